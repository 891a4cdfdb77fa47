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
//! costs = "my-machine.toml"        # optional: cost-table rows of this machine, before the
//!                                  # built-in table (crates/d3d-sweep/costs.toml, its layout)
//! [slurm]                          # optional: sbatch settings of `--runner slurm` (flags of
//! partition = "cpu"                # the same names override them): partition, time,
//! time = "04:00:00"                # cpus_per_task (1), mem, gpus, account, extra
//!
//! [[tasks]]                        # required, one or more
//! env = "Hopper-v4"                # required: Gymnasium ID (`d3d envs`)
//! datasets = { medium-expert = "data/hopper-v4-medium-expert.hdf5" }
//!                                  # name = D4RL HDF5 file or Minari folder; required when an
//!                                  # algo trains; the name labels tables, figures and folders
//! [[algos]]                        # required, one or more
//! label = "D3D"                    # required: the method's name (rows, legends, folders)
//! algo = "d3d"                     # required: d3d | dt | defog | cql | bc (trained offline on
//!                                  # each dataset) | td3 (a frozen online policy, evaluated only)
//!                                  # | rlrd (trained online, a run per seed and drop rate)
//! preset = "cpu"                   # trained algos (rlrd too), required: paper | cpu | tiny
//! steps = 150000                   # trained algos, optional: training steps (the preset's;
//!                                  # DeFog: the masked phase, its fine-tuning follows; rlrd:
//!                                  # environment steps of each run)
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
//! train_drop = "per-rate"          # dt/cql/bc, optional: "none" (default) or "per-rate": a
//!                                  # model per (seed, drop rate μ), trained on the dataset
//!                                  # masked at μ (`d3d train --train-drop-rate`), evaluated at μ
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
//! was not trained with (e.g. the shipped seed-0 model plus trained seeds 1 and 2). An algo
//! with `train_drop = "per-rate"` has a cell per (seed, drop rate μ),
//! `<out>/<env>/<dataset>/<label>/seed<S>/mu<μ>/`, whose results hold μ only; the report takes
//! a seed's drop-rate cells together as one seed of one row. An `rlrd` algo is trained online,
//! under each drop rate (the D3D paper's protocol for RLRD), with no dataset: a cell per
//! (task, seed, μ), `<out>/<env>/<label>/seed<S>/mu<μ>/`, trained by `d3d train-online rlrd
//! --preset P --steps N --seed S --drop-rate μ --out CELL/run --threads 1 [--resume]`,
//! evaluated at μ, its row in every dataset's table of the task (like td3).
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
//! model's training footprint, [`crate::costs::Cost::model_mib`]); the numbers are peak RSS
//! measured with `/usr/bin/time -v d3d train ...` (the cost table says which).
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
//! the cost table ([`crate::costs`]: one libtorch thread of the machine d3d is developed on,
//! each row with its source, or the sweep's own `costs`); the rows not measured yet are
//! placeholders, marked `*` in the listing. The eval part is an upper bound (episodes that fall end before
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
//!
//! # Runners
//! By default the cells run as children of the sweep process ([`runner::LocalRunner`]).
//! `--runner slurm` submits the cells left as one Slurm job array and returns; each array task
//! runs `d3d sweep --config FILE --cell NAME`, the same training and evaluation into the same
//! folders ([`slurm`]). `--status` shows each cell's state on disk and in Slurm.
//!
//! Modules: [`spec`] (the sweep file), [`cells`] (cells and their status), [`costs`] (the cost
//! table), [`estimate`] (time and memory), [`runner`] (the [`runner::CellRunner`] seam and the
//! local runner), [`slurm`] (the Slurm runner), [`events`] (the sweep log), [`report`]
//! (tables, figures, JSON), [`figure`] (score vs drop rate plots).

pub mod cells;
pub mod costs;
pub mod estimate;
pub mod events;
pub mod figure;
pub mod report;
pub mod runner;
pub mod slurm;
pub mod spec;

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use d3d_core::stop::{Interrupted, StopSignal};

use crate::cells::*;
use crate::estimate::*;
use crate::events::*;
use crate::report::*;
use crate::runner::*;
use crate::spec::*;

/// What `d3d sweep` was asked to do.
#[derive(Debug, Clone)]
pub struct SweepOptions {
    /// The sweep file.
    pub config: PathBuf,
    /// List the cells with their status and estimated time; run nothing.
    pub dry_run: bool,
    /// Write the report from the cells done so far; run nothing.
    pub report: bool,
    /// Cells at once (None: the sweep file's `jobs`, else the number of cores).
    pub jobs: Option<usize>,
    /// Who runs the cells.
    pub runner: RunnerKind,
    /// `--runner slurm` settings given as flags (over the sweep file's `[slurm]`).
    pub slurm: crate::slurm::SlurmOptions,
    /// Run this one cell (its name, as `--dry-run` lists it) in the foreground: what each
    /// Slurm array task does.
    pub cell: Option<String>,
    /// Show each cell's status (on disk, and in Slurm where submitted); run nothing.
    pub status: bool,
    /// Set by a signal (the CLI installs the handlers): the running cells stop at a
    /// checkpoint, no new ones start, and the sweep ends with [`d3d_core::stop::Interrupted`].
    pub stop: StopSignal,
}

/// `--runner`: the cells as children of this process, or as a Slurm job array.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RunnerKind {
    #[default]
    Local,
    Slurm,
}

/// The error and its causes on one line (`outer: inner: root`), newlines folded to spaces.
pub fn one_line(e: &anyhow::Error) -> String {
    let text = format!("{e:#}");
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Writes `bytes` to `path` atomically (temp file + rename).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    d3d_core::fsx::write_atomic(path, bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}

pub fn run(args: &SweepOptions) -> Result<()> {
    if args.jobs == Some(0) {
        anyhow::bail!("--jobs: must be at least 1");
    }
    // `--cell` checks only its own cell's dataset (an online cell needs none); `--dry-run` and
    // `--status` mark the cells whose dataset is missing
    let lists = args.status || (args.dry_run && args.runner == RunnerKind::Local);
    let need = if args.report || args.cell.is_some() || lists {
        Datasets::Optional
    } else {
        Datasets::Needed
    };
    let sw = parse(&args.config, need)?;
    let cells = cells(&sw);
    if let Some(name) = &args.cell {
        return run_one(&sw, &cells, name, &args.stop);
    }
    if args.status {
        crate::slurm::print_status(&sw, &cells);
        return Ok(());
    }
    if args.runner == RunnerKind::Slurm {
        let opts = sw.slurm.overridden_by(&args.slurm);
        return crate::slurm::submit(&sw, &cells, &opts, &args.config, args.dry_run);
    }
    let jobs = args
        .jobs
        .or(sw.jobs)
        .unwrap_or_else(d3d_algos::runtime::cores);
    if args.dry_run {
        dry_run(&sw, &cells, jobs);
        return Ok(());
    }
    let failures = if args.report {
        Vec::new()
    } else {
        let mut runner = LocalRunner::new(jobs, args.stop.clone())?;
        run_cells(&sw, &cells, &mut runner, &args.stop)?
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

/// `--cell NAME`: runs that cell (training with resume, then evaluation) as the local runner
/// would, in the foreground, holding the cell's folder rather than the whole `out`, so the
/// array tasks of one sweep run side by side. A done cell is skipped. Only the cell's own
/// dataset must exist (none for a td3 or rlrd cell).
fn run_one(sw: &Sweep, cells: &[Cell], name: &str, stop: &StopSignal) -> Result<()> {
    let Some(i) = cells.iter().position(|c| c.name == name) else {
        anyhow::bail!(
            "--cell {name}: not a cell of sweep file {} (`--dry-run` lists them)",
            sw.file
        );
    };
    let cell = &cells[i];
    if let Some(data) = cell.missing_dataset(sw) {
        anyhow::bail!("sweep file {}: {}", sw.file, no_data(cell, data));
    }
    std::fs::create_dir_all(&cell.dir)
        .with_context(|| format!("--cell {name}: cannot create {}", cell.dir.display()))?;
    let _lock = d3d_core::fsx::DirLock::acquire(&cell.dir)
        .with_context(|| format!("--cell {name}: {}", cell.dir.display()))?;
    let mut log = EventLog::open(&sw.out.join("sweep.jsonl"))?;
    if matches!(status(sw, cell), Status::Done) {
        println!("skip {name} (done: {})", cell.results().display());
        return log.log(Some(name), Event::Skip);
    }
    let failures = LocalRunner::new(1, stop.clone())?.run(sw, cells, &[i], &mut log)?;
    if let Some(signal) = stop.requested() {
        return Err(stopped(signal, &format!("--cell {name}")));
    }
    match failures.first() {
        None => Ok(()),
        Some(f) => Err(anyhow!(
            "--cell {name} ({}): {} (log: {})",
            f.phase,
            f.error,
            f.log.display()
        )),
    }
}

/// `key `tasks[T].datasets.NAME`: PATH: no such file`, for a cell whose dataset is missing.
fn no_data(cell: &Cell, data: &DatasetRef) -> String {
    format!(
        "key `tasks[{}].datasets.{}`: {}: no such file",
        cell.task,
        data.name,
        data.path.display()
    )
}

/// Runs the cells that are not done with `runner`; returns the failed ones. Every event goes
/// to `<out>/sweep.jsonl`.
fn run_cells(
    sw: &Sweep,
    cells: &[Cell],
    runner: &mut dyn CellRunner,
    stop: &StopSignal,
) -> Result<Vec<Failure>> {
    std::fs::create_dir_all(&sw.out).with_context(|| {
        format!(
            "sweep file {}: key `out`: cannot create {}",
            sw.file,
            sw.out.display()
        )
    })?;
    // one sweep per `out`: two would train one cell twice at once
    let _lock = d3d_core::fsx::DirLock::acquire(&sw.out)
        .with_context(|| format!("sweep file {}: key `out`: {}", sw.file, sw.out.display()))?;
    let jobs = runner.slots();
    let mut log = EventLog::open(&sw.out.join("sweep.jsonl"))?;
    log.log(
        None,
        Event::Sweep {
            config: sw.file.clone(),
            cells: cells.len(),
            jobs,
            pid: std::process::id(),
        },
    )?;
    let other: Vec<(&str, String)> = cells
        .iter()
        .filter_map(|c| other_config(sw, c).map(|w| (c.name.as_str(), w)))
        .collect();
    warn_other_configs(&other);
    let mut pending: Vec<usize> = Vec::new();
    for (i, c) in cells.iter().enumerate() {
        if matches!(status(sw, c), Status::Done) {
            println!("skip {} (done: {})", c.name, c.results().display());
            log.log(Some(&c.name), Event::Skip)?;
        } else {
            pending.push(i);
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
    let failures = runner.run(sw, cells, &pending, &mut log)?;
    log.log(
        None,
        Event::End {
            failed: failures.len(),
            stopped: stop.requested().is_some(),
        },
    )?;
    if let Some(signal) = stop.requested() {
        return Err(stopped(signal, &format!("sweep file {}", sw.file)));
    }
    Ok(failures)
}

/// The error of a sweep (or `--cell`, `what`) a signal stopped: its running cells stopped at
/// their checkpoints, and the same command goes on from them.
fn stopped(signal: i32, what: &str) -> anyhow::Error {
    Interrupted {
        signal,
        message: format!(
            "{what}: the running cells stopped at their checkpoints; run the same command \
             again to go on"
        ),
    }
    .into()
}

pub(crate) fn dry_run(sw: &Sweep, cells: &[Cell], jobs: usize) {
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
    let mut no_data_lines: Vec<String> = Vec::new();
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
        if let (false, Some(data)) = (matches!(st, Status::Done), cell.missing_dataset(sw)) {
            text.push_str(", no data");
            let line = no_data(cell, data);
            if !no_data_lines.contains(&line) {
                no_data_lines.push(line);
            }
        }
        let secs = time_estimate(sw, cell, &st, &cal);
        let c = cost(sw, a.algo, a.preset);
        let calibrated = (!cell.trains(sw) || cal.factor(cell.algo, Phase::Train).is_some())
            && cal.factor(cell.algo, Phase::Eval).is_some();
        let mark = if !c.measured && !calibrated && !matches!(st, Status::Done) {
            if !placeholders.contains(&a.algo.tag()) {
                placeholders.push(a.algo.tag());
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
         (the cost table's speeds: costs.toml, or the sweep's `costs`; evaluation assumes \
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
    if !no_data_lines.is_empty() {
        eprintln!(
            "warning: the cells marked `no data` need datasets that are not there (the sweep \
             will not start without them; `--cell` runs a cell that has its own): {}",
            no_data_lines.join("; ")
        );
    }
}

/// The cells of [`other_config`] (name, what the sweep would train it from), one warning.
pub(crate) fn warn_other_configs(cells: &[(&str, String)]) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::Phase;
    use d3d_core::Estimation;
    use d3d_nn::d3d::D3dConfig;
    use d3d_nn::Preset;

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

    /// An rlrd algo trains online: a cell per (task, seed, drop rate) with no dataset, run as
    /// `d3d train-online rlrd --preset P --steps N --drop-rate μ` (N: `steps`, else the
    /// preset's), evaluated at μ only; it needs `preset` and takes none of the offline keys.
    #[test]
    fn rlrd_cells_train_online_per_drop_rate() {
        let dir = tempfile::tempdir().expect("tmp");
        let (data, _, _) = dataset_and_x0_walker_config(dir.path());
        let sweep = |extra: &str| {
            format!(
                "out = \"o\"\ndrop_rates = [0, 0.4]\nseeds = [1]\n\
                 [[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ a = \"{d}\", b = \"{d}\" }}\n\
                 [[algos]]\nlabel = \"RLRD\"\nalgo = \"rlrd\"\n{extra}\n",
                d = data.display()
            )
        };
        let sw = parse(
            &write(dir.path(), &sweep("preset = \"cpu\"\nsteps = 5000")),
            Datasets::Needed,
        )
        .expect("parse");
        let cells = cells(&sw);
        let names: Vec<&str> = cells.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["Hopper-v4/RLRD/seed1/mu0", "Hopper-v4/RLRD/seed1/mu0.4"]
        );
        assert!(cells.iter().all(|c| c.trains(&sw) && c.dataset.is_none()));
        assert_eq!(cells[1].drop_rates(&sw), vec![0.4]);
        let args: Vec<String> = train_args(&sw, &cells[1], true)
            .into_iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        assert_eq!(&args[..2], ["train-online", "rlrd"]);
        for pair in [
            ["--preset", "cpu"],
            ["--steps", "5000"],
            ["--seed", "1"],
            ["--drop-rate", "0.4"],
            ["--env", "Hopper-v4"],
        ] {
            assert!(args.windows(2).any(|w| w == pair), "{pair:?} in {args:?}");
        }
        assert!(args.contains(&"--resume".to_string()));
        let eval: Vec<String> = eval_args(&sw, &cells[1])
            .into_iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        assert!(
            eval.windows(2).any(|w| w == ["--drop-rates", "0.4"]),
            "{eval:?}"
        );
        assert!(!eval.contains(&"--dataset".to_string()), "{eval:?}");
        assert_eq!(estimate::target_steps(&sw, &cells[0]), 5000);
        // without `steps`, the preset's length
        let sw = parse(
            &write(dir.path(), &sweep("preset = \"tiny\"")),
            Datasets::Needed,
        )
        .expect("parse");
        assert_eq!(estimate::target_steps(&sw, &cells[0]), 600);
        for (extra, needle) in [
            ("steps = 10", "key `algos[0].preset`: missing"),
            (
                "preset = \"cpu\"\nsteps = 0",
                "key `algos[0].steps`: must be at least 1",
            ),
            (
                "preset = \"cpu\"\nestimation = [\"hold\"]",
                "key `algos[0].estimation`: not for algo = \"rlrd\"",
            ),
            (
                "preset = \"cpu\"\npolicy = \"expert\"",
                "key `algos[0].policy`",
            ),
        ] {
            let p = write(dir.path(), &sweep(extra));
            let e = format!("{:#}", parse(&p, Datasets::Needed).err().expect("an error"));
            assert!(e.contains(needle), "{needle} not in {e}");
        }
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

    /// A cell without a run yet takes its length from the algo's `configs` file for its task
    /// (not the preset's), and a run's own config.toml wins once there is one.
    #[test]
    fn target_steps_read_the_configs_file_before_the_preset() {
        let dir = tempfile::tempdir().expect("tmp");
        let (data, config, mut x0) = dataset_and_x0_walker_config(dir.path());
        assert_ne!(x0.train_steps, 1234);
        x0.train_steps = 1234;
        std::fs::write(&config, toml::to_string(&x0).expect("toml")).expect("write");
        let sweep_text = format!(
            "out = \"{o}\"\ndrop_rates = [0]\nseeds = [0]\nepisodes = 1\n\
             [[tasks]]\nenv = \"Walker2d-v4\"\ndatasets = {{ a = \"{d}\" }}\n\
             [[algos]]\nlabel = \"D3D\"\nalgo = \"d3d\"\npreset = \"tiny\"\n\
             configs = {{ \"Walker2d-v4\" = \"{c}\" }}\n",
            o = dir.path().join("o").display(),
            d = data.display(),
            c = config.display()
        );
        let sw = parse(&write(dir.path(), &sweep_text), Datasets::Needed).expect("parse");
        let cells = cells(&sw);
        assert_eq!(estimate::target_steps(&sw, &cells[0]), 1234);
        let run = cells[0].run_dir();
        std::fs::create_dir_all(&run).expect("mkdir");
        let mut own = x0.clone();
        own.train_steps = 77;
        let text = d3d_nn::run::tagged_toml("d3d", &own).expect("toml");
        std::fs::write(run.join("config.toml"), text).expect("write");
        assert_eq!(estimate::target_steps(&sw, &cells[0]), 77);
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
