//! The noise model ε_θ of a D3D level: Decision Diffuser's temporal U-Net or DiffuserLite's
//! transformer ([`Backbone`]), behind the calls the training loss and the sampler make.

use tch::{nn, Kind, Tensor};

use crate::dit::{DitConfig, PlanTransformer};
use crate::unet::{TemporalUnet, UnetConfig};
use crate::NnError;

/// Which network a level's noise model is (config key `backbone`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// Decision Diffuser's temporal U-Net (`[unet]`).
    #[default]
    Unet,
    /// DiffuserLite's small transformer over the plan (`[transformer]`).
    Transformer,
}

impl Backbone {
    /// Whether this is the default (configs leave the key out then).
    pub fn is_unet(&self) -> bool {
        *self == Self::Unet
    }
}

/// A level's network: built from its `backbone`, `unet` and `transformer` config values.
#[derive(Debug)]
pub enum Denoiser {
    Unet(Box<TemporalUnet>),
    Transformer(Box<PlanTransformer>),
}

impl Denoiser {
    /// The network of `backbone` under `p` (the transformer with `transformer`, or its
    /// defaults when None).
    pub fn new(
        p: &nn::Path,
        obs: i64,
        backbone: Backbone,
        unet: &UnetConfig,
        transformer: Option<&DitConfig>,
    ) -> Result<Self, NnError> {
        Ok(match backbone {
            Backbone::Unet => Self::Unet(Box::new(TemporalUnet::new(p, obs, unet)?)),
            Backbone::Transformer => {
                let cfg = transformer.cloned().unwrap_or_default();
                Self::Transformer(Box::new(PlanTransformer::new(p, obs, &cfg)?))
            }
        })
    }

    fn condition_dropout(&self) -> f64 {
        match self {
            Self::Unet(u) => u.config().condition_dropout,
            Self::Transformer(t) => t.config().condition_dropout,
        }
    }

    /// ε_θ(x_k, R, k) as [`TemporalUnet::forward`] (the return dropped with probability
    /// `condition_dropout` per sample in training, all of it with `force_dropout` or no return).
    pub fn forward(
        &self,
        x: &Tensor,
        t: &Tensor,
        returns: Option<&Tensor>,
        force_dropout: bool,
        train: bool,
    ) -> Tensor {
        let p = self.condition_dropout();
        let keep = return_mask(x, returns.is_some(), force_dropout, train, p);
        self.forward_masked(x, t, returns, &keep)
    }

    /// ε_θ with an explicit per-sample mask on the return embedding.
    pub fn forward_masked(
        &self,
        x: &Tensor,
        t: &Tensor,
        returns: Option<&Tensor>,
        keep: &Tensor,
    ) -> Tensor {
        match self {
            Self::Unet(u) => u.forward_masked(x, t, returns, keep),
            Self::Transformer(m) => m.forward_masked(x, t, returns, keep),
        }
    }

    /// The classifier-free guidance model: one call on 2·batch rows, the conditional pass
    /// first (see [`TemporalUnet::guided_eps`]).
    pub fn guided_eps<'a>(&'a self, returns: &Tensor) -> impl Fn(&Tensor, &Tensor) -> Tensor + 'a {
        let (returns2, keep) = guidance_batch(returns);
        move |x: &Tensor, t: &Tensor| self.forward_masked(x, t, Some(&returns2), &keep)
    }
}

/// The per-sample return mask of a forward pass on `x`'s batch: 0 for the unconditional pass
/// (`force_dropout`, or no return), in training 1 with probability 1 − `dropout` (DD's
/// Bernoulli mask), else 1.
pub(crate) fn return_mask(
    x: &Tensor,
    has_returns: bool,
    force_dropout: bool,
    train: bool,
    dropout: f64,
) -> Tensor {
    let b = x.size()[0];
    let opts = (Kind::Float, x.device());
    if !has_returns || force_dropout {
        Tensor::zeros([b], opts)
    } else if train && dropout > 0.0 {
        Tensor::rand([b], opts).ge(dropout).to_kind(Kind::Float)
    } else {
        Tensor::ones([b], opts)
    }
}

/// The returns and mask of a classifier-free guidance batch: `returns` twice, kept for the
/// first half (the conditional pass), dropped for the second. returns: [batch, 1] ->
/// ([2·batch, 1], [2·batch])
pub(crate) fn guidance_batch(returns: &Tensor) -> (Tensor, Tensor) {
    let b = returns.size()[0];
    let dev = returns.device();
    let keep = Tensor::cat(
        &[
            Tensor::ones([b], (Kind::Float, dev)),
            Tensor::zeros([b], (Kind::Float, dev)),
        ],
        0,
    );
    (Tensor::cat(&[returns, returns], 0), keep)
}
