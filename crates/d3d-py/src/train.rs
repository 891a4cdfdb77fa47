//! `d3d.train` and `d3d.train_online`: training as `d3d train` and `d3d train-online` run it,
//! into a run folder that `d3d.load_agent`, `d3d eval --run` and `--resume` read.

use std::path::PathBuf;

use d3d_algos::online::{RlrdJob, Td3Job, TD3_DEFAULTS};
use d3d_algos::registry::{ConfigChoice, TrainDrop, TrainJob};
use d3d_algos::Algo;
use d3d_nn::rlrd::Backup;
use d3d_nn::Preset;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::progress::Bar;
use crate::value_error;

/// A preset by its name.
fn parse_preset(name: &str) -> PyResult<Preset> {
    [Preset::Paper, Preset::Cpu, Preset::Tiny]
        .into_iter()
        .find(|x| x.name() == name)
        .ok_or_else(|| value_error(format!("preset {name}: not paper, cpu or tiny")))
}

/// Trains `algo` (`d3d`, `dt`, `defog`, `cql`, `bc`) on `dataset` into the run folder `out`
/// and returns what it did. Ctrl-C stops it after the current step with a checkpoint of that
/// step, then raises KeyboardInterrupt; `resume=True` goes on from it. The GIL is released
/// while it trains.
#[pyfunction]
#[pyo3(signature = (algo, env, dataset, out, preset=None, config=None, steps=None, seed=None, resume=false, train_drop_rate=None, train_drop_seed=0, device="cpu", threads=None, progress=true))]
#[allow(clippy::too_many_arguments)]
pub fn train<'py>(
    py: Python<'py>,
    algo: &str,
    env: &str,
    dataset: PathBuf,
    out: PathBuf,
    preset: Option<&str>,
    config: Option<PathBuf>,
    steps: Option<usize>,
    seed: Option<u64>,
    resume: bool,
    train_drop_rate: Option<f64>,
    train_drop_seed: u64,
    device: &str,
    threads: Option<usize>,
    progress: bool,
) -> PyResult<Bound<'py, PyDict>> {
    crate::check_exists("dataset", &dataset)?;
    let algo = Algo::from_tag(algo).ok_or_else(|| {
        let tags: Vec<&str> = Algo::ALL.iter().map(|a| a.tag()).collect();
        value_error(format!("algo {algo}: not one of {}", tags.join(", ")))
    })?;
    let preset = preset.map(parse_preset).transpose()?;
    if preset.is_some() && config.is_some() {
        return Err(value_error("preset and config: give one of them"));
    }
    let device = d3d_algos::runtime::parse_device(device).map_err(value_error)?;
    if let Some(t) = threads {
        d3d_nn::set_threads(t).map_err(|e| value_error(format!("threads: {e}")))?;
    }
    let job = TrainJob {
        algo,
        env,
        dataset: &dataset,
        out: &out,
        resume,
        config: ConfigChoice {
            preset,
            file: config.as_deref(),
            steps,
            seed,
        },
        device,
        command: format!("d3d.train(algo={:?}, env={env:?})", algo.tag()),
        train_drop: train_drop_rate.map(|rate| TrainDrop {
            rate,
            seed: train_drop_seed,
        }),
    };
    let (result, bar) = py.detach(|| {
        let mut bar = Bar::new(progress, 0, "steps");
        let mut warnings = Vec::new();
        let result = d3d_algos::registry::train_job(&job, &mut |p| bar.train_step(p), &mut |w| {
            warnings.push(w.to_string())
        });
        for w in &warnings {
            bar.warn(w);
        }
        (result, bar)
    });
    if let Err(e) = &result {
        if e.is_interrupted() {
            eprintln!("d3d.train: {e}");
        }
    }
    let summary = bar.finish(result, value_error)?;
    let d = PyDict::new(py);
    d.set_item("out", out)?;
    d.set_item("algo", algo.tag())?;
    d.set_item("steps", summary.steps)?;
    d.set_item("summary", summary.line)?;
    Ok(d)
}

/// Trains `algo` (`td3`, `rlrd`) online on task `env` into the run folder `out`, as
/// `d3d train-online` does, and returns its checkpoints. Arguments left at None take the
/// CLI's defaults; the ones of the other algorithm are refused. Ctrl-C stops the run with its
/// resume state saved at the current step, then raises KeyboardInterrupt; `resume=True` goes
/// on from it. The GIL is released while it trains.
#[pyfunction]
#[pyo3(signature = (algo, env, out, steps=None, seed=0, resume=false, preset=None, config=None, drop_rate=None, random_delays=false, max_obs_delay=None, max_act_delay=None, start_steps=None, backup=None, eval_interval=None, eval_episodes=None, checkpoint_interval=None, use_contact_forces=None, save_replay=None, device="cpu", threads=None, progress=true))]
#[allow(clippy::too_many_arguments)]
pub fn train_online<'py>(
    py: Python<'py>,
    algo: &str,
    env: &str,
    out: PathBuf,
    steps: Option<usize>,
    seed: u64,
    resume: bool,
    preset: Option<&str>,
    config: Option<PathBuf>,
    drop_rate: Option<f64>,
    random_delays: bool,
    max_obs_delay: Option<usize>,
    max_act_delay: Option<usize>,
    start_steps: Option<usize>,
    backup: Option<&str>,
    eval_interval: Option<usize>,
    eval_episodes: Option<usize>,
    checkpoint_interval: Option<usize>,
    use_contact_forces: Option<bool>,
    save_replay: Option<PathBuf>,
    device: &str,
    threads: Option<usize>,
    progress: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let device = d3d_algos::runtime::parse_device(device).map_err(value_error)?;
    let refuse = |given: &[(&str, bool)], what: &str| -> PyResult<()> {
        match given.iter().find(|(_, g)| *g) {
            Some((arg, _)) => Err(value_error(format!("{arg}: {what}"))),
            None => Ok(()),
        }
    };
    let run = match algo {
        "td3" => {
            refuse(
                &[
                    ("preset", preset.is_some()),
                    ("config", config.is_some()),
                    ("drop_rate", drop_rate.is_some()),
                    ("random_delays", random_delays),
                    ("max_obs_delay", max_obs_delay.is_some()),
                    ("max_act_delay", max_act_delay.is_some()),
                    ("backup", backup.is_some()),
                ],
                "not a TD3 setting (TD3 trains without drops; RLRD takes it)",
            )?;
            let d = TD3_DEFAULTS;
            Online::Td3(Td3Job {
                resume,
                steps: steps.unwrap_or(d.steps),
                seed,
                eval_interval: eval_interval.unwrap_or(d.eval_interval),
                eval_episodes: eval_episodes.unwrap_or(d.eval_episodes),
                checkpoint_interval: checkpoint_interval.unwrap_or(d.checkpoint_interval),
                start_steps: start_steps.unwrap_or(d.start_steps),
                use_contact_forces,
                device,
                command: format!("d3d.train_online(algo=\"td3\", env={env:?})"),
                save_replay: save_replay.as_deref(),
                ..Td3Job::new(env, &out)
            })
        }
        "rlrd" => {
            refuse(
                &[("save_replay", save_replay.is_some())],
                "not an RLRD setting (TD3 writes its replay buffer)",
            )?;
            if preset.is_some() && config.is_some() {
                return Err(value_error("preset and config: give one of them"));
            }
            let backup = backup
                .map(|b| match b {
                    "reference" => Ok(Backup::Reference),
                    "n-step" => Ok(Backup::NStep),
                    _ => Err(value_error(format!("backup {b}: not reference or n-step"))),
                })
                .transpose()?;
            Online::Rlrd(RlrdJob {
                resume,
                preset: preset
                    .map(parse_preset)
                    .transpose()?
                    .unwrap_or(Preset::Paper),
                config_file: config.as_deref(),
                steps,
                seed,
                drop_rate,
                random_delays,
                max_obs_delay,
                max_act_delay,
                start_steps,
                backup,
                eval_interval,
                eval_episodes,
                checkpoint_interval,
                use_contact_forces,
                device,
                ..RlrdJob::new(env, &out)
            })
        }
        _ => {
            return Err(value_error(format!(
                "algo {algo}: not td3 or rlrd (the online algorithms; `d3d.train` trains the \
                 offline ones)"
            )))
        }
    };
    if let Some(t) = threads {
        d3d_nn::set_threads(t).map_err(|e| value_error(format!("threads: {e}")))?;
    }
    let (result, bar) = py.detach(|| {
        let mut bar = Bar::new(progress, 0, "steps");
        let result = match &run {
            Online::Td3(job) => d3d_algos::online::train_td3(job, &mut |p| bar.online_step(p)),
            Online::Rlrd(job) => d3d_algos::online::train_rlrd(job, &mut |p| bar.online_step(p)),
        };
        (result, bar)
    });
    if let Err(e) = &result {
        if e.is_interrupted() {
            eprintln!("d3d.train_online: {e}");
        }
    }
    let summary = bar.finish(result, value_error)?;
    let records = PyList::empty(py);
    for r in &summary.records {
        let d = PyDict::new(py);
        d.set_item("step", r.step)?;
        d.set_item("file", out.join(&r.file))?;
        d.set_item("eval_return_mean", r.eval_return_mean)?;
        d.set_item("eval_return_ci95", r.eval_return_ci95)?;
        d.set_item("eval_normalized", r.eval_normalized)?;
        d.set_item("eval_success_rate", r.eval_success_rate)?;
        records.append(d)?;
    }
    let d = PyDict::new(py);
    d.set_item("out", &out)?;
    d.set_item("algo", algo)?;
    d.set_item("steps", summary.records.last().map_or(0, |r| r.step))?;
    d.set_item("checkpoints", records)?;
    d.set_item("summary", summary.line)?;
    d.set_item("replay", summary.replay)?;
    Ok(d)
}

/// One online run, of either algorithm.
enum Online<'a> {
    Td3(Td3Job<'a>),
    Rlrd(RlrdJob<'a>),
}
