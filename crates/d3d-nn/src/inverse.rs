//! The inverse dynamics model a_t = f_φ(s_t, s_{t+1}) of D3D (paper eq. (7), trained with the
//! MSE term of eq. (8)); Table II: 3 layers, 1024 hidden units, ReLU. Decision Diffuser's code
//! (`GaussianInvDynDiffusion.inv_model`) is Linear(2·obs, 256) → ReLU → Linear(256, 256) → ReLU →
//! Linear(256, act) — three Linear layers, no output squashing — so "3 layers" is read as three
//! Linear layers (two hidden layers of `hidden` units) and the output is left linear, as in DD.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::mlp::Mlp;
use crate::NnError;

/// Inverse dynamics hyper-parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InvDynConfig {
    /// Width of each hidden layer (Table II: 1024; DD's code: 256, its paper text: 512).
    pub hidden: i64,
    /// Number of Linear layers, the output layer included (Table II: 3, i.e. 2 hidden layers,
    /// the same structure as DD's code). ReLU between layers, none after the last; no dropout.
    pub layers: usize,
}

impl Default for InvDynConfig {
    fn default() -> Self {
        Self {
            hidden: 1024,
            layers: 3,
        }
    }
}

/// f_φ: [s_t, s_{t+1}] -> a_t, parameters `l0`, `l1`, ... under the given path.
#[derive(Debug)]
pub struct InverseDynamics {
    net: Mlp,
    obs_dim: i64,
    act_dim: i64,
}

impl InverseDynamics {
    pub fn new(
        p: nn::Path,
        obs_dim: i64,
        act_dim: i64,
        cfg: &InvDynConfig,
    ) -> Result<Self, NnError> {
        if cfg.layers < 1 || cfg.hidden < 1 || obs_dim < 1 || act_dim < 1 {
            return Err(NnError::Invalid(format!(
                "inverse dynamics: layers {}, hidden {}, obs_dim {obs_dim}, act_dim {act_dim} \
                 must all be positive",
                cfg.layers, cfg.hidden
            )));
        }
        let mut dims = vec![2 * obs_dim];
        dims.extend(std::iter::repeat_n(cfg.hidden, cfg.layers - 1));
        dims.push(act_dim);
        Ok(Self {
            net: Mlp::new(p, &dims),
            obs_dim,
            act_dim,
        })
    }

    pub fn obs_dim(&self) -> i64 {
        self.obs_dim
    }

    pub fn act_dim(&self) -> i64 {
        self.act_dim
    }

    /// x = [s_t, s_{t+1}]: [batch, 2·obs] -> [batch, act]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.net.forward(x)
    }

    /// s, s_next: [batch, obs] -> [batch, act]
    pub fn act(&self, s: &Tensor, s_next: &Tensor) -> Tensor {
        self.forward(&Tensor::cat(&[s, s_next], -1))
    }

    /// Mean squared error ‖a − f_φ(s, s')‖² averaged over batch and action dims (DD's
    /// `F.mse_loss`). s, s_next: [batch, obs], a: [batch, act] -> scalar
    pub fn loss(&self, s: &Tensor, s_next: &Tensor, a: &Tensor) -> Tensor {
        (self.act(s, s_next) - a).square().mean(Kind::Float)
    }
}
