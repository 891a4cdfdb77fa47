//! d3d-algos: the algorithms layer of d3d, between the networks (d3d-nn) and the front ends
//! (the `d3d` binary, the experiment grid, Python).
//!
//! - [`algorithm`] — [`Algo`] and the [`Algorithm`] trait every algorithm implements (configs
//!   and presets, training into a run folder, an agent from a run folder).
//! - [`registry`] — which implementation each [`Algo`] is, training through it, and
//!   [`algo_of`], which tells a run folder's algorithm from its `config.toml`.
//! - [`evaluate`](mod@evaluate) — evaluation under the RDMDP frame-drop protocol as one call:
//!   an [`EvalSpec`] and a [`LoadedAgent`] in, an [`EvalReport`] out.
//! - [`report`] — [`EvalReport`], the results file every writer and reader shares.
//! - [`collect`](mod@collect) — datasets made by rolling a policy out (`d3d collect`).
//! - [`config`] — how a run's config is made from a preset, a config file or the run itself.
//! - [`online`] — TD3 and RLRD trained online from arguments (`d3d train-online`, Python).
//! - [`policies`] — the shipped policies (TD3 `expert` / `medium` per task) and policy files.
//! - [`runtime`] — process settings: MKL's pinned code path, `--device` strings.
//! - [`algos`] — one file per algorithm, registered in [`registry`].

pub mod algorithm;
pub mod algos;
pub mod collect;
pub mod config;
pub mod evaluate;
pub mod online;
pub mod policies;
pub mod registry;
pub mod report;
pub mod runtime;

pub use evaluate::{
    evaluate, EnvBinding, EvalAgent, EvalProgress, EvalSpec, LoadOptions, LoadedAgent,
};
pub use registry::{algo_of, Algo, Algorithm, TrainProgress, TrainRequest, TrainSummary};
pub use report::EvalReport;

/// Errors of the algorithms layer: each names the file or option and what is wrong with it.
#[derive(Debug, thiserror::Error)]
pub enum AlgoError {
    #[error(transparent)]
    Nn(#[from] d3d_nn::NnError),
    #[error(transparent)]
    Train(#[from] d3d_nn::online::TrainError),
    #[error(transparent)]
    Env(#[from] d3d_core::EnvError),
    /// Bad input; the message names the file or option.
    #[error("{0}")]
    Input(String),
    /// `context: error` (what the error happened to, e.g. a flag or a file). The inner error
    /// is part of the message, not a `source`: an error chain printed in full (anyhow's
    /// `{:#}`) would otherwise say it twice.
    #[error("{context}: {error}")]
    Context {
        context: String,
        error: Box<AlgoError>,
    },
}

impl AlgoError {
    /// A bad-input error with `message`.
    pub fn input(message: impl std::fmt::Display) -> Self {
        Self::Input(message.to_string())
    }

    /// A training run its progress callback stopped ([`d3d_nn::training::TrainError::Interrupted`]),
    /// under any context.
    pub fn is_interrupted(&self) -> bool {
        match self {
            Self::Train(d3d_nn::training::TrainError::Interrupted { .. }) => true,
            Self::Context { error, .. } => error.is_interrupted(),
            _ => false,
        }
    }
}

/// FNV-1a's 64-bit offset basis: where [`fnv1a`] starts.
pub(crate) const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a (64 bit): `h` with `bytes` fed in. The setting seeds and dataset fingerprints hash
/// with it: stable across platforms and Rust versions, unlike std's hasher.
pub(crate) fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for b in bytes {
        h = (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

pub type Result<T, E = AlgoError> = std::result::Result<T, E>;

/// Adds what an error happened to (`context: error`), as anyhow's `with_context` does.
pub trait Context<T> {
    fn context_with<C: std::fmt::Display>(self, context: impl FnOnce() -> C) -> Result<T>;
}

impl<T, E: Into<AlgoError>> Context<T> for std::result::Result<T, E> {
    fn context_with<C: std::fmt::Display>(self, context: impl FnOnce() -> C) -> Result<T> {
        self.map_err(|e| AlgoError::Context {
            context: context().to_string(),
            error: Box::new(e.into()),
        })
    }
}

/// Returns `Err(AlgoError::Input(..))` with a formatted message unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($msg:tt)+) => {
        if !$cond {
            return Err($crate::AlgoError::Input(format!($($msg)+)));
        }
    };
}
pub(crate) use ensure;
