//! The cells of a sweep (task × dataset × algorithm × seed), their folders, and their status
//! from what is on disk (results that cover the sweep's settings, a partial run).

use std::path::{Path, PathBuf};

use d3d_algos::registry::ConfigChoice;
use d3d_algos::EvalReport;

use crate::spec::*;

#[derive(Clone)]
pub struct Cell {
    /// `<env>/<dataset>/<label>/seed<S>`, `<env>/<label>` for a frozen policy, or
    /// `<env>/<dataset>/<label>/pretrained` for a run given in `runs`.
    pub(crate) name: String,
    pub(crate) dir: PathBuf,
    /// A pretrained run's folder (`runs`); else `dir/run`.
    pub(crate) run: Option<PathBuf>,
    pub(crate) task: usize,
    /// Trained cells only.
    pub(crate) dataset: Option<usize>,
    pub(crate) algo: usize,
    /// The seed this cell trains with (trained cells only).
    pub(crate) seed: Option<u64>,
    /// The training seed of the cell's model, for the report: `seed`, or a pretrained run's
    /// (its config.toml); `None` for frozen policies.
    pub(crate) train_seed: Option<u64>,
    /// `train_drop = "per-rate"`: the drop rate the cell's model trains on (its dataset
    /// masked) and is evaluated at.
    pub(crate) train_drop: Option<f64>,
}

impl Cell {
    pub(crate) fn run_dir(&self) -> PathBuf {
        self.run.clone().unwrap_or_else(|| self.dir.join("run"))
    }

    /// The cell trains before it is evaluated (not a frozen policy or a pretrained run).
    pub(crate) fn trains(&self, sw: &Sweep) -> bool {
        self.run.is_none() && sw.algos[self.algo].trains()
    }

    pub(crate) fn results(&self) -> PathBuf {
        self.dir.join("results.json")
    }

    /// The dataset the cell trains on, when its file is not there (`None` when it is, or when
    /// the cell needs none).
    pub(crate) fn missing_dataset<'a>(&self, sw: &'a Sweep) -> Option<&'a DatasetRef> {
        let d = &sw.tasks[self.task].datasets[self.dataset?];
        (!d.path.exists()).then_some(d)
    }

    /// The drop rates the cell is evaluated at: its `train_drop` rate, else the sweep's.
    pub(crate) fn drop_rates(&self, sw: &Sweep) -> Vec<f64> {
        self.train_drop
            .map_or_else(|| sw.drop_rates.clone(), |rate| vec![rate])
    }
}

/// The cells in run order: evaluation-only first, then seed by seed.
pub(crate) fn cells(sw: &Sweep) -> Vec<Cell> {
    let mut cells = Vec::new();
    for (ti, t) in sw.tasks.iter().enumerate() {
        for (ai, a) in sw.algos.iter().enumerate() {
            if !a.algo.trained() && !a.algo.trained_online() {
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
                    train_drop: None,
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
                    train_drop: None,
                });
            }
        }
    }
    for &seed in &sw.seeds {
        for (ti, t) in sw.tasks.iter().enumerate() {
            // online algos: a run per drop rate, `<env>/<label>/seed<S>/mu<rate>`
            for (ai, a) in sw.algos.iter().enumerate() {
                if !a.algo.trained_online() {
                    continue;
                }
                for &rate in &sw.drop_rates {
                    let name = format!("{}/{}/seed{seed}/mu{rate}", t.env, a.label);
                    cells.push(Cell {
                        dir: sw.out.join(&name),
                        name,
                        run: None,
                        task: ti,
                        dataset: None,
                        algo: ai,
                        seed: Some(seed),
                        train_seed: Some(seed),
                        train_drop: Some(rate),
                    });
                }
            }
            for (di, d) in t.datasets.iter().enumerate() {
                for (ai, a) in sw.algos.iter().enumerate() {
                    if !a.trains() || a.algo.trained_online() || a.pretrained(&t.env, &d.name, seed)
                    {
                        continue;
                    }
                    let base = format!("{}/{}/{}/seed{seed}", t.env, d.name, a.label);
                    // per-rate: a model per drop rate, `seed<S>/mu<rate>`
                    let per: Vec<(String, Option<f64>)> = match a.train_drop {
                        TrainDropMode::None => vec![(base, None)],
                        TrainDropMode::PerRate => sw
                            .drop_rates
                            .iter()
                            .map(|&r| (format!("{base}/mu{r}"), Some(r)))
                            .collect(),
                    };
                    for (name, train_drop) in per {
                        cells.push(Cell {
                            dir: sw.out.join(&name),
                            name,
                            run: None,
                            task: ti,
                            dataset: Some(di),
                            algo: ai,
                            seed: Some(seed),
                            train_seed: Some(seed),
                            train_drop,
                        });
                    }
                }
            }
        }
    }
    cells
}

/// A cell's results, or None where there is no readable results file.
pub(crate) fn read_results(path: &Path) -> Option<EvalReport> {
    EvalReport::read(path).ok()
}

/// Whether a cell's results hold every (drop rate, estimation) of the cell, with the sweep's
/// episodes and eval seed.
pub(crate) fn covers(r: &EvalReport, sw: &Sweep, cell: &Cell) -> bool {
    let algo = &sw.algos[cell.algo];
    r.episodes.is_none_or(|e| e == sw.episodes)
        && r.seed.is_none_or(|s| s == sw.eval_seed)
        && cell.drop_rates(sw).iter().all(|&rate| {
            algo.estimation
                .iter()
                .all(|&e| r.setting(rate, e).is_some())
        })
}

pub(crate) enum Status {
    Done,
    /// A run folder exists (its last checkpoint's step), or a results.json that does not cover
    /// the sweep's settings.
    Partial {
        step: Option<usize>,
        stale_results: bool,
    },
    Todo,
}

/// What a cell's training is asked for, as `d3d train` gets it from the sweep's flags: the
/// algo's preset, its `configs` file for the task, its `steps`, the cell's seed.
pub(crate) fn config_choice<'a>(sw: &'a Sweep, cell: &Cell) -> ConfigChoice<'a> {
    let a = &sw.algos[cell.algo];
    ConfigChoice {
        preset: a.preset,
        file: a.config_for(&sw.tasks[cell.task].env),
        steps: a.steps,
        seed: cell.seed,
    }
}

/// A trained cell whose run (finished or partial) has another config than the one the sweep
/// gives the cell now (its `configs` file, `preset` or `steps` changed since): what the sweep
/// would train it from, for a warning. The cell keeps its results; the sweep does not delete
/// a run to retrain it.
pub(crate) fn other_config(sw: &Sweep, cell: &Cell) -> Option<String> {
    let dir = cell.run_dir();
    if !cell.trains(sw) || !dir.join("config.toml").is_file() {
        return None;
    }
    let a = &sw.algos[cell.algo];
    let env = &sw.tasks[cell.task].env;
    let (Some(preset), Some(_)) = (a.preset, cell.seed) else {
        return None;
    };
    let config = a.config_for(env);
    let choice = config_choice(sw, cell);
    match a.algo.get().run_has_config(env, &dir, &choice) {
        Ok(false) => Some(match config {
            Some(p) => p.display().to_string(),
            None => format!("preset `{}`", preset.name()),
        }),
        // an unreadable config.toml is the training's error to report
        Ok(true) | Err(_) => None,
    }
}

pub(crate) fn status(sw: &Sweep, cell: &Cell) -> Status {
    let mut stale_results = false;
    if let Some(r) = read_results(&cell.results()) {
        if covers(&r, sw, cell) {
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

/// The step a resumed run continues from: `state.json`'s (or `state/state.json`'s) `step`
/// (written at each checkpoint), else the last `step` of `metrics.jsonl`, else 0.
pub(crate) fn checkpoint_step(run: &Path) -> Option<usize> {
    // offline runs keep it in the run folder, online ones (RLRD) under state/
    let from_state = std::fs::read_to_string(run.join("state.json"))
        .or_else(|_| std::fs::read_to_string(run.join("state/state.json")))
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
