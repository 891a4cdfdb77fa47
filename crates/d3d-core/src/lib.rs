//! d3d-core: what every algorithm and environment of d3d shares, with no native dependency.
//!
//! - [`env`] — the [`Env`] trait (Gymnasium semantics: `reset(seed)`, `step(action)` with
//!   `terminated` / `truncated`) and [`VecEnv`], N envs stepped together across threads.
//! - [`drop`] — the RDMDP frame-drop wrapper of the D3D paper, eq. (1)-(2).
//! - [`delay`] — random delays and frame drops as RLRD sees them (its augmented state).
//! - [`dataset`] — offline datasets in memory, D4RL layout, split into episodes.
//! - [`scores`] — D4RL normalized scores (d4rl/infos.py reference min/max).
//! - [`fsx`] — atomic file writes (temp file + rename).

pub mod dataset;
pub mod delay;
pub mod drop;
pub mod env;
pub mod eval;
pub mod fsx;
pub mod planning;
pub mod scores;
pub mod sequence;
pub mod stop;

pub use dataset::{Array, ArrayData, Dataset, DatasetError, DatasetStats, Episode, MetaValue};
pub use drop::{
    mask_dataset, DropConfig, DropError, DropModel, DropProcess, DropStats, DroppedStep, FrameDrop,
};
pub use env::{Env, EnvError, EnvSpec, Step, VecEnv};
pub use eval::{
    mean_ci, run_episodes, Agent, EpisodeResult, Estimation, HoldLast, MeanCi, RandomAgent,
    SettingResult,
};
