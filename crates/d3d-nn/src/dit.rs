//! A small transformer noise model over the plan, the backbone DiffuserLite plans with
//! (CleanDiffuser's `DiT1d`, `cleandiffuser/nn_diffusion/dit.py`): the plan's states are tokens,
//! conditioned through adaptive layer norm (adaLN-Zero) on an embedding of the diffusion step
//! and the return. Its structure, kept exactly:
//!
//! - tokens `x_proj(x) + pos(h)`, `x_proj` Linear(obs, d), `pos` the sinusoidal embedding of the
//!   token index ([sin, cos], CleanDiffuser's `SinusoidalEmbedding(d)`);
//! - embedding `e = map_emb(step(k) + keep · returns_mlp(R))`, `step` DD's sinusoidal embedding
//!   of the diffusion step (the U-Net's, [`crate::unet::sinusoidal`]; DiffuserLite embeds a
//!   continuous flow time instead), `returns_mlp` = Linear(1, d) → LeakyReLU → Linear(d, d)
//!   (CleanDiffuser's `MLPCondition(1, d, [d])`), `map_emb` = Linear(d, d) → Mish → Linear(d, d)
//!   → Mish; `keep` is the classifier-free mask, as the U-Net's;
//! - `depth` blocks, each: (shift, scale, gate) × 2 = Linear(d, 6d)(SiLU(e));
//!   `x = LN(x)·(1 + scale₁) + shift₁; x = x + gate₁ · MHA(x); x = x + gate₂ · MLP(LN(x)·(1 +
//!   scale₂) + shift₂)`, LN without affine (ε 1e-6), MLP = Linear(d, 4d) → GELU(tanh) →
//!   Linear(4d, d). (CleanDiffuser's block adds the attention to the *modulated* x, unlike the
//!   DiT paper's; kept.)
//! - final: (shift, scale) = Linear(d, 2d)(SiLU(e)), `Linear(d, obs)(LN(x)·(1 + scale) + shift)`;
//! - init: Xavier-uniform weights and zero biases, `map_emb` weights N(0, 0.02), every adaLN
//!   modulation and the output layer zero (so the untrained net predicts 0).
//!
//! Attention is PyTorch's `nn.MultiheadAttention` (one `in_proj` of 3d rows: q, k, v; then
//! `out_proj`), computed here directly; `bench/dit_ref.py` is the PyTorch twin that the
//! parity test runs.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::NnError;

/// The transformer's hyper-parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DitConfig {
    /// Token width d, also the embedding's (DiffuserLite: 256).
    pub d_model: i64,
    /// Attention heads; must divide `d_model` (DiffuserLite: 8).
    pub heads: i64,
    /// Blocks (DiffuserLite: 2).
    pub depth: i64,
    /// Whether the net sees the return R(τ) (classifier-free guidance needs it).
    pub returns_condition: bool,
    /// Probability that training drops the return embedding (CleanDiffuser: 0.25).
    pub condition_dropout: f64,
}

impl Default for DitConfig {
    fn default() -> Self {
        Self {
            d_model: 64,
            heads: 4,
            depth: 2,
            returns_condition: true,
            condition_dropout: 0.25,
        }
    }
}

impl DitConfig {
    /// Checks the values the network cannot be built with.
    pub fn validate(&self) -> Result<(), NnError> {
        use crate::limits::{at_most, DEPTH, WIDTH};
        let bad = |m: String| Err(NnError::Invalid(format!("transformer: {m}")));
        at_most("transformer.d_model", self.d_model.max(0) as usize, WIDTH)?;
        at_most("transformer.depth", self.depth.max(0) as usize, DEPTH)?;
        if self.d_model < 2 || self.d_model % 2 != 0 {
            return bad(format!(
                "d_model {} must be even and at least 2 (sinusoidal embeddings)",
                self.d_model
            ));
        }
        if self.heads < 1 || self.d_model % self.heads != 0 {
            return bad(format!(
                "heads {} must be positive and divide d_model {}",
                self.heads, self.d_model
            ));
        }
        if self.depth < 1 {
            return bad(format!("depth {} must be at least 1", self.depth));
        }
        if !(0.0..=1.0).contains(&self.condition_dropout) {
            return bad(format!(
                "condition_dropout {} must lie in [0, 1]",
                self.condition_dropout
            ));
        }
        Ok(())
    }
}

/// PyTorch's `nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)` over the last dim.
fn layer_norm(x: &Tensor) -> Tensor {
    let d = *x.size().last().unwrap_or(&1);
    x.layer_norm([d], None::<Tensor>, None::<Tensor>, 1e-6, false)
}

/// `x · (1 + scale) + shift`, scale and shift [batch, d] broadcast over the tokens.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
    x * (scale.unsqueeze(1) + 1.0) + shift.unsqueeze(1)
}

/// A linear layer with CleanDiffuser's init: Xavier-uniform weight, zero bias.
fn xavier(p: nn::Path, c_in: i64, c_out: i64) -> nn::Linear {
    let bound = (6.0 / (c_in + c_out) as f64).sqrt();
    nn::Linear {
        ws: p.var(
            "weight",
            &[c_out, c_in],
            nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        ),
        bs: Some(p.var("bias", &[c_out], nn::Init::Const(0.0))),
    }
}

/// A zero-initialized linear layer (adaLN modulations, the output layer).
fn zeros(p: nn::Path, c_in: i64, c_out: i64) -> nn::Linear {
    nn::Linear {
        ws: p.var("weight", &[c_out, c_in], nn::Init::Const(0.0)),
        bs: Some(p.var("bias", &[c_out], nn::Init::Const(0.0))),
    }
}

#[derive(Debug)]
struct Block {
    heads: i64,
    in_proj: nn::Linear,
    out_proj: nn::Linear,
    fc1: nn::Linear,
    fc2: nn::Linear,
    ada: nn::Linear,
}

impl Block {
    fn new(p: nn::Path, d: i64, heads: i64) -> Self {
        Self {
            heads,
            in_proj: xavier(&p / "attn" / "in_proj", d, 3 * d),
            out_proj: xavier(&p / "attn" / "out_proj", d, d),
            fc1: xavier(&p / "mlp" / "fc1", d, 4 * d),
            fc2: xavier(&p / "mlp" / "fc2", 4 * d, d),
            ada: zeros(&p / "ada", d, 6 * d),
        }
    }

    /// Multi-head self-attention. x: [batch, tokens, d] -> [batch, tokens, d]
    fn attention(&self, x: &Tensor) -> Tensor {
        let (b, n, d) = x.size3().unwrap_or((1, 1, 1));
        let hd = d / self.heads;
        let qkv = self
            .in_proj
            .forward(x)
            .reshape([b, n, 3, self.heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let att = (q.matmul(&k.transpose(-2, -1)) / (hd as f64).sqrt()).softmax(-1, Kind::Float);
        let y = att.matmul(&v).transpose(1, 2).reshape([b, n, d]);
        self.out_proj.forward(&y)
    }

    fn forward(&self, x: &Tensor, e: &Tensor) -> Tensor {
        let m = self.ada.forward(&e.silu()).chunk(6, 1);
        let x = modulate(&layer_norm(x), &m[0], &m[1]);
        let x = &x + m[2].unsqueeze(1) * self.attention(&x);
        let h = modulate(&layer_norm(&x), &m[3], &m[4]);
        let h = self.fc2.forward(&self.fc1.forward(&h).gelu("tanh"));
        &x + m[5].unsqueeze(1) * h
    }
}

/// The transformer noise model (same calls as [`crate::unet::TemporalUnet`]); any horizon.
#[derive(Debug)]
pub struct PlanTransformer {
    cfg: DitConfig,
    transition_dim: i64,
    x_proj: nn::Linear,
    returns_mlp: Option<[nn::Linear; 2]>,
    map1: nn::Linear,
    map2: nn::Linear,
    blocks: Vec<Block>,
    final_ada: nn::Linear,
    final_out: nn::Linear,
}

impl PlanTransformer {
    /// Builds the net under `p` for states of `transition_dim`.
    pub fn new(p: &nn::Path, transition_dim: i64, cfg: &DitConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        if transition_dim < 1 {
            return Err(NnError::Invalid(format!(
                "transformer: transition_dim {transition_dim} must be positive"
            )));
        }
        let d = cfg.d_model;
        let normal = |q: nn::Path, c_in: i64, c_out: i64| nn::Linear {
            ws: q.var(
                "weight",
                &[c_out, c_in],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            bs: Some(q.var("bias", &[c_out], nn::Init::Const(0.0))),
        };
        let returns_mlp = cfg.returns_condition.then(|| {
            let rp = p / "returns_mlp";
            [xavier(&rp / "fc1", 1, d), xavier(&rp / "fc2", d, d)]
        });
        Ok(Self {
            cfg: cfg.clone(),
            transition_dim,
            x_proj: xavier(p / "x_proj", transition_dim, d),
            returns_mlp,
            map1: normal(p / "map_emb" / "fc1", d, d),
            map2: normal(p / "map_emb" / "fc2", d, d),
            blocks: (0..cfg.depth)
                .map(|i| Block::new(p / "blocks" / i, d, cfg.heads))
                .collect(),
            final_ada: zeros(p / "final" / "ada", d, 2 * d),
            final_out: zeros(p / "final" / "out", d, transition_dim),
        })
    }

    pub fn config(&self) -> &DitConfig {
        &self.cfg
    }

    /// The state size the net was built for.
    pub fn transition_dim(&self) -> i64 {
        self.transition_dim
    }

    /// The noise model with an explicit per-sample mask on the return embedding (1 =
    /// conditional, 0 = unconditional).
    /// x: [batch, horizon, obs], t: [batch] int64, returns: [batch, 1] (None: all
    /// unconditional), keep: [batch] float -> [batch, horizon, obs]
    pub fn forward_masked(
        &self,
        x: &Tensor,
        t: &Tensor,
        returns: Option<&Tensor>,
        keep: &Tensor,
    ) -> Tensor {
        let d = self.cfg.d_model;
        let h = x.size()[1];
        let pos = pos_embedding(h, d, x.device());
        let mut tok = self.x_proj.forward(x) + pos.unsqueeze(0);
        let step = crate::unet::sinusoidal(t, d);
        let e = match (&self.returns_mlp, returns) {
            (Some([r1, r2]), Some(r)) => {
                let r = r.to_kind(Kind::Float).reshape([-1, 1]);
                let c = r2.forward(&r1.forward(&r).leaky_relu());
                step + c * keep.to_kind(Kind::Float).reshape([-1, 1])
            }
            _ => step,
        };
        let e = self.map2.forward(&self.map1.forward(&e).mish()).mish();
        for block in &self.blocks {
            tok = block.forward(&tok, &e);
        }
        let m = self.final_ada.forward(&e.silu()).chunk(2, 1);
        self.final_out
            .forward(&modulate(&layer_norm(&tok), &m[0], &m[1]))
    }
}

/// CleanDiffuser's `SinusoidalEmbedding(d)` of the token indices 0..h: [sin, cos]. -> [h, d]
fn pos_embedding(h: i64, d: i64, device: tch::Device) -> Tensor {
    let idx = Tensor::arange(h, (Kind::Float, device));
    crate::unet::sinusoidal(&idx, d)
}
