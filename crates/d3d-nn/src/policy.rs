//! A frozen deterministic actor (TD3's π) as a batched [`Agent`]: one forward pass for all N
//! envs per step. A policy is two files: `NAME.safetensors` (the actor's weights, tensors
//! `actor.pi.l*`) and `NAME.json` ([`PolicyMeta`]: env, dims, action bounds, hidden sizes and
//! how it was made). Under drops it is wrapped in [`d3d_core::HoldLast`] (the paper's TD3
//! baseline sees the last received observation).

use std::path::{Path, PathBuf};

use d3d_core::{Agent, EnvError};
use tch::nn::{self, Module};
use tch::{Device, Tensor};

use crate::td3::Actor;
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
    Ok(meta)
}

/// Writes `meta` as `NAME.json` beside the weights `NAME.safetensors`, atomically.
pub fn write_meta(weights: &Path, meta: &PolicyMeta) -> Result<(), NnError> {
    let mp = meta_path(weights);
    let text = serde_json::to_string_pretty(meta).map_err(|e| NnError::file(&mp, e))?;
    d3d_core::fsx::write_atomic(&mp, text.as_bytes()).map_err(|e| NnError::file(&mp, e))
}

/// obs [N][obs_dim] -> actions [N][act_dim] through `actor`, without gradients.
pub fn actor_forward(
    actor: &Actor,
    obs: &[Vec<f64>],
    obs_dim: usize,
    device: Device,
) -> Result<Vec<Vec<f32>>, NnError> {
    if obs.is_empty() {
        return Ok(Vec::new());
    }
    let mut flat = Vec::with_capacity(obs.len() * obs_dim);
    for (i, o) in obs.iter().enumerate() {
        if o.len() != obs_dim {
            return Err(NnError::Invalid(format!(
                "observation {i} has {} values, the policy takes {obs_dim}",
                o.len()
            )));
        }
        flat.extend(o.iter().map(|x| *x as f32));
    }
    let x = Tensor::from_slice(&flat)
        .view([obs.len() as i64, obs_dim as i64])
        .to_device(device);
    let y = tch::no_grad(|| actor.forward(&x)).to_device(Device::Cpu);
    let act_dim = y.size().get(1).copied().unwrap_or(0) as usize;
    let v: Vec<f32> = Vec::try_from(y.flatten(0, -1))?;
    Ok(v.chunks(act_dim.max(1)).map(<[f32]>::to_vec).collect())
}

/// The batch a deterministic actor sees: inactive or dropped envs get a zero observation (their
/// action is ignored, or the caller wrapped the policy in [`d3d_core::HoldLast`]).
pub fn zero_filled(obs: &[Option<Vec<f64>>], obs_dim: usize) -> Vec<Vec<f64>> {
    obs.iter()
        .map(|o| o.clone().unwrap_or_else(|| vec![0.0; obs_dim]))
        .collect()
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
