//! d3d-mujoco: MuJoCo tasks named by their Gymnasium IDs, with Gymnasium's observations,
//! rewards, `terminated`/`truncated` and time limits (gymnasium 1.4.0, gymnasium-robotics 1.4.2,
//! MuJoCo 3.17.0), plus `set_state`/`get_state` for replay and parity checks.
//!
//! - [`sim`] — the shared MuJoCo core (Gymnasium's `MujocoEnv`).
//! - [`locomotion`] — Hopper, Walker2d, HalfCheetah, Ant (v4 and v5).
//! - [`adroit`] — AdroitHandDoor/Pen/Relocate/Hammer-v1.

pub mod adroit;
pub mod locomotion;
pub mod sim;

use std::collections::BTreeMap;

use d3d_core::{Env, EnvError, VecEnv};

/// A full simulator state as Gymnasium's `set_state` takes it, plus whatever else fixes an
/// episode (Adroit: the goal / target / object placement), keyed by gymnasium-robotics' names.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct EnvState {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Vec<f64>>,
}

/// A MuJoCo task: an [`Env`] whose state can be read and set.
pub trait MujocoTask: Env {
    fn get_state(&self) -> EnvState;
    /// Sets the state as Gymnasium's `set_state` does (then `mj_forward`); returns the
    /// observation of that state. Does not touch the time-limit counter.
    fn set_state(&mut self, state: &EnvState) -> Result<Vec<f64>, EnvError>;
}

/// Options of `gymnasium.make` that change a task (only those d3d needs).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvOptions {
    /// Ant: include the 84 clipped contact forces in the observation (v4: 27 → 111 dims, as
    /// D4RL's ant data; v5: 105 dims, Gymnasium's v5 default is `true`).
    pub use_contact_forces: Option<bool>,
}

/// Every task ID `make` knows, locomotion first.
pub fn env_ids() -> impl Iterator<Item = &'static str> {
    locomotion::IDS.iter().chain(adroit::IDS).copied()
}

/// Builds the task with Gymnasium ID `id`.
pub fn make(id: &str, opts: &EnvOptions) -> Result<Box<dyn MujocoTask>, EnvError> {
    if let Some(task) = locomotion::make(id, opts)? {
        return Ok(task);
    }
    if let Some(task) = adroit::make(id, opts)? {
        return Ok(task);
    }
    Err(EnvError::UnknownId {
        id: id.to_string(),
        known: env_ids().collect::<Vec<_>>().join(", "),
    })
}

/// `n` copies of a task, stepped together across threads.
pub fn make_vec(
    id: &str,
    n: usize,
    opts: &EnvOptions,
) -> Result<VecEnv<Box<dyn MujocoTask>>, EnvError> {
    let envs = (0..n)
        .map(|_| make(id, opts))
        .collect::<Result<Vec<_>, _>>()?;
    VecEnv::new(envs)
}

/// Observation/action dims of a task without stepping it.
pub fn dims(id: &str, opts: &EnvOptions) -> Result<(usize, usize), EnvError> {
    let task = make(id, opts)?;
    let spec = task.spec();
    Ok((spec.obs_dim, spec.act_dim))
}

/// The options of task `id` under which it has `obs_dim`/`act_dim` dims: `opts` where they
/// fit; where they do not and `opts.use_contact_forces` is unset, the other observation layout
/// of an Ant that fits (D4RL's ant data are Ant-v4 with contact forces, 111 dims); `None` when
/// nothing fits.
pub fn options_for_dims(
    id: &str,
    opts: &EnvOptions,
    obs_dim: usize,
    act_dim: usize,
) -> Result<Option<EnvOptions>, EnvError> {
    let fits = |o: &EnvOptions| Ok::<_, EnvError>(dims(id, o)? == (obs_dim, act_dim));
    if fits(opts)? {
        return Ok(Some(opts.clone()));
    }
    if opts.use_contact_forces.is_none() && id.starts_with("Ant-") {
        for cf in [true, false] {
            let o = EnvOptions {
                use_contact_forces: Some(cf),
            };
            if fits(&o)? {
                return Ok(Some(o));
            }
        }
    }
    Ok(None)
}
