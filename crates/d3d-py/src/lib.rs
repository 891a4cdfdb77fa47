//! `d3d._d3d`, the native half of the Python package `d3d` (crates/d3d-py/python/d3d): the
//! tasks behind the RDMDP frame-drop wrapper, one at a time ([`env::Env`]) or N stepped across
//! threads with the GIL released ([`env::VecEnv`]), datasets as numpy arrays
//! ([`data::load_dataset`]), the registry's agents ([`agent::Agent`]) and the evaluator
//! ([`agent::evaluate`]), which also runs a Python callable under the same protocol and seeds,
//! and training, offline ([`train::train`]) and online ([`train::train_online`]).
//!
//! The Python half loads torch's libtorch and the mujoco wheel's libmujoco before this module,
//! so the process holds one of each; see `python/d3d/_native.py`.

use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;

mod agent;
mod data;
mod env;
mod progress;
mod train;

/// A bad argument or file, as the CLI words it: one line, raised as `ValueError`.
pub(crate) fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A dataset file error: `FileNotFoundError` for a missing path, `OSError` for one that cannot
/// be read as HDF5, `ValueError` for one whose contents are wrong.
pub(crate) fn data_error(e: d3d_data::DataError) -> PyErr {
    use d3d_data::DataErrorKind as K;
    match &e.kind {
        K::NotFound => PyFileNotFoundError::new_err(e.to_string()),
        K::Io(_) | K::NotHdf5(_) | K::Hdf5 { .. } => PyOSError::new_err(e.to_string()),
        _ => value_error(e),
    }
}

/// `FileNotFoundError` naming `what` (`run`, `policy`) when `path` does not exist.
pub(crate) fn check_exists(what: &str, path: &std::path::Path) -> PyResult<()> {
    if path.exists() {
        return Ok(());
    }
    Err(PyFileNotFoundError::new_err(format!(
        "{what} {}: no such file or directory",
        path.display()
    )))
}

/// Every task ID `d3d.make` / `gymnasium.make("d3d/ID")` knows.
#[pyfunction]
fn env_ids() -> Vec<&'static str> {
    d3d_mujoco::env_ids().collect()
}

/// Takes the model files whose paths start with `prefix` (`gymnasium`, `gymnasium_robotics`)
/// from `path` (the installed packages' asset folders); `$D3D_ASSETS` still wins.
#[pyfunction]
fn set_asset_root(prefix: &str, path: std::path::PathBuf) {
    d3d_mujoco::sim::set_asset_root(prefix, path);
}

/// libtorch's intra-op threads for the agents' networks (the CLI's `--threads`).
#[pyfunction]
fn set_threads(n: usize) -> PyResult<()> {
    d3d_nn::set_threads(n).map_err(|e| value_error(format!("threads: {e}")))
}

/// The D4RL normalized score of a return on task `env` (100 · (R − random) / (expert −
/// random), D4RL's reference returns), None for a task without references.
#[pyfunction]
fn normalized_score(env: &str, ret: f64) -> Option<f64> {
    d3d_core::scores::normalized_score(env, ret)
}

#[pymodule]
fn _d3d(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<env::Env>()?;
    m.add_class::<env::VecEnv>()?;
    m.add_class::<agent::Agent>()?;
    m.add_function(wrap_pyfunction!(env_ids, m)?)?;
    m.add_function(wrap_pyfunction!(set_asset_root, m)?)?;
    m.add_function(wrap_pyfunction!(set_threads, m)?)?;
    m.add_function(wrap_pyfunction!(normalized_score, m)?)?;
    m.add_function(wrap_pyfunction!(data::load_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(data::collect, m)?)?;
    m.add_function(wrap_pyfunction!(agent::load_agent, m)?)?;
    m.add_function(wrap_pyfunction!(agent::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(train::train, m)?)?;
    m.add_function(wrap_pyfunction!(train::train_online, m)?)?;
    Ok(())
}
