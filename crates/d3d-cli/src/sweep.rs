//! `d3d sweep --config sweeps/NAME.toml`: the paper's experiment grid (D3D §IV-B, Fig. 4-5:
//! tasks × offline datasets × algorithms × training seeds, each evaluated under random frame
//! drops at a list of drop rates) run as child processes of this binary, resumable, with a
//! markdown table, a JSON aggregate and a figure per task and dataset.
//!
//! # The sweep file (TOML)
//! Relative paths (`out`, dataset files, policy files) are relative to the current directory.
//! ```toml
//! out = "runs/sweep-fig4"          # required: the folder the cells live in
//! drop_rates = [0.0, 0.2, 0.4]     # required: drop rates μ, each a number in [0, 1)
//! seeds = [0, 1, 2]                # required: training seeds (one cell per seed)
//! episodes = 10                    # optional (10): evaluation episodes per (cell, drop rate)
//! eval_seed = 0                    # optional (0): seed of the evaluation episodes and drops
//! jobs = 2                         # optional (number of cores): cells at once; --jobs overrides
//!
//! [[tasks]]                        # required, one or more
//! env = "Hopper-v4"                # required: Gymnasium ID (`d3d envs`)
//! datasets = { medium-expert = "data/hopper-v4-medium-expert.hdf5" }
//!                                  # name = D4RL HDF5 file or Minari folder; required when an
//!                                  # algo trains; the name labels tables, figures and folders
//! [[algos]]                        # required, one or more
//! label = "D3D"                    # required: the method's name (rows, legends, folders)
//! algo = "d3d"                     # required: d3d | dt | defog (trained offline on each
//!                                  # dataset) | td3 (a frozen online policy, evaluated only)
//! preset = "cpu"                   # d3d/dt/defog, required: paper | cpu | tiny
//! steps = 150000                   # d3d/dt/defog, optional: training steps (the preset's;
//!                                  # DeFog: the masked phase, its fine-tuning follows)
//! estimation = ["iterative", "direct"]  # d3d only, optional: how D3D fills a dropped frame
//!                                  # (default all three: iterative, direct, hold)
//! policy = "expert"                # td3 only, required: expert | medium (policies/ENV/) or a
//!                                  # policy file
//! runs = { "Hopper-v4/medium-expert" = "policies/Hopper-v4/d3d-cpu" }
//!                                  # d3d/dt/defog, optional: runs trained already,
//!                                  # "ENV/DATASET" = run folder; each is evaluated, not
//!                                  # trained. Without `preset` the algo has no other cells
//!                                  # (a run is one cell whatever the seeds); with `preset` a
//!                                  # run stands for the training seed in its config.toml and
//!                                  # the sweep trains the other seeds
//! configs = { "Walker2d-v4" = "sweeps/walker2d-d3d-cpu.toml" }
//!                                  # d3d/dt/defog with `preset`, optional: a full config
//!                                  # (`d3d train --config`: a run's config.toml, edited) per
//!                                  # env, trained there instead of the preset, its seed and
//!                                  # (with `steps`) steps set per cell; checked before
//!                                  # anything runs. The time estimate still uses the preset's
//! ```
//! Unknown keys, a missing required key, a dataset or policy file that is not there, a drop
//! rate that is not a number or is outside [0, 1), duplicate labels, envs, seeds or rates are
//! errors naming the file and the key (one line, exit 2), found before anything runs.
//!
//! # Cells
//! A cell is (task, dataset, algo, seed), in `<out>/<env>/<dataset>/<label>/seed<S>/`: `run/`
//! (the `d3d train` run folder), `results.json` (`d3d eval --json`), `train.log` and
//! `eval.log` (the children's stdout and stderr, appended, one `# ...` header line per
//! attempt). A `td3` algo is not trained and does not depend on the dataset or the training
//! seed, so it is one cell per task, `<out>/<env>/<label>/results.json` (with `eval.log`),
//! shown in every dataset's table and figure of that task (the paper: "TD3 [is an] online
//! algorithm, so [its] performance does not change with the dataset in the same task"). An
//! algo's `runs` are evaluated only too: one cell per listed (env, dataset),
//! `<out>/<env>/<dataset>/<label>/pretrained/` (`results.json`, `eval.log`), evaluating the
//! given run folder (never written to); it counts as one seed. An algo with both `runs` and
//! `preset` has trained cells too, for each seed of the sweep that the (env, dataset)'s run
//! was not trained with (e.g. the shipped seed-0 model plus trained seeds 1 and 2).
//! Cells run in this order: the evaluation-only cells first, then seed by seed (all tasks,
//! datasets and algos of the first seed before any of the second), so the tables fill in early.
//!
//! Each cell runs as child processes of this executable on one core (`--threads 1` and
//! `RAYON_NUM_THREADS=1`, [`child_command`]):
//! `d3d train --algo A --env ENV --dataset FILE --preset P [--steps N] --seed S --out CELL/run
//! --threads 1 [--resume]` (`--resume` when `CELL/run/config.toml` exists; `--config FILE`
//! instead of `--preset` for an env in `configs`, and neither on `--resume`: a run keeps the
//! config it started with; a cell whose run has another config than the one the sweep gives it
//! now, after a `configs`, `preset` or `steps` change, is named in a warning and in `--dry-run`
//! as `other config`, and kept: delete its folder to redo it), then `d3d eval
//! --run CELL/run --drop-rates .. --episodes N --seed EVAL_SEED --label LABEL --dataset NAME
//! --json CELL/results.json --threads 1` (`--estimation ..` for d3d); a td3 cell is `d3d eval
//! --env ENV --policy P --drop-rates .. --episodes N --seed EVAL_SEED --label LABEL --json ..`.
//!
//! # Resuming
//! A cell is done when its `results.json` parses and holds every (drop rate, estimation) of
//! the sweep with its episode count and eval seed (`d3d eval --json` writes atomically); done
//! cells are skipped (a line on stdout and a `skip` event). Any other cell is run again: a
//! trained one with `--resume`, which continues from the run's last checkpoint (or returns at
//! once when training had finished), then evaluated. Children get `PR_SET_PDEATHSIG`
//! (SIGKILL) on Linux, so a killed sweep leaves no orphan trainers behind. Every event is a
//! JSON line in `<out>/sweep.jsonl`, with `time` and its sweep's `sweep_id`: `sweep` (the
//! start: cells, jobs, pid), `skip`, `start` (one per child process: `phase` train or eval,
//! `pid`, `resume`), `wait_memory`, `done` (`seconds` of the cell), `failed` (`phase`,
//! `seconds`, `error`: the log's last error line).
//!
//! # Parallel cells and memory
//! Up to `jobs` cells run at once, and a cell starts only when its estimated peak memory fits:
//! estimate + Σ over running cells of (their estimate − their current RSS) ≤ MemAvailable
//! (/proc/meminfo); otherwise it waits for a running cell to end. A cell that does not fit when
//! nothing else runs is started anyway, with a warning. The estimate ([`mem_estimate`]) is
//! 1.25 × (libtorch runtime 170 MiB + 2 × the dataset's size on disk + the (algo, preset)
//! model's training footprint, [`Cost::model_mib`]); the numbers are peak RSS measured with
//! `/usr/bin/time -v d3d train ...` (2-core VM): `--preset tiny` on a 0.4 MB dataset 167 MB,
//! on a 40 MB one 233 MB (the factor 2), d3d `cpu` 248 MB, d3d `paper` 1.74 GB (others: [`cost`]).
//!
//! # `--report`
//! Writes the results below from the cells done so far and runs nothing (no `sweep.jsonl`
//! events): the tables of a grid that takes several sessions, or of a killed sweep. The
//! datasets need not exist here (only the cells' results are read), so a clone of a grid's
//! committed results can be tabled without them.
//!
//! # `--dry-run`
//! Prints every cell with its status (done; partial, with the step of the run's last
//! checkpoint; to do), its estimated time and memory, and the sweep's estimated time:
//! Σ cell times / jobs (at least the longest cell). A cell's time is (steps left) / steps per
//! second + (drop rates × estimations × the env's episode limit) × decision ms of a batch of
//! `episodes` episodes + 1 s per child process (start-up and dataset load), from the table in
//! [`cost`]: one libtorch thread on the 2-core VM d3d is developed on, each entry with its
//! source; the entries not measured yet (defog `paper`, dt/defog `tiny`) are placeholders,
//! marked `*` in the listing. The eval part is an upper bound (episodes that fall end before
//! the limit). Total steps come from the run's config.toml, else from the preset.
//!
//! The table is one machine on one day; the cells already run into `out` say how fast this
//! machine is ([`Calibration`]). From `sweep.jsonl`, each cell that was trained in one go (or
//! resumed from a logged step) and went on to its evaluation gives a train-phase ratio
//! measured ÷ table time, each evaluation that ended `done` an eval-phase ratio; an algo
//! entry's train and eval times are then scaled by the median of its last 3 ratios of that
//! phase (the listing prints the factors). Entries with none keep the table's time. Those cells
//! are this sweep's and any other of its tasks and labels in the log (a subset sweep's other
//! seeds and datasets). A phase counts only when one sweep process logged both its ends (each
//! event carries its sweep's `sweep_id`, `<pid>@<unix ms>`), so sweeps run side by side into
//! one `out` calibrate too, and a cell that a killed sweep left is timed only from its restart.
//!
//! # Results
//! After the cells (also when all were skipped, and when some failed): `<out>/results.md`, one
//! table per task and dataset, rows = methods (the label, `LABEL-ESTIMATION` for each of D3D's
//! estimations), columns = drop rates, entries = D4RL normalized score (raw return where the
//! task has no reference scores), mean over the seeds of each seed's mean ± the 95% Student t
//! CI over seeds, and the seeds done; a method with a single seed done (td3 always) shows the
//! CI over its episodes instead, marked "(1 seed: CI over episodes)". Below each table, for the
//! methods with several seeds, each seed's own mean and which training seed it is (results.json:
//! `per_seed` per point, `seeds` per method, in the same order). One figure per task and
//! dataset, `<out>/fig-<env>-<dataset>.png` and `.svg` (the layout of `d3d plot`), and the
//! aggregate as `<out>/results.json`. A failed cell does not stop the others: the sweep
//! reports each failed cell and its log's last error line at the end and exits 2.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fmt::Display;
use std::fs::OpenOptions;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, Context, Result};
use clap::Args;
use d3d_core::mean_ci;
use d3d_nn::d3d::Preset;
use d3d_nn::dt::DtConfig;
use indicatif::{ProgressBar, ProgressStyle};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::plot::{write_figure, Series};

#[derive(Args)]
pub struct SweepArgs {
    /// The sweep file (TOML: tasks, datasets, algos, seeds, drop rates; see sweeps/*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Print every cell with its status (done / partial / to do) and the estimated time; run
    /// nothing.
    #[arg(long)]
    dry_run: bool,
    /// Write results.md, results.json and the figures from the cells done so far; run
    /// nothing (a grid that takes several sessions, or a sweep that was killed).
    #[arg(long, conflicts_with = "dry_run")]
    report: bool,
    /// Cells at once (default: the sweep file's `jobs`, else the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
}

/// The algorithms a sweep runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
enum Algo {
    /// D3D (trained offline; evaluated with each `estimation`).
    D3d,
    /// Decision Transformer (trained offline; holds the last observation).
    Dt,
    /// DeFog (trained offline; holds the last observation).
    Defog,
    /// A frozen TD3 policy (trained online beforehand): evaluated only.
    Td3,
}

impl Algo {
    fn name(self) -> &'static str {
        match self {
            Algo::D3d => "d3d",
            Algo::Dt => "dt",
            Algo::Defog => "defog",
            Algo::Td3 => "td3",
        }
    }

    /// Trained offline on a dataset (one cell per dataset and seed); td3 is evaluated only.
    fn trained(self) -> bool {
        self != Algo::Td3
    }

    /// The `d3d train --algo` of a trained algo.
    fn train_algo(self) -> Option<crate::train::Algo> {
        match self {
            Algo::D3d => Some(crate::train::Algo::D3d),
            Algo::Dt => Some(crate::train::Algo::Dt),
            Algo::Defog => Some(crate::train::Algo::Defog),
            Algo::Td3 => None,
        }
    }
}

/// The `--preset` value of a model preset.
fn preset_name(p: Preset) -> &'static str {
    match p {
        Preset::Paper => "paper",
        Preset::Cpu => "cpu",
        Preset::Tiny => "tiny",
    }
}

/// D3D's estimation modes (`d3d eval --estimation`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum Estimation {
    Iterative,
    Direct,
    Hold,
}

impl Estimation {
    fn name(self) -> &'static str {
        match self {
            Estimation::Iterative => "iterative",
            Estimation::Direct => "direct",
            Estimation::Hold => "hold",
        }
    }
}

/// A named offline dataset of a task.
struct DatasetRef {
    name: String,
    path: PathBuf,
    /// Size on disk (a Minari folder: its files together).
    bytes: u64,
}

struct Task {
    env: String,
    /// In name order.
    datasets: Vec<DatasetRef>,
    /// Steps per episode at most (the env's time limit).
    max_episode_steps: usize,
}

struct AlgoSpec {
    label: String,
    algo: Algo,
    /// Trained algos only.
    preset: Option<Preset>,
    steps: Option<usize>,
    /// d3d: the `estimation` list; the others hold the last observation.
    estimation: Vec<Estimation>,
    /// td3 only.
    policy: Option<String>,
    /// Trained algos: already-trained run folders to evaluate instead of training, per
    /// (env, dataset name); such an algo has no other cells.
    runs: Option<Vec<PretrainedRun>>,
    /// Trained algos: a full config file per env, trained instead of the preset there.
    configs: Vec<(String, PathBuf)>,
}

/// One entry of an algo's `runs` table.
struct PretrainedRun {
    env: String,
    dataset: String,
    dir: PathBuf,
    /// The env and training seed in the run's config.toml.
    run_env: Option<String>,
    seed: Option<u64>,
}

impl AlgoSpec {
    /// The `configs` file for `env`, if any.
    fn config_for(&self, env: &str) -> Option<&Path> {
        self.configs
            .iter()
            .find(|(e, _)| e == env)
            .map(|(_, p)| p.as_path())
    }

    /// Trains cells: an offline algo with a preset (one without is only its `runs`).
    fn trains(&self) -> bool {
        self.algo.trained() && self.preset.is_some()
    }

    /// A pretrained run stands for this (env, dataset, seed), so the seed is not trained.
    fn pretrained(&self, env: &str, dataset: &str, seed: u64) -> bool {
        self.runs.iter().flatten().any(|r| {
            r.env == env && r.dataset == dataset && (self.preset.is_none() || r.seed == Some(seed))
        })
    }

    /// The row name of an estimation: `LABEL-ESTIMATION` for D3D, the label for the others.
    fn method(&self, est: Estimation) -> String {
        match self.algo {
            Algo::D3d => format!("{}-{}", self.label, est.name()),
            _ => self.label.clone(),
        }
    }
}

/// A validated sweep file.
struct Sweep {
    file: String,
    out: PathBuf,
    drop_rates: Vec<f64>,
    seeds: Vec<u64>,
    episodes: usize,
    eval_seed: u64,
    jobs: Option<usize>,
    tasks: Vec<Task>,
    algos: Vec<AlgoSpec>,
}

// ---------------------------------------------------------------------------------------------
// Reading the sweep file

/// One TOML table of the sweep file and its dotted key path (for errors naming the key).
struct Keys<'a> {
    file: &'a str,
    at: String,
    table: &'a toml::Table,
}

impl<'a> Keys<'a> {
    fn name(&self, key: &str) -> String {
        if self.at.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.at)
        }
    }

    fn error(&self, key: &str, msg: impl Display) -> anyhow::Error {
        anyhow!("sweep file {}: key `{}`: {msg}", self.file, self.name(key))
    }

    fn get<T: DeserializeOwned>(&self, key: &str) -> Result<Option<T>> {
        self.table
            .get(key)
            .map(|v| {
                v.clone()
                    .try_into::<T>()
                    .map_err(|e| self.error(key, e.message()))
            })
            .transpose()
    }

    fn need<T: DeserializeOwned>(&self, key: &str) -> Result<T> {
        self.get(key)?.ok_or_else(|| self.error(key, "missing"))
    }

    fn has(&self, key: &str) -> bool {
        self.table.contains_key(key)
    }

    /// Errors on the first key not in `allowed`.
    fn allow(&self, allowed: &[&str]) -> Result<()> {
        match self.table.keys().find(|k| !allowed.contains(&k.as_str())) {
            Some(k) => Err(self.error(k, format!("unknown key (known: {})", allowed.join(", ")))),
            None => Ok(()),
        }
    }

    /// A required, non-empty array of tables (`[[key]]`).
    fn tables(&self, key: &str) -> Result<Vec<Keys<'a>>> {
        let v = self
            .table
            .get(key)
            .ok_or_else(|| self.error(key, "missing"))?;
        let arr = v
            .as_array()
            .ok_or_else(|| self.error(key, "must be an array of tables ([[...]])"))?;
        if arr.is_empty() {
            return Err(self.error(key, "must not be empty"));
        }
        arr.iter()
            .enumerate()
            .map(|(i, v)| {
                let at = format!("{}[{i}]", self.name(key));
                v.as_table()
                    .map(|table| Keys {
                        file: self.file,
                        at: at.clone(),
                        table,
                    })
                    .ok_or_else(|| anyhow!("sweep file {}: key `{at}`: must be a table", self.file))
            })
            .collect()
    }
}

/// A name that is safe as a folder name: letters, digits, `-`, `_`, `.`, `+`, not starting
/// with `.`.
fn check_name(keys: &Keys, key: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.+".contains(c));
    if ok {
        Ok(())
    } else {
        Err(keys.error(
            key,
            format!("`{name}`: use letters, digits, -, _, ., + (it names a folder)"),
        ))
    }
}

/// Bytes of a file, or of the files under a folder.
fn disk_size(path: &Path) -> u64 {
    let Ok(meta) = std::fs::metadata(path) else {
        return 0;
    };
    if meta.is_file() {
        return meta.len();
    }
    std::fs::read_dir(path)
        .map(|rd| rd.flatten().map(|e| disk_size(&e.path())).sum())
        .unwrap_or(0)
}

/// Whether the datasets a sweep names must exist: to run or list cells they must; `--report`
/// only reads the cells' results, so a grid finished on another machine can be tabled there.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Datasets {
    Needed,
    Optional,
}

fn parse(path: &Path, need: Datasets) -> Result<Sweep> {
    let file = path.display().to_string();
    let text =
        std::fs::read_to_string(path).with_context(|| format!("sweep file {file}: cannot read"))?;
    let root: toml::Table = toml::from_str(&text).map_err(|e| {
        let line = e
            .span()
            .map(|s| format!("line {}: ", text[..s.start].matches('\n').count() + 1))
            .unwrap_or_default();
        anyhow!("sweep file {file}: {line}{}", e.message())
    })?;
    let top = Keys {
        file: &file,
        at: String::new(),
        table: &root,
    };
    top.allow(&[
        "out",
        "drop_rates",
        "seeds",
        "episodes",
        "eval_seed",
        "jobs",
        "tasks",
        "algos",
    ])?;
    let out: String = top.need("out")?;
    if out.is_empty() {
        return Err(top.error("out", "must not be empty"));
    }
    let rates: Vec<toml::Value> = top.need("drop_rates")?;
    if rates.is_empty() {
        return Err(top.error("drop_rates", "must not be empty"));
    }
    let mut drop_rates: Vec<f64> = Vec::new();
    for (i, v) in rates.into_iter().enumerate() {
        let key = format!("drop_rates[{i}]");
        let r: f64 = v.try_into().map_err(|e| top.error(&key, e.message()))?;
        if !(r.is_finite() && (0.0..1.0).contains(&r)) {
            return Err(top.error(&key, format!("{r} is outside [0, 1)")));
        }
        if drop_rates.contains(&r) {
            return Err(top.error(&key, format!("{r} is listed twice")));
        }
        drop_rates.push(r);
    }
    let seeds: Vec<u64> = top.need("seeds")?;
    if seeds.is_empty() {
        return Err(top.error("seeds", "must not be empty"));
    }
    if let Some(s) = seeds
        .iter()
        .enumerate()
        .find(|(i, s)| seeds[..*i].contains(s))
    {
        return Err(top.error("seeds", format!("{} is listed twice", s.1)));
    }
    let episodes: usize = top.get("episodes")?.unwrap_or(10);
    if episodes == 0 {
        return Err(top.error("episodes", "must be at least 1"));
    }
    let eval_seed: u64 = top.get("eval_seed")?.unwrap_or(0);
    let jobs: Option<usize> = top.get("jobs")?;
    if jobs == Some(0) {
        return Err(top.error("jobs", "must be at least 1"));
    }

    let mut algos: Vec<AlgoSpec> = Vec::new();
    let algo_keys = top.tables("algos")?;
    for a in &algo_keys {
        a.allow(&[
            "label",
            "algo",
            "preset",
            "steps",
            "estimation",
            "policy",
            "runs",
            "configs",
        ])?;
        let label: String = a.need("label")?;
        check_name(a, "label", &label)?;
        if algos.iter().any(|o| o.label == label) {
            return Err(a.error("label", format!("`{label}` is used twice")));
        }
        let algo: Algo = a.need("algo")?;
        let spec = if algo.trained() {
            if a.has("policy") {
                return Err(a.error("policy", "only for algo = \"td3\""));
            }
            let runs = match a.table.get("runs") {
                None => None,
                Some(v) => Some(pretrained_runs(a, v, algo)?),
            };
            if runs.is_some() && !a.has("preset") && a.has("steps") {
                return Err(a.error(
                    "steps",
                    "not with `runs` alone (the runs are trained already; add `preset` to \
                     train the other seeds)",
                ));
            }
            let preset: Option<Preset> = if runs.is_some() {
                a.get("preset")?
            } else {
                Some(a.need("preset")?)
            };
            let steps: Option<usize> = a.get("steps")?;
            if steps == Some(0) {
                return Err(a.error("steps", "must be at least 1"));
            }
            let configs = match a.table.get("configs") {
                None => Vec::new(),
                Some(_) if preset.is_none() => {
                    return Err(a.error(
                        "configs",
                        "needs `preset` (an algo with `runs` alone trains nothing)",
                    ))
                }
                Some(v) => env_configs(a, v, algo)?,
            };
            let estimation = if algo == Algo::D3d {
                let e: Vec<Estimation> = a.get("estimation")?.unwrap_or_else(|| {
                    vec![Estimation::Iterative, Estimation::Direct, Estimation::Hold]
                });
                if e.is_empty() {
                    return Err(a.error("estimation", "must not be empty"));
                }
                if e.iter().enumerate().any(|(i, x)| e[..i].contains(x)) {
                    return Err(a.error("estimation", "lists a mode twice"));
                }
                e
            } else {
                if a.has("estimation") {
                    return Err(a.error(
                        "estimation",
                        "only for algo = \"d3d\" (dt and defog hold the last observation)",
                    ));
                }
                vec![Estimation::Hold]
            };
            AlgoSpec {
                label,
                algo,
                preset,
                steps,
                estimation,
                policy: None,
                runs,
                configs,
            }
        } else {
            for key in ["preset", "steps", "estimation", "runs", "configs"] {
                if a.has(key) {
                    return Err(
                        a.error(key, "not for algo = \"td3\" (a frozen policy, not trained)")
                    );
                }
            }
            AlgoSpec {
                label,
                algo,
                preset: None,
                steps: None,
                estimation: vec![Estimation::Hold],
                policy: Some(a.need("policy")?),
                runs: None,
                configs: Vec::new(),
            }
        };
        algos.push(spec);
    }
    let trains = algos.iter().any(|a| a.algo.trained());

    let mut tasks: Vec<Task> = Vec::new();
    for t in top.tables("tasks")? {
        t.allow(&["env", "datasets"])?;
        let env: String = t.need("env")?;
        if !d3d_mujoco::env_ids().any(|id| id == env) {
            return Err(t.error("env", format!("unknown env `{env}` (see `d3d envs`)")));
        }
        if tasks.iter().any(|o| o.env == env) {
            return Err(t.error("env", format!("`{env}` is listed twice")));
        }
        let spec = d3d_mujoco::make(&env, &d3d_mujoco::EnvOptions::default())
            .map_err(|e| t.error("env", e))?
            .spec()
            .clone();
        let mut datasets = Vec::new();
        match t.table.get("datasets") {
            None if trains => {
                return Err(t.error("datasets", "missing (an algo trains on the datasets)"))
            }
            None => {}
            Some(v) => {
                let table = v
                    .as_table()
                    .ok_or_else(|| t.error("datasets", "must be a table of name = \"path\""))?;
                let d = Keys {
                    file: &file,
                    at: t.name("datasets"),
                    table,
                };
                if trains && table.is_empty() {
                    return Err(t.error("datasets", "must not be empty"));
                }
                for name in table.keys() {
                    check_name(&d, name, name)?;
                    let path: PathBuf = d.need::<String>(name)?.into();
                    if need == Datasets::Needed && !path.exists() {
                        return Err(d.error(name, format!("{}: no such file", path.display())));
                    }
                    datasets.push(DatasetRef {
                        name: name.clone(),
                        bytes: disk_size(&path),
                        path,
                    });
                }
            }
        }
        tasks.push(Task {
            env,
            datasets,
            max_episode_steps: spec.max_episode_steps,
        });
    }

    // per-env configs name tasks of the sweep
    for (a, keys) in algos.iter().zip(&algo_keys) {
        for (env, _) in &a.configs {
            if !tasks.iter().any(|t| &t.env == env) {
                return Err(keys.error(
                    &format!("configs.\"{env}\""),
                    format!("{env} is not a task of the sweep"),
                ));
            }
        }
    }

    // pretrained runs: each names a task and one of its datasets, and was made for that env
    for (a, keys) in algos.iter().zip(&algo_keys) {
        for r in a.runs.iter().flatten() {
            let key = format!("runs.\"{}/{}\"", r.env, r.dataset);
            let Some(task) = tasks.iter().find(|t| t.env == r.env) else {
                return Err(keys.error(&key, format!("{} is not a task of the sweep", r.env)));
            };
            if !task.datasets.iter().any(|d| d.name == r.dataset) {
                return Err(
                    keys.error(&key, format!("{} is not a dataset of {}", r.dataset, r.env))
                );
            }
            let run_env = &r.run_env;
            if run_env.as_deref() != Some(r.env.as_str()) {
                return Err(keys.error(
                    &key,
                    format!(
                        "{}: a run for {}, not {}",
                        r.dir.display(),
                        run_env.as_deref().unwrap_or("an unknown env"),
                        r.env
                    ),
                ));
            }
        }
    }

    // evaluation-only cells: the policy exists for each task, the folder is not a dataset's
    for (a, keys) in algos.iter().zip(&algo_keys) {
        let Some(policy) = &a.policy else { continue };
        for task in &tasks {
            if task.datasets.iter().any(|d| d.name == a.label) {
                return Err(keys.error(
                    "label",
                    format!(
                        "`{}` is also a dataset of {} (both name a folder)",
                        a.label, task.env
                    ),
                ));
            }
            let resolved = crate::eval::resolve_policy(policy, &task.env)
                .map_err(|e| keys.error("policy", format!("{policy}: {e:#}")))?;
            if let Some(p) = resolved {
                if !p.is_file() {
                    return Err(keys.error(
                        "policy",
                        format!("{}: no such file (for {})", p.display(), task.env),
                    ));
                }
            }
        }
    }

    Ok(Sweep {
        file,
        out: PathBuf::from(out),
        drop_rates,
        seeds,
        episodes,
        eval_seed,
        jobs,
        tasks,
        algos,
    })
}

// ---------------------------------------------------------------------------------------------
// Cells and their status

#[derive(Clone)]
struct Cell {
    /// `<env>/<dataset>/<label>/seed<S>`, `<env>/<label>` for a frozen policy, or
    /// `<env>/<dataset>/<label>/pretrained` for a run given in `runs`.
    name: String,
    dir: PathBuf,
    /// A pretrained run's folder (`runs`); else `dir/run`.
    run: Option<PathBuf>,
    task: usize,
    /// Trained cells only.
    dataset: Option<usize>,
    algo: usize,
    /// The seed this cell trains with (trained cells only).
    seed: Option<u64>,
    /// The training seed of the cell's model, for the report: `seed`, or a pretrained run's
    /// (its config.toml); `None` for frozen policies.
    train_seed: Option<u64>,
}

impl Cell {
    fn run_dir(&self) -> PathBuf {
        self.run.clone().unwrap_or_else(|| self.dir.join("run"))
    }

    /// The cell trains before it is evaluated (not a frozen policy or a pretrained run).
    fn trains(&self, sw: &Sweep) -> bool {
        self.run.is_none() && sw.algos[self.algo].trains()
    }

    fn results(&self) -> PathBuf {
        self.dir.join("results.json")
    }
}

/// The cells in run order: evaluation-only first, then seed by seed.
fn cells(sw: &Sweep) -> Vec<Cell> {
    let mut cells = Vec::new();
    for (ti, t) in sw.tasks.iter().enumerate() {
        for (ai, a) in sw.algos.iter().enumerate() {
            if !a.algo.trained() {
                let name = format!("{}/{}", t.env, a.label);
                cells.push(Cell {
                    dir: sw.out.join(&name),
                    name,
                    run: None,
                    task: ti,
                    dataset: None,
                    algo: ai,
                    seed: None,
                    train_seed: None,
                });
            }
            for r in a.runs.iter().flatten().filter(|r| r.env == t.env) {
                let Some(di) = t.datasets.iter().position(|d| d.name == r.dataset) else {
                    continue;
                };
                let name = format!("{}/{}/{}/pretrained", t.env, r.dataset, a.label);
                cells.push(Cell {
                    dir: sw.out.join(&name),
                    name,
                    run: Some(r.dir.clone()),
                    task: ti,
                    dataset: Some(di),
                    algo: ai,
                    seed: None,
                    train_seed: r.seed,
                });
            }
        }
    }
    for &seed in &sw.seeds {
        for (ti, t) in sw.tasks.iter().enumerate() {
            for (di, d) in t.datasets.iter().enumerate() {
                for (ai, a) in sw.algos.iter().enumerate() {
                    if a.trains() && !a.pretrained(&t.env, &d.name, seed) {
                        let name = format!("{}/{}/{}/seed{seed}", t.env, d.name, a.label);
                        cells.push(Cell {
                            dir: sw.out.join(&name),
                            name,
                            run: None,
                            task: ti,
                            dataset: Some(di),
                            algo: ai,
                            seed: Some(seed),
                            train_seed: Some(seed),
                        });
                    }
                }
            }
        }
    }
    cells
}

/// The parts of a `d3d eval --json` file the sweep reads.
#[derive(Deserialize)]
struct EvalFile {
    /// Episodes per setting.
    #[serde(default)]
    episodes: Option<usize>,
    #[serde(default)]
    seed: Option<u64>,
    results: Vec<EvalSetting>,
}

#[derive(Deserialize)]
struct EvalSetting {
    drop_rate: f64,
    estimation: String,
    return_mean: f64,
    return_ci95: Option<f64>,
    normalized_mean: Option<f64>,
    normalized_ci95: Option<f64>,
}

fn read_results(path: &Path) -> Option<EvalFile> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

impl EvalFile {
    fn setting(&self, rate: f64, est: Estimation) -> Option<&EvalSetting> {
        self.results
            .iter()
            .find(|s| (s.drop_rate - rate).abs() < 1e-9 && s.estimation == est.name())
    }

    /// Holds every (drop rate, estimation) of the sweep, with its episodes and eval seed.
    fn covers(&self, sw: &Sweep, algo: &AlgoSpec) -> bool {
        self.episodes.is_none_or(|e| e == sw.episodes)
            && self.seed.is_none_or(|s| s == sw.eval_seed)
            && sw.drop_rates.iter().all(|&r| {
                algo.estimation
                    .iter()
                    .all(|&e| self.setting(r, e).is_some())
            })
    }
}

enum Status {
    Done,
    /// A run folder exists (its last checkpoint's step), or a results.json that does not cover
    /// the sweep's settings.
    Partial {
        step: Option<usize>,
        stale_results: bool,
    },
    Todo,
}

/// A trained cell whose run (finished or partial) has another config than the one the sweep
/// gives the cell now (its `configs` file, `preset` or `steps` changed since): what the sweep
/// would train it from, for a warning. The cell keeps its results; the sweep does not delete
/// a run to retrain it.
fn other_config(sw: &Sweep, cell: &Cell) -> Option<String> {
    let dir = cell.run_dir();
    if !cell.trains(sw) || !dir.join("config.toml").is_file() {
        return None;
    }
    let a = &sw.algos[cell.algo];
    let env = &sw.tasks[cell.task].env;
    let (algo, preset, seed) = (a.algo.train_algo()?, a.preset?, cell.seed?);
    let config = a.config_for(env);
    match crate::train::run_has_config(algo, env, &dir, config, preset, seed, a.steps) {
        Ok(false) => Some(match config {
            Some(p) => p.display().to_string(),
            None => format!("preset `{}`", preset_name(preset)),
        }),
        // an unreadable config.toml is the training's error to report
        Ok(true) | Err(_) => None,
    }
}

fn status(sw: &Sweep, cell: &Cell) -> Status {
    let algo = &sw.algos[cell.algo];
    let mut stale_results = false;
    if let Some(r) = read_results(&cell.results()) {
        if r.covers(sw, algo) {
            return Status::Done;
        }
        stale_results = true;
    }
    if cell.trains(sw) && cell.run_dir().join("config.toml").is_file() {
        return Status::Partial {
            step: checkpoint_step(&cell.run_dir()),
            stale_results,
        };
    }
    if stale_results {
        Status::Partial {
            step: None,
            stale_results,
        }
    } else {
        Status::Todo
    }
}

/// The step a resumed run continues from: `state.json`'s `step` (written at each
/// checkpoint), else the last `step` of `metrics.jsonl`, else 0.
fn checkpoint_step(run: &Path) -> Option<usize> {
    let from_state = std::fs::read_to_string(run.join("state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["step"].as_u64());
    let from_metrics = || {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .ok()?
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["step"].as_u64())
    };
    from_state.or_else(from_metrics).map(|s| s as usize)
}

// ---------------------------------------------------------------------------------------------
// Time and memory estimates

/// What a cell costs on one libtorch thread of the 2-core VM d3d is developed on.
struct Cost {
    /// Training steps per second (the whole loop: sampling, logging, checkpoints).
    steps_per_sec: f64,
    /// Milliseconds per env step of `n` episodes batched = `decision_ms` + `n` ×
    /// `decision_ms_per_episode`.
    decision_ms: f64,
    decision_ms_per_episode: f64,
    /// Peak training RSS above the runtime's, MiB.
    model_mib: f64,
    /// Measured (false: a placeholder).
    measured: bool,
}

/// Start-up of one child process (libtorch, MuJoCo, the dataset), seconds: `d3d train
/// --preset tiny --steps 30` takes 1.28 s in all, `d3d eval` of a small run 0.5 s.
const PROCESS_SECONDS: f64 = 1.0;
/// Peak RSS of `d3d train --preset tiny` on a 0.4 MB dataset: 167 MB.
const RUNTIME_MIB: f64 = 170.0;
/// A 40 MB dataset file raised the peak by 66 MB (tiny preset): ×1.65, rounded up.
const DATASET_FACTOR: f64 = 2.0;
/// Safety margin on the memory estimate.
const MEM_MARGIN: f64 = 1.25;

/// The cost table: one libtorch thread of the 2-core VM d3d is developed on (other jobs may
/// have shared it), Hopper-v4 dims; train speeds from the runs' `time/it_per_sec`, peak RSS
/// from `/usr/bin/time -v` on a 40 MB dataset, decisions from `d3d eval` wall times
/// (1 and 10 episodes, minus 0.5 s start-up, over the longest episode's steps). Sources:
/// - d3d `paper`: 2415 ms per train step (docs/d3d.md, `d3d bench d3d`), 1.74 GB peak; its
///   decision (10 s per episode) is derived, not measured: ≈ 25 ms per U-Net row forward (a
///   third of the 2.4 s step over 32 rows) × 2 CFG rows × 200 DDPM steps.
/// - d3d `cpu`: 47 steps/s over a whole run; decisions 7.8 ms for one episode, 20.0 ms for 10
///   batched (docs/d3d.md); 248 MB peak.
/// - d3d `tiny`: 300 steps in 4.7 s with start-up; decision a rough guess (~25-step episodes).
/// - dt `cpu` 11 steps/s, 315 MB, decisions ≈ 1.6 / 2.6 ms (1 / 10 episodes); dt `paper`
///   3.7 steps/s, 440 MB, decisions rough (30-step episodes); defog `cpu` 10 (masked) to 14
///   (fine-tuning) steps/s, 314 MB, decisions ≈ 1.5 / 3.2 ms.
/// - defog `paper`, dt and defog `tiny`: placeholders, not measured (marked in `--dry-run`);
///   defog `paper` scaled from dt `paper` by its FLOPs (4× wider, 4/3 deeper, 4× the batch).
/// - td3: 10 episodes × 1000 steps in 0.6 s (`d3d eval --policy expert`).
fn cost(algo: Algo, preset: Option<Preset>) -> Cost {
    let c = |steps_per_sec, decision_ms, per_ep, model_mib, measured| Cost {
        steps_per_sec,
        decision_ms,
        decision_ms_per_episode: per_ep,
        model_mib,
        measured,
    };
    match (algo, preset.unwrap_or(Preset::Cpu)) {
        (Algo::D3d, Preset::Paper) => c(0.41, 0.0, 10_000.0, 1550.0, true),
        (Algo::D3d, Preset::Cpu) => c(47.0, 6.7, 1.33, 60.0, true),
        (Algo::D3d, Preset::Tiny) => c(80.0, 3.0, 0.3, 20.0, true),
        (Algo::Dt, Preset::Paper) => c(3.7, 3.0, 0.7, 190.0, true),
        (Algo::Dt, Preset::Cpu) => c(11.0, 1.5, 0.12, 70.0, true),
        (Algo::Defog, Preset::Paper) => c(0.05, 10.0, 5.0, 800.0, false),
        (Algo::Defog, Preset::Cpu) => c(11.0, 1.4, 0.18, 70.0, true),
        (Algo::Dt | Algo::Defog, Preset::Tiny) => c(100.0, 1.0, 0.1, 30.0, false),
        (Algo::Td3, _) => c(f64::INFINITY, 0.02, 0.06, 0.0, true),
    }
}

/// Training steps of a cell's run in all (DeFog: the masked phase + fine-tuning): the run's
/// config.toml (`train_steps` + `finetune_steps`), else the preset's (`Preset::config`,
/// `DtConfig::preset`), with the algo's `steps` in place of `train_steps`.
fn target_steps(sw: &Sweep, cell: &Cell) -> usize {
    let a = &sw.algos[cell.algo];
    let from_run = std::fs::read_to_string(cell.run_dir().join("config.toml"))
        .ok()
        .and_then(|t| toml::from_str::<toml::Table>(&t).ok())
        .and_then(|t| {
            let n = |k: &str| {
                t.get(k)
                    .and_then(toml::Value::as_integer)
                    .map(|v| v as usize)
            };
            Some((n("train_steps")?, n("finetune_steps").unwrap_or(0)))
        });
    let env = &sw.tasks[cell.task].env;
    let preset = a.preset.unwrap_or(Preset::Cpu);
    let (train, finetune) = from_run.unwrap_or_else(|| match a.algo {
        Algo::D3d => (preset.config(env).train_steps, 0),
        Algo::Dt | Algo::Defog => {
            let c = DtConfig::preset(preset, env, a.algo == Algo::Defog);
            (c.train_steps, c.finetune_steps)
        }
        Algo::Td3 => (0, 0),
    });
    a.steps.unwrap_or(train) + finetune
}

/// The table's seconds for `steps` training steps of a cell (one child process).
fn train_secs(sw: &Sweep, cell: &Cell, steps: usize) -> f64 {
    let a = &sw.algos[cell.algo];
    PROCESS_SECONDS + steps as f64 / cost(a.algo, a.preset).steps_per_sec
}

/// The table's seconds for a cell's evaluation (one child process, full-length episodes).
fn eval_secs(sw: &Sweep, cell: &Cell) -> f64 {
    let a = &sw.algos[cell.algo];
    let c = cost(a.algo, a.preset);
    let decision_ms = c.decision_ms + c.decision_ms_per_episode * sw.episodes as f64;
    let steps = sw.drop_rates.len() * a.estimation.len() * sw.tasks[cell.task].max_episode_steps;
    PROCESS_SECONDS + steps as f64 * decision_ms / 1000.0
}

/// Estimated seconds left of a cell: the table's times, scaled by `cal`'s factors.
fn time_estimate(sw: &Sweep, cell: &Cell, st: &Status, cal: &Calibration) -> f64 {
    if matches!(st, Status::Done) {
        return 0.0;
    }
    let mut secs = 0.0;
    if cell.trains(sw) {
        let done = match st {
            Status::Partial { step, .. } => step.unwrap_or(0),
            _ => 0,
        };
        let left = target_steps(sw, cell).saturating_sub(done);
        secs += train_secs(sw, cell, left) * cal.factor(cell.algo, Phase::Train).unwrap_or(1.0);
    }
    secs + eval_secs(sw, cell) * cal.factor(cell.algo, Phase::Eval).unwrap_or(1.0)
}

/// How much slower (> 1) or faster than the [`cost`] table this machine ran the sweep's
/// earlier cells, per algo entry and phase, from `sweep.jsonl` (the module doc, `--dry-run`).
struct Calibration {
    /// Per algo entry (`Sweep::algos` index): measured ÷ table seconds of each train phase
    /// and each evaluation, in the log's order.
    train: Vec<Vec<f64>>,
    eval: Vec<Vec<f64>>,
}

/// How many of the latest ratios a factor is the median of.
const CALIBRATION_LAST: usize = 3;

impl Calibration {
    /// Reads `OUT/sweep.jsonl` (none, or lines that do not parse: no ratios from them). A
    /// phase counts only when both its ends are logged by the same `d3d sweep` process (the
    /// same `sweep_id`; lines without one: no `sweep` event between them): a train phase from
    /// its `start` to the cell's eval `start` (a resumed one only with its `from_step`), an
    /// eval from its `start` to `done`. Besides `cells`, the log's other trained cells of this
    /// sweep's tasks and labels count too ([`logged_cell`]: another seed or dataset, as a
    /// subset sweep into the same `out` leaves them); the rest are skipped.
    fn read(sw: &Sweep, cells: &[Cell]) -> Calibration {
        let n = sw.algos.len();
        let mut cal = Calibration {
            train: vec![Vec::new(); n],
            eval: vec![Vec::new(); n],
        };
        let Ok(text) = std::fs::read_to_string(sw.out.join("sweep.jsonl")) else {
            return cal;
        };
        // cell name -> (train start time, steps trained from, sweep id), (eval start time,
        // sweep id); an end pairs only with a start of the same sweep id
        type Open<T> = std::collections::HashMap<String, (T, Option<String>)>;
        let mut train_open: Open<(f64, usize)> = Default::default();
        let mut eval_open: Open<f64> = Default::default();
        for line in text.lines() {
            let Ok(e) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            let (Some(event), Some(time)) = (e["event"].as_str(), e["time"].as_f64()) else {
                continue;
            };
            let id = e["sweep_id"].as_str().map(str::to_string);
            if event == "sweep" {
                // lines without an id (logs before it): a new sweep ends what was open
                train_open.retain(|_, (_, open_id)| open_id.is_some());
                eval_open.retain(|_, (_, open_id)| open_id.is_some());
                continue;
            }
            let Some(name) = e["cell"].as_str() else {
                continue;
            };
            let in_sweep = cells.iter().find(|c| c.name == name).cloned();
            let Some(cell) = in_sweep.or_else(|| logged_cell(sw, name)) else {
                continue;
            };
            match (event, e["phase"].as_str()) {
                ("start", Some("train")) => {
                    let from = if e["resume"].as_bool() == Some(true) {
                        e["from_step"].as_u64().map(|s| s as usize)
                    } else {
                        Some(0)
                    };
                    match from {
                        Some(from) => train_open.insert(name.to_string(), ((time, from), id)),
                        None => train_open.remove(name),
                    };
                }
                ("start", Some("eval")) => {
                    let start = train_open
                        .remove(name)
                        .filter(|(_, open_id)| *open_id == id);
                    if let Some(((t0, from), _)) = start {
                        let steps = target_steps(sw, &cell).saturating_sub(from);
                        let table = train_secs(sw, &cell, steps);
                        if steps > 0 && time > t0 {
                            cal.train[cell.algo].push((time - t0) / table);
                        }
                    }
                    eval_open.insert(name.to_string(), (time, id));
                }
                ("done", _) => {
                    let start = eval_open.remove(name).filter(|(_, open_id)| *open_id == id);
                    if let Some((t0, _)) = start {
                        if time > t0 {
                            cal.eval[cell.algo].push((time - t0) / eval_secs(sw, &cell));
                        }
                    }
                }
                ("failed", _) => {
                    train_open.remove(name);
                    eval_open.remove(name);
                }
                _ => {}
            }
        }
        cal
    }

    /// The median of an algo entry's last [`CALIBRATION_LAST`] ratios of a phase.
    fn factor(&self, algo: usize, phase: Phase) -> Option<f64> {
        let all = match phase {
            Phase::Train => &self.train[algo],
            Phase::Eval => &self.eval[algo],
        };
        let mut last = all[all.len().saturating_sub(CALIBRATION_LAST)..].to_vec();
        if last.is_empty() {
            return None;
        }
        last.sort_by(f64::total_cmp);
        let m = last.len() / 2;
        Some(if last.len() % 2 == 1 {
            last[m]
        } else {
            0.5 * (last[m - 1] + last[m])
        })
    }
}

/// A trained cell named in `OUT/sweep.jsonl` that this sweep's [`cells`] do not list, for the
/// calibration only: `<env>/<dataset>/<label>/seed<S>` with `env` one of this sweep's tasks
/// and `label` one of its trained algo entries (the same label in the same `out` is taken for
/// the same algo and preset, as a cell's folder is). Its steps come from its own run's
/// config.toml (`target_steps`); any other name gives `None`.
fn logged_cell(sw: &Sweep, name: &str) -> Option<Cell> {
    let [env, dataset, label, seed] = name.split('/').collect::<Vec<_>>()[..] else {
        return None;
    };
    let seed: u64 = seed.strip_prefix("seed")?.parse().ok()?;
    let task = sw.tasks.iter().position(|t| t.env == env)?;
    let algo = sw
        .algos
        .iter()
        .position(|a| a.label == label && a.trains())?;
    Some(Cell {
        name: name.to_string(),
        dir: sw.out.join(name),
        run: None,
        task,
        dataset: sw.tasks[task]
            .datasets
            .iter()
            .position(|d| d.name == dataset),
        algo,
        seed: Some(seed),
        train_seed: Some(seed),
    })
}

/// Estimated peak memory of a cell, bytes (the module doc: "Parallel cells and memory").
fn mem_estimate(sw: &Sweep, cell: &Cell) -> u64 {
    let a = &sw.algos[cell.algo];
    let data = cell
        .dataset
        .map_or(0, |d| sw.tasks[cell.task].datasets[d].bytes) as f64;
    let mib = RUNTIME_MIB + cost(a.algo, a.preset).model_mib;
    (MEM_MARGIN * (mib * 1024.0 * 1024.0 + DATASET_FACTOR * data)) as u64
}

/// MemAvailable of /proc/meminfo, bytes (None where there is none).
fn mem_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    kib_field(&text, "MemAvailable:")
}

/// Resident memory of a process, bytes.
fn rss(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    kib_field(&text, "VmRSS:")
}

fn kib_field(text: &str, key: &str) -> Option<u64> {
    let v = text.lines().find_map(|l| l.strip_prefix(key))?;
    let kib: u64 = v.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}

fn human_secs(s: f64) -> String {
    if !s.is_finite() {
        return "?".into();
    }
    let s = s.round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

fn mib(bytes: u64) -> String {
    format!("{:.0} MiB", bytes as f64 / (1024.0 * 1024.0))
}

// ---------------------------------------------------------------------------------------------
// Running

pub fn run(args: &SweepArgs) -> Result<()> {
    if args.jobs == Some(0) {
        anyhow::bail!("--jobs: must be at least 1");
    }
    let need = if args.report {
        Datasets::Optional
    } else {
        Datasets::Needed
    };
    let sw = parse(&args.config, need)?;
    let cells = cells(&sw);
    let jobs = args.jobs.or(sw.jobs).unwrap_or_else(crate::cores);
    if args.dry_run {
        dry_run(&sw, &cells, jobs);
        return Ok(());
    }
    let failures = if args.report {
        Vec::new()
    } else {
        run_cells(&sw, &cells, jobs)?
    };
    let report = report(&sw, &cells)?;
    println!(
        "results: {} ({}), {}",
        sw.out.join("results.md").display(),
        count(report.tables.len(), "table"),
        sw.out.join("results.json").display()
    );
    if failures.is_empty() {
        return Ok(());
    }
    println!("failed cells ({} of {}):", failures.len(), cells.len());
    for f in &failures {
        println!(
            "  {} ({}): {} (log: {})",
            f.cell,
            f.phase,
            f.error,
            f.log.display()
        );
    }
    let first = &failures[0];
    Err(anyhow!(
        "sweep file {}: {} of {} cells failed (first: {} ({}): {}); see {}",
        sw.file,
        failures.len(),
        cells.len(),
        first.cell,
        first.phase,
        first.error,
        sw.out.join("sweep.jsonl").display()
    ))
}

/// "1 job", "2 jobs": a count with its noun, for the sweep's stdout lines.
fn count(n: usize, noun: &str) -> String {
    format!("{n} {noun}{}", if n == 1 { "" } else { "s" })
}

fn dry_run(sw: &Sweep, cells: &[Cell], jobs: usize) {
    println!(
        "sweep {}: {}, {}, out {}",
        sw.file,
        count(cells.len(), "cell"),
        count(jobs, "job"),
        sw.out.display()
    );
    println!("{:<34} {:>14} {:>9}  cell", "status", "est. time", "memory");
    let cal = Calibration::read(sw, cells);
    let (mut total, mut longest) = (0.0f64, 0.0f64);
    let mut placeholders: Vec<&str> = Vec::new();
    let (mut n_done, mut n_partial, mut n_todo) = (0, 0, 0);
    let mut other_configs: Vec<(&str, String)> = Vec::new();
    for cell in cells {
        let st = status(sw, cell);
        let a = &sw.algos[cell.algo];
        let other = other_config(sw, cell);
        let mut text = match &st {
            Status::Done => {
                n_done += 1;
                "done".to_string()
            }
            Status::Partial {
                step,
                stale_results,
            } => {
                n_partial += 1;
                match (step, stale_results) {
                    (Some(s), _) => format!("partial (step {s} of {})", target_steps(sw, cell)),
                    (None, false) => "partial (no checkpoint yet)".into(),
                    (None, true) => "partial (stale results.json)".into(),
                }
            }
            Status::Todo => {
                n_todo += 1;
                "to do".into()
            }
        };
        if let Some(want) = other {
            text.push_str(", other config");
            other_configs.push((cell.name.as_str(), want));
        }
        let secs = time_estimate(sw, cell, &st, &cal);
        let c = cost(a.algo, a.preset);
        let calibrated = (!cell.trains(sw) || cal.factor(cell.algo, Phase::Train).is_some())
            && cal.factor(cell.algo, Phase::Eval).is_some();
        let mark = if !c.measured && !calibrated && !matches!(st, Status::Done) {
            if !placeholders.contains(&a.algo.name()) {
                placeholders.push(a.algo.name());
            }
            "*"
        } else {
            ""
        };
        total += secs;
        longest = longest.max(secs);
        let time = if matches!(st, Status::Done) {
            "-".to_string()
        } else {
            format!("{}{mark}", human_secs(secs))
        };
        println!(
            "{text:<34} {time:>14} {:>9}  {}",
            mib(mem_estimate(sw, cell)),
            cell.name
        );
    }
    let est = (total / jobs as f64).max(longest);
    let mut factors = Vec::new();
    for (i, a) in sw.algos.iter().enumerate() {
        let f = |phase| {
            cal.factor(i, phase)
                .map(|f| format!("{} ×{f:.2}", phase.name()))
        };
        let both: Vec<String> = [f(Phase::Train), f(Phase::Eval)]
            .into_iter()
            .flatten()
            .collect();
        if !both.is_empty() {
            factors.push(format!("{} {}", a.label, both.join(", ")));
        }
    }
    println!(
        "{n_done} done, {n_partial} partial, {n_todo} to do; estimated time ≈ {} with {} \
         (speeds measured on one thread of a 2-core VM, sweep.rs `cost`; evaluation assumes \
         full-length episodes, an upper bound)",
        human_secs(est),
        count(jobs, "job")
    );
    if !factors.is_empty() {
        println!(
            "scaled by this machine's earlier cells in {} (measured ÷ table time, median of \
             the last {CALIBRATION_LAST}): {}",
            sw.out.join("sweep.jsonl").display(),
            factors.join("; ")
        );
    }
    if !placeholders.is_empty() {
        println!(
            "* {} speeds are placeholders, not measured: their cells' times are guesses",
            placeholders.join(", ")
        );
    }
    warn_other_configs(&other_configs);
}

/// The cells of [`other_config`] (name, what the sweep would train it from), one warning.
fn warn_other_configs(cells: &[(&str, String)]) {
    if cells.is_empty() {
        return;
    }
    let list: Vec<String> = cells
        .iter()
        .map(|(name, want)| format!("{name} (the sweep's: {want})"))
        .collect();
    eprintln!(
        "warning: {} cell(s) kept as trained, with another config than the sweep gives now \
         (delete a cell's folder to redo it with the sweep's): {}",
        cells.len(),
        list.join("; ")
    );
}

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Train,
    Eval,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Eval => "eval",
        }
    }
}

impl Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A cell with a child process running.
struct Running {
    cell: usize,
    phase: Phase,
    child: Child,
    started: Instant,
    mem: u64,
}

struct Failure {
    cell: String,
    phase: Phase,
    error: String,
    log: PathBuf,
}

/// `<out>/sweep.jsonl`: one JSON object per event, appended.
struct EventLog {
    file: std::fs::File,
    path: PathBuf,
    /// `<pid>@<unix ms>` of this sweep process, on every event (`sweep_id`): which sweep
    /// logged a line, when several run side by side into one `out` ([`Calibration`]).
    id: String,
}

impl EventLog {
    fn open(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis());
        Ok(Self {
            file,
            path: path.to_path_buf(),
            id: format!("{}@{ms}", std::process::id()),
        })
    }

    fn log(
        &mut self,
        event: &str,
        cell: Option<&str>,
        mut fields: serde_json::Value,
    ) -> Result<()> {
        let time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        if let Some(m) = fields.as_object_mut() {
            m.insert(
                "time".into(),
                serde_json::json!((time * 1000.0).round() / 1000.0),
            );
            m.insert("event".into(), event.into());
            m.insert("sweep_id".into(), self.id.as_str().into());
            if let Some(c) = cell {
                m.insert("cell".into(), c.into());
            }
        }
        writeln!(self.file, "{fields}")
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

/// Children die with the sweep: `PR_SET_PDEATHSIG` = SIGKILL (delivered when the thread
/// that spawned them, the sweep's main thread, ends).
#[cfg(target_os = "linux")]
fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs in the forked child before exec and only makes
    // async-signal-safe calls (prctl, getppid, _exit).
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // the sweep died between fork and prctl: no signal will come
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_cmd: &mut Command) {}

/// A cell's child process, `exe args`, on one core: `--threads 1` (in `args`) for libtorch and
/// `RAYON_NUM_THREADS=1` for the env stepping, so `jobs` cells use `jobs` cores. With the
/// default two rayon threads a cell's envs wait for a descheduled thread at every step: a D3D
/// evaluation (`cpu` model, 4 episodes at μ = 0.4) beside two busy jobs took 74 s, 51 s on one.
fn child_command(exe: &Path, args: &[OsString]) -> Command {
    let mut cmd = Command::new(exe);
    cmd.args(args).env("RAYON_NUM_THREADS", "1");
    cmd
}

/// Starts `exe args` with stdout and stderr appended to `log` (after a `# ...` header line).
fn spawn(exe: &Path, args: &[OsString], log: &Path) -> Result<Child> {
    if let Some(dir) = log.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut out = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    let line: Vec<String> = args
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    writeln!(out, "# d3d {}", line.join(" "))
        .with_context(|| format!("cannot write {}", log.display()))?;
    let err = out.try_clone()?;
    let mut cmd = child_command(exe, args);
    cmd.stdin(Stdio::null()).stdout(out).stderr(err);
    die_with_parent(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("cannot start {}", exe.display()))
}

fn csv<T: Display>(xs: &[T]) -> String {
    xs.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

fn train_args(sw: &Sweep, cell: &Cell, resume: bool) -> Vec<OsString> {
    let a = &sw.algos[cell.algo];
    let task = &sw.tasks[cell.task];
    let mut v: Vec<OsString> = vec!["train".into(), "--algo".into(), a.algo.name().into()];
    v.extend(["--env".into(), task.env.clone().into()]);
    if let Some(d) = cell.dataset {
        v.extend([
            "--dataset".into(),
            task.datasets[d].path.clone().into_os_string(),
        ]);
    }
    // a resumed run keeps its own config.toml (`d3d train` refuses --config with --resume)
    match (a.config_for(&task.env), resume) {
        (Some(path), false) => v.extend(["--config".into(), path.as_os_str().to_owned()]),
        (Some(_), true) => {}
        (None, _) => {
            if let Some(p) = a.preset {
                v.extend(["--preset".into(), preset_name(p).into()]);
            }
        }
    }
    if let Some(s) = a.steps {
        v.extend(["--steps".into(), s.to_string().into()]);
    }
    if let Some(s) = cell.seed {
        v.extend(["--seed".into(), s.to_string().into()]);
    }
    v.extend(["--out".into(), cell.run_dir().into_os_string()]);
    v.extend(["--threads".into(), "1".into()]);
    if resume {
        v.push("--resume".into());
    }
    v
}

fn eval_args(sw: &Sweep, cell: &Cell) -> Vec<OsString> {
    let a = &sw.algos[cell.algo];
    let task = &sw.tasks[cell.task];
    let mut v: Vec<OsString> = vec!["eval".into()];
    match &a.policy {
        Some(p) => v.extend([
            "--env".into(),
            task.env.clone().into(),
            "--policy".into(),
            p.clone().into(),
        ]),
        None => v.extend(["--run".into(), cell.run_dir().into_os_string()]),
    }
    v.extend(["--drop-rates".into(), csv(&sw.drop_rates).into()]);
    v.extend(["--episodes".into(), sw.episodes.to_string().into()]);
    v.extend(["--seed".into(), sw.eval_seed.to_string().into()]);
    v.extend(["--label".into(), a.label.clone().into()]);
    if let Some(d) = cell.dataset {
        v.extend(["--dataset".into(), task.datasets[d].name.clone().into()]);
    }
    if a.algo == Algo::D3d {
        let e: Vec<&str> = a.estimation.iter().map(|e| e.name()).collect();
        v.extend(["--estimation".into(), e.join(",").into()]);
    }
    v.extend(["--json".into(), cell.results().into_os_string()]);
    v.extend(["--threads".into(), "1".into()]);
    v
}

/// The error line of a child's log: its last attempt's last `d3d: ...` line, else its last
/// non-empty line.
fn last_error_line(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let attempt = text.rsplit("\n# d3d ").next().unwrap_or(&text);
    let lines: Vec<&str> = attempt
        .lines()
        .skip(1)
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    lines
        .iter()
        .rev()
        .find(|l| l.starts_with("d3d:"))
        .or(lines.last())
        .map_or_else(|| "(no output)".to_string(), |l| l.to_string())
}

fn exit_text(st: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = st.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match st.code() {
        Some(c) => format!("exit {c}"),
        None => "exit ?".into(),
    }
}

/// Runs the cells that are not done; returns the failed ones.
fn run_cells(sw: &Sweep, cells: &[Cell], jobs: usize) -> Result<Vec<Failure>> {
    std::fs::create_dir_all(&sw.out).with_context(|| {
        format!(
            "sweep file {}: key `out`: cannot create {}",
            sw.file,
            sw.out.display()
        )
    })?;
    let mut log = EventLog::open(&sw.out.join("sweep.jsonl"))?;
    let exe = self_exe()?;
    log.log(
        "sweep",
        None,
        serde_json::json!({"config": sw.file, "cells": cells.len(), "jobs": jobs, "pid": std::process::id()}),
    )?;
    let other: Vec<(&str, String)> = cells
        .iter()
        .filter_map(|c| other_config(sw, c).map(|w| (c.name.as_str(), w)))
        .collect();
    warn_other_configs(&other);
    let mut pending: VecDeque<usize> = VecDeque::new();
    for (i, c) in cells.iter().enumerate() {
        if matches!(status(sw, c), Status::Done) {
            println!("skip {} (done: {})", c.name, c.results().display());
            log.log("skip", Some(&c.name), serde_json::json!({}))?;
        } else {
            pending.push_back(i);
        }
    }
    let cal = Calibration::read(sw, cells);
    let est: f64 = pending
        .iter()
        .map(|&i| time_estimate(sw, &cells[i], &status(sw, &cells[i]), &cal))
        .sum();
    println!(
        "{} of {} cells to run, {jobs} at once (estimated ≈ {}; `--dry-run` lists them)",
        pending.len(),
        cells.len(),
        human_secs(est / jobs as f64)
    );
    let bar = ProgressBar::new(pending.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] [{bar:30}] {pos}/{len} cells, ETA {eta} {wide_msg}",
        )?
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(250));
    let mut running: Vec<Running> = Vec::new();
    let mut failures: Vec<Failure> = Vec::new();
    let mut waiting_for: Option<usize> = None;
    loop {
        // reap the children that ended
        let mut i = 0;
        while i < running.len() {
            let Some(exit) = running[i].child.try_wait().context("waiting for a child")? else {
                i += 1;
                continue;
            };
            let r = running.swap_remove(i);
            let cell = &cells[r.cell];
            let log_path = cell.dir.join(format!("{}.log", r.phase));
            let secs = r.started.elapsed().as_secs_f64();
            let failed = |error: String, log: &mut EventLog, failures: &mut Vec<Failure>| {
                bar.suspend(|| println!("failed {} ({}): {error}", cell.name, r.phase));
                bar.inc(1);
                failures.push(Failure {
                    cell: cell.name.clone(),
                    phase: r.phase,
                    error: error.clone(),
                    log: log_path.clone(),
                });
                log.log(
                    "failed",
                    Some(&cell.name),
                    serde_json::json!({"phase": r.phase.name(), "seconds": secs, "error": error,
                        "log": log_path.display().to_string()}),
                )
            };
            if !exit.success() {
                let error = format!("{}: {}", exit_text(exit), last_error_line(&log_path));
                failed(error, &mut log, &mut failures)?;
                continue;
            }
            match r.phase {
                Phase::Train => {
                    let args = eval_args(sw, cell);
                    match spawn(&exe, &args, &cell.dir.join("eval.log")) {
                        Ok(child) => {
                            log.log(
                                "start",
                                Some(&cell.name),
                                serde_json::json!({"phase": "eval", "pid": child.id(), "resume": false}),
                            )?;
                            running.push(Running {
                                phase: Phase::Eval,
                                child,
                                ..r
                            });
                        }
                        Err(e) => failed(format!("{e:#}"), &mut log, &mut failures)?,
                    }
                }
                Phase::Eval => {
                    let ok = read_results(&cell.results())
                        .is_some_and(|f| f.covers(sw, &sw.algos[cell.algo]));
                    if ok {
                        bar.suspend(|| println!("done {} in {}", cell.name, human_secs(secs)));
                        bar.inc(1);
                        log.log(
                            "done",
                            Some(&cell.name),
                            serde_json::json!({"seconds": secs}),
                        )?;
                    } else {
                        let error = format!(
                            "{} does not hold the sweep's settings",
                            cell.results().display()
                        );
                        failed(error, &mut log, &mut failures)?;
                    }
                }
            }
        }
        // start cells while slots and memory allow
        while running.len() < jobs {
            let Some(&next) = pending.front() else { break };
            let cell = &cells[next];
            let need = mem_estimate(sw, cell);
            let avail = mem_available();
            let reserved: u64 = running
                .iter()
                .map(|r| r.mem.saturating_sub(rss(r.child.id()).unwrap_or(0)))
                .sum();
            let fits = avail.is_none_or(|a| need + reserved <= a);
            if !fits && !running.is_empty() {
                if waiting_for != Some(next) {
                    waiting_for = Some(next);
                    log.log(
                        "wait_memory",
                        Some(&cell.name),
                        serde_json::json!({"need": need, "reserved": reserved, "available": avail}),
                    )?;
                }
                bar.set_message(format!(
                    "{} waits for memory ({} needed, {} available)",
                    cell.name,
                    mib(need),
                    mib(avail.unwrap_or(0).saturating_sub(reserved))
                ));
                break;
            }
            if !fits {
                bar.suspend(|| {
                    println!(
                        "warning: {} may not fit in memory ({} estimated, {} available); \
                         starting it as nothing else runs",
                        cell.name,
                        mib(need),
                        mib(avail.unwrap_or(0))
                    )
                });
            }
            pending.pop_front();
            let (phase, args, resume) = if cell.trains(sw) {
                let resume = cell.run_dir().join("config.toml").is_file();
                (Phase::Train, train_args(sw, cell, resume), resume)
            } else {
                (Phase::Eval, eval_args(sw, cell), false)
            };
            // the step a resumed run goes on from (for `Calibration`)
            let from_step = resume.then(|| checkpoint_step(&cell.run_dir()).unwrap_or(0));
            let started = Instant::now();
            match spawn(&exe, &args, &cell.dir.join(format!("{phase}.log"))) {
                Ok(child) => {
                    log.log(
                        "start",
                        Some(&cell.name),
                        serde_json::json!({"phase": phase.name(), "pid": child.id(), "resume": resume,
                            "from_step": from_step, "mem_estimate": need}),
                    )?;
                    running.push(Running {
                        cell: next,
                        phase,
                        child,
                        started,
                        mem: need,
                    });
                }
                Err(e) => {
                    let error = format!("{e:#}");
                    bar.suspend(|| println!("failed {} ({phase}): {error}", cell.name));
                    bar.inc(1);
                    log.log(
                        "failed",
                        Some(&cell.name),
                        serde_json::json!({"phase": phase.name(), "seconds": 0.0, "error": error}),
                    )?;
                    failures.push(Failure {
                        cell: cell.name.clone(),
                        phase,
                        error,
                        log: cell.dir.join(format!("{phase}.log")),
                    });
                }
            }
        }
        if running.is_empty() && pending.is_empty() {
            break;
        }
        if waiting_for.is_none_or(|w| pending.front() != Some(&w)) {
            let names: Vec<String> = running
                .iter()
                .map(|r| format!("{} ({})", cells[r.cell].name, r.phase))
                .collect();
            bar.set_message(names.join(", "));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    bar.finish_and_clear();
    log.log("end", None, serde_json::json!({"failed": failures.len()}))?;
    Ok(failures)
}

// ---------------------------------------------------------------------------------------------
// Results: tables, figures, JSON

#[derive(Serialize)]
struct Report {
    config: String,
    drop_rates: Vec<f64>,
    episodes: usize,
    eval_seed: u64,
    tables: Vec<ResultTable>,
}

/// One task and dataset (the dataset is None for a task without datasets).
#[derive(Serialize)]
struct ResultTable {
    env: String,
    dataset: Option<String>,
    /// `normalized` (D4RL normalized score) or `return` (the task has no reference scores).
    score: &'static str,
    figures: Vec<String>,
    methods: Vec<MethodRow>,
}

#[derive(Serialize)]
struct MethodRow {
    method: String,
    label: String,
    algo: Algo,
    estimation: &'static str,
    seeds_done: usize,
    seeds_total: usize,
    /// `seeds` (Student t over the seeds' means), `episodes` (one seed: its episode CI), or
    /// `none` (no seed done).
    ci: &'static str,
    /// The training seed of each done cell, in the order of every point's `per_seed`
    /// (`null` where unknown: a frozen policy, a pretrained run without a seed in its config).
    seeds: Vec<Option<u64>>,
    points: Vec<Point>,
}

#[derive(Serialize)]
struct Point {
    drop_rate: f64,
    mean: Option<f64>,
    ci95: Option<f64>,
    /// Each done seed's mean, in seed order.
    per_seed: Vec<f64>,
}

fn report(sw: &Sweep, cells: &[Cell]) -> Result<Report> {
    let loaded: Vec<Option<EvalFile>> = cells
        .iter()
        .map(|c| read_results(&c.results()).filter(|r| r.covers(sw, &sw.algos[c.algo])))
        .collect();
    let mut tables = Vec::new();
    for (ti, task) in sw.tasks.iter().enumerate() {
        let datasets: Vec<Option<usize>> = if task.datasets.is_empty() {
            vec![None]
        } else {
            (0..task.datasets.len()).map(Some).collect()
        };
        for di in datasets {
            // the algo's cells of this table: its seeds here, or the task's evaluation cell
            let members = |ai: usize| -> Vec<usize> {
                (0..cells.len())
                    .filter(|&i| {
                        let c = &cells[i];
                        c.task == ti && c.algo == ai && (c.dataset.is_none() || c.dataset == di)
                    })
                    .collect()
            };
            let all: Vec<&EvalFile> = (0..sw.algos.len())
                .flat_map(&members)
                .filter_map(|i| loaded[i].as_ref())
                .collect();
            let normalized = all
                .iter()
                .all(|f| f.results.iter().all(|s| s.normalized_mean.is_some()));
            let mut methods = Vec::new();
            for (ai, a) in sw.algos.iter().enumerate() {
                if a.algo.trained() && di.is_none() {
                    continue;
                }
                let member = members(ai);
                let done_cells: Vec<usize> = member
                    .iter()
                    .copied()
                    .filter(|&i| loaded[i].is_some())
                    .collect();
                let done: Vec<&EvalFile> = done_cells
                    .iter()
                    .filter_map(|&i| loaded[i].as_ref())
                    .collect();
                for &est in &a.estimation {
                    let points = sw
                        .drop_rates
                        .iter()
                        .map(|&rate| {
                            let settings: Vec<&EvalSetting> =
                                done.iter().filter_map(|f| f.setting(rate, est)).collect();
                            let value = |s: &EvalSetting| {
                                if normalized {
                                    (s.normalized_mean.unwrap_or(f64::NAN), s.normalized_ci95)
                                } else {
                                    (s.return_mean, s.return_ci95)
                                }
                            };
                            let per_seed: Vec<f64> = settings.iter().map(|s| value(s).0).collect();
                            let (mean, ci95) = match settings.as_slice() {
                                [] => (None, None),
                                [one] => (Some(value(one).0), value(one).1),
                                _ => {
                                    let m = mean_ci(&per_seed);
                                    (Some(m.mean), Some(m.ci95))
                                }
                            };
                            Point {
                                drop_rate: rate,
                                mean: mean.filter(|m| m.is_finite()),
                                ci95: ci95.filter(|c| c.is_finite()),
                                per_seed,
                            }
                        })
                        .collect();
                    methods.push(MethodRow {
                        method: a.method(est),
                        label: a.label.clone(),
                        algo: a.algo,
                        estimation: est.name(),
                        seeds_done: done.len(),
                        seeds_total: member.len(),
                        ci: match done.len() {
                            0 => "none",
                            1 => "episodes",
                            _ => "seeds",
                        },
                        seeds: done_cells.iter().map(|&i| cells[i].train_seed).collect(),
                        points,
                    });
                }
            }
            tables.push(ResultTable {
                env: task.env.clone(),
                dataset: di.map(|d| task.datasets[d].name.clone()),
                score: if normalized { "normalized" } else { "return" },
                figures: Vec::new(),
                methods,
            });
        }
    }
    for t in &mut tables {
        let series: Vec<Series> = t
            .methods
            .iter()
            .map(|m| Series {
                label: m.method.clone(),
                points: m
                    .points
                    .iter()
                    .filter_map(|p| {
                        p.mean
                            .map(|mean| (p.drop_rate, mean, p.ci95.unwrap_or(0.0)))
                    })
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect();
        if series.is_empty() {
            continue;
        }
        let (stem, title) = match &t.dataset {
            Some(d) => (format!("fig-{}-{d}", t.env), format!("{} — {d}", t.env)),
            None => (format!("fig-{}", t.env), t.env.clone()),
        };
        for ext in ["png", "svg"] {
            let name = format!("{stem}.{ext}");
            write_figure(&series, &title, t.score == "return", &sw.out.join(&name))?;
            t.figures.push(name);
        }
    }
    let report = Report {
        config: sw.file.clone(),
        drop_rates: sw.drop_rates.clone(),
        episodes: sw.episodes,
        eval_seed: sw.eval_seed,
        tables,
    };
    crate::out::write_atomic(
        &sw.out.join("results.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    crate::out::write_atomic(&sw.out.join("results.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

fn markdown(r: &Report) -> String {
    let mut s = format!(
        "# Sweep results: {}\n\n\
         Entries: D4RL normalized score (raw return where a task has no reference scores), \
         mean over the training seeds of each seed's mean ± 95% CI (Student t over the \
         seeds); a method with one seed done shows the CI over its episodes instead. \
         {} episodes per setting, eval seed {}. Frozen online policies (td3) are one cell per \
         task, the same in each dataset's table. Written by `d3d sweep`.\n",
        r.config, r.episodes, r.eval_seed
    );
    for t in &r.tables {
        let title = match &t.dataset {
            Some(d) => format!("{} — {d}", t.env),
            None => t.env.clone(),
        };
        s += &format!("\n## {title}\n\n");
        if t.score == "return" {
            s += "(raw returns: no reference scores for this task)\n\n";
        }
        s += &table_header(&r.drop_rates, "seeds");
        for m in &t.methods {
            s += &format!("| {} |", m.method);
            for p in &m.points {
                s += &match (p.mean, p.ci95) {
                    (Some(mean), Some(ci)) => format!(" {mean:.1} ± {ci:.1} |"),
                    (Some(mean), None) => format!(" {mean:.1} |"),
                    _ => " – |".into(),
                };
            }
            let note = if m.seeds_done == 1 {
                " (1 seed: CI over episodes)"
            } else {
                ""
            };
            s += &format!(" {}/{}{note} |\n", m.seeds_done, m.seeds_total);
        }
        if t.methods.iter().any(|m| m.seeds_done > 1) {
            s += &per_seed_table(r, t);
        }
        if let Some(png) = t.figures.iter().find(|f| f.ends_with(".png")) {
            s += &format!("\n![{title}]({png})\n");
        }
    }
    s
}

/// A markdown table's header: `method`, one column per drop rate, then `last`.
fn table_header(drop_rates: &[f64], last: &str) -> String {
    let mut s = String::from("| method |");
    for rate in drop_rates {
        s += &format!(" μ = {rate} |");
    }
    s += &format!(" {last} |\n|---|");
    for _ in drop_rates {
        s += "---:|";
    }
    s + "---|\n"
}

/// Each training seed's own mean (over its episodes), for the methods with several seeds: the
/// spread a mean ± CI over three seeds summarises.
fn per_seed_table(r: &Report, t: &ResultTable) -> String {
    let mut s = String::from(
        "\nPer training seed (each seed's mean over its episodes, in the order of the last \
         column):\n\n",
    );
    s += &table_header(&r.drop_rates, "training seeds");
    for m in t.methods.iter().filter(|m| m.seeds_done > 1) {
        s += &format!("| {} |", m.method);
        for p in &m.points {
            let v: Vec<String> = p.per_seed.iter().map(|x| format!("{x:.1}")).collect();
            s += &format!(" {} |", v.join(" / "));
        }
        let seeds: Vec<String> = m
            .seeds
            .iter()
            .map(|x| x.map_or_else(|| "?".to_string(), |x| x.to_string()))
            .collect();
        s += &format!(" {} |\n", seeds.join(", "));
    }
    s
}

/// The executable children run: this very binary. On Linux `/proc/self/exe`, which a child
/// execs as the parent's own file even after a rebuild replaced (unlinked) it on disk, where
/// `current_exe` would name a path that is gone (`... (deleted)`) or a newer build.
fn self_exe() -> Result<PathBuf> {
    let proc = Path::new("/proc/self/exe");
    if proc.exists() {
        return Ok(proc.to_path_buf());
    }
    std::env::current_exe().context("cannot find the d3d executable")
}

/// An algo's `configs` table: `"ENV" = "CONFIG.toml"`, each file a full config of `algo` for
/// that env as `d3d train --config` takes it (checked now, so a bad one fails before any cell).
fn env_configs(a: &Keys, v: &toml::Value, algo: Algo) -> Result<Vec<(String, PathBuf)>> {
    let table = v
        .as_table()
        .ok_or_else(|| a.error("configs", "must be a table of \"ENV\" = \"CONFIG.toml\""))?;
    let Some(train_algo) = algo.train_algo() else {
        return Err(a.error("configs", "not for algo = \"td3\""));
    };
    let mut out = Vec::new();
    for (env, v) in table {
        let key = format!("configs.\"{env}\"");
        let path = PathBuf::from(
            v.as_str()
                .ok_or_else(|| a.error(&key, "must be a config file's path"))?,
        );
        crate::train::check_config_file(train_algo, env, &path)
            .map_err(|e| a.error(&key, format!("{}: {}", path.display(), crate::one_line(&e))))?;
        out.push((env.clone(), path));
    }
    Ok(out)
}

/// An algo's `runs` table: `"ENV/DATASET" = "RUN_DIR"`, each folder a `d3d train` run of
/// `algo` (checked against the tasks once they are read).
fn pretrained_runs(a: &Keys, v: &toml::Value, algo: Algo) -> Result<Vec<PretrainedRun>> {
    let table = v
        .as_table()
        .ok_or_else(|| a.error("runs", "must be a table of \"ENV/DATASET\" = \"RUN_DIR\""))?;
    if table.is_empty() {
        return Err(a.error("runs", "must not be empty"));
    }
    let mut runs = Vec::new();
    for (k, v) in table {
        let key = format!("runs.\"{k}\"");
        let Some((env, dataset)) = k.split_once('/') else {
            return Err(a.error(&key, "the key must be \"ENV/DATASET\""));
        };
        let dir = PathBuf::from(
            v.as_str()
                .ok_or_else(|| a.error(&key, "must be a run folder's path"))?,
        );
        let kind = crate::eval::run_kind(&dir).map_err(|e| a.error(&key, e))?;
        if kind.name().to_lowercase() != algo.name() {
            return Err(a.error(
                &key,
                format!(
                    "{}: a {} run, not {}",
                    dir.display(),
                    kind.name(),
                    algo.name()
                ),
            ));
        }
        let config = std::fs::read_to_string(dir.join("config.toml"))
            .ok()
            .and_then(|t| toml::from_str::<toml::Table>(&t).ok());
        let get = |key: &str| config.as_ref().and_then(|t| t.get(key));
        let run_env = get("env").and_then(|e| e.as_str().map(String::from));
        let seed = get("seed")
            .and_then(toml::Value::as_integer)
            .and_then(|s| u64::try_from(s).ok());
        runs.push(PretrainedRun {
            env: env.to_string(),
            dataset: dataset.to_string(),
            dir,
            run_env,
            seed,
        });
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use d3d_nn::d3d::D3dConfig;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("s.toml");
        std::fs::write(&p, text).expect("write");
        p
    }

    /// The grid's cells: td3 once per task first, then seed-major; d3d rows per estimation.
    #[test]
    fn cells_are_laid_out_seed_major_with_td3_once_per_task() {
        let dir = tempfile::tempdir().expect("tmp");
        let data = dir.path().join("d.hdf5");
        std::fs::write(&data, b"x").expect("write");
        let text = format!(
            "out = \"o\"\ndrop_rates = [0, 0.5]\nseeds = [0, 1]\n\
             [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ b = \"{d}\", a = \"{d}\" }}\n\
             [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\nestimation = [\"direct\"]\n\
             [[algos]]\nlabel = \"TD3\"\nalgo = \"td3\"\npolicy = \"expert\"\n",
            d = data.display()
        );
        let sw = parse(&write(dir.path(), &text), Datasets::Needed).expect("parse");
        let names: Vec<String> = cells(&sw).into_iter().map(|c| c.name).collect();
        assert_eq!(
            names,
            [
                "Hopper-v4/TD3",
                "Hopper-v4/a/D3D/seed0",
                "Hopper-v4/b/D3D/seed0",
                "Hopper-v4/a/D3D/seed1",
                "Hopper-v4/b/D3D/seed1"
            ]
        );
        assert_eq!(sw.drop_rates, [0.0, 0.5]);
        assert_eq!(sw.algos[0].method(Estimation::Direct), "D3D-direct");
        assert_eq!(sw.algos[1].method(Estimation::Hold), "TD3");
    }

    /// In `dir`: a stand-in dataset file (parsing only checks that it exists) and a `configs`
    /// file for Walker2d, the tiny preset with x₀-prediction; their paths and that config.
    fn dataset_and_x0_walker_config(dir: &Path) -> (PathBuf, PathBuf, D3dConfig) {
        let data = dir.join("d.hdf5");
        std::fs::write(&data, b"x").expect("write");
        let walker = dir.join("walker.toml");
        let mut x0 = Preset::Tiny.config("Walker2d-v4");
        x0.prediction = d3d_nn::diffusion::Prediction::X0;
        std::fs::write(&walker, toml::to_string(&x0).expect("toml")).expect("write");
        (data, walker, x0)
    }

    /// A cell's run with another config than the sweep gives the cell now (the preset's where
    /// the sweep names a `configs` file, other steps than the preset's) is named with what the
    /// sweep would train it from; a run with the sweep's config, or no run, is not.
    #[test]
    fn runs_with_another_config_are_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let (data, walker, x0) = dataset_and_x0_walker_config(dir.path());
        let text = format!(
            "out = \"{o}\"\ndrop_rates = [0]\nseeds = [3]\n\
             [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
             [[tasks]]\nenv = \"Walker2d-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
             [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\n\
             configs = {{ \"Walker2d-v4\" = \"{w}\" }}\n",
            o = dir.path().join("o").display(),
            d = data.display(),
            w = walker.display()
        );
        let sw = parse(&write(dir.path(), &text), Datasets::Needed).expect("parse");
        let cells = cells(&sw);
        assert_eq!(cells[0].name, "Hopper-v4/a/D3D/seed3");
        assert_eq!(cells[1].name, "Walker2d-v4/a/D3D/seed3");
        assert!(cells.iter().all(|c| other_config(&sw, c).is_none()));
        let put = |i: usize, mut cfg: D3dConfig| {
            cfg.seed = 3;
            let run = cells[i].run_dir();
            std::fs::create_dir_all(&run).expect("mkdir");
            let text = toml::to_string(&cfg).expect("toml");
            std::fs::write(run.join("config.toml"), text).expect("write");
        };
        put(0, Preset::Tiny.config("Hopper-v4"));
        assert_eq!(other_config(&sw, &cells[0]), None);
        let mut longer = Preset::Tiny.config("Hopper-v4");
        longer.train_steps += 1;
        put(0, longer);
        assert_eq!(
            other_config(&sw, &cells[0]).as_deref(),
            Some("preset `tiny`")
        );
        put(1, Preset::Tiny.config("Walker2d-v4"));
        assert_eq!(
            other_config(&sw, &cells[1]),
            Some(walker.display().to_string())
        );
        put(1, x0);
        assert_eq!(other_config(&sw, &cells[1]), None);
    }

    /// A dataset that is not there stops a sweep that runs or lists cells, naming the key and
    /// the path, but not `--report`, which only reads results.
    #[test]
    fn missing_datasets_are_an_error_but_for_the_report() {
        let dir = tempfile::tempdir().expect("tmp");
        let gone = dir.path().join("gone.hdf5");
        let text = format!(
            "out = \"o\"\ndrop_rates = [0]\nseeds = [0]\n\
             [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ expert = \"{}\" }}\n\
             [[algos]]\nlabel = \"DT\"\nalgo = \"dt\"\npreset = \"tiny\"\n",
            gone.display()
        );
        let p = write(dir.path(), &text);
        let e = format!("{:#}", parse(&p, Datasets::Needed).err().expect("an error"));
        assert!(e.contains("datasets.expert"), "{e}");
        assert!(e.contains("gone.hdf5: no such file"), "{e}");
        let sw = parse(&p, Datasets::Optional).expect("parse for --report");
        let names: Vec<String> = cells(&sw).into_iter().map(|c| c.name).collect();
        assert_eq!(names, ["Hopper-v4/expert/DT/seed0"]);
    }

    /// `configs`: the env's cells train with `--config FILE` (not on resume, where the run keeps
    /// its config), the other envs with the preset; a file for another env, one that is not a
    /// config, or an env that is not a task is an error naming the key.
    #[test]
    fn per_env_configs_replace_the_preset_there() {
        let dir = tempfile::tempdir().expect("tmp");
        let (data, walker, _) = dataset_and_x0_walker_config(dir.path());
        let sweep = |configs: &str| {
            format!(
                "out = \"o\"\ndrop_rates = [0]\nseeds = [3]\n\
                 [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
                 [[tasks]]\nenv = \"Walker2d-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
                 [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\n{configs}\n",
                d = data.display()
            )
        };
        let text = sweep(&format!(
            "configs = {{ \"Walker2d-v4\" = \"{}\" }}",
            walker.display()
        ));
        let sw = parse(&write(dir.path(), &text), Datasets::Needed).expect("parse");
        let cells = cells(&sw);
        let args = |i: usize, resume: bool| -> Vec<String> {
            train_args(&sw, &cells[i], resume)
                .into_iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        assert_eq!(cells[0].name, "Hopper-v4/a/D3D/seed3");
        assert!(args(0, false).windows(2).any(|w| w == ["--preset", "tiny"]));
        let w = args(1, false);
        assert_eq!(cells[1].name, "Walker2d-v4/a/D3D/seed3");
        assert!(w
            .windows(2)
            .any(|p| p == ["--config", &walker.display().to_string()]));
        assert!(w.windows(2).any(|p| p == ["--seed", "3"]));
        assert!(!w.contains(&"--preset".to_string()), "{w:?}");
        let r = args(1, true);
        assert!(r.contains(&"--resume".to_string()));
        assert!(!r.contains(&"--config".to_string()) && !r.contains(&"--preset".to_string()));

        let hopper_file = dir.path().join("hopper.toml");
        std::fs::write(
            &hopper_file,
            toml::to_string(&d3d_nn::d3d::Preset::Tiny.config("Hopper-v4")).expect("toml"),
        )
        .expect("write");
        let ant_file = dir.path().join("ant.toml");
        std::fs::write(
            &ant_file,
            toml::to_string(&d3d_nn::d3d::Preset::Tiny.config("Ant-v4")).expect("toml"),
        )
        .expect("write");
        let not_toml = dir.path().join("bad.toml");
        std::fs::write(&not_toml, "horizon = \"long\"\n").expect("write");
        for (configs, needle) in [
            (
                format!(
                    "configs = {{ \"Walker2d-v4\" = \"{}\" }}",
                    hopper_file.display()
                ),
                "key `algos[0].configs.\"Walker2d-v4\"`",
            ),
            (
                format!(
                    "configs = {{ \"Walker2d-v4\" = \"{}\" }}",
                    not_toml.display()
                ),
                "not a D3D config",
            ),
            (
                format!("configs = {{ \"Ant-v4\" = \"{}\" }}", ant_file.display()),
                "Ant-v4 is not a task of the sweep",
            ),
            (
                "configs = { \"Walker2d-v4\" = \"/no/such.toml\" }".to_string(),
                "cannot read",
            ),
        ] {
            let e = format!(
                "{:#}",
                parse(&write(dir.path(), &sweep(&configs)), Datasets::Needed)
                    .err()
                    .expect("error")
            );
            assert!(e.contains(needle), "{needle}: {e}");
            assert!(!e.contains('\n'), "one line: {e}");
        }
    }

    #[test]
    fn bad_values_name_the_key() {
        let dir = tempfile::tempdir().expect("tmp");
        let base = "out = \"o\"\nseeds = [0]\n[[tasks]]\nenv = \"Hopper-v4\"\n\
                    [[algos]]\nlabel = \"TD3\"\nalgo = \"td3\"\npolicy = \"expert\"\n";
        for (rates, needle) in [
            ("[0, \"x\"]", "key `drop_rates[1]`: invalid type"),
            ("[0, 1.0]", "key `drop_rates[1]`: 1 is outside [0, 1)"),
            ("[0.2, 0.2]", "key `drop_rates[1]`: 0.2 is listed twice"),
        ] {
            let p = write(dir.path(), &format!("drop_rates = {rates}\n{base}"));
            let e = format!("{:#}", parse(&p, Datasets::Needed).err().expect("an error"));
            assert!(e.contains(needle), "{e}");
        }
    }

    #[test]
    fn children_run_on_one_core() {
        let cmd = child_command(
            Path::new("d3d"),
            &["eval".into(), "--threads".into(), "1".into()],
        );
        let envs: Vec<_> = cmd.get_envs().collect();
        assert_eq!(
            envs,
            vec![(
                std::ffi::OsStr::new("RAYON_NUM_THREADS"),
                Some(std::ffi::OsStr::new("1"))
            )]
        );
        assert_eq!(
            cmd.get_args().collect::<Vec<_>>(),
            ["eval", "--threads", "1"]
        );
    }

    /// The estimate's factors come only from phases logged whole by one `d3d sweep` (lines
    /// with a `sweep_id` pair within that id; for lines without one a new `sweep` event drops
    /// what was open; a resumed train start counts only with its `from_step`), as measured ÷
    /// table time, and scale a cell's estimate by their median. Logged cells the sweep does
    /// not list count when their task and label are the sweep's.
    #[test]
    fn calibration_uses_whole_logged_phases() {
        let dir = tempfile::tempdir().expect("tmp");
        let data = dir.path().join("d.hdf5");
        std::fs::write(&data, b"x").expect("write");
        let out = dir.path().join("o");
        std::fs::create_dir_all(&out).expect("mkdir");
        let text = format!(
            "out = \"{o}\"\ndrop_rates = [0, 0.5]\nseeds = [0, 1, 2, 3]\nepisodes = 2\n\
             [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
             [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\nsteps = 300\n\
             estimation = [\"direct\"]\n",
            o = out.display(),
            d = data.display()
        );
        let sw = parse(&write(dir.path(), &text), Datasets::Needed).expect("parse");
        let cells = cells(&sw);
        let name = |seed: u64| format!("Hopper-v4/a/D3D/seed{seed}");
        assert_eq!(cells[0].name, name(0));
        let (train, eval) = (train_secs(&sw, &cells[0], 300), eval_secs(&sw, &cells[0]));
        let train_200 = train_secs(&sw, &cells[0], 200);
        // one log line: `extra`'s keys beside the event, cell and time
        let other = |cell: &str, event: &str, time: f64, extra: serde_json::Value| {
            let mut v = serde_json::json!({"event": event, "cell": cell, "time": time});
            for (k, x) in extra.as_object().expect("object") {
                v[k] = x.clone();
            }
            v.to_string()
        };
        let ev = |event: &str, seed: u64, time: f64, extra: serde_json::Value| {
            other(&name(seed), event, time, extra)
        };
        let start_train = |seed, t, resume: bool, from: Option<u64>| {
            let extra = serde_json::json!({"phase": "train", "resume": resume, "from_step": from});
            ev("start", seed, t, extra)
        };
        let start_eval = |seed, t| ev("start", seed, t, serde_json::json!({"phase": "eval"}));
        let done = |seed, t| ev("done", seed, t, serde_json::json!({}));
        let train_phase = serde_json::json!({"phase": "train", "resume": false});
        let eval_phase = serde_json::json!({"phase": "eval"});
        let none = || serde_json::json!({});
        let lines = [
            r#"{"event":"sweep","time":0.0}"#.to_string(),
            // seed 0: trained in one go at twice the table's time, evaluated at 3×
            start_train(0, 0.0, false, None),
            start_eval(0, 2.0 * train),
            done(0, 2.0 * train + 3.0 * eval),
            // seed 1: killed while training (a new sweep follows), its eval alone is not a pair
            start_train(1, 1000.0, false, None),
            r#"{"event":"sweep","time":2000.0}"#.to_string(),
            start_eval(1, 9000.0),
            // seed 2: resumed without a logged step: its train phase is not counted, its eval is
            start_train(2, 3000.0, true, None),
            start_eval(2, 3100.0),
            done(2, 3100.0 + 5.0 * eval),
            // seed 3: resumed from step 100 (200 steps left), at 1.5×
            start_train(3, 4000.0, true, Some(100)),
            start_eval(3, 4000.0 + 1.5 * train_200),
            "not json".to_string(),
            ev("start", 9, 5000.0, serde_json::json!({"phase": "train"})),
        ];
        // Cells this sweep does not list: seed 7 of another dataset (a subset sweep's earlier
        // cell) counts, at 2.5× / 6×; another task or another label does not.
        let whole = |cell: &str, t0: f64, train_x: f64, eval_x: f64| {
            let t1 = t0 + train_x * train;
            [
                other(cell, "start", t0, train_phase.clone()),
                other(cell, "start", t1, eval_phase.clone()),
                other(cell, "done", t1 + eval_x * eval, none()),
            ]
        };
        // Lines with a sweep_id pair only within one sweep: sweep B starting beside sweep A
        // leaves A's cell whole (3× / 7×); a cell sweep A left, evaluated by sweep C, gives
        // C's eval (8×) but no train phase.
        let by = |id: &str, line: String| {
            let mut v: serde_json::Value = serde_json::from_str(&line).expect("json");
            v["sweep_id"] = id.into();
            v.to_string()
        };
        let sweep = |id: &str, t: f64| by(id, format!(r#"{{"event":"sweep","time":{t}}}"#));
        let (a5, a6) = ("Hopper-v4/c/D3D/seed5", "Hopper-v4/c/D3D/seed6");
        let t5 = 9000.0 + 3.0 * train;
        let ided = [
            sweep("A", 9000.0),
            by("A", other(a5, "start", 9000.0, train_phase.clone())),
            by("A", other(a6, "start", 9000.0, train_phase.clone())),
            sweep("B", 9001.0),
            by("A", other(a5, "start", t5, eval_phase.clone())),
            by("A", other(a5, "done", t5 + 7.0 * eval, none())),
            sweep("C", 20000.0),
            by("C", other(a6, "start", 20001.0, eval_phase.clone())),
            by("C", other(a6, "done", 20001.0 + 8.0 * eval, none())),
        ];
        let lines: Vec<String> = lines
            .into_iter()
            .chain(whole("Hopper-v4/b/D3D/seed7", 6000.0, 2.5, 6.0))
            .chain(whole("Walker2d-v4/a/D3D/seed0", 7000.0, 9.0, 9.0))
            .chain(whole("Hopper-v4/a/DT/seed0", 8000.0, 9.0, 9.0))
            .chain(ided)
            .collect();
        std::fs::write(out.join("sweep.jsonl"), lines.join("\n")).expect("write");
        let cal = Calibration::read(&sw, &cells);
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
        };
        assert!(
            close(&cal.train[0], &[2.0, 1.5, 2.5, 3.0]),
            "{:?}",
            cal.train
        );
        assert!(
            close(&cal.eval[0], &[3.0, 5.0, 6.0, 7.0, 8.0]),
            "{:?}",
            cal.eval
        );
        let f_train = cal.factor(0, Phase::Train).expect("train factor");
        let f_eval = cal.factor(0, Phase::Eval).expect("eval factor");
        assert!((f_train - 2.5).abs() < 1e-9 && (f_eval - 7.0).abs() < 1e-9);
        let est = time_estimate(&sw, &cells[1], &Status::Todo, &cal);
        assert!((est - (2.5 * train + 7.0 * eval)).abs() < 1e-6, "{est}");
        // no log: the table's time
        std::fs::remove_file(out.join("sweep.jsonl")).expect("rm");
        let none = Calibration::read(&sw, &cells);
        assert!(none.factor(0, Phase::Train).is_none());
        let est = time_estimate(&sw, &cells[1], &Status::Todo, &none);
        assert!((est - (train + eval)).abs() < 1e-6, "{est}");
        // the median of the last CALIBRATION_LAST ratios only
        let many = Calibration {
            train: vec![vec![100.0, 1.0, 2.0, 3.0]],
            eval: vec![vec![]],
        };
        assert_eq!(many.factor(0, Phase::Train), Some(2.0));
        assert_eq!(many.factor(0, Phase::Eval), None);
    }

    #[test]
    fn time_and_count_formats() {
        assert_eq!(human_secs(42.4), "42 s");
        assert_eq!(human_secs(125.0), "2 min 05 s");
        assert_eq!(human_secs(3.0 * 3600.0 + 300.0), "3 h 05 min");
        assert_eq!(count(1, "job"), "1 job");
        assert_eq!(count(2, "job"), "2 jobs");
        assert_eq!(count(0, "cell"), "0 cells");
    }
}
