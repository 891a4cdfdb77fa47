//! The MLP networks of the actor-critic baselines (TD3 now, CQL next) and of BC: a
//! deterministic actor squashed into the action box, twin Q critics, and the batched forward
//! pass a frozen actor acts with. Parameters are named by path (`pi/l0`, `q/q1/l0`, ...).

use tch::nn::{self, Module};
use tch::{Device, Tensor};

use crate::mlp::Mlp;
use crate::NnError;

/// The deterministic actor π(s) = mid + half · tanh(MLP(s)).
#[derive(Debug)]
pub struct Actor {
    net: Mlp,
    mid: Tensor,
    half: Tensor,
}

impl Actor {
    pub fn new(p: nn::Path, obs_dim: usize, low: &[f32], high: &[f32], hidden: &[i64]) -> Self {
        let mut dims = vec![obs_dim as i64];
        dims.extend_from_slice(hidden);
        dims.push(low.len() as i64);
        let mid: Vec<f32> = low.iter().zip(high).map(|(l, h)| 0.5 * (l + h)).collect();
        let half: Vec<f32> = low.iter().zip(high).map(|(l, h)| 0.5 * (h - l)).collect();
        let device = p.device();
        Self {
            net: Mlp::new(p, &dims),
            mid: Tensor::from_slice(&mid).to_device(device),
            half: Tensor::from_slice(&half).to_device(device),
        }
    }
}

impl Module for Actor {
    /// obs: [batch, obs_dim] -> actions [batch, act_dim] within [low, high]
    fn forward(&self, obs: &Tensor) -> Tensor {
        self.net.forward(obs).tanh() * &self.half + &self.mid
    }
}

/// Twin critics Q1(s, a), Q2(s, a).
#[derive(Debug)]
pub struct Critic {
    q1: Mlp,
    q2: Mlp,
}

impl Critic {
    pub fn new(p: nn::Path, obs_dim: usize, act_dim: usize, hidden: &[i64]) -> Self {
        let mut dims = vec![(obs_dim + act_dim) as i64];
        dims.extend_from_slice(hidden);
        dims.push(1);
        Self {
            q1: Mlp::new(&p / "q1", &dims),
            q2: Mlp::new(&p / "q2", &dims),
        }
    }

    /// obs: [batch, obs_dim], actions: [batch, act_dim] -> (Q1, Q2), each [batch, 1]
    pub fn forward(&self, obs: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let x = Tensor::cat(&[obs, actions], 1);
        (self.q1.forward(&x), self.q2.forward(&x))
    }

    /// Q1 only (the actor's objective).
    pub fn q1(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        self.q1.forward(&Tensor::cat(&[obs, actions], 1))
    }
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
