//! One file per algorithm of the registry, each implementing [`crate::Algorithm`] on top of
//! d3d-nn's networks and training loops: its config type's presets and checks, training into
//! a run folder with progress, and its agent for evaluation under drops.

pub mod bc;
pub mod cql;
pub mod d3d;
pub mod dt;
pub mod rlrd;
pub mod td3;
