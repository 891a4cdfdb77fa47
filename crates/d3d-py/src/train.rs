//! `d3d.train`: offline training through the registry, as `d3d train` runs it, into a run
//! folder that `d3d.load_agent`, `d3d eval --run` and `--resume` read.

use std::path::PathBuf;

use d3d_algos::registry::{ConfigChoice, TrainDrop, TrainJob};
use d3d_algos::Algo;
use d3d_nn::Preset;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::progress::Bar;
use crate::value_error;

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
    let preset = preset
        .map(|p| {
            [Preset::Paper, Preset::Cpu, Preset::Tiny]
                .into_iter()
                .find(|x| x.name() == p)
                .ok_or_else(|| value_error(format!("preset {p}: not paper, cpu or tiny")))
        })
        .transpose()?;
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
