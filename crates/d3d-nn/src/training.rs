//! Training plumbing every algorithm shares: the error of a training run, metrics as JSON
//! lines (appended, and cut back to a checkpoint's step on resume), atomic text writes, and
//! the one soft update (Polyak averaging) behind target networks and EMA copies.

use std::io::Write;
use std::path::Path;

use d3d_core::EnvError;
use tch::nn;

use crate::NnError;

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Nn(#[from] NnError),
    #[error("env: {0}")]
    Env(#[from] EnvError),
    #[error("{path}: {message}")]
    Run { path: String, message: String },
    /// The progress callback asked the run to stop (a signal; Ctrl-C) after step `step`;
    /// `checkpoint`: the step of the last checkpoint, which `--resume` goes on from.
    #[error("{}", interrupted_text(*step, *checkpoint))]
    Interrupted {
        step: usize,
        checkpoint: Option<usize>,
    },
}

fn interrupted_text(step: usize, checkpoint: Option<usize>) -> String {
    match checkpoint {
        Some(c) if c == step => {
            format!("interrupted at step {step}, checkpoint saved there (`--resume` goes on)")
        }
        Some(c) => format!(
            "interrupted at step {step}; the last checkpoint is at step {c} (`--resume` goes \
             on from it)"
        ),
        None => format!("interrupted at step {step}, before the first checkpoint"),
    }
}

/// What a progress callback returns after a step: go on, or stop the run (checkpointed where
/// the algorithm can, then [`TrainError::Interrupted`]).
pub use std::ops::ControlFlow;

pub(crate) fn run_err(path: &Path, message: impl std::fmt::Display) -> TrainError {
    TrainError::Run {
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

/// Writes `text` to `path` through a temp file + rename ([`d3d_core::fsx::write_atomic`]).
pub(crate) fn write_atomic(path: &Path, text: &str) -> Result<(), TrainError> {
    d3d_core::fsx::write_atomic(path, text.as_bytes()).map_err(|e| run_err(path, e))
}

/// Appends one JSON line.
pub(crate) fn append_jsonl(path: &Path, value: &serde_json::Value) -> Result<(), TrainError> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| run_err(path, e))?;
    writeln!(f, "{value}").map_err(|e| run_err(path, e))
}

/// Keeps only the lines of a JSONL file whose `step` is at most `step` (after a resume).
pub(crate) fn truncate_jsonl(path: &Path, step: usize) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(path, &kept)
}

/// The libtorch seed of training step `step` of a run seeded `seed`, `salt` apart per
/// algorithm: seeding each step so makes a resumed run draw what the uninterrupted one drew.
pub(crate) fn step_seed(salt: u64, seed: u64, step: usize) -> i64 {
    (seed.wrapping_mul(salt) ^ step as u64) as i64 & i64::MAX
}

/// `batch` row indices drawn uniformly from 0..n by `rng`, as a tensor on `device`.
pub(crate) fn uniform_rows(
    rng: &mut impl rand::Rng,
    n: usize,
    batch: usize,
    device: tch::Device,
) -> tch::Tensor {
    let idx: Vec<i64> = (0..batch).map(|_| rng.random_range(0..n) as i64).collect();
    tch::Tensor::from_slice(&idx).to_device(device)
}

/// target ← τ·source + (1 − τ)·target, variable by variable (matched by name).
pub fn soft_update(target: &mut nn::VarStore, source: &nn::VarStore, tau: f64) {
    let src = source.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(s) = src.get(&name) {
                t.copy_(&(s * tau + &t * (1.0 - tau)));
            }
        }
    });
}
