//! Helpers shared by d3d-nn's test binaries: the lock around libtorch's one global generator,
//! and stopping a training run from its progress callback.
#![allow(dead_code)] // each test binary uses its own subset

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::{Mutex, MutexGuard, PoisonError};

use d3d_nn::training::TrainError;

/// libtorch has one global generator (weight init, `tch::manual_seed`): tests that seed and
/// sample hold this lock, so a concurrent test cannot reseed or draw from the stream under them.
static TORCH_RNG: Mutex<()> = Mutex::new(());

/// One libtorch thread, and the generator's lock.
pub fn setup() -> MutexGuard<'static, ()> {
    tch::set_num_threads(1);
    TORCH_RNG.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A progress callback that asks to stop after step `at` (as a signal does in the CLI); `step`
/// reads a progress value's step.
pub fn stop_after<P>(at: usize, step: fn(&P) -> usize) -> impl FnMut(&P) -> ControlFlow<()> {
    move |p| {
        if step(p) == at {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

/// Asserts that `result` is a run stopped after step `at` with a checkpoint of that step in
/// `dir` (its `state.json`), not only the one before it.
pub fn assert_stopped_at<T>(result: Result<T, TrainError>, dir: &Path, at: usize) {
    let Err(e) = result else {
        panic!("the run was not stopped");
    };
    assert!(
        matches!(e, TrainError::Interrupted { step, checkpoint: Some(c) } if step == at && c == at),
        "{e}"
    );
    assert!(e.to_string().contains("checkpoint saved there"), "{e}");
    let state = d3d_nn::checkpoint::file(dir, "state.json");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(state).expect("state")).expect("json");
    assert_eq!(state["step"], at, "the checkpoint is not the stop's");
}
