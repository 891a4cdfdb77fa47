//! A frozen deterministic actor (TD3's π) as a batched [`Agent`]: one forward pass for all N
//! envs per step. A policy is two files: `NAME.safetensors` (the actor's weights, tensors
//! `actor.pi.l*`) and `NAME.json` ([`PolicyMeta`]: env, dims, action bounds, hidden sizes and
//! how it was made). Under drops it is wrapped in [`d3d_core::HoldLast`] (the paper's TD3
//! baseline sees the last received observation).

use std::path::{Path, PathBuf};

use d3d_core::{Agent, EnvError};
use tch::nn;
use tch::Device;

use crate::actor::Actor;
pub use crate::actor::{actor_forward, zero_filled};
use crate::NnError;

/// What a policy file needs besides its weights, and where it came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyMeta {
    /// Gymnasium ID it was trained on.
    pub env: String,
    /// Ant: the contact-force observation (111 dims on Ant-v4).
    #[serde(default)]
    pub use_contact_forces: Option<bool>,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<i64>,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// Environment steps of training behind these weights.
    pub step: usize,
    pub seed: u64,
    /// Mean undiscounted return of the evaluation made when it was saved.
    pub eval_return: Option<f64>,
    /// The command that made it.
    #[serde(default)]
    pub command: String,
}

/// `NAME.json` beside `NAME.safetensors`.
pub fn meta_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// Reads `NAME.json` of the policy weights `NAME.safetensors`, checked against its act_dim.
pub fn read_meta(weights: &Path) -> Result<PolicyMeta, NnError> {
    let mp = meta_path(weights);
    let text = std::fs::read_to_string(&mp)
        .map_err(|e| NnError::file(&mp, format!("cannot read policy metadata ({e})")))?;
    let meta: PolicyMeta = serde_json::from_str(&text)
        .map_err(|e| NnError::file(&mp, format!("bad policy metadata ({e})")))?;
    if meta.action_low.len() != meta.act_dim || meta.action_high.len() != meta.act_dim {
        return Err(NnError::file(&mp, "action bounds do not match act_dim"));
    }
    // sizes come from a file: bounded before the network is allocated
    use crate::limits::{at_most, DEPTH, DIMS, WIDTH};
    let sizes = || -> Result<(), NnError> {
        at_most("obs_dim", meta.obs_dim, DIMS)?;
        at_most("act_dim", meta.act_dim, DIMS)?;
        at_most("hidden layers", meta.hidden.len(), DEPTH)?;
        for h in &meta.hidden {
            if *h < 1 {
                return Err(NnError::Invalid(format!(
                    "hidden width {h} must be positive"
                )));
            }
            at_most("hidden", *h as usize, WIDTH)?;
        }
        if meta.obs_dim < 1 || meta.act_dim < 1 {
            return Err(NnError::Invalid(
                "obs_dim and act_dim must be positive".into(),
            ));
        }
        Ok(())
    };
    sizes().map_err(|e| NnError::file(&mp, e))?;
    Ok(meta)
}

/// Writes `meta` as `NAME.json` beside the weights `NAME.safetensors`, atomically.
pub fn write_meta(weights: &Path, meta: &PolicyMeta) -> Result<(), NnError> {
    let mp = meta_path(weights);
    let text = serde_json::to_string_pretty(meta).map_err(|e| NnError::file(&mp, e))?;
    d3d_core::fsx::write_atomic(&mp, text.as_bytes()).map_err(|e| NnError::file(&mp, e))
}

/// A loaded, frozen actor.
pub struct ActorPolicy {
    pub meta: PolicyMeta,
    _vs: nn::VarStore,
    actor: Actor,
    device: Device,
}

impl ActorPolicy {
    /// Loads `NAME.safetensors` and its `NAME.json`.
    pub fn load(weights: &Path, device: Device) -> Result<Self, NnError> {
        let meta = read_meta(weights)?;
        let mut vs = nn::VarStore::new(device);
        let actor = Actor::new(
            vs.root() / "pi",
            meta.obs_dim,
            &meta.action_low,
            &meta.action_high,
            &meta.hidden,
        );
        crate::checkpoint::load(weights, &mut [("actor", &mut vs)])?;
        vs.freeze();
        Ok(Self {
            meta,
            _vs: vs,
            actor,
            device,
        })
    }

    /// Deterministic actions for a batch of observations.
    pub fn act_batch(&self, obs: &[Vec<f64>]) -> Result<Vec<Vec<f32>>, NnError> {
        actor_forward(&self.actor, obs, self.meta.obs_dim, self.device)
    }
}

impl Agent for ActorPolicy {
    fn reset(&mut self, _seeds: &[u64], _first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _reward: &[f64],
        _active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let batch = zero_filled(obs, self.meta.obs_dim);
        self.act_batch(&batch)
            .map_err(|e| EnvError::Invalid(format!("policy: {e}")))
    }
}
