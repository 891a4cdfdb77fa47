//! The DAPG expert policies of the Adroit tasks (Rajeswaran et al. 2018; the policies D4RL rolled
//! out for its `*-expert` Adroit data), read from their JSON export: mjrl's Gaussian MLP policy,
//! two tanh hidden layers, with input and output shifts and scales and a per-dimension log std.
//!
//! For an observation o: x = (o − in_shift) / (in_scale + 1e-8); x = tanh(W₀x + b₀);
//! x = tanh(W₁x + b₁); mean = (W₂x + b₂) · out_scale + out_shift. The mean action is `mean`;
//! D4RL's data used the sampled action mean + exp(log_std) · N(0, I), clipped to the env's
//! bounds here. Computed in f64, one observation at a time (the nets are 32 or 64 wide).

use std::path::Path;

use d3d_core::{Agent, EnvError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::NnError;

/// An array of the JSON export: its shape and row-major data.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Array {
    shape: Vec<usize>,
    data: Vec<f64>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LayerFile {
    weight: Array,
    bias: Array,
}

/// The JSON export's layout (`policies/adroit-dapg/README.md`).
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PolicyFile {
    #[serde(default)]
    source: String,
    obs_dim: usize,
    act_dim: usize,
    hidden_activation: String,
    layers: Vec<LayerFile>,
    in_shift: Array,
    in_scale: Array,
    out_shift: Array,
    out_scale: Array,
    log_std: Array,
    min_log_std: f64,
}

/// One linear layer, W row-major [out, in].
#[derive(Debug, Clone)]
struct Layer {
    w: Vec<f64>,
    b: Vec<f64>,
    inputs: usize,
}

impl Layer {
    fn forward(&self, x: &[f64]) -> Vec<f64> {
        self.b
            .iter()
            .enumerate()
            .map(|(o, b)| {
                let row = &self.w[o * self.inputs..(o + 1) * self.inputs];
                b + row.iter().zip(x).map(|(w, v)| w * v).sum::<f64>()
            })
            .collect()
    }
}

/// How a DAPG policy picks its action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DapgAction {
    /// The Gaussian's mean (deterministic).
    Mean,
    /// mean + exp(log_std) · N(0, I), as D4RL's data; each env's noise stream is seeded from
    /// its episode seed.
    Sample,
}

/// A DAPG policy: the network and its Gaussian's log std.
#[derive(Debug, Clone)]
pub struct DapgPolicy {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Where the weights came from (the export's `source`).
    pub source: String,
    layers: Vec<Layer>,
    in_shift: Vec<f64>,
    in_scale: Vec<f64>,
    out_shift: Vec<f64>,
    out_scale: Vec<f64>,
    /// max(log_std, min_log_std), mjrl's floor.
    log_std: Vec<f64>,
}

impl DapgPolicy {
    /// Reads a JSON export; every shape is checked against obs_dim, act_dim and the layer
    /// chain, every number must be finite.
    pub fn load(path: &Path) -> Result<Self, NnError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| NnError::file(path, format!("cannot read ({e})")))?;
        let file: PolicyFile = serde_json::from_str(&text)
            .map_err(|e| NnError::file(path, format!("not a DAPG policy ({e})")))?;
        Self::from_file(file).map_err(|e| NnError::file(path, e))
    }

    fn from_file(f: PolicyFile) -> Result<Self, String> {
        use crate::limits::{DEPTH, DIMS, WIDTH};
        if f.hidden_activation != "tanh" {
            return Err(format!(
                "hidden_activation `{}` (DAPG's nets are tanh)",
                f.hidden_activation
            ));
        }
        if !(1..=DIMS).contains(&f.obs_dim) || !(1..=DIMS).contains(&f.act_dim) {
            return Err(format!(
                "obs_dim {} and act_dim {} must lie in 1..={DIMS}",
                f.obs_dim, f.act_dim
            ));
        }
        if f.layers.is_empty() || f.layers.len() > DEPTH {
            return Err(format!("{} layers (1..={DEPTH})", f.layers.len()));
        }
        let vector = |what: &str, a: &Array, n: usize| -> Result<Vec<f64>, String> {
            if a.shape != [n] || a.data.len() != n {
                return Err(format!(
                    "{what}: shape {:?} with {} values, expected [{n}]",
                    a.shape,
                    a.data.len()
                ));
            }
            if let Some(x) = a.data.iter().find(|x| !x.is_finite()) {
                return Err(format!("{what}: {x} is not a finite number"));
            }
            Ok(a.data.clone())
        };
        let mut layers = Vec::with_capacity(f.layers.len());
        let mut inputs = f.obs_dim;
        for (i, l) in f.layers.iter().enumerate() {
            let [out, inp] = l.weight.shape[..] else {
                return Err(format!(
                    "layers[{i}].weight: shape {:?}, expected [out, in]",
                    l.weight.shape
                ));
            };
            let last = i + 1 == f.layers.len();
            let want_out = if last { f.act_dim } else { out };
            if inp != inputs || out != want_out || !(1..=WIDTH).contains(&out) {
                return Err(format!(
                    "layers[{i}].weight: shape [{out}, {inp}], expected [{want_out}, {inputs}]"
                ));
            }
            let w = vector(&format!("layers[{i}].weight"), &flat(&l.weight), out * inp)?;
            let b = vector(&format!("layers[{i}].bias"), &l.bias, out)?;
            layers.push(Layer { w, b, inputs });
            inputs = out;
        }
        let min = f.min_log_std;
        if !min.is_finite() {
            return Err(format!("min_log_std {min} is not a finite number"));
        }
        Ok(Self {
            obs_dim: f.obs_dim,
            act_dim: f.act_dim,
            source: f.source,
            layers,
            in_shift: vector("in_shift", &f.in_shift, f.obs_dim)?,
            in_scale: vector("in_scale", &f.in_scale, f.obs_dim)?,
            out_shift: vector("out_shift", &f.out_shift, f.act_dim)?,
            out_scale: vector("out_scale", &f.out_scale, f.act_dim)?,
            log_std: vector("log_std", &f.log_std, f.act_dim)?
                .into_iter()
                .map(|l| l.max(min))
                .collect(),
        })
    }

    /// The Gaussian's mean for one observation (errors on a wrong length).
    pub fn mean(&self, obs: &[f64]) -> Result<Vec<f64>, EnvError> {
        EnvError::check_vector("DAPG observation", obs, self.obs_dim)?;
        let mut x: Vec<f64> = obs
            .iter()
            .zip(self.in_shift.iter().zip(&self.in_scale))
            .map(|(o, (s, c))| (o - s) / (c + 1e-8))
            .collect();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x);
            if i < last {
                x.iter_mut().for_each(|v| *v = v.tanh());
            }
        }
        Ok(x.iter()
            .zip(self.out_scale.iter().zip(&self.out_shift))
            .map(|(v, (c, s))| v * c + s)
            .collect())
    }

    /// The per-dimension log std (after mjrl's floor).
    pub fn log_std(&self) -> &[f64] {
        &self.log_std
    }

    /// The sampled action of a mean: mean + exp(log_std) · ε, ε ~ N(0, I) from `rng`.
    pub fn noised(&self, mean: &[f64], rng: &mut ChaCha8Rng) -> Vec<f64> {
        mean.iter()
            .zip(&self.log_std)
            .map(|(m, l)| {
                let e: f64 = StandardNormal.sample(rng);
                m + l.exp() * e
            })
            .collect()
    }

    /// A sampled action for one observation ([`DapgPolicy::noised`] of its mean).
    pub fn sample(&self, obs: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, EnvError> {
        Ok(self.noised(&self.mean(obs)?, rng))
    }
}

/// `action` as the env takes it: f32, each dimension clipped to [low, high].
pub fn clipped(action: &[f64], low: &[f32], high: &[f32]) -> Vec<f32> {
    action
        .iter()
        .zip(low.iter().zip(high))
        .map(|(x, (l, h))| (*x as f32).clamp(*l, *h))
        .collect()
}

/// A weight array as a flat one: shape [out · in].
fn flat(a: &Array) -> Array {
    Array {
        shape: vec![a.shape.iter().product()],
        data: a.data.clone(),
    }
}

/// A DAPG policy as a batched [`Agent`]: mean or sampled actions, clipped to the env's bounds
/// once they are set.
pub struct DapgAgent {
    pub policy: DapgPolicy,
    pub action: DapgAction,
    /// Clip actions to these (the env's), when set.
    pub action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    rngs: Vec<ChaCha8Rng>,
}

impl DapgAgent {
    /// `policy` acting with `action`.
    pub fn new(policy: DapgPolicy, action: DapgAction) -> Self {
        Self {
            policy,
            action,
            action_bounds: None,
            rngs: Vec::new(),
        }
    }

    /// Seeds env i's noise stream from `seeds[i]` (sampled actions only).
    pub fn seed(&mut self, seeds: &[u64]) {
        self.rngs = seeds
            .iter()
            .map(|s| ChaCha8Rng::seed_from_u64(s ^ 0xda9_0000))
            .collect();
    }

    /// The actions for a batch of observations (env i's noise from its stream), clipped.
    pub fn act_batch(&mut self, obs: &[Vec<f64>]) -> Result<Vec<Vec<f32>>, EnvError> {
        if self.action == DapgAction::Sample && self.rngs.len() != obs.len() {
            return Err(EnvError::Invalid(format!(
                "DAPG: {} observations for {} seeded envs",
                obs.len(),
                self.rngs.len()
            )));
        }
        obs.iter()
            .enumerate()
            .map(|(i, o)| {
                let a = match self.action {
                    DapgAction::Mean => self.policy.mean(o)?,
                    DapgAction::Sample => self.policy.sample(o, &mut self.rngs[i])?,
                };
                Ok(match &self.action_bounds {
                    Some((low, high)) => clipped(&a, low, high),
                    None => a.iter().map(|x| *x as f32).collect(),
                })
            })
            .collect()
    }
}

impl Agent for DapgAgent {
    fn reset(&mut self, seeds: &[u64], _first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        self.seed(seeds);
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _reward: &[f64],
        _active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let batch = crate::policy::zero_filled(obs, self.policy.obs_dim);
        self.act_batch(&batch)
    }
}
