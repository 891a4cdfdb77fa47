//! What a cell costs: the cost table (training steps per second, decision time, memory per
//! algorithm and preset), calibrated by the phases the sweep log holds, and the memory a cell
//! may start with.

use std::path::Path;

use d3d_algos::Algo;
use d3d_nn::Preset;

use crate::cells::*;
use crate::costs::{Cost, CostTable};
use crate::events::*;
use crate::spec::*;

/// Start-up of one child process (libtorch, MuJoCo, the dataset), seconds: `d3d train
/// --preset tiny --steps 30` takes 1.28 s in all, `d3d eval` of a small run 0.5 s.
pub(crate) const PROCESS_SECONDS: f64 = 1.0;
/// Peak RSS of `d3d train --preset tiny` on a 0.4 MB dataset: 167 MB.
pub(crate) const RUNTIME_MIB: f64 = 170.0;
/// A 40 MB dataset file raised the peak by 66 MB (tiny preset): ×1.65, rounded up.
pub(crate) const DATASET_FACTOR: f64 = 2.0;
/// Safety margin on the memory estimate.
pub(crate) const MEM_MARGIN: f64 = 1.25;

/// What a cell of `algo` with `preset` (None: `cpu`) costs: the sweep's own `costs` table
/// first, then the built-in one; an algorithm neither lists costs nothing, marked unmeasured.
pub(crate) fn cost(sw: &Sweep, algo: Algo, preset: Option<Preset>) -> Cost {
    let preset = preset.unwrap_or(Preset::Cpu).name();
    sw.costs
        .as_ref()
        .and_then(|t| t.find(algo, preset))
        .or_else(|| CostTable::builtin().find(algo, preset))
        .cloned()
        .unwrap_or(Cost {
            algo,
            preset: preset.to_string(),
            steps_per_sec: f64::INFINITY,
            decision_ms: 0.0,
            decision_ms_per_episode: 0.0,
            model_mib: 0.0,
            measured: false,
            source: "no row in the cost table".into(),
        })
}

/// Training steps of a cell's run in all (DeFog: the masked phase + fine-tuning), as its
/// training will take them: the algorithm's own answer ([`d3d_algos::Algorithm::train_steps`]:
/// the run's config.toml where the cell has a run, else the algo's `configs` file for the
/// task or its preset, with the algo's `steps`). A run whose config cannot be read counts as
/// a new one (its training will report the error).
pub(crate) fn target_steps(sw: &Sweep, cell: &Cell) -> usize {
    let a = &sw.algos[cell.algo];
    let env = &sw.tasks[cell.task].env;
    let choice = config_choice(sw, cell);
    let algo = a.algo.get();
    algo.train_steps(env, &cell.run_dir(), &choice)
        .or_else(|_| algo.train_steps(env, Path::new(""), &choice))
        .unwrap_or(0)
}

/// The table's seconds for `steps` training steps of a cell (one child process).
pub(crate) fn train_secs(sw: &Sweep, cell: &Cell, steps: usize) -> f64 {
    let a = &sw.algos[cell.algo];
    PROCESS_SECONDS + steps as f64 / cost(sw, a.algo, a.preset).steps_per_sec
}

/// The table's seconds for a cell's evaluation (one child process, full-length episodes).
pub(crate) fn eval_secs(sw: &Sweep, cell: &Cell) -> f64 {
    let a = &sw.algos[cell.algo];
    let c = cost(sw, a.algo, a.preset);
    let decision_ms = c.decision_ms + c.decision_ms_per_episode * sw.episodes as f64;
    let steps =
        cell.drop_rates(sw).len() * a.estimation.len() * sw.tasks[cell.task].max_episode_steps;
    PROCESS_SECONDS + steps as f64 * decision_ms / 1000.0
}

/// Estimated seconds left of a cell: the table's times, scaled by `cal`'s factors.
pub(crate) fn time_estimate(sw: &Sweep, cell: &Cell, st: &Status, cal: &Calibration) -> f64 {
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
pub(crate) struct Calibration {
    /// Per algo entry (`Sweep::algos` index): measured ÷ table seconds of each train phase
    /// and each evaluation, in the log's order.
    pub(crate) train: Vec<Vec<f64>>,
    pub(crate) eval: Vec<Vec<f64>>,
}

/// How many of the latest ratios a factor is the median of.
pub(crate) const CALIBRATION_LAST: usize = 3;

impl Calibration {
    /// Reads `OUT/sweep.jsonl` (none, or lines that do not parse: no ratios from them). A
    /// phase counts only when both its ends are logged by the same `d3d sweep` process (the
    /// same `sweep_id`; lines without one: no `sweep` event between them): a train phase from
    /// its `start` to the cell's eval `start` (a resumed one only with its `from_step`), an
    /// eval from its `start` to `done`. Besides `cells`, the log's other trained cells of this
    /// sweep's tasks and labels count too ([`logged_cell`]: another seed or dataset, as a
    /// subset sweep into the same `out` leaves them); the rest are skipped.
    pub(crate) fn read(sw: &Sweep, cells: &[Cell]) -> Calibration {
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
            let Some(e) = EventLine::parse(line) else {
                continue;
            };
            let (time, id) = (e.time, e.sweep_id);
            if matches!(e.event, Event::Sweep { .. }) {
                // lines without an id (logs before it): a new sweep ends what was open
                train_open.retain(|_, (_, open_id)| open_id.is_some());
                eval_open.retain(|_, (_, open_id)| open_id.is_some());
                continue;
            }
            let Some(name) = e.cell.as_deref() else {
                continue;
            };
            let in_sweep = cells.iter().find(|c| c.name == name).cloned();
            let Some(cell) = in_sweep.or_else(|| logged_cell(sw, name)) else {
                continue;
            };
            match e.event {
                Event::Start {
                    phase: Phase::Train,
                    resume,
                    from_step,
                    ..
                } => {
                    let from = if resume { from_step } else { Some(0) };
                    match from {
                        Some(from) => train_open.insert(name.to_string(), ((time, from), id)),
                        None => train_open.remove(name),
                    };
                }
                Event::Start {
                    phase: Phase::Eval, ..
                } => {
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
                Event::Done { .. } => {
                    let start = eval_open.remove(name).filter(|(_, open_id)| *open_id == id);
                    if let Some((t0, _)) = start {
                        if time > t0 {
                            cal.eval[cell.algo].push((time - t0) / eval_secs(sw, &cell));
                        }
                    }
                }
                Event::Failed { .. } | Event::Stopped { .. } => {
                    train_open.remove(name);
                    eval_open.remove(name);
                }
                _ => {}
            }
        }
        cal
    }

    /// The median of an algo entry's last [`CALIBRATION_LAST`] ratios of a phase.
    pub(crate) fn factor(&self, algo: usize, phase: Phase) -> Option<f64> {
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
pub(crate) fn logged_cell(sw: &Sweep, name: &str) -> Option<Cell> {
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
        train_drop: None,
    })
}

/// Estimated peak memory of a cell, bytes (the module doc: "Parallel cells and memory").
pub(crate) fn mem_estimate(sw: &Sweep, cell: &Cell) -> u64 {
    let a = &sw.algos[cell.algo];
    let data = cell
        .dataset
        .map_or(0, |d| sw.tasks[cell.task].datasets[d].bytes) as f64;
    let mib = RUNTIME_MIB + cost(sw, a.algo, a.preset).model_mib;
    (MEM_MARGIN * (mib * 1024.0 * 1024.0 + DATASET_FACTOR * data)) as u64
}

/// MemAvailable of /proc/meminfo, bytes (None where there is none).
pub(crate) fn mem_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    kib_field(&text, "MemAvailable:")
}

/// Resident memory of a process, bytes.
pub(crate) fn rss(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    kib_field(&text, "VmRSS:")
}

pub(crate) fn kib_field(text: &str, key: &str) -> Option<u64> {
    let v = text.lines().find_map(|l| l.strip_prefix(key))?;
    let kib: u64 = v.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}

pub(crate) fn human_secs(s: f64) -> String {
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

pub(crate) fn mib(bytes: u64) -> String {
    format!("{:.0} MiB", bytes as f64 / (1024.0 * 1024.0))
}

// ---------------------------------------------------------------------------------------------
// Running

/// "1 job", "2 jobs": a count with its noun, for the sweep's stdout lines.
pub(crate) fn count(n: usize, noun: &str) -> String {
    format!("{n} {noun}{}", if n == 1 { "" } else { "s" })
}
