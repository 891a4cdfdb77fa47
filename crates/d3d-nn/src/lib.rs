//! d3d-nn: the networks and algorithms of d3d on libtorch (tch 0.26; see
//! ../shared/design/native-deps.md for why tch).
//!
//! - [`init`] — PyTorch's default layer initialisation (the reference codes are PyTorch).
//! - [`mlp`] — a plain MLP with parameters named by path (`l0`, `l1`, ...).
//! - [`actor`] — the actor and twin critics of TD3 and BC, and a frozen actor's forward pass.
//! - [`training`] — training plumbing: [`training::TrainError`], metrics JSONL, soft updates.
//! - [`adam`] — Adam / AdamW with torch's update whose moments are saved (resume).
//! - [`checkpoint`] — several VarStores in one safetensors file, written atomically.
//! - [`replay`] — the transition replay buffer of online agents, saved for resume.
//! - [`td3`] — TD3 (Fujimoto et al. 2018), the paper's TD3 baseline and d3d's data collector.
//! - [`policy`] — a frozen deterministic actor as a batched [`d3d_core::Agent`].
//! - [`preset`] — the `paper` / `cpu` / `tiny` presets every algorithm's config starts from.
//! - [`unet`] — Decision Diffuser's temporal U-Net ε_θ(x_k, R, k), D3D's noise model.
//! - [`diffusion`] — the cosine schedule, ε-loss and the one sampler loop (CFG, low temperature,
//!   inpainting, DDPM/DDIM, warm starts) of D3D §III-B and Algorithm 1.
//! - [`inverse`] — the inverse dynamics a_t = f_φ(s_t, s_{t+1}) of D3D eq. (7).
//! - [`d3d`] — the D3D model (U-Net + inverse dynamics + EMA, eq. (8)) and its batched planner.
//! - [`d3d_train`] — offline D3D training into a resumable run folder.
//! - [`dt`] — Decision Transformer and DeFog (drop-span embedding, frame masking): one module.
//! - [`dt_train`] — offline DT / DeFog training (DeFog: masked training, then fine-tuning).
//! - [`run`] — the run folder of offline training (config tagged with `algo`, metrics,
//!   resume state).
//! - [`bc`] — behaviour cloning into a TD3-shaped actor (D4RL's Adroit `cloned` recipe).
//! - [`rlrd`] — RLRD's DC/AC, online on the delay-augmented state, the paper's RLRD baseline.

pub mod actor;
pub mod adam;
pub mod bc;
pub mod checkpoint;
pub mod cql;
pub mod d3d;
pub mod d3d_train;
pub mod dapg;
pub mod denoiser;
pub mod diffusion;
pub mod dit;
pub mod dt;
pub mod dt_train;
pub mod init;
pub mod inverse;
pub mod mlp;
pub mod online;
pub mod policy;
pub mod preset;
pub mod replay;
pub mod rlrd;
pub mod run;
pub mod td3;
pub mod training;
pub mod unet;

pub use preset::Preset;

/// Errors of the network code, each naming what failed.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

impl NnError {
    pub fn file(path: &std::path::Path, message: impl std::fmt::Display) -> Self {
        Self::File {
            path: path.display().to_string(),
            message: message.to_string(),
        }
    }
}

/// Ceilings on the sizes a config or policy file may ask for, checked before anything is
/// allocated: far above every preset (the paper's widths are 1024, its horizons 100), far
/// below what makes libtorch abort or the machine swap.
pub mod limits {
    /// Rows of a training batch.
    pub const BATCH: usize = 1 << 16;
    /// Steps of a planned sequence or a transformer context.
    pub const SEQUENCE: usize = 1 << 12;
    /// Units of one hidden layer or channels of one U-Net level.
    pub const WIDTH: usize = 1 << 14;
    /// Hidden layers of an MLP, levels of a U-Net, transformer blocks.
    pub const DEPTH: usize = 64;
    /// Diffusion steps K.
    pub const DIFFUSION_STEPS: usize = 1 << 14;
    /// Observation or action dimensions of a policy file.
    pub const DIMS: usize = 1 << 14;

    /// `Err` naming `what` when `value` is above `max`.
    pub fn at_most(what: &str, value: usize, max: usize) -> Result<(), crate::NnError> {
        if value > max {
            return Err(crate::NnError::Invalid(format!(
                "{what} = {value} is more than d3d allows ({max})"
            )));
        }
        Ok(())
    }
}

/// The most libtorch intra-op threads a command may ask for.
pub const MAX_THREADS: usize = 1024;

/// Sets libtorch's intra-op thread count (reported by every benchmark): 1 to [`MAX_THREADS`].
pub fn set_threads(n: usize) -> Result<(), NnError> {
    if !(1..=MAX_THREADS).contains(&n) {
        return Err(NnError::Invalid(format!(
            "{n} threads: must be 1 to {MAX_THREADS}"
        )));
    }
    tch::set_num_threads(n as i32);
    Ok(())
}

/// Network batches with fewer rows than this run on one libtorch thread: below it the
/// threads' hand-offs cost more than they save (one D3D decision, the CFG pair of 2 rows,
/// measured slower on 2 threads than on 1; `d3d bench d3d`).
pub const ONE_THREAD_BELOW_ROWS: usize = 8;

/// Runs `f` with libtorch on one intra-op thread when `rows` < [`ONE_THREAD_BELOW_ROWS`], then
/// restores the thread count; larger batches keep the count set by [`set_threads`].
pub fn with_threads_for<R>(rows: usize, f: impl FnOnce() -> R) -> R {
    let n = tch::get_num_threads();
    if rows >= ONE_THREAD_BELOW_ROWS || n <= 1 {
        return f();
    }
    tch::set_num_threads(1);
    let r = f();
    tch::set_num_threads(n);
    r
}
