//! Datasets as D4RL's dict of numpy arrays (`env.get_dataset()`'s keys: `observations`,
//! `actions`, `rewards`, `terminals`, `timeouts`, `next_observations` where the file has them,
//! `infos/...` and `metadata/...`), from D4RL files, Minari datasets and ours alike; and
//! [`collect`], `d3d collect` as a call.

use std::path::PathBuf;

use d3d_algos::collect::CollectSpec;
use d3d_core::{Array, ArrayData, MetaValue};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::progress::Bar;
use crate::{data_error, value_error};

fn rows<'py, T: numpy::Element>(
    py: Python<'py>,
    values: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, values)
        .reshape(shape.to_vec())?
        .into_any())
}

fn array<'py>(py: Python<'py>, a: Array) -> PyResult<Bound<'py, PyAny>> {
    match a.data {
        ArrayData::F32(v) => rows(py, v, &a.shape),
        ArrayData::F64(v) => rows(py, v, &a.shape),
        ArrayData::I64(v) => rows(py, v, &a.shape),
        ArrayData::Bool(v) => rows(py, v, &a.shape),
    }
}

/// Reads the dataset at `path` (a D4RL HDF5 file, a Minari dataset folder or `.hdf5`, or one of
/// ours) into D4RL's dict; also returns its format (`d4rl` or `minari`).
#[pyfunction]
pub fn load_dataset<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<(Bound<'py, PyDict>, &'static str)> {
    let (ds, format) = py
        .detach(|| d3d_data::read_any(&path))
        .map_err(data_error)?;
    let n = ds.len();
    let out = PyDict::new(py);
    out.set_item("observations", rows(py, ds.observations, &[n, ds.obs_dim])?)?;
    out.set_item("actions", rows(py, ds.actions, &[n, ds.act_dim])?)?;
    out.set_item("rewards", rows(py, ds.rewards, &[n])?)?;
    out.set_item("terminals", rows(py, ds.terminals, &[n])?)?;
    out.set_item("timeouts", rows(py, ds.timeouts, &[n])?)?;
    if let Some(next) = ds.next_observations {
        out.set_item("next_observations", rows(py, next, &[n, ds.obs_dim])?)?;
    }
    for (key, a) in ds.infos {
        out.set_item(format!("infos/{key}"), array(py, a)?)?;
    }
    for (key, v) in ds.metadata {
        let key = format!("metadata/{key}");
        match v {
            MetaValue::Bool(b) => out.set_item(key, b)?,
            MetaValue::Int(i) => out.set_item(key, i)?,
            MetaValue::Float(x) => out.set_item(key, x)?,
            MetaValue::Str(s) => out.set_item(key, s)?,
        }
    }
    let format = match format {
        d3d_data::Format::D4rl => "d4rl",
        d3d_data::Format::Minari => "minari",
    };
    Ok((out, format))
}

/// `d3d collect`: rolls `policy` (or each part of `mix`) out for `transitions` and writes the
/// dataset to `out` (atomically); returns its statistics. The GIL is released meanwhile;
/// `threads` sets libtorch's threads (the envs step on rayon's pool: `RAYON_NUM_THREADS`).
#[pyfunction]
#[pyo3(signature = (env, out, policy="expert", mix=None, transitions=1_000_000, seed=0, noise=0.0, envs=16, use_contact_forces=None, threads=None, progress=true))]
#[allow(clippy::too_many_arguments)]
pub fn collect<'py>(
    py: Python<'py>,
    env: &str,
    out: PathBuf,
    policy: &str,
    mix: Option<Vec<String>>,
    transitions: usize,
    seed: u64,
    noise: f64,
    envs: usize,
    use_contact_forces: Option<bool>,
    threads: Option<usize>,
    progress: bool,
) -> PyResult<Bound<'py, PyDict>> {
    if out.is_dir() {
        return Err(value_error(format!(
            "out {}: is a folder, not a file path",
            out.display()
        )));
    }
    let spec = CollectSpec {
        env: env.to_string(),
        parts: mix.unwrap_or_else(|| vec![policy.to_string()]),
        transitions,
        seed,
        noise,
        envs,
        use_contact_forces,
    };
    if let Some(t) = threads {
        d3d_nn::set_threads(t).map_err(|e| value_error(format!("threads: {e}")))?;
    }
    let total = spec.parts.len() * transitions;
    let (ds, bar) = py.detach(|| {
        let mut bar = Bar::new(progress, total, "transitions");
        // on this thread (the envs step on rayon's global pool), so that the signal check
        // runs on Python's main thread
        let ds = d3d_algos::collect::collect(&spec, &mut bar);
        (ds, bar)
    });
    let ds = bar.finish(ds, value_error)?;
    py.detach(|| d3d_data::write_d4rl(&out, &ds))
        .map_err(data_error)?;
    let s = ds.stats();
    let d = PyDict::new(py);
    d.set_item("path", out)?;
    d.set_item("transitions", s.transitions)?;
    d.set_item("episodes", s.episodes)?;
    d.set_item("return_mean", s.return_mean)?;
    d.set_item("return_std", s.return_std)?;
    Ok(d)
}
