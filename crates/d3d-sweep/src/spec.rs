//! The sweep file: its keys, read and checked in one pass (every error names the file and the
//! key), into a [`Sweep`] of tasks, datasets, algorithms and seeds.

use std::fmt::Display;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use d3d_algos::Algo;
use d3d_core::Estimation;
use d3d_nn::Preset;
use serde::de::DeserializeOwned;

/// The sweep's view of a registry algorithm.
pub(crate) trait SweepAlgo {
    /// Trained offline on a dataset (one cell per dataset and seed); td3 is evaluated only.
    fn trained(self) -> bool;
    /// Trained online by the sweep (rlrd): a cell per task, seed and drop rate, trained
    /// under that rate and evaluated at it, shown in every dataset's table of its task.
    fn trained_online(self) -> bool;
}

impl SweepAlgo for Algo {
    fn trained(self) -> bool {
        self.get().offline()
    }
    fn trained_online(self) -> bool {
        self == Algo::Rlrd
    }
}

/// A named offline dataset of a task.
pub(crate) struct DatasetRef {
    pub(crate) name: String,
    pub(crate) path: PathBuf,
    /// Size on disk (a Minari folder: its files together).
    pub(crate) bytes: u64,
}

pub(crate) struct Task {
    pub(crate) env: String,
    /// In name order.
    pub(crate) datasets: Vec<DatasetRef>,
    /// Steps per episode at most (the env's time limit).
    pub(crate) max_episode_steps: usize,
}

pub(crate) struct AlgoSpec {
    pub(crate) label: String,
    pub(crate) algo: Algo,
    /// Trained algos only.
    pub(crate) preset: Option<Preset>,
    pub(crate) steps: Option<usize>,
    /// d3d: the `estimation` list; the others hold the last observation.
    pub(crate) estimation: Vec<Estimation>,
    /// td3 only.
    pub(crate) policy: Option<String>,
    /// Trained algos: already-trained run folders to evaluate instead of training, per
    /// (env, dataset name); such an algo has no other cells.
    pub(crate) runs: Option<Vec<PretrainedRun>>,
    /// Trained algos: a full config file per env, trained instead of the preset there.
    pub(crate) configs: Vec<(String, PathBuf)>,
    /// How the training data see drops (`train_drop`).
    pub(crate) train_drop: TrainDropMode,
}

/// An algo entry's `train_drop`: whether its models train on the complete dataset (`none`,
/// one model per seed, evaluated at every drop rate) or on the dataset masked at each drop
/// rate (`per-rate`, the paper's protocol for offline baselines: one model per seed and drop
/// rate, evaluated at that rate). DT, CQL and BC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainDropMode {
    #[default]
    None,
    PerRate,
}

/// One entry of an algo's `runs` table.
pub(crate) struct PretrainedRun {
    pub(crate) env: String,
    pub(crate) dataset: String,
    pub(crate) dir: PathBuf,
    /// The env and training seed in the run's config.toml.
    pub(crate) run_env: Option<String>,
    pub(crate) seed: Option<u64>,
}

impl AlgoSpec {
    /// The `configs` file for `env`, if any.
    pub(crate) fn config_for(&self, env: &str) -> Option<&Path> {
        self.configs
            .iter()
            .find(|(e, _)| e == env)
            .map(|(_, p)| p.as_path())
    }

    /// Trains cells: an offline algo with a preset (one without is only its `runs`), or an
    /// online one (rlrd).
    pub(crate) fn trains(&self) -> bool {
        (self.algo.trained() && self.preset.is_some()) || self.algo.trained_online()
    }

    /// A pretrained run stands for this (env, dataset, seed), so the seed is not trained.
    pub(crate) fn pretrained(&self, env: &str, dataset: &str, seed: u64) -> bool {
        self.runs.iter().flatten().any(|r| {
            r.env == env && r.dataset == dataset && (self.preset.is_none() || r.seed == Some(seed))
        })
    }

    /// The row name of an estimation: `LABEL-ESTIMATION` for D3D, the label for the others.
    pub(crate) fn method(&self, est: Estimation) -> String {
        match self.algo {
            Algo::D3d => format!("{}-{}", self.label, est.name()),
            _ => self.label.clone(),
        }
    }
}

/// A validated sweep file.
pub struct Sweep {
    pub(crate) file: String,
    pub(crate) out: PathBuf,
    pub(crate) drop_rates: Vec<f64>,
    pub(crate) seeds: Vec<u64>,
    pub(crate) episodes: usize,
    pub(crate) eval_seed: u64,
    pub(crate) jobs: Option<usize>,
    /// The sweep's own cost table (`costs`), before the built-in one.
    pub(crate) costs: Option<crate::costs::CostTable>,
    /// The `[slurm]` table: sbatch settings of `--runner slurm`.
    pub(crate) slurm: crate::slurm::SlurmOptions,
    pub(crate) tasks: Vec<Task>,
    pub(crate) algos: Vec<AlgoSpec>,
}

// ---------------------------------------------------------------------------------------------
// Reading the sweep file

/// The sweep file as written: every key typed, no other key allowed. [`parse`] reads it in
/// one pass (the types, then the values and how they fit together) into a [`Sweep`].
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// The folder of the cells, tables and figures.
    pub out: String,
    /// Drop rates μ, each in [0, 1), none twice.
    pub drop_rates: Vec<f64>,
    /// Training seeds, none twice.
    pub seeds: Vec<u64>,
    /// Evaluation episodes per (cell, drop rate); default 10.
    #[serde(default)]
    pub episodes: Option<usize>,
    /// Seed of the evaluation episodes and their drops; default 0.
    #[serde(default)]
    pub eval_seed: Option<u64>,
    /// Cells at once; default the number of cores.
    #[serde(default)]
    pub jobs: Option<usize>,
    /// A cost table of this machine, before the built-in one.
    #[serde(default)]
    pub costs: Option<String>,
    /// sbatch settings for `--runner slurm` (its flags override them).
    #[serde(default)]
    pub slurm: Option<crate::slurm::SlurmOptions>,
    pub tasks: Vec<TaskFile>,
    pub algos: Vec<AlgoFile>,
}

/// A `[[tasks]]` entry.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    /// Gymnasium ID.
    pub env: String,
    /// `name = "path"` (D4RL HDF5 file or Minari folder), in the file's order.
    #[serde(default)]
    pub datasets: Option<toml::Value>,
}

/// An `[[algos]]` entry.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgoFile {
    pub label: String,
    pub algo: Algo,
    #[serde(default)]
    pub preset: Option<Preset>,
    #[serde(default)]
    pub steps: Option<usize>,
    #[serde(default)]
    pub estimation: Option<Vec<Estimation>>,
    #[serde(default)]
    pub policy: Option<String>,
    /// `{ "ENV/DATASET" = "RUN_DIR" }`.
    #[serde(default)]
    pub runs: Option<toml::Value>,
    /// `{ "ENV" = "CONFIG.toml" }`.
    #[serde(default)]
    pub configs: Option<toml::Value>,
    /// `"none"` (default) or `"per-rate"`.
    #[serde(default)]
    pub train_drop: TrainDropMode,
}

/// A type error of the sweep file as `key `PATH`: message` (serde's "unknown field" and
/// "missing field" said as the key they are about).
fn type_error(file: &str, e: serde_path_to_error::Error<toml::de::Error>) -> anyhow::Error {
    let path = e.path().to_string();
    let path = if path == "." { String::new() } else { path };
    let at = |name: &str| {
        if path.is_empty() {
            name.to_string()
        } else {
            format!("{path}.{name}")
        }
    };
    let msg = e.inner().message().to_string();
    let quoted = |rest: &str| rest.split('`').next().unwrap_or("").to_string();
    let (key, msg) = if let Some(rest) = msg.strip_prefix("unknown field `") {
        let name = quoted(rest);
        let known: Vec<&str> = rest
            .split_once("expected")
            .map(|(_, k)| k.split('`').skip(1).step_by(2).collect())
            .unwrap_or_default();
        let key = if path.ends_with(&name) {
            path.clone()
        } else {
            at(&name)
        };
        (key, format!("unknown key (known: {})", known.join(", ")))
    } else if let Some(rest) = msg.strip_prefix("missing field `") {
        (at(&quoted(rest)), "missing".to_string())
    } else {
        (path, msg)
    };
    anyhow!("sweep file {file}: key `{key}`: {msg}")
}

/// One TOML table of the sweep file and its dotted key path (for errors naming the key).
pub(crate) struct Keys<'a> {
    pub(crate) file: &'a str,
    pub(crate) at: String,
    pub(crate) table: &'a toml::Table,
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

    fn need<T: DeserializeOwned>(&self, key: &str) -> Result<T> {
        let v = self
            .table
            .get(key)
            .ok_or_else(|| self.error(key, "missing"))?;
        v.clone()
            .try_into::<T>()
            .map_err(|e| self.error(key, e.message()))
    }
}

/// A name that is safe as a folder name: letters, digits, `-`, `_`, `.`, `+`, not starting
/// with `.`.
pub(crate) fn check_name(keys: &Keys, key: &str, name: &str) -> Result<()> {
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
pub(crate) fn disk_size(path: &Path) -> u64 {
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
pub(crate) enum Datasets {
    Needed,
    Optional,
}

pub(crate) fn parse(path: &Path, need: Datasets) -> Result<Sweep> {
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
    let raw: SweepFile = serde_path_to_error::deserialize(toml::Value::Table(root.clone()))
        .map_err(|e| type_error(&file, e))?;
    let top = Keys {
        file: &file,
        at: String::new(),
        table: &root,
    };
    let entries = |key: &str| -> Vec<&toml::Table> {
        root.get(key)
            .and_then(toml::Value::as_array)
            .map(|a| a.iter().filter_map(toml::Value::as_table).collect())
            .unwrap_or_default()
    };
    let keys_of = |key: &str, i: usize, table| Keys {
        file: &file,
        at: format!("{key}[{i}]"),
        table,
    };
    let out = raw.out;
    if out.is_empty() {
        return Err(top.error("out", "must not be empty"));
    }
    if raw.drop_rates.is_empty() {
        return Err(top.error("drop_rates", "must not be empty"));
    }
    let mut drop_rates: Vec<f64> = Vec::new();
    for (i, &r) in raw.drop_rates.iter().enumerate() {
        let key = format!("drop_rates[{i}]");
        if !(r.is_finite() && (0.0..1.0).contains(&r)) {
            return Err(top.error(&key, format!("{r} is outside [0, 1)")));
        }
        if drop_rates.contains(&r) {
            return Err(top.error(&key, format!("{r} is listed twice")));
        }
        drop_rates.push(r);
    }
    let seeds = raw.seeds;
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
    let episodes = raw.episodes.unwrap_or(10);
    if episodes == 0 {
        return Err(top.error("episodes", "must be at least 1"));
    }
    let eval_seed = raw.eval_seed.unwrap_or(0);
    let jobs = raw.jobs;
    if jobs == Some(0) {
        return Err(top.error("jobs", "must be at least 1"));
    }
    let costs = match &raw.costs {
        None => None,
        Some(p) => Some(
            crate::costs::CostTable::read(Path::new(p))
                .map_err(|e| top.error("costs", crate::one_line(&e)))?,
        ),
    };
    for key in ["algos", "tasks"] {
        if entries(key).is_empty() {
            return Err(top.error(key, "must not be empty"));
        }
    }

    let mut algos: Vec<AlgoSpec> = Vec::new();
    let algo_tables = entries("algos");
    let algo_keys: Vec<Keys> = algo_tables
        .iter()
        .enumerate()
        .map(|(i, t)| keys_of("algos", i, t))
        .collect();
    for (a, raw) in algo_keys.iter().zip(raw.algos) {
        let AlgoFile {
            label,
            algo,
            preset,
            steps,
            estimation,
            policy,
            runs,
            configs,
            train_drop,
        } = raw;
        if train_drop == TrainDropMode::PerRate {
            if !d3d_algos::registry::TrainDrop::takes(algo) {
                return Err(a.error(
                    "train_drop",
                    format!(
                        "\"per-rate\" is for algo = \"dt\", \"cql\" or \"bc\", not {}",
                        algo.tag()
                    ),
                ));
            }
            if runs.is_some() {
                return Err(a.error(
                    "train_drop",
                    "not with `runs` (a pretrained run was trained on one dataset)",
                ));
            }
        }
        check_name(a, "label", &label)?;
        if algos.iter().any(|o| o.label == label) {
            return Err(a.error("label", format!("`{label}` is used twice")));
        }
        let spec = if algo.trained() {
            if policy.is_some() {
                return Err(a.error("policy", "only for algo = \"td3\""));
            }
            let runs = match &runs {
                None => None,
                Some(v) => Some(pretrained_runs(a, v, algo)?),
            };
            if runs.is_some() && preset.is_none() && steps.is_some() {
                return Err(a.error(
                    "steps",
                    "not with `runs` alone (the runs are trained already; add `preset` to \
                     train the other seeds)",
                ));
            }
            if runs.is_none() && preset.is_none() {
                return Err(a.error("preset", "missing"));
            }
            if steps == Some(0) {
                return Err(a.error("steps", "must be at least 1"));
            }
            let configs = match &configs {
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
                let e: Vec<Estimation> = estimation.unwrap_or_else(|| {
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
                if estimation.is_some() {
                    return Err(a.error(
                        "estimation",
                        "only for algo = \"d3d\" (the other algorithms hold the last observation)",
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
                train_drop,
            }
        } else if algo.trained_online() {
            let given = [
                ("estimation", estimation.is_some()),
                ("policy", policy.is_some()),
                ("runs", runs.is_some()),
                ("configs", configs.is_some()),
            ];
            if let Some((key, _)) = given.iter().find(|(_, has)| *has) {
                return Err(a.error(key, "not for algo = \"rlrd\" (trained online)"));
            }
            if preset.is_none() {
                return Err(a.error("preset", "missing"));
            }
            if steps == Some(0) {
                return Err(a.error("steps", "must be at least 1"));
            }
            AlgoSpec {
                label,
                algo,
                preset,
                steps,
                estimation: vec![Estimation::Hold],
                policy: None,
                runs: None,
                configs: Vec::new(),
                // the paper's protocol: a run per drop rate, trained under it
                train_drop: TrainDropMode::PerRate,
            }
        } else {
            let given = [
                ("preset", preset.is_some()),
                ("steps", steps.is_some()),
                ("estimation", estimation.is_some()),
                ("runs", runs.is_some()),
                ("configs", configs.is_some()),
            ];
            if let Some((key, _)) = given.iter().find(|(_, has)| *has) {
                return Err(a.error(key, "not for algo = \"td3\" (a frozen policy, not trained)"));
            }
            let Some(policy) = policy else {
                return Err(a.error("policy", "missing"));
            };
            AlgoSpec {
                label,
                algo,
                preset: None,
                steps: None,
                estimation: vec![Estimation::Hold],
                policy: Some(policy),
                runs: None,
                configs: Vec::new(),
                train_drop: TrainDropMode::None,
            }
        };
        algos.push(spec);
    }
    let trains = algos.iter().any(|a| a.algo.trained());

    let mut tasks: Vec<Task> = Vec::new();
    let task_tables = entries("tasks");
    for (i, raw) in raw.tasks.into_iter().enumerate() {
        let t = keys_of("tasks", i, task_tables[i]);
        let t = &t;
        let env = raw.env;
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
        match &raw.datasets {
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
            let resolved = d3d_algos::policies::resolve_policy(policy, &task.env)
                .map(d3d_algos::policies::PolicyChoice::into_path)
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
        costs,
        slurm: raw.slurm.unwrap_or_default(),
        tasks,
        algos,
    })
}

// ---------------------------------------------------------------------------------------------
// Cells and their status

/// An algo's `configs` table: `"ENV" = "CONFIG.toml"`, each file a full config of `algo` for
/// that env as `d3d train --config` takes it (checked now, so a bad one fails before any cell).
pub(crate) fn env_configs(a: &Keys, v: &toml::Value, algo: Algo) -> Result<Vec<(String, PathBuf)>> {
    let table = v
        .as_table()
        .ok_or_else(|| a.error("configs", "must be a table of \"ENV\" = \"CONFIG.toml\""))?;
    if !algo.trained() {
        return Err(a.error("configs", "not for algo = \"td3\""));
    }
    let mut out = Vec::new();
    for (env, v) in table {
        let key = format!("configs.\"{env}\"");
        let path = PathBuf::from(
            v.as_str()
                .ok_or_else(|| a.error(&key, "must be a config file's path"))?,
        );
        algo.get().check_config_file(env, &path).map_err(|e| {
            a.error(
                &key,
                format!("{}: {}", path.display(), crate::one_line(&e.into())),
            )
        })?;
        out.push((env.clone(), path));
    }
    Ok(out)
}

/// An algo's `runs` table: `"ENV/DATASET" = "RUN_DIR"`, each folder a `d3d train` run of
/// `algo` (checked against the tasks once they are read).
pub(crate) fn pretrained_runs(a: &Keys, v: &toml::Value, algo: Algo) -> Result<Vec<PretrainedRun>> {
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
        let kind = d3d_algos::algo_of(&dir).map_err(|e| a.error(&key, e))?;
        if kind != algo {
            return Err(a.error(
                &key,
                format!(
                    "{}: a {} run, not {}",
                    dir.display(),
                    kind.name(),
                    algo.tag()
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
