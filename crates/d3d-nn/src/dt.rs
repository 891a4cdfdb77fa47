//! Decision Transformer (Chen et al. 2021) and DeFog (Hu et al., ICLR 2023) as one module: a
//! causal GPT over (return-to-go, state, action) tokens that predicts a_t from the state token
//! of step t; DeFog is the same network with a drop-span embedding (steps since the last
//! received observation) added to the state and return tokens, trained on batches whose frames
//! are randomly dropped (held at the last received one), then fine-tuned with everything but the
//! drop-span embedding and the action head frozen (facts in reference-facts.md, "DeFog").
//!
//! Layout (CORL's `dt.py`): each token embedded by a Linear, plus a learned timestep embedding
//! added to all three; LayerNorm and dropout on the embedded sequence; pre-LN blocks
//! (LN → causal multi-head self-attention → residual, LN → MLP 4·hidden GELU → residual); a
//! final LayerNorm; a_t = tanh(Linear(h_state,t)). Loss: MSE on the actions of the real (not
//! padded) steps. AdamW with linear warmup, global-norm clipping.
//!
//! Choices, all stated: Linear layers start at PyTorch's default initialisation
//! ([`crate::init`]), embeddings at `nn.Embedding`'s N(0, 1) and the attention projections at
//! `nn.MultiheadAttention`'s (Xavier in-projection, zero biases) — CORL re-initialises all to
//! N(0, 0.02); training windows end at every step of every episode and are left-padded with
//! zeros (as the original DT; CORL pads at the right), which is exactly the context
//! [`DtAgent`] builds early in an episode; the loss is the mean over real steps (CORL divides by
//! all positions, padded ones included); weight decay applies to Linear weights only
//! ([`DecayParams`]); fine-tuning starts a fresh optimizer (moments and warmup) over the
//! parameters it leaves trainable.

use std::collections::VecDeque;
use std::path::Path;

use d3d_core::dataset::Dataset;
use d3d_core::{Agent, EnvError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint;
use crate::d3d::Preset;
use crate::NnError;

/// Which parameters AdamW's decoupled weight decay applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DecayParams {
    /// The weights of Linear layers (minGPT's split: no decay on biases, LayerNorms,
    /// embeddings).
    LinearWeights,
    /// Every parameter (`torch.optim.AdamW(model.parameters())`).
    All,
}

/// Everything that defines a DT / DeFog model and its training (saved as `config.toml`).
/// `Default` is CORL's DT; [`DtConfig::defog`] is DeFog's reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DtConfig {
    /// Gymnasium ID of the task the model is for (empty in unit tests that use no env).
    #[serde(default)]
    pub env: String,
    /// The preset the values came from (informative).
    #[serde(default = "default_preset")]
    pub preset: Preset,
    /// Context length K in timesteps (3K tokens; CORL, DeFog: 20).
    pub context: usize,
    /// Transformer blocks (CORL: 3, DeFog: 4).
    pub layers: usize,
    /// Attention heads; must divide `hidden` (CORL: 1, DeFog: 4).
    pub heads: usize,
    /// Embedding width (CORL: 128, DeFog: 512).
    pub hidden: usize,
    /// Dropout on the embeddings, the attention weights and both residual branches (0.1).
    pub dropout: f64,
    /// Rows of the timestep embedding; later timesteps use the last row (MuJoCo: 1000).
    pub max_timestep: usize,
    /// DeFog: add a drop-span embedding to the state and return-to-go tokens.
    pub drop_span_embedding: bool,
    /// Rows of the drop-span embedding; longer spans use the last row.
    pub max_span: usize,
    /// Training drops each timestep (but a window's first real one) with this probability,
    /// holding the last received state and return-to-go (DeFog: 0.8; 0 turns masking off).
    pub drop_p: f64,
    /// The drop mask is resampled every this many training steps (DeFog: 500).
    pub mask_every: usize,
    /// AdamW learning rate after warmup (1e-4).
    pub lr: f64,
    /// AdamW decoupled weight decay (CORL: 1e-4, DeFog: 1e-3).
    pub weight_decay: f64,
    /// What the weight decay applies to.
    pub decay: DecayParams,
    /// Linear warmup: lr · min((t + 1) / warmup, 1) at optimizer step t (10k).
    pub warmup_steps: usize,
    /// Windows per step (CORL: 64, DeFog: 256).
    pub batch_size: usize,
    /// Clip the global gradient norm to this (0.25).
    pub grad_clip: Option<f64>,
    /// Returns-to-go are divided by this (1000).
    pub reward_scale: f64,
    /// Return the agent asks for, unscaled, per task ([`corl_target_return`]).
    pub target_return: f64,
    /// Training steps (CORL: 100k, DeFog: 50k).
    pub train_steps: usize,
    /// Fine-tuning steps after [`DtModel::finetune_freeze`] (DeFog: 10k; DT: 0).
    pub finetune_steps: usize,
    /// Seed of the weights, the data sampling and the drop masks.
    pub seed: u64,
    /// A metrics line (means over the interval) every this many steps.
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    /// A resumable checkpoint every this many steps (and at the end).
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: usize,
}

fn default_preset() -> Preset {
    Preset::Paper
}

fn default_log_every() -> usize {
    100
}

fn default_checkpoint_every() -> usize {
    1000
}

impl Default for DtConfig {
    /// CORL's DT (3 layers, 1 head, 128 wide, lr 1e-4, wd 1e-4, batch 64, 100k steps), no
    /// drop-span embedding, no masking; target return 3600 (CORL's Hopper).
    fn default() -> Self {
        Self {
            context: 20,
            layers: 3,
            heads: 1,
            hidden: 128,
            dropout: 0.1,
            max_timestep: 1000,
            drop_span_embedding: false,
            max_span: 1000,
            drop_p: 0.0,
            mask_every: 500,
            lr: 1e-4,
            weight_decay: 1e-4,
            decay: DecayParams::LinearWeights,
            warmup_steps: 10_000,
            batch_size: 64,
            grad_clip: Some(0.25),
            reward_scale: 1000.0,
            target_return: 3600.0,
            train_steps: 100_000,
            finetune_steps: 0,
            seed: 0,
            env: String::new(),
            preset: Preset::Paper,
            log_every: default_log_every(),
            checkpoint_every: default_checkpoint_every(),
        }
    }
}

/// CORL's DT evaluation target return (the higher of its two) for a Gymnasium ID, where it
/// gives one: Hopper 3600, Walker2d 5000, HalfCheetah 12000.
pub fn corl_target_return(env: &str) -> Option<f64> {
    if env.starts_with("Hopper") {
        Some(3600.0)
    } else if env.starts_with("Walker2d") {
        Some(5000.0)
    } else if env.starts_with("HalfCheetah") {
        Some(12000.0)
    } else {
        None
    }
}

/// Training steps of the `cpu` preset (DT and DeFog's first phase).
const CPU_TRAIN_STEPS: usize = 20_000;
/// DeFog's fine-tuning steps in the `cpu` preset (DeFog's 10k : 50k ratio).
const CPU_FINETUNE_STEPS: usize = 4_000;

/// DeFog's fine-tuning steps in the `tiny` preset.
const TINY_FINETUNE_STEPS: usize = 50;

/// The return DT / DeFog condition on for `env`: CORL's target ([`corl_target_return`]) where
/// it gives one, else the D4RL expert reference return of the task, else 1000.
pub fn target_return_for(env: &str) -> f64 {
    corl_target_return(env)
        .or_else(|| d3d_core::scores::score_ref(env).map(|r| r.max))
        .unwrap_or(1000.0)
}

impl DtConfig {
    /// DeFog's reference: 4 layers, 4 heads, 512 wide, wd 1e-3, batch 256, 50k + 10k steps,
    /// drop-span embedding, masking with p = 0.8 resampled every 500 steps.
    pub fn defog() -> Self {
        Self {
            layers: 4,
            heads: 4,
            hidden: 512,
            weight_decay: 1e-3,
            batch_size: 256,
            train_steps: 50_000,
            finetune_steps: 10_000,
            ..Self::default()
        }
        .with_defog()
    }

    /// The config of `preset` for DT (`defog` false) or DeFog on `env`, seed 0, target return
    /// [`target_return_for`] `env`:
    /// - `paper`: CORL's DT ([`DtConfig::default`]) / DeFog's reference ([`DtConfig::defog`]);
    /// - `cpu`: [`DtConfig::cpu`], 2 layers, 2 heads, 64 wide, lr 3e-4, 2000 warmup steps, the
    ///   rest CORL's (DeFog: with the span embedding and masking, and fine-tuning steps);
    /// - `tiny`: [`DtConfig::tiny`] (DeFog: with the span embedding and masking).
    pub fn preset(preset: Preset, env: &str, defog: bool) -> Self {
        let base = match (preset, defog) {
            (Preset::Paper, false) => Self::default(),
            (Preset::Paper, true) => Self::defog(),
            (Preset::Cpu, false) => Self::cpu(),
            (Preset::Cpu, true) => Self {
                finetune_steps: CPU_FINETUNE_STEPS,
                ..Self::cpu().with_defog()
            },
            (Preset::Tiny, false) => Self::tiny(),
            (Preset::Tiny, true) => Self {
                finetune_steps: TINY_FINETUNE_STEPS,
                ..Self::tiny().with_defog()
            },
        };
        let target_return = if preset == Preset::Tiny {
            base.target_return
        } else {
            target_return_for(env)
        };
        Self {
            env: env.to_string(),
            preset,
            target_return,
            ..base
        }
    }

    /// This config with DeFog's drop-span embedding and masking (p = 0.8, every 500 steps)
    /// turned on, sizes unchanged.
    pub fn with_defog(self) -> Self {
        Self {
            drop_span_embedding: true,
            drop_p: 0.8,
            mask_every: 500,
            ..self
        }
    }

    /// DT sized for 2 CPU cores (see [`DtConfig::preset`]).
    pub fn cpu() -> Self {
        Self {
            preset: Preset::Cpu,
            layers: 2,
            heads: 2,
            hidden: 64,
            lr: 3e-4,
            warmup_steps: 2_000,
            train_steps: CPU_TRAIN_STEPS,
            ..Self::default()
        }
    }

    /// Seconds-long models for tests: K = 5, 1 layer, 2 heads, 32 wide, no dropout, lr 1e-3,
    /// warmup 10, batch 16, max timestep 64.
    pub fn tiny() -> Self {
        Self {
            context: 5,
            layers: 1,
            heads: 2,
            hidden: 32,
            dropout: 0.0,
            max_timestep: 64,
            max_span: 64,
            mask_every: 50,
            lr: 1e-3,
            warmup_steps: 10,
            batch_size: 16,
            grad_clip: Some(1.0),
            target_return: 10.0,
            reward_scale: 10.0,
            train_steps: 300,
            preset: Preset::Tiny,
            log_every: 10,
            checkpoint_every: 100,
            ..Self::default()
        }
    }

    /// The run folder's `algo` tag: DeFog with the drop-span embedding, else DT.
    pub fn algo(&self) -> &'static str {
        if self.drop_span_embedding {
            ALGO_DEFOG
        } else {
            ALGO_DT
        }
    }

    /// Checks every value the model cannot be built or trained with (the message names it).
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Invalid(format!("dt config: {m}")));
        use crate::limits::{at_most, BATCH, DEPTH, SEQUENCE, WIDTH};
        at_most("context", self.context, SEQUENCE)?;
        at_most("hidden", self.hidden, WIDTH)?;
        at_most("layers", self.layers, DEPTH)?;
        at_most("heads", self.heads, WIDTH)?;
        at_most("batch_size", self.batch_size, BATCH)?;
        at_most("max_timestep", self.max_timestep, 1 << 24)?;
        at_most("max_span", self.max_span, 1 << 24)?;
        if self.context < 1 || self.layers < 1 || self.heads < 1 || self.hidden < 1 {
            return bad(format!(
                "context {}, layers {}, heads {} and hidden {} must all be at least 1",
                self.context, self.layers, self.heads, self.hidden
            ));
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return bad(format!(
                "hidden {} is not a multiple of heads {}",
                self.hidden, self.heads
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} must lie in [0, 1)", self.dropout));
        }
        if self.max_timestep < 1 || self.max_span < 1 {
            return bad(format!(
                "max_timestep {} and max_span {} must be at least 1",
                self.max_timestep, self.max_span
            ));
        }
        if !(0.0..1.0).contains(&self.drop_p) {
            return bad(format!("drop_p {} must lie in [0, 1)", self.drop_p));
        }
        if self.finetune_steps > 0 && !self.drop_span_embedding {
            return bad(format!(
                "finetune_steps {} needs the drop-span embedding (DeFog); DT has none",
                self.finetune_steps
            ));
        }
        if self.mask_every < 1 {
            return bad("mask_every must be at least 1".into());
        }
        if !self.lr.is_finite() || self.lr <= 0.0 {
            return bad(format!("learning rate {} must be positive", self.lr));
        }
        if !self.weight_decay.is_finite() || self.weight_decay < 0.0 {
            return bad(format!(
                "weight decay {} must be zero or positive",
                self.weight_decay
            ));
        }
        if self.batch_size < 1 {
            return bad("batch size must be at least 1".into());
        }
        if let Some(c) = self.grad_clip {
            if !c.is_finite() || c <= 0.0 {
                return bad(format!("grad_clip {c} must be positive"));
            }
        }
        if !self.reward_scale.is_finite() || self.reward_scale <= 0.0 {
            return bad(format!(
                "reward scale {} must be positive",
                self.reward_scale
            ));
        }
        if !self.target_return.is_finite() {
            return bad(format!(
                "target return {} is not finite",
                self.target_return
            ));
        }
        Ok(())
    }

    /// AdamW's learning rate at optimizer step `t` (0-based): linear warmup, then constant.
    pub fn lr_at(&self, t: usize) -> f64 {
        let w = self.warmup_steps.max(1) as f64;
        self.lr * ((t + 1) as f64 / w).min(1.0)
    }
}

/// A Linear with U(−bound, bound) weights and zero bias (`nn.MultiheadAttention`'s layers).
fn uniform_linear(p: nn::Path, in_dim: i64, out_dim: i64, bound: f64) -> nn::Linear {
    nn::linear(
        p,
        in_dim,
        out_dim,
        nn::LinearConfig {
            ws_init: nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
    )
}

/// `nn.MultiheadAttention`'s in-projection: Xavier-uniform over the whole [out, in] matrix.
fn xavier_linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    uniform_linear(p, in_dim, out_dim, (6.0 / (in_dim + out_dim) as f64).sqrt())
}

/// `nn.MultiheadAttention`'s out-projection: PyTorch's Linear weight bound 1/√in.
fn out_linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    uniform_linear(p, in_dim, out_dim, 1.0 / (in_dim.max(1) as f64).sqrt())
}

/// One pre-LN GPT block.
#[derive(Debug)]
struct Block {
    ln1: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    ln2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    heads: i64,
    dropout: f64,
}

impl Block {
    fn new(p: nn::Path, e: i64, heads: i64, dropout: f64) -> Self {
        Self {
            ln1: nn::layer_norm(&p / "ln1", vec![e], Default::default()),
            qkv: xavier_linear(&p / "qkv", e, 3 * e),
            proj: out_linear(&p / "proj", e, e),
            ln2: nn::layer_norm(&p / "ln2", vec![e], Default::default()),
            fc1: crate::init::linear(&p / "fc1", e, 4 * e),
            fc2: crate::init::linear(&p / "fc2", 4 * e, e),
            heads,
            dropout,
        }
    }

    /// x: [B, T, E], allowed: [B, 1, T, T] bool (query row may attend key column) -> [B, T, E]
    fn forward(&self, x: &Tensor, allowed: &Tensor, train: bool) -> Tensor {
        let size = x.size();
        let (b, t, e) = (size[0], size[1], size[2]);
        let d = e / self.heads;
        let qkv = self.qkv.forward(&self.ln1.forward(x));
        let heads = |i: i64| {
            qkv.narrow(2, i * e, e)
                .reshape([b, t, self.heads, d])
                .transpose(1, 2)
        };
        let (q, k, v) = (heads(0), heads(1), heads(2));
        let att = (q.matmul(&k.transpose(-2, -1)) / (d as f64).sqrt())
            .masked_fill(&allowed.logical_not(), f64::NEG_INFINITY)
            .softmax(-1, Kind::Float)
            .dropout(self.dropout, train);
        let y = att
            .matmul(&v)
            .transpose(1, 2)
            .contiguous()
            .reshape([b, t, e]);
        let x = x + self.proj.forward(&y).dropout(self.dropout, train);
        let h = self
            .fc2
            .forward(&self.fc1.forward(&self.ln2.forward(&x)).gelu("none"))
            .dropout(self.dropout, train);
        x + h
    }
}

/// The transformer of DT and DeFog, owning its parameters. Parameter paths: `return_in`,
/// `state_in`, `action_in` (token Linears), `timestep_emb`, `span_emb` (DeFog), `emb_ln`,
/// `blocks.<i>.{ln1,qkv,proj,ln2,fc1,fc2}`, `out_ln`, `action_head`.
pub struct DecisionTransformer {
    vs: VarStore,
    return_in: nn::Linear,
    state_in: nn::Linear,
    action_in: nn::Linear,
    timestep_emb: nn::Embedding,
    span_emb: Option<nn::Embedding>,
    emb_ln: nn::LayerNorm,
    blocks: Vec<Block>,
    out_ln: nn::LayerNorm,
    action_head: nn::Linear,
    dropout: f64,
    max_timestep: i64,
    max_span: i64,
}

/// Path of the drop-span embedding and the action head (what fine-tuning trains).
const SPAN_EMB: &str = "span_emb";
const ACTION_HEAD: &str = "action_head";
const TIMESTEP_EMB: &str = "timestep_emb";

impl DecisionTransformer {
    /// Fresh parameters for `obs_dim` / `act_dim` (libtorch's generator: seed it first).
    pub fn new(
        cfg: &DtConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, NnError> {
        cfg.validate()?;
        if obs_dim == 0 || act_dim == 0 {
            return Err(NnError::Invalid(format!(
                "dt: observation ({obs_dim}) and action ({act_dim}) dims must be positive"
            )));
        }
        let vs = VarStore::new(device);
        let root = vs.root();
        let e = cfg.hidden as i64;
        let emb =
            |name: &str, n: usize| nn::embedding(&root / name, n as i64, e, Default::default());
        let blocks_path = &root / "blocks";
        let blocks = (0..cfg.layers)
            .map(|i| Block::new(&blocks_path / i, e, cfg.heads as i64, cfg.dropout))
            .collect();
        Ok(Self {
            return_in: crate::init::linear(&root / "return_in", 1, e),
            state_in: crate::init::linear(&root / "state_in", obs_dim as i64, e),
            action_in: crate::init::linear(&root / "action_in", act_dim as i64, e),
            timestep_emb: emb(TIMESTEP_EMB, cfg.max_timestep),
            span_emb: cfg.drop_span_embedding.then(|| emb(SPAN_EMB, cfg.max_span)),
            emb_ln: nn::layer_norm(&root / "emb_ln", vec![e], Default::default()),
            blocks,
            out_ln: nn::layer_norm(&root / "out_ln", vec![e], Default::default()),
            action_head: crate::init::linear(&root / ACTION_HEAD, e, act_dim as i64),
            dropout: cfg.dropout,
            max_timestep: cfg.max_timestep as i64,
            max_span: cfg.max_span as i64,
            vs,
        })
    }

    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    pub fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Whether the network has DeFog's drop-span embedding.
    pub fn has_span_embedding(&self) -> bool {
        self.span_emb.is_some()
    }

    /// rtg: [B, K, 1], states: [B, K, obs], actions: [B, K, act], timesteps: [B, K] int64,
    /// spans: [B, K] int64 (DeFog; `None` = all observed; ignored without a span embedding),
    /// mask: [B, K] (1/true = real step, 0/false = padding; `None` = all real)
    /// -> predicted actions [B, K, act] in [−1, 1], a_t from the state token of step t (it sees
    /// R_≤t, s_≤t, a_<t). Timesteps and spans past their embeddings use the last row.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        rtg: &Tensor,
        states: &Tensor,
        actions: &Tensor,
        timesteps: &Tensor,
        spans: Option<&Tensor>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let size = states.size();
        let (b, k) = (size[0], size[1]);
        let dev = states.device();
        let time = self
            .timestep_emb
            .forward(&timesteps.clamp(0, self.max_timestep - 1));
        let mut r = self.return_in.forward(rtg) + &time;
        let mut s = self.state_in.forward(states) + &time;
        let a = self.action_in.forward(actions) + &time;
        if let Some(emb) = &self.span_emb {
            let sp = match spans {
                Some(sp) => sp.clamp(0, self.max_span - 1),
                None => Tensor::zeros([b, k], (Kind::Int64, dev)),
            };
            let es = emb.forward(&sp);
            r += &es;
            s += &es;
        }
        let e = r.size()[2];
        // (R_1, s_1, a_1, R_2, ...): [B, K, 3, E] -> [B, 3K, E]
        let x = Tensor::stack(&[r, s, a], 2).reshape([b, 3 * k, e]);
        let x = self.emb_ln.forward(&x).dropout(self.dropout, train);
        let t = 3 * k;
        let causal = Tensor::ones([t, t], (Kind::Bool, dev)).tril(0);
        let allowed = match mask {
            Some(m) => {
                let keys = m
                    .to_kind(Kind::Bool)
                    .unsqueeze(-1)
                    .expand([b, k, 3], false)
                    .reshape([b, 1, 1, t]);
                // a padded query attends to itself only, so no softmax row is empty (its output
                // is never used: real steps do not attend to padding, and the loss skips it)
                let eye = Tensor::eye(t, (Kind::Bool, dev));
                keys.logical_and(&causal).logical_or(&eye)
            }
            None => causal.reshape([1, 1, t, t]),
        };
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(&x, &allowed, train);
        }
        let x = self.out_ln.forward(&x).reshape([b, k, 3, e]).select(2, 1);
        self.action_head.forward(&x).tanh()
    }
}

/// One training batch of K-step windows, left-padded.
#[derive(Debug)]
pub struct DtBatch {
    /// Normalized states [B, K, obs] (0 at padding).
    pub states: Tensor,
    /// Actions [B, K, act] (0 at padding).
    pub actions: Tensor,
    /// Returns-to-go / reward scale [B, K, 1] (0 at padding).
    pub rtg: Tensor,
    /// Step within the episode [B, K] int64, clamped to max_timestep − 1 (0 at padding).
    pub timesteps: Tensor,
    /// 1 at real steps, 0 at padding: [B, K] float.
    pub mask: Tensor,
}

/// A dataset ready for DT training: normalized states, returns-to-go, timesteps.
pub struct DtData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub context: usize,
    /// Per-dimension mean and std (+1e-6, as CORL) of the dataset's observations.
    pub state_mean: Vec<f64>,
    pub state_std: Vec<f64>,
    /// Undiscounted return-to-go of every row, divided by the reward scale.
    pub rtg: Vec<f64>,
    /// Rows N..: one zero row that padding indexes.
    obs: Tensor,
    act: Tensor,
    rtg_t: Tensor,
    timesteps: Tensor,
    /// (first row of the episode, row) of every step: a window ends at each.
    ends: Vec<(usize, usize)>,
}

impl DtData {
    /// Splits `ds` into episodes, fits the state normalizer, computes returns-to-go (γ = 1, to
    /// the episode end, / `cfg.reward_scale`) and timesteps.
    pub fn new(ds: &Dataset, cfg: &DtConfig, device: Device) -> Result<Self, NnError> {
        cfg.validate()?;
        let n = ds.len();
        if n == 0 {
            return Err(NnError::Invalid("dataset: no transitions".into()));
        }
        let (od, ad) = (ds.obs_dim, ds.act_dim);
        let mut state_mean = vec![0.0; od];
        let mut state_std = vec![0.0; od];
        for i in 0..n {
            for (j, x) in ds.observation(i).iter().enumerate() {
                state_mean[j] += f64::from(*x) / n as f64;
            }
        }
        for i in 0..n {
            for (j, x) in ds.observation(i).iter().enumerate() {
                state_std[j] += (f64::from(*x) - state_mean[j]).powi(2) / n as f64;
            }
        }
        for s in &mut state_std {
            *s = s.sqrt() + 1e-6;
        }
        let mut rtg = vec![0.0; n];
        let mut ts = vec![0i64; n + 1];
        let mut ends = Vec::with_capacity(n);
        for e in ds.episodes() {
            let mut acc = 0.0;
            for i in (e.start..e.end).rev() {
                acc += f64::from(ds.rewards[i]);
                rtg[i] = acc / cfg.reward_scale;
            }
            for (o, t) in ts[e.start..e.end].iter_mut().enumerate() {
                *t = (o as i64).min(cfg.max_timestep as i64 - 1);
                ends.push((e.start, e.start + o));
            }
        }
        let mut norm: Vec<f32> = Vec::with_capacity((n + 1) * od);
        for i in 0..n {
            norm.extend(
                ds.observation(i)
                    .iter()
                    .enumerate()
                    .map(|(j, x)| ((f64::from(*x) - state_mean[j]) / state_std[j]) as f32),
            );
        }
        norm.extend(std::iter::repeat_n(0.0f32, od));
        let mut act = ds.actions.clone();
        act.extend(std::iter::repeat_n(0.0f32, ad));
        let mut rtg_f: Vec<f32> = rtg.iter().map(|r| *r as f32).collect();
        rtg_f.push(0.0);
        let rows = (n + 1) as i64;
        Ok(Self {
            obs_dim: od,
            act_dim: ad,
            context: cfg.context,
            state_mean,
            state_std,
            rtg,
            obs: Tensor::from_slice(&norm)
                .reshape([rows, od as i64])
                .to_device(device),
            act: Tensor::from_slice(&act)
                .reshape([rows, ad as i64])
                .to_device(device),
            rtg_t: Tensor::from_slice(&rtg_f)
                .reshape([rows, 1])
                .to_device(device),
            timesteps: Tensor::from_slice(&ts).to_device(device),
            ends,
        })
    }

    /// Windows (a window per step of the data).
    pub fn len(&self) -> usize {
        self.ends.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    /// The model metadata of this data: dims and the state normalizer.
    pub fn meta(&self) -> DtMeta {
        DtMeta {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            state_mean: self.state_mean.clone(),
            state_std: self.state_std.clone(),
            step: 0,
            finetuning: false,
        }
    }

    /// The window ending at the `w`-th step: K dataset rows, the padding row (N) before the
    /// episode start.
    pub fn window_rows(&self, w: usize) -> Vec<i64> {
        let (start, end) = self.ends[w];
        let k = self.context;
        let pad = self.ends.len() as i64;
        (0..k)
            .map(|j| {
                // row end − (k − 1 − j)
                match (end + j + 1).checked_sub(k) {
                    Some(r) if r >= start => r as i64,
                    _ => pad,
                }
            })
            .collect()
    }

    /// `batch` windows drawn uniformly over all steps (so episodes by length).
    pub fn sample(&self, rng: &mut ChaCha8Rng, batch: usize) -> DtBatch {
        let mut rows = Vec::with_capacity(batch * self.context);
        for _ in 0..batch {
            let w = rng.random_range(0..self.ends.len());
            rows.extend(self.window_rows(w));
        }
        self.batch_of(&rows, batch)
    }

    /// The batch of the given windows (indices as in [`DtData::window_rows`]).
    pub fn windows(&self, ws: &[usize]) -> DtBatch {
        let rows: Vec<i64> = ws.iter().flat_map(|w| self.window_rows(*w)).collect();
        self.batch_of(&rows, ws.len())
    }

    fn batch_of(&self, rows: &[i64], batch: usize) -> DtBatch {
        let (b, k) = (batch as i64, self.context as i64);
        let dev = self.obs.device();
        let pad = self.ends.len() as i64;
        let mask: Vec<f32> = rows
            .iter()
            .map(|r| if *r == pad { 0.0 } else { 1.0 })
            .collect();
        let idx = Tensor::from_slice(rows).to_device(dev);
        DtBatch {
            states: self
                .obs
                .index_select(0, &idx)
                .reshape([b, k, self.obs_dim as i64]),
            actions: self
                .act
                .index_select(0, &idx)
                .reshape([b, k, self.act_dim as i64]),
            rtg: self.rtg_t.index_select(0, &idx).reshape([b, k, 1]),
            timesteps: self.timesteps.index_select(0, &idx).reshape([b, k]),
            mask: Tensor::from_slice(&mask).reshape([b, k]).to_device(dev),
        }
    }
}

/// DeFog's training drop mask: [batch, context] bool, each step dropped with probability `p`,
/// the first never. Drawn from `rng` on the CPU, moved to `device`.
pub fn drop_mask(
    rng: &mut ChaCha8Rng,
    batch: usize,
    context: usize,
    p: f64,
    device: Device,
) -> Tensor {
    let m: Vec<bool> = (0..batch * context)
        .map(|i| i % context != 0 && rng.random::<f64>() < p)
        .collect();
    Tensor::from_slice(&m)
        .reshape([batch as i64, context as i64])
        .to_device(device)
}

/// A batch as a DeFog agent would have seen it under drops.
#[derive(Debug)]
pub struct DroppedBatch {
    /// [B, K, obs]: at a dropped step, the state of the last received step.
    pub states: Tensor,
    /// [B, K, 1]: at a dropped step, the return-to-go of the last received step.
    pub rtg: Tensor,
    /// [B, K] int64: steps since the last received observation (0 where received).
    pub spans: Tensor,
}

/// Applies a drop mask to a batch. states: [B, K, obs], rtg: [B, K, 1], dropped: [B, K] bool,
/// valid: [B, K] (1/true = real step; `None` = all real). A step counts as dropped only where
/// `dropped` is set, it is real and the step before it is real: the first step of a window,
/// and the first real step after left padding, are always received.
pub fn apply_drop(
    states: &Tensor,
    rtg: &Tensor,
    dropped: &Tensor,
    valid: Option<&Tensor>,
) -> DroppedBatch {
    let k = states.size()[1];
    let mut eff = dropped.to_kind(Kind::Bool);
    if let Some(v) = valid {
        let v = v.to_kind(Kind::Bool);
        let prev = Tensor::cat(&[v.narrow(1, 0, 1).zeros_like(), v.narrow(1, 0, k - 1)], 1);
        eff = eff.logical_and(&v).logical_and(&prev);
    }
    let mut held_s = states.select(1, 0);
    let mut held_r = rtg.select(1, 0);
    let mut span = eff.select(1, 0).zeros_like().to_kind(Kind::Int64);
    let (mut ss, mut rs, mut sp) = (
        vec![held_s.shallow_clone()],
        vec![held_r.shallow_clone()],
        vec![span.shallow_clone()],
    );
    for j in 1..k {
        let d = eff.select(1, j);
        let d1 = d.unsqueeze(-1);
        held_s = held_s.where_self(&d1, &states.select(1, j));
        held_r = held_r.where_self(&d1, &rtg.select(1, j));
        span = (&span + 1).where_self(&d, &span.zeros_like());
        ss.push(held_s.shallow_clone());
        rs.push(held_r.shallow_clone());
        sp.push(span.shallow_clone());
    }
    DroppedBatch {
        states: Tensor::stack(&ss, 1),
        rtg: Tensor::stack(&rs, 1),
        spans: Tensor::stack(&sp, 1),
    }
}

/// What a trained model needs beyond its config (saved as `model.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DtMeta {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// State normalizer: (s − mean) / std per dimension.
    pub state_mean: Vec<f64>,
    pub state_std: Vec<f64>,
    /// Training steps done (training and fine-tuning together).
    pub step: usize,
    /// [`DtModel::finetune_freeze`] was called: only the drop-span embedding and the action
    /// head train.
    pub finetuning: bool,
}

/// File names inside a DT / DeFog model folder.
/// The `algo` tags of DT and DeFog run folders' `config.toml`.
pub const ALGO_DT: &str = "dt";
pub const ALGO_DEFOG: &str = "defog";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIM_FILE: &str = "optim.safetensors";
pub const META_FILE: &str = "model.json";
pub const CONFIG_FILE: &str = "config.toml";

/// The network with its optimizer, normalizer and training state.
pub struct DtModel {
    pub cfg: DtConfig,
    pub meta: DtMeta,
    net: DecisionTransformer,
    opt: Adam,
    /// Optimizer steps since the optimizer was made (warmup restarts at fine-tuning).
    opt_step: usize,
    /// The current drop mask and the period (step / mask_every) it was drawn for.
    mask: Option<(usize, Tensor)>,
}

impl DtModel {
    /// Fresh networks (seeded by `cfg.seed`) for the dims and normalizer of `meta`.
    pub fn new(cfg: &DtConfig, meta: DtMeta, device: Device) -> Result<Self, NnError> {
        cfg.validate()?;
        if meta.state_mean.len() != meta.obs_dim || meta.state_std.len() != meta.obs_dim {
            return Err(NnError::Invalid(format!(
                "dt model: normalizer of {}/{} dims for {} observation dims",
                meta.state_mean.len(),
                meta.state_std.len(),
                meta.obs_dim
            )));
        }
        if meta.state_std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(NnError::Invalid(
                "dt model: state std must be positive".into(),
            ));
        }
        tch::manual_seed(cfg.seed as i64);
        let net = DecisionTransformer::new(cfg, meta.obs_dim, meta.act_dim, device)?;
        let opt = Self::optimizer(cfg, &net);
        let mut m = Self {
            cfg: cfg.clone(),
            meta,
            net,
            opt,
            opt_step: 0,
            mask: None,
        };
        if m.meta.finetuning {
            m.meta.finetuning = false;
            m.finetune_freeze()?;
        }
        Ok(m)
    }

    fn optimizer(cfg: &DtConfig, net: &DecisionTransformer) -> Adam {
        let decay = cfg.decay;
        Adam::new(net.var_store(), move |name, p| match decay {
            DecayParams::All => true,
            // Linear weights are the 2-D `weight`s that are not embedding tables
            DecayParams::LinearWeights => {
                p.dim() == 2
                    && name.ends_with(".weight")
                    && !name.starts_with(TIMESTEP_EMB)
                    && !name.starts_with(SPAN_EMB)
            }
        })
    }

    pub fn net(&self) -> &DecisionTransformer {
        &self.net
    }

    pub fn device(&self) -> Device {
        self.net.device()
    }

    /// Training steps done.
    pub fn step(&self) -> usize {
        self.meta.step
    }

    /// The learning rate the next step uses (warmup restarts at fine-tuning).
    pub fn current_lr(&self) -> f64 {
        self.cfg.lr_at(self.opt_step)
    }

    /// Parameters in the network, and those the optimizer trains.
    pub fn param_counts(&self) -> (usize, usize) {
        let all = self
            .net
            .var_store()
            .variables()
            .values()
            .map(|t| t.numel())
            .sum();
        let trained = self.opt.numel();
        (all, trained)
    }

    /// Names of the parameters the optimizer trains, sorted.
    pub fn trainable_names(&self) -> Vec<String> {
        self.opt.names()
    }

    /// The drop mask of the current step: resampled when a new period of `mask_every` steps
    /// starts (or the batch shape changes), from a stream of the seed keyed by the period, so
    /// a resumed run sees the same masks.
    fn current_mask(&mut self, b: usize, k: usize, device: Device) -> Tensor {
        let period = self.meta.step / self.cfg.mask_every;
        if let Some((p, m)) = &self.mask {
            if *p == period && m.size() == [b as i64, k as i64] {
                return m.shallow_clone();
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0xdef0_9d70_u64);
        rng.set_stream(period as u64);
        let m = drop_mask(&mut rng, b, k, self.cfg.drop_p, device);
        self.mask = Some((period, m.shallow_clone()));
        m
    }

    /// One AdamW step on the masked action MSE; with `drop_p` > 0 the batch first goes through
    /// [`apply_drop`] with the current mask (spans fed to the drop-span embedding). Returns
    /// the loss.
    pub fn train_step(&mut self, b: &DtBatch) -> Result<f64, NnError> {
        let size = b.states.size();
        let (od, ad) = (self.meta.obs_dim as i64, self.meta.act_dim as i64);
        if size.len() != 3 || size[2] != od || b.actions.size().last() != Some(&ad) {
            return Err(NnError::Invalid(format!(
                "dt batch: states {:?} and actions {:?} for a model of {od} observation and \
                 {ad} action dims",
                size,
                b.actions.size()
            )));
        }
        let (bs, k) = (size[0] as usize, size[1] as usize);
        let dropped = (self.cfg.drop_p > 0.0).then(|| {
            let m = self.current_mask(bs, k, b.states.device());
            apply_drop(&b.states, &b.rtg, &m, Some(&b.mask))
        });
        let (states, rtg, spans) = match &dropped {
            Some(d) => (&d.states, &d.rtg, Some(&d.spans)),
            None => (&b.states, &b.rtg, None),
        };
        let pred = self.net.forward(
            rtg,
            states,
            &b.actions,
            &b.timesteps,
            spans,
            Some(&b.mask),
            true,
        );
        let w = b.mask.unsqueeze(-1);
        let denom = w.sum(Kind::Float) * self.meta.act_dim as f64;
        let loss = ((pred - &b.actions).square() * &w).sum(Kind::Float) / denom.clamp_min(1.0);
        self.opt.zero_grad();
        loss.backward();
        let lr = self.cfg.lr_at(self.opt_step);
        self.opt.step(lr, self.cfg.weight_decay, self.cfg.grad_clip);
        self.opt_step += 1;
        self.meta.step += 1;
        let l = loss.double_value(&[]);
        if !l.is_finite() {
            return Err(NnError::Invalid(format!(
                "dt training diverged at step {}: loss {l}",
                self.meta.step
            )));
        }
        Ok(l)
    }

    /// DeFog's fine-tuning: freezes every parameter but the drop-span embedding and the action
    /// head and starts a fresh optimizer (moments, warmup) over those. Errors on a model
    /// without a drop-span embedding.
    pub fn finetune_freeze(&mut self) -> Result<(), NnError> {
        if !self.net.has_span_embedding() {
            return Err(NnError::Invalid(
                "dt: fine-tuning trains the drop-span embedding, which this model (DT, \
                 drop_span_embedding = false) lacks"
                    .into(),
            ));
        }
        for (name, p) in self.net.var_store().variables() {
            let keep = name.starts_with(&format!("{SPAN_EMB}."))
                || name.starts_with(&format!("{ACTION_HEAD}."));
            let _ = p.set_requires_grad(keep);
        }
        self.opt = Self::optimizer(&self.cfg, &self.net);
        self.opt_step = 0;
        self.meta.finetuning = true;
        Ok(())
    }

    /// Evaluation forward (no dropout, no grad); shapes as [`DecisionTransformer::forward`].
    pub fn predict(
        &self,
        rtg: &Tensor,
        states: &Tensor,
        actions: &Tensor,
        timesteps: &Tensor,
        spans: Option<&Tensor>,
        mask: Option<&Tensor>,
    ) -> Tensor {
        tch::no_grad(|| {
            self.net
                .forward(rtg, states, actions, timesteps, spans, mask, false)
        })
    }

    /// Writes `model.safetensors` (`model.*`), `optim.safetensors` (AdamW moments),
    /// `model.json` (meta, optimizer step) and `config.toml` into `dir`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), NnError> {
        std::fs::create_dir_all(dir).map_err(|e| NnError::file(dir, e))?;
        checkpoint::save(&dir.join(MODEL_FILE), &[("model", self.net.var_store())])?;
        checkpoint::write_tensors(&dir.join(OPTIM_FILE), &self.opt.named())?;
        let saved = SavedMeta {
            meta: self.meta.clone(),
            opt_step: self.opt_step,
        };
        let meta = dir.join(META_FILE);
        let text = serde_json::to_string(&saved).map_err(|e| NnError::file(&meta, e))?;
        d3d_core::fsx::write_atomic(&meta, text.as_bytes()).map_err(|e| NnError::file(&meta, e))?;
        let cfg = dir.join(CONFIG_FILE);
        let text = crate::run::tagged_toml(self.cfg.algo(), &self.cfg)
            .map_err(|e| NnError::file(&cfg, e))?;
        d3d_core::fsx::write_atomic(&cfg, text.as_bytes()).map_err(|e| NnError::file(&cfg, e))
    }

    /// Rebuilds a saved model from `dir` (and the optimizer moments when `with_optimizer`).
    pub fn load(dir: &Path, device: Device, with_optimizer: bool) -> Result<Self, NnError> {
        let cfg_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path)
            .map_err(|e| NnError::file(&cfg_path, format!("cannot read ({e})")))?;
        let cfg: DtConfig = crate::run::parse_config(&text)
            .map_err(|e| NnError::file(&cfg_path, format!("not a DT config ({e})")))?;
        let meta_path = checkpoint::file(dir, META_FILE);
        let text = std::fs::read_to_string(&meta_path)
            .map_err(|e| NnError::file(&meta_path, format!("cannot read ({e})")))?;
        let saved: SavedMeta = serde_json::from_str(&text)
            .map_err(|e| NnError::file(&meta_path, format!("bad model metadata ({e})")))?;
        let mut m = Self::new(&cfg, saved.meta, device)?;
        checkpoint::load(
            &checkpoint::file(dir, MODEL_FILE),
            &mut [("model", m.net.var_store_mut())],
        )?;
        if with_optimizer {
            m.opt
                .load(&checkpoint::file(dir, OPTIM_FILE), saved.opt_step)?;
            m.opt_step = saved.opt_step;
        }
        Ok(m)
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct SavedMeta {
    #[serde(flatten)]
    meta: DtMeta,
    opt_step: usize,
}

/// One step of an env's context.
#[derive(Debug, Clone)]
struct ContextStep {
    /// Normalized (held, where the frame was dropped).
    state: Vec<f32>,
    /// Return-to-go / reward scale.
    rtg: f32,
    timestep: i64,
    span: i64,
    action: Vec<f32>,
}

/// One env's context: the last K steps.
#[derive(Debug, Clone, Default)]
struct EnvContext {
    /// Oldest first.
    steps: VecDeque<ContextStep>,
    last_obs: Vec<f64>,
    /// Target return minus the rewards delivered so far, / reward scale.
    rtg: f64,
    t: i64,
    span: i64,
}

/// DT / DeFog as a batched [`Agent`]: per env the last K steps; the return-to-go starts at the
/// target return and drops only by the rewards actually delivered (`reward` in `act`); a
/// dropped frame is replaced by the last received observation, and a DeFog model is also told
/// the steps since it (DT's network has no span input).
pub struct DtAgent {
    pub model: DtModel,
    /// Unscaled return-to-go at an episode's start.
    pub target_return: f64,
    ctx: Vec<EnvContext>,
    subs: Vec<Option<Vec<f64>>>,
}

fn agent_err(e: impl std::fmt::Display) -> EnvError {
    EnvError::Invalid(format!("dt agent: {e}"))
}

impl DtAgent {
    /// An agent on `model` with its config's target return.
    pub fn new(model: DtModel) -> Self {
        let target_return = model.cfg.target_return;
        Self {
            model,
            target_return,
            ctx: Vec::new(),
            subs: Vec::new(),
        }
    }

    /// The current return-to-go of each env, unscaled (target minus delivered rewards).
    pub fn returns_to_go(&self) -> Vec<f64> {
        self.ctx
            .iter()
            .map(|c| c.rtg * self.model.cfg.reward_scale)
            .collect()
    }

    /// The drop span (steps since the last received observation) of each env.
    pub fn spans(&self) -> Vec<usize> {
        self.ctx.iter().map(|c| c.span as usize).collect()
    }

    fn normalize(&self, s: &[f64]) -> Vec<f32> {
        let m = &self.model.meta;
        s.iter()
            .zip(m.state_mean.iter().zip(&m.state_std))
            .map(|(x, (mu, sd))| ((x - mu) / sd) as f32)
            .collect()
    }
}

impl Agent for DtAgent {
    fn reset(&mut self, _seeds: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        let d = self.model.meta.obs_dim;
        let rtg = self.target_return / self.model.cfg.reward_scale;
        self.ctx = Vec::with_capacity(first_obs.len());
        for o in first_obs {
            if o.len() != d {
                return Err(EnvError::Dimension {
                    what: "dt agent observation".into(),
                    expected: d,
                    got: o.len(),
                });
            }
            self.ctx.push(EnvContext {
                last_obs: o.clone(),
                rtg,
                ..EnvContext::default()
            });
        }
        self.subs = vec![None; first_obs.len()];
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        reward: &[f64],
        active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let n = self.ctx.len();
        for (what, len) in [
            ("obs", obs.len()),
            ("reward", reward.len()),
            ("active", active.len()),
        ] {
            if len != n {
                return Err(EnvError::Dimension {
                    what: format!("dt agent {what}"),
                    expected: n,
                    got: len,
                });
            }
        }
        let (od, ad) = (self.model.meta.obs_dim, self.model.meta.act_dim);
        let k = self.model.cfg.context;
        let scale = self.model.cfg.reward_scale;
        let max_t = self.model.cfg.max_timestep as i64 - 1;
        let span_input = self.model.net.has_span_embedding();
        let mut rows = Vec::new();
        for i in 0..n {
            self.subs[i] = None;
            if !active[i] {
                continue;
            }
            match &obs[i] {
                Some(o) => {
                    if o.len() != od {
                        return Err(EnvError::Dimension {
                            what: "dt agent observation".into(),
                            expected: od,
                            got: o.len(),
                        });
                    }
                    self.ctx[i].last_obs.clone_from(o);
                    self.ctx[i].span = 0;
                }
                None => {
                    self.ctx[i].span += 1;
                    self.subs[i] = Some(self.ctx[i].last_obs.clone());
                }
            }
            let s = self.normalize(&self.ctx[i].last_obs);
            let c = &mut self.ctx[i];
            c.rtg -= reward[i] / scale;
            c.steps.push_back(ContextStep {
                state: s,
                rtg: c.rtg as f32,
                timestep: c.t.min(max_t),
                span: c.span,
                // the action of this step is not taken yet (DT feeds 0 here, as CORL)
                action: vec![0.0f32; ad],
            });
            while c.steps.len() > k {
                c.steps.pop_front();
            }
            c.t += 1;
            rows.push(i);
        }
        let mut out = vec![vec![0.0f32; ad]; n];
        if rows.is_empty() {
            return Ok(out);
        }
        let b = rows.len();
        let (mut st, mut ac, mut rt) = (
            Vec::with_capacity(b * k * od),
            Vec::with_capacity(b * k * ad),
            Vec::with_capacity(b * k),
        );
        let (mut ts, mut sp, mut mk) = (
            Vec::with_capacity(b * k),
            Vec::with_capacity(b * k),
            Vec::with_capacity(b * k),
        );
        for &i in &rows {
            let steps = &self.ctx[i].steps;
            let pad = k - steps.len();
            st.extend(std::iter::repeat_n(0.0f32, pad * od));
            ac.extend(std::iter::repeat_n(0.0f32, pad * ad));
            rt.extend(std::iter::repeat_n(0.0f32, pad));
            ts.extend(std::iter::repeat_n(0i64, pad));
            sp.extend(std::iter::repeat_n(0i64, pad));
            mk.extend(std::iter::repeat_n(0.0f32, pad));
            for c in steps {
                st.extend_from_slice(&c.state);
                ac.extend_from_slice(&c.action);
                rt.push(c.rtg);
                ts.push(c.timestep);
                sp.push(c.span);
                mk.push(1.0);
            }
        }
        let dev = self.model.device();
        let (bi, ki) = (b as i64, k as i64);
        let t = |v: &[f32], d: i64| Tensor::from_slice(v).reshape([bi, ki, d]).to_device(dev);
        let states = t(&st, od as i64);
        let actions = t(&ac, ad as i64);
        let rtg = t(&rt, 1);
        let timesteps = Tensor::from_slice(&ts).reshape([bi, ki]).to_device(dev);
        let spans = Tensor::from_slice(&sp).reshape([bi, ki]).to_device(dev);
        let mask = Tensor::from_slice(&mk).reshape([bi, ki]).to_device(dev);
        let pred = crate::with_threads_for(b, || {
            self.model.predict(
                &rtg,
                &states,
                &actions,
                &timesteps,
                span_input.then_some(&spans),
                Some(&mask),
            )
        });
        let last = pred.select(1, ki - 1).to_device(Device::Cpu).contiguous();
        let flat = Vec::<f32>::try_from(last.flatten(0, -1)).map_err(agent_err)?;
        for (j, &i) in rows.iter().enumerate() {
            let a = flat[j * ad..(j + 1) * ad].to_vec();
            if let Some(e) = self.ctx[i].steps.back_mut() {
                e.action.clone_from(&a);
            }
            out[i] = a;
        }
        Ok(out)
    }

    fn substitutes(&self) -> Option<&[Option<Vec<f64>>]> {
        Some(&self.subs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_validate_and_name_bad_values() {
        let presets = [Preset::Paper, Preset::Cpu, Preset::Tiny]
            .into_iter()
            .flat_map(|p| [false, true].map(|defog| DtConfig::preset(p, "Walker2d-v4", defog)));
        for c in [DtConfig::default(), DtConfig::defog(), DtConfig::tiny()]
            .into_iter()
            .chain(presets)
        {
            c.validate().expect("valid");
            assert_eq!(
                c.drop_span_embedding,
                c.finetune_steps > 0 || c.drop_p > 0.0
            );
            let text = toml::to_string(&c).expect("toml");
            let back: DtConfig = toml::from_str(&text).expect("parse");
            assert_eq!(back, c);
        }
        let c = DtConfig {
            hidden: 30,
            heads: 4,
            ..DtConfig::tiny()
        };
        let e = c.validate().expect_err("30 % 4");
        assert!(e.to_string().contains("not a multiple of heads"), "{e}");
        let c = DtConfig {
            drop_p: 1.0,
            ..DtConfig::tiny()
        };
        assert!(c
            .validate()
            .expect_err("p = 1")
            .to_string()
            .contains("drop_p"));
        let c = DtConfig {
            finetune_steps: 10,
            ..DtConfig::tiny()
        };
        let e = c.validate().expect_err("DT fine-tuning");
        assert!(e.to_string().contains("drop-span embedding"), "{e}");
        let w = DtConfig::preset(Preset::Cpu, "Walker2d-v4", true);
        assert_eq!((w.env.as_str(), w.target_return), ("Walker2d-v4", 5000.0));
        let cfg = DtConfig::default();
        assert!((cfg.lr_at(0) - 1e-8).abs() < 1e-15);
        assert!((cfg.lr_at(9_999) - 1e-4).abs() < 1e-15);
        assert!((cfg.lr_at(50_000) - 1e-4).abs() < 1e-15);
    }

    /// A step's prediction depends on its past only (causality), and padding to its left does
    /// not change it.
    #[test]
    fn forward_is_causal_and_ignores_padding() {
        tch::manual_seed(1);
        let cfg = DtConfig::tiny().with_defog();
        let net = DecisionTransformer::new(&cfg, 3, 2, Device::Cpu).expect("net");
        let (b, k) = (2, cfg.context as i64);
        let opts = (Kind::Float, Device::Cpu);
        let rtg = Tensor::randn([b, k, 1], opts);
        let s = Tensor::randn([b, k, 3], opts);
        let a = Tensor::randn([b, k, 2], opts);
        let ts = Tensor::arange(k, (Kind::Int64, Device::Cpu)).expand([b, k], false);
        let y = net.forward(&rtg, &s, &a, &ts, None, None, false);
        // changing the last step's action and state changes nothing before it
        let s2 = s.copy();
        let _ = s2.select(1, k - 1).fill_(5.0);
        let a2 = a.copy();
        let _ = a2.select(1, k - 1).fill_(5.0);
        let y2 = net.forward(&rtg, &s2, &a2, &ts, None, None, false);
        let gap = (y.narrow(1, 0, k - 1) - y2.narrow(1, 0, k - 1))
            .abs()
            .max()
            .double_value(&[]);
        assert!(gap < 1e-6, "future leaked: {gap}");
        // the last action is predicted before a_K is seen; s_K changes it
        let a3 = a.copy();
        let _ = a3.select(1, k - 1).fill_(-5.0);
        let y3 = net.forward(&rtg, &s, &a3, &ts, None, None, false);
        let gap = (&y - &y3).abs().max().double_value(&[]);
        assert!(gap < 1e-6, "a_K leaked into its own prediction: {gap}");
        assert!((&y - &y2).abs().max().double_value(&[]) > 1e-4);
        // two real steps, left-padded with garbage under mask 0, predict as the two alone
        let mask = Tensor::from_slice(&[0f32, 0., 0., 1., 1.]).reshape([1, k]);
        let full = net.forward(
            &rtg.narrow(0, 0, 1),
            &s.narrow(0, 0, 1),
            &a.narrow(0, 0, 1),
            &ts.narrow(0, 0, 1),
            None,
            Some(&mask),
            false,
        );
        let tail = |x: &Tensor| x.narrow(0, 0, 1).narrow(1, k - 2, 2);
        let alone = net.forward(
            &tail(&rtg),
            &tail(&s),
            &tail(&a),
            &tail(&ts),
            None,
            None,
            false,
        );
        let gap = (full.narrow(1, k - 2, 2) - alone)
            .abs()
            .max()
            .double_value(&[]);
        assert!(gap < 1e-5, "padding leaked: {gap}");
        assert_eq!(
            full.isnan().any().int64_value(&[]),
            0,
            "NaN at padded steps"
        );
    }
}
