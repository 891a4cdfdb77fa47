//! The environment seam: one trait with Gymnasium's semantics (`reset(seed)` → observation,
//! `step(action)` → observation, reward, `terminated`, `truncated`), and a vectorized form that
//! steps N environments together across threads for batched evaluation.
//!
//! Observations are `f64` (Gymnasium's MuJoCo observation dtype); actions are `f32` (Gymnasium's
//! Box action dtype, which also fixes the precision of the control cost, see reference-facts.md).
//! Nothing here knows about frame drops: that is [`crate::drop::FrameDrop`].

use rayon::prelude::*;

/// What an environment is: its Gymnasium ID and the shapes an agent needs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSpec {
    /// Gymnasium ID, e.g. `Hopper-v4`.
    pub id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Time limit (Gymnasium's `TimeLimit` wrapper): `truncated` is set on this step.
    pub max_episode_steps: usize,
    /// Action bounds (from the model's `ctrlrange`); actions outside are passed to the simulator
    /// unchanged, as Gymnasium does.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
}

/// The result of one environment step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Task success where the task defines it (Adroit's `info["success"]`), else `None`.
    pub success: Option<bool>,
}

/// Errors an environment reports instead of panicking.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown env ID `{id}` (known: {known})")]
    UnknownId { id: String, known: String },
    #[error("{what}: expected {expected} values, got {got}")]
    Dimension {
        what: String,
        expected: usize,
        got: usize,
    },
    #[error("{what}: value {index} is not finite ({value})")]
    NonFinite {
        what: String,
        index: usize,
        value: f64,
    },
    #[error("model asset `{path}`: {message}")]
    Asset { path: String, message: String },
    #[error("simulator: {0}")]
    Simulator(String),
    #[error("{0}")]
    Invalid(String),
}

impl EnvError {
    /// Checks `values` has `expected` entries, all finite; `what` names it in the error.
    pub fn check_vector<T: Copy + Into<f64>>(
        what: &str,
        values: &[T],
        expected: usize,
    ) -> Result<(), EnvError> {
        if values.len() != expected {
            return Err(EnvError::Dimension {
                what: what.to_string(),
                expected,
                got: values.len(),
            });
        }
        for (index, v) in values.iter().enumerate() {
            let value: f64 = (*v).into();
            if !value.is_finite() {
                return Err(EnvError::NonFinite {
                    what: what.to_string(),
                    index,
                    value,
                });
            }
        }
        Ok(())
    }
}

/// A single environment with Gymnasium semantics.
///
/// `step` keeps simulating after `terminated` (as an unwrapped Gymnasium env does); callers that
/// run episodes stop at `terminated || truncated` and call `reset`.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode. `Some(seed)` reseeds the env's RNG (Gymnasium's `reset(seed=...)`);
    /// `None` continues its stream. Returns the first observation.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError>;
    /// action: [act_dim] -> next observation, reward and flags.
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        (**self).step(action)
    }
}

/// N environments stepped together: `step` runs the N `Env::step` calls on rayon's pool, so a
/// batched agent makes one decision for all N and the simulators run in parallel.
pub struct VecEnv<E: Env> {
    envs: Vec<E>,
}

impl<E: Env> VecEnv<E> {
    /// All envs must share one spec (the same task).
    pub fn new(envs: Vec<E>) -> Result<Self, EnvError> {
        if envs.is_empty() {
            return Err(EnvError::Invalid(
                "a vectorized env needs at least one env".into(),
            ));
        }
        let first = envs[0].spec().id.clone();
        if let Some(other) = envs.iter().find(|e| e.spec().id != first) {
            return Err(EnvError::Invalid(format!(
                "a vectorized env holds one task, got `{first}` and `{}`",
                other.spec().id
            )));
        }
        Ok(Self { envs })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn spec(&self) -> &EnvSpec {
        self.envs[0].spec()
    }

    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    pub fn envs_mut(&mut self) -> &mut [E] {
        &mut self.envs
    }

    /// Resets every env; env i gets `seeds[i]`.
    pub fn reset(&mut self, seeds: &[Option<u64>]) -> Result<Vec<Vec<f64>>, EnvError> {
        if seeds.len() != self.envs.len() {
            return Err(EnvError::Dimension {
                what: "VecEnv::reset seeds".into(),
                expected: self.envs.len(),
                got: seeds.len(),
            });
        }
        self.envs
            .par_iter_mut()
            .zip(seeds.par_iter())
            .map(|(e, s)| e.reset(*s))
            .collect()
    }

    /// actions: [N][act_dim] -> N steps. Env i steps only where `active[i]` (or all, when
    /// `active` is `None`); inactive ones give `None`.
    pub fn step(
        &mut self,
        actions: &[Vec<f32>],
        active: Option<&[bool]>,
    ) -> Result<Vec<Option<Step>>, EnvError> {
        if actions.len() != self.envs.len() {
            return Err(EnvError::Dimension {
                what: "VecEnv::step actions".into(),
                expected: self.envs.len(),
                got: actions.len(),
            });
        }
        self.envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .enumerate()
            .map(|(i, (e, a))| {
                if active.is_none_or(|m| m.get(i).copied().unwrap_or(false)) {
                    e.step(a).map(Some)
                } else {
                    Ok(None)
                }
            })
            .collect()
    }
}
