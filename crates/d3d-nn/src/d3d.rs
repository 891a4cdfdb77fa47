//! D3D, the model (paper §III-B, eqs. (4)–(8), Table II; Decision Diffuser's
//! `GaussianInvDynDiffusion`, facts in reference-facts.md): the temporal U-Net ε_θ over state
//! windows of H steps conditioned on the return R(τ) (classifier-free dropout), the inverse
//! dynamics f_φ, trained together on L = ½ (diffusion + inverse dynamics) (eq. (8) as DD weighs
//! it), with an EMA copy for evaluation; and [`DiffusionPlanner`], PREDICT of Algorithm 1
//! (history inpainting, CFG pair in one batch, low temperature) for [`d3d_core::planning`].
//!
//! Training conditions the first c states of each window, c ~ U{1..=C} (the history the
//! planner inpaints at evaluation; DD conditions only the first state), with loss weight 0 on
//! them. States are normalized (CDF or Gaussian) for both networks; actions are not (the
//! inverse dynamics regresses raw actions, its output linear as in DD).
//!
//! Deviations from DD, all stated: Adam without DD's gradient accumulation of 2; optional
//! gradient-norm clipping (off in the `paper` preset, as DD's trainer); the optimizer is a plain
//! Adam written here (same update as torch's) so its moments are saved and a resumed run is
//! the uninterrupted one.

use std::path::Path;

use d3d_core::dataset::Dataset;
use d3d_core::planning::Planner;
use d3d_core::sequence::{Normalizer, NormalizerKind, ReturnConfig, SequenceData};
use d3d_core::EnvError;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint;
use crate::denoiser::{Backbone, Denoiser};
use crate::diffusion::Temperature;
use crate::diffusion::{
    BetaSchedule, Guidance, Inpaint, Prediction, SampleOpts, Sampler, SamplerConfig, WarmStart,
    WarmStartConfig,
};
use crate::dit::DitConfig;
use crate::inverse::{InvDynConfig, InverseDynamics};
pub use crate::preset::Preset;
use crate::training::soft_update;
use crate::unet::UnetConfig;
use crate::NnError;

/// Everything that defines a D3D run (saved as the run's `config.toml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct D3dConfig {
    /// Gymnasium ID of the task the model is for.
    pub env: String,
    /// The preset the values came from (informative).
    pub preset: Preset,
    /// Planning horizon H (states per window); ≥ C + 1 and a multiple of 2^(levels − 1).
    pub horizon: usize,
    /// History length C: the planner inpaints up to C past states (Table II: 20).
    pub history: usize,
    /// Diffusion steps K (Table II: 200).
    pub diffusion_steps: usize,
    /// What the U-Net predicts: `epsilon` (DD, the default; a config without the key is one)
    /// or `x0` (Diffuser's locomotion setting), see [`crate::diffusion`]'s header.
    #[serde(default)]
    pub prediction: Prediction,
    /// The noise model's network: `unet` (DD's temporal U-Net, `[unet]`) or `transformer`
    /// (DiffuserLite's small transformer, `[transformer]`); a config without the key is `unet`.
    #[serde(default, skip_serializing_if = "Backbone::is_unet")]
    pub backbone: Backbone,
    /// The U-Net noise model ε_θ (used with `backbone = "unet"`).
    pub unet: UnetConfig,
    /// The transformer noise model (with `backbone = "transformer"`; absent: its defaults).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transformer: Option<DitConfig>,
    /// The inverse dynamics f_φ.
    pub invdyn: InvDynConfig,
    /// Sampling at evaluation: guidance ω, temperature α, DDPM or DDIM.
    pub sampler: SamplerConfig,
    /// State normalizer (DD: empirical CDF to [−1, 1]; `limits`: min–max, for data with
    /// dimensions stuck in a tiny range, see [`d3d_core::sequence::narrow_dims`]).
    pub normalizer: NormalizerKind,
    /// Return-to-go discount and termination penalty (DD: γ 0.99, −100).
    pub returns: ReturnConfig,
    /// Adam learning rate (Table II: 2e-4).
    pub lr: f64,
    /// Windows (and inverse-dynamics pairs) per step (Table II: 32).
    pub batch_size: usize,
    /// Share of each batch's windows drawn from episode starts (windows that begin in an
    /// episode's first H steps: the plans of its first H + C decisions), the rest uniform over
    /// all windows (DD: 0, uniform; a config without the key is 0). With H = 32 such windows are
    /// ~3% of those of 1000-step expert episodes, too few for the planner to learn the first
    /// steps from a standing pose (docs/notes/d3d-walker2d-diagnosis.md).
    #[serde(default)]
    pub start_share: f64,
    /// Loss weight of s_{t+1}, the planned state the inverse dynamics acts on, against 1 for
    /// the other planned states (DD: 1; DiffuserLite: 10; a config without the key is 1).
    #[serde(default = "one")]
    pub next_state_weight: f64,
    /// Std of Gaussian noise added to the (normalized) s_{t+1} the inverse dynamics trains on,
    /// so that it learns to act on next states as far off as the planner's (DD: 0, exact
    /// dataset pairs; a config without the key is 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub inverse_noise: f64,
    /// Std of Gaussian noise added to the (normalized) inpainted history states before the
    /// current one, in training only; the current state and the planned states stay clean, so
    /// the planner learns to plan the data's continuation from a history slightly off the
    /// data's path, as the closed loop makes it (DD: 0; a config without the key is 0;
    /// `plan_space = "states"` only).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub history_noise: f64,
    /// Clip the global gradient norm to this (None: no clipping, as DD's trainer).
    pub grad_clip: Option<f64>,
    /// EMA decay of the evaluation copy (DD: 0.995).
    pub ema_decay: f64,
    /// EMA update every this many steps (DD: 10).
    pub ema_every: usize,
    /// Before this step the EMA copy is reset to the weights at each update (DD: 2000).
    pub ema_start: usize,
    /// Total training steps (Table II: 2e6).
    pub train_steps: usize,
    /// Checkpoint (model, EMA, optimizer, RNG) every this many steps.
    pub checkpoint_every: usize,
    /// One `metrics.jsonl` line every this many steps.
    pub log_every: usize,
    /// Normalized return R(τ) the planner conditions on (DD: 0.9); in [0, 1.5].
    pub target_return: f64,
    /// Seed of the weights, the data sampling and the diffusion noise of training.
    pub seed: u64,
    /// A coarse plan over a longer horizon that sets the end point of the plan above
    /// (DiffuserLite's coarse-to-fine planning, two levels); absent: one level, as DD.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coarse: Option<CoarseConfig>,
    /// What the diffused sequence holds: `states` (DD, the default; a config without the key
    /// is one) or `differences`, see [`PlanSpace`].
    #[serde(default, skip_serializing_if = "PlanSpace::is_states")]
    pub plan_space: PlanSpace,
    /// Plan the actions beside the states (Diffuser's joint [s, a] rows) and act with the
    /// plan's a_t instead of f_φ(s_t, ŝ_{t+1}) (DD: false, inverse dynamics; a config without
    /// the key is false). The history inpaints states only; the planned states still serve
    /// Algorithm 1's estimates, and f_φ still trains beside it (eq. (8) unchanged).
    /// One level, `plan_space = "states"`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub plan_actions: bool,
    /// With `plan_actions`: the loss weight of the planned a_t against 1 for the other entries
    /// (Diffuser: 10; a config without the key is 1).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub action_weight: f64,
}

/// The sequence the noise model denoises.
///
/// `states`: the normalized states s_t, ..., s_{t+H−1} (DD). `differences`: the first state,
/// then the steps s_{k+1} − s_k standardized per dimension (mean and std fitted on the
/// dataset's consecutive normalized states, saved in `model.json`), so a planned state is the
/// current one plus the planned steps: the plan starts where the history ends by construction,
/// and a joint angle moves by a step the size the data move it by. The history is inpainted in
/// the same form (its first state and its steps). With `sampler.clip_denoised`, x̂_0 is clipped
/// to the data's largest standardized step per dimension (the states' [−1, 1] in this space)
/// and the summed states to [−1, 1]. One level only (a coarse plan's end point would be a sum
/// of steps, not a position to inpaint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanSpace {
    #[default]
    States,
    Differences,
}

impl PlanSpace {
    pub fn is_states(&self) -> bool {
        *self == PlanSpace::States
    }
}

/// Per-dimension mean and std of s_{k+1} − s_k over the dataset's consecutive normalized
/// states (a model with `plan_space = "differences"`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// The largest |step − mean| / std per dimension (the sampler's clip bound).
    pub max: Vec<f64>,
}

/// Steps smaller than this (in normalized units) are taken as this: a dimension that never
/// moves is not blown up by its std.
const MIN_STEP_STD: f64 = 1e-4;

fn one() -> f64 {
    1.0
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

/// The coarse level of a two-level planner (DiffuserLite's plan refinement, one coarse level).
///
/// A second U-Net plans `tokens` states `stride` steps apart from the current state, conditioned
/// on it and on R(τ), so (tokens − 1)·stride steps ahead. The fine model plans the first stride
/// steps between the current state and the coarse plan's second state, which it inpaints as its
/// end point beside the history: it needs H ≥ C + stride, and learns to reach a given state, a
/// short task, while the coarse model carries the long-horizon return. Both train together on
/// L = ½ (fine + coarse diffusion + inverse dynamics); the coarse windows are drawn apart from
/// the fine ones. The plan the agent sees is the history, the fine states to the end point,
/// then the coarse states linearly interpolated (so direct estimation reads far ahead).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoarseConfig {
    /// Steps between two coarse states (DiffuserLite: 32 and 8 for its two upper levels).
    pub stride: usize,
    /// States in a coarse plan, the current one included (DiffuserLite: 5).
    pub tokens: usize,
    /// The coarse noise model's network, as the fine level's `backbone`.
    #[serde(default, skip_serializing_if = "Backbone::is_unet")]
    pub backbone: Backbone,
    /// The coarse noise model (its horizon is `tokens`).
    pub unet: UnetConfig,
    /// The coarse transformer (with `backbone = "transformer"`; absent: its defaults).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transformer: Option<DitConfig>,
}

impl Preset {
    /// The preset's configuration for `env`.
    ///
    /// `cpu`: H = 32 (the Adroit tasks: the paper's 20 for pen, 40 for the others), C = 8, U-Net
    /// dim 32 with mults (1, 2) (two levels: 8 residual blocks instead of 12; 270k + 72k
    /// parameters at Hopper's dims), K = 100, inverse dynamics 256
    /// hidden, batch 32, gradient-norm clip 1.0 (guards the first steps), EMA from step 2000,
    /// 150k steps. Sampling: DDIM (η = 0) in 5 steps, each plan after an episode's first
    /// warm-started from the previous plan noised to k0 = 29 (DD App. E). Why: one decision
    /// (the CFG pair, 2 rows, 5 U-Net calls + f_φ) must take ≤ 8 ms so that 10 episodes × 1000
    /// steps × 15 drop settings evaluate in minutes, and a Hopper model must train in about an
    /// hour (46 steps/s on one free core here: 150k steps in 55 min); a libtorch CPU forward
    /// of this size is bound by per-op overhead, so levels and sampler steps are what cost, and
    /// H = 32 still covers drop runs of 24 steps past an 8-state history (direct estimation
    /// regenerates beyond). The warm start is what makes the 5-step sampler work: on the
    /// Hopper medium-expert run at 100k steps (4 episodes, μ = 0), cold DDIM 5 returned 473,
    /// cold DDIM 20 665, cold DDPM 100 1094, warm DDPM 20 (k0 = 19) 2151, warm DDIM 5 from
    /// k0 = 19 / 29 / 49: 2338 / 2586 / 2168 (one-step plan errors: `examples/plan_check.rs`
    /// in d3d-cli). Consecutive cold plans are independent draws, so s_{t+1} jitters from
    /// plan to plan and f_φ(s_t, s_{t+1}) with it; a warm start keeps the plans consistent.
    pub fn config(self, env: &str) -> D3dConfig {
        let base = D3dConfig {
            env: env.to_string(),
            preset: self,
            horizon: 100,
            history: 20,
            diffusion_steps: 200,
            prediction: Prediction::Epsilon,
            backbone: Backbone::Unet,
            unet: UnetConfig::default(),
            transformer: None,
            invdyn: InvDynConfig::default(),
            sampler: SamplerConfig::default(),
            normalizer: NormalizerKind::Cdf,
            returns: ReturnConfig::default(),
            lr: 2e-4,
            batch_size: 32,
            start_share: 0.0,
            next_state_weight: 1.0,
            inverse_noise: 0.0,
            history_noise: 0.0,
            grad_clip: None,
            ema_decay: 0.995,
            ema_every: 10,
            ema_start: 2000,
            train_steps: 2_000_000,
            checkpoint_every: 10_000,
            log_every: 1000,
            target_return: 0.9,
            seed: 0,
            coarse: None,
            plan_space: PlanSpace::States,
            plan_actions: false,
            action_weight: 1.0,
        };
        // the paper's Adroit horizons (Table II): pen 20, the other hand tasks 40
        let adroit = if env.starts_with("AdroitHandPen") {
            Some(20)
        } else if env.starts_with("AdroitHand") {
            Some(40)
        } else {
            None
        };
        match self {
            Preset::Paper => {
                let horizon = adroit.unwrap_or(100);
                D3dConfig {
                    horizon,
                    history: 20.min(horizon / 2),
                    ..base
                }
            }
            Preset::Cpu => D3dConfig {
                horizon: adroit.unwrap_or(32),
                history: 8,
                diffusion_steps: 100,
                unet: UnetConfig {
                    dim: 32,
                    dim_mults: vec![1, 2],
                    ..UnetConfig::default()
                },
                invdyn: InvDynConfig {
                    hidden: 256,
                    layers: 3,
                },
                sampler: SamplerConfig {
                    sampler: Sampler::Ddim { steps: 5, eta: 0.0 },
                    warm_start: Some(WarmStartConfig { k0: 29, steps: 5 }),
                    ..SamplerConfig::default()
                },
                grad_clip: Some(1.0),
                train_steps: 150_000,
                checkpoint_every: 5000,
                log_every: 500,
                ..base
            },
            Preset::Tiny => D3dConfig {
                horizon: 8,
                history: 2,
                diffusion_steps: 10,
                unet: UnetConfig {
                    dim: 8,
                    dim_mults: vec![1, 2],
                    ..UnetConfig::default()
                },
                invdyn: InvDynConfig {
                    hidden: 32,
                    layers: 3,
                },
                sampler: SamplerConfig {
                    sampler: Sampler::Ddim { steps: 5, eta: 0.0 },
                    temperature: Temperature::PaperVariance { alpha: 0.5 },
                    ..SamplerConfig::default()
                },
                batch_size: 8,
                lr: 1e-3,
                grad_clip: Some(1.0),
                ema_start: 100,
                train_steps: 30,
                checkpoint_every: 10,
                log_every: 5,
                ..base
            },
        }
    }
}

impl D3dConfig {
    /// Checks every value the model cannot be built or run with (one message naming the field).
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Invalid(format!("d3d config: {m}")));
        if !(0.0..=1.5).contains(&self.target_return) {
            return bad(format!(
                "target return {} must lie in [0, 1.5] (returns are normalized to [0, 1))",
                self.target_return
            ));
        }
        use crate::limits::{at_most, BATCH, DEPTH, DIFFUSION_STEPS, SEQUENCE, WIDTH};
        at_most("horizon", self.horizon, SEQUENCE)?;
        at_most("diffusion_steps", self.diffusion_steps, DIFFUSION_STEPS)?;
        at_most("batch_size", self.batch_size, BATCH)?;
        at_most("invdyn.hidden", self.invdyn.hidden.max(0) as usize, WIDTH)?;
        at_most("invdyn.layers", self.invdyn.layers, DEPTH)?;
        if self.history < 1 {
            return bad("history C must be at least 1".into());
        }
        if self.horizon < self.history + 1 {
            return bad(format!(
                "horizon shorter than the history: H = {} must be at least C + 1 = {}",
                self.horizon,
                self.history + 1
            ));
        }
        self.unet.validate()?;
        match self.backbone {
            Backbone::Unet => self.unet.check_horizon(self.horizon as i64)?,
            Backbone::Transformer => self.transformer.clone().unwrap_or_default().validate()?,
        }
        self.sampler.validate()?;
        if self.diffusion_steps < 1 {
            return bad("diffusion steps K must be at least 1".into());
        }
        if let Some(w) = self.sampler.warm_start {
            if w.k0 >= self.diffusion_steps {
                return bad(format!(
                    "warm start k0 = {} must be below the diffusion steps K = {}",
                    w.k0, self.diffusion_steps
                ));
            }
        }
        if !(self.next_state_weight.is_finite() && self.next_state_weight > 0.0) {
            return bad(format!(
                "next_state_weight {} must be a positive number",
                self.next_state_weight
            ));
        }
        for (name, sigma) in [
            ("history_noise", self.history_noise),
            ("inverse_noise", self.inverse_noise),
        ] {
            if !(sigma.is_finite() && sigma >= 0.0) {
                return bad(format!("{name} {sigma} must be a number ≥ 0"));
            }
        }
        if self.history_noise > 0.0 && self.plan_space != PlanSpace::States {
            return bad(
                "history_noise needs plan_space = \"states\" (the noise is on states, not steps)"
                    .into(),
            );
        }
        if !(self.action_weight.is_finite() && self.action_weight > 0.0) {
            return bad(format!(
                "action_weight {} must be a positive number",
                self.action_weight
            ));
        }
        if self.plan_actions && (self.coarse.is_some() || self.plan_space != PlanSpace::States) {
            return bad(
                "plan_actions plans one level of states and actions: remove [coarse] and \
                 plan_space"
                    .into(),
            );
        }
        if !(0.0..=1.0).contains(&self.start_share) {
            return bad(format!(
                "start_share {} must lie in [0, 1]",
                self.start_share
            ));
        }
        if self.batch_size < 1 || !self.lr.is_finite() || self.lr <= 0.0 {
            return bad(format!(
                "batch size {} and learning rate {} must be positive",
                self.batch_size, self.lr
            ));
        }
        if !(0.0..=1.0).contains(&self.ema_decay) || self.ema_every < 1 {
            return bad(format!(
                "EMA decay {} must lie in [0, 1] and ema_every {} be ≥ 1",
                self.ema_decay, self.ema_every
            ));
        }
        if let Some(c) = self.grad_clip {
            if !c.is_finite() || c <= 0.0 {
                return bad(format!("grad_clip {c} must be positive"));
            }
        }
        if self.invdyn.layers < 1 || self.invdyn.hidden < 1 {
            return bad("inverse dynamics layers and hidden must be positive".into());
        }
        if let Some(k) = &self.coarse {
            if self.plan_space == PlanSpace::Differences {
                return bad(
                    "plan_space = \"differences\" plans one level: remove [coarse] or plan \
                     states"
                        .into(),
                );
            }
            at_most("coarse.tokens", k.tokens, SEQUENCE)?;
            at_most("coarse.stride", k.stride, SEQUENCE)?;
            if k.stride < 2 || k.tokens < 2 {
                return bad(format!(
                    "coarse.stride {} and coarse.tokens {} must be at least 2",
                    k.stride, k.tokens
                ));
            }
            if self.horizon < self.history + k.stride {
                return bad(format!(
                    "with a coarse level the horizon H = {} must be at least C + coarse.stride \
                     = {} (the fine plan reaches the coarse plan's next state)",
                    self.horizon,
                    self.history + k.stride
                ));
            }
            at_most("the coarse plan's span", k.tokens * k.stride, SEQUENCE)?;
            k.unet
                .validate()
                .map_err(|e| NnError::Invalid(format!("coarse.{e}")))?;
            let conditioned = match k.backbone {
                Backbone::Unet => {
                    k.unet
                        .check_horizon(k.tokens as i64)
                        .map_err(|e| NnError::Invalid(format!("coarse.{e} (coarse.tokens)")))?;
                    k.unet.returns_condition
                }
                Backbone::Transformer => {
                    let t = k.transformer.clone().unwrap_or_default();
                    t.validate()
                        .map_err(|e| NnError::Invalid(format!("coarse.{e}")))?;
                    t.returns_condition
                }
            };
            if self.sampler.guidance != Guidance::Plain && !conditioned {
                return bad(format!(
                    "classifier-free guidance needs coarse.{}.returns_condition",
                    if k.backbone.is_unet() {
                        "unet"
                    } else {
                        "transformer"
                    }
                ));
            }
        }
        Ok(())
    }

    /// Length of the plans the agent sees: H, or with a coarse level C + (tokens − 1)·stride.
    pub fn plan_length(&self) -> usize {
        match &self.coarse {
            Some(k) => self.history + (k.tokens - 1) * k.stride,
            None => self.horizon,
        }
    }
}

/// What a trained model needs beyond its config: dims, the fitted normalizer and the return
/// scale (saved as `model.json` beside the weights).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelMeta {
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// State normalizer fitted on the dataset's observations.
    pub normalizer: Normalizer,
    /// R(τ) = return-to-go / return_scale ∈ [0, 1) on the dataset.
    pub return_scale: f64,
    /// Training steps done when saved.
    pub step: usize,
    /// The step statistics of a `plan_space = "differences"` model (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub differences: Option<StepStats>,
}

/// One training batch: state windows with returns and history lengths, and transition pairs.
#[derive(Debug)]
pub struct SequenceBatch {
    /// Normalized windows [B, H, obs].
    pub states: Tensor,
    /// R(τ): [B, 1].
    pub returns: Tensor,
    /// States conditioned (inpainted, loss weight 0) per window: [B] int64 in 1..=C.
    pub history: Tensor,
    /// Inverse dynamics pairs: s_t, s_{t+1} normalized [B, obs], a_t [B, act].
    pub s: Tensor,
    pub s_next: Tensor,
    pub a: Tensor,
    /// With a coarse level: its windows [B, tokens, obs] (normalized) and their R(τ) [B, 1].
    pub coarse: Option<(Tensor, Tensor)>,
    /// With `plan_actions`: the windows' actions [B, H, act] (raw).
    pub actions: Option<Tensor>,
}

/// A dataset ready for training: windows, normalized states on the device, transition pairs.
pub struct TrainData {
    pub seq: SequenceData,
    /// Normalized observations [N, obs].
    obs: Tensor,
    /// Actions [N, act].
    act: Tensor,
    /// Rows i whose next row i + 1 is in the same episode.
    pairs: Vec<i64>,
    /// The windows that begin in their episode's first H steps, and the share of a batch drawn
    /// from them.
    starts: Vec<usize>,
    start_share: f64,
    /// (stride, tokens) of the coarse level.
    coarse: Option<(usize, usize)>,
    /// Windows carry their actions (`plan_actions`).
    actions: bool,
}

impl TrainData {
    /// Cuts `ds` into windows of the config's horizon and normalizes its states.
    pub fn new(
        ds: &Dataset,
        cfg: &D3dConfig,
        normalizer: &Normalizer,
        device: Device,
    ) -> Result<Self, NnError> {
        let seq = SequenceData::new(ds, cfg.horizon, &cfg.returns);
        if seq.windows.is_empty() {
            return Err(NnError::Invalid("dataset: no transitions".into()));
        }
        let pairs: Vec<i64> = seq
            .episodes
            .iter()
            .flat_map(|e| (e.start..e.end.saturating_sub(1)).map(|i| i as i64))
            .collect();
        if pairs.is_empty() {
            return Err(NnError::Invalid(
                "dataset: no episode has two steps (the inverse dynamics needs (s, a, s') pairs)"
                    .into(),
            ));
        }
        let norm: Vec<f32> = ds
            .observations
            .iter()
            .enumerate()
            .map(|(i, x)| normalizer.normalize_one(i % ds.obs_dim, f64::from(*x)) as f32)
            .collect();
        let n = ds.len() as i64;
        let obs = Tensor::from_slice(&norm)
            .reshape([n, ds.obs_dim as i64])
            .to_device(device);
        let act = Tensor::from_slice(&ds.actions)
            .reshape([n, ds.act_dim as i64])
            .to_device(device);
        let starts: Vec<usize> = (0..seq.windows.len())
            .filter(|&w| seq.windows[w].1 < cfg.horizon)
            .collect();
        Ok(Self {
            seq,
            obs,
            act,
            pairs,
            starts,
            start_share: cfg.start_share,
            coarse: cfg.coarse.as_ref().map(|k| (k.stride, k.tokens)),
            actions: cfg.plan_actions,
        })
    }

    /// A window index: with `start_share`, with that probability one of the episode starts.
    fn draw_window(&self, rng: &mut ChaCha8Rng) -> usize {
        if self.start_share > 0.0 && !self.starts.is_empty() && rng.random_bool(self.start_share) {
            self.starts[rng.random_range(0..self.starts.len())]
        } else {
            rng.random_range(0..self.seq.windows.len())
        }
    }

    /// `batch` windows (uniform over all window starts; with the config's `start_share`, each
    /// window with that probability one that begins in its episode's first H steps) and `batch`
    /// transition pairs, with the conditioned history length c ~ U{1..=history} per window.
    /// With start_share 0 no extra number is drawn: the stream is the one from before the key.
    pub fn sample(&self, rng: &mut ChaCha8Rng, batch: usize, history: usize) -> SequenceBatch {
        let h = self.seq.horizon as i64;
        let dev = self.obs.device();
        let mut rows = Vec::with_capacity(batch * self.seq.horizon);
        let mut returns = Vec::with_capacity(batch);
        let mut lengths = Vec::with_capacity(batch);
        for _ in 0..batch {
            let w = self.draw_window(rng);
            rows.extend(self.seq.window_rows(w).into_iter().map(|r| r as i64));
            returns.push(self.seq.window_return(w) as f32);
            lengths.push(rng.random_range(1..=history) as i64);
        }
        let pair_rows: Vec<i64> = (0..batch)
            .map(|_| self.pairs[rng.random_range(0..self.pairs.len())])
            .collect();
        let b = batch as i64;
        let obs_dim = self.obs.size()[1];
        // drawn after everything else, so a one-level run's stream is unchanged
        let coarse = self.coarse.map(|(stride, tokens)| {
            let mut rows = Vec::with_capacity(batch * tokens);
            let mut returns = Vec::with_capacity(batch);
            for _ in 0..batch {
                let w = self.draw_window(rng);
                rows.extend(
                    self.seq
                        .strided_rows(w, tokens, stride)
                        .into_iter()
                        .map(|r| r as i64),
                );
                returns.push(self.seq.window_return(w) as f32);
            }
            let idx = Tensor::from_slice(&rows).to_device(dev);
            (
                self.obs
                    .index_select(0, &idx)
                    .reshape([b, tokens as i64, obs_dim]),
                Tensor::from_slice(&returns).reshape([b, 1]).to_device(dev),
            )
        });
        let idx = Tensor::from_slice(&rows).to_device(dev);
        let pidx = Tensor::from_slice(&pair_rows).to_device(dev);
        let act_dim = self.act.size()[1];
        SequenceBatch {
            coarse,
            actions: self
                .actions
                .then(|| self.act.index_select(0, &idx).reshape([b, h, act_dim])),
            states: self.obs.index_select(0, &idx).reshape([b, h, obs_dim]),
            returns: Tensor::from_slice(&returns).reshape([b, 1]).to_device(dev),
            history: Tensor::from_slice(&lengths).to_device(dev),
            s: self.obs.index_select(0, &pidx),
            s_next: self.obs.index_select(0, &(&pidx + 1)),
            a: self.act.index_select(0, &pidx),
        }
    }
}

/// The loss terms of one step (eq. (8)).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Losses {
    pub diffusion: f64,
    pub inverse: f64,
    /// The coarse level's diffusion loss (0 without one).
    pub coarse: f64,
}

/// The D3D networks with their EMA copy, optimizer, schedule, normalizer and return scale.
pub struct D3dModel {
    pub cfg: D3dConfig,
    pub meta: ModelMeta,
    vs: VarStore,
    unet: Denoiser,
    inv: InverseDynamics,
    ema_vs: VarStore,
    ema_unet: Denoiser,
    ema_inv: InverseDynamics,
    /// The coarse level's noise model and its EMA copy.
    coarse: Option<(Denoiser, Denoiser)>,
    /// With `plan_space = "differences"`: the step mean, std and clip bound, [1, 1, obs] each.
    steps: Option<(Tensor, Tensor, Tensor)>,
    opt: Adam,
    schedule: BetaSchedule,
}

/// File names inside a run folder.
/// The `algo` tag of a D3D run folder's `config.toml`.
pub const ALGO: &str = "d3d";
pub const MODEL_FILE: &str = "model.safetensors";
pub const META_FILE: &str = "model.json";
pub const OPTIM_FILE: &str = "optim.safetensors";
pub const CONFIG_FILE: &str = "config.toml";

impl D3dModel {
    /// Fresh networks (seeded by `cfg.seed`) for the dims and normalizer of `meta`.
    pub fn new(cfg: &D3dConfig, meta: ModelMeta, device: Device) -> Result<Self, NnError> {
        cfg.validate()?;
        if meta.normalizer.dim() != meta.obs_dim {
            return Err(NnError::Invalid(format!(
                "model: normalizer of {} dims for {} observation dims",
                meta.normalizer.dim(),
                meta.obs_dim
            )));
        }
        let steps = match (cfg.plan_space, &meta.differences) {
            (PlanSpace::States, _) => None,
            (PlanSpace::Differences, Some(st))
                if [&st.mean, &st.std, &st.max]
                    .iter()
                    .all(|v| v.len() == meta.obs_dim) =>
            {
                let t = |v: &[f64]| {
                    Tensor::from_slice(&v.iter().map(|x| *x as f32).collect::<Vec<f32>>())
                        .view([1, 1, meta.obs_dim as i64])
                        .to_device(device)
                };
                Some((t(&st.mean), t(&st.std), t(&st.max)))
            }
            (PlanSpace::Differences, _) => {
                return Err(NnError::Invalid(format!(
                    "model: plan_space = \"differences\" needs the step statistics of {} \
                     dims in its metadata",
                    meta.obs_dim
                )))
            }
        };
        tch::manual_seed(cfg.seed as i64);
        let (obs, act) = (meta.obs_dim as i64, meta.act_dim as i64);
        // the fine level's rows: the state, and with plan_actions the action beside it
        let width = if cfg.plan_actions { obs + act } else { obs };
        let vs = VarStore::new(device);
        // the fine level's parameters: `unet.*` or `transformer.*`
        let fine_net = |root: nn::Path| {
            let name = if cfg.backbone.is_unet() {
                "unet"
            } else {
                "transformer"
            };
            Denoiser::new(
                &(root / name),
                width,
                cfg.backbone,
                &cfg.unet,
                cfg.transformer.as_ref(),
            )
        };
        let unet = fine_net(vs.root())?;
        let inv = InverseDynamics::new(vs.root() / "inv", obs, act, &cfg.invdyn)?;
        let mut ema_vs = VarStore::new(device);
        let ema_unet = fine_net(ema_vs.root())?;
        let ema_inv = InverseDynamics::new(ema_vs.root() / "inv", obs, act, &cfg.invdyn)?;
        // built after the fine networks, so a one-level model's weights are unchanged
        let coarse_net = |root: nn::Path, k: &CoarseConfig| {
            Denoiser::new(
                &(root / "coarse"),
                obs,
                k.backbone,
                &k.unet,
                k.transformer.as_ref(),
            )
        };
        let coarse = match &cfg.coarse {
            Some(k) => Some((coarse_net(vs.root(), k)?, coarse_net(ema_vs.root(), k)?)),
            None => None,
        };
        ema_vs.freeze();
        soft_update(&mut ema_vs, &vs, 1.0);
        let opt = Adam::new(&vs, |_, _| false);
        let schedule = BetaSchedule::cosine(cfg.diffusion_steps)?.to_device(device);
        Ok(Self {
            cfg: cfg.clone(),
            meta,
            vs,
            unet,
            inv,
            ema_vs,
            ema_unet,
            ema_inv,
            coarse,
            steps,
            opt,
            schedule,
        })
    }

    /// States [B, L, obs] (normalized) -> the sequence the noise model denoises (the same
    /// under `plan_space = "states"`; the first state and the standardized steps otherwise).
    pub fn encode(&self, x: &Tensor) -> Tensor {
        let Some((mean, std, _)) = &self.steps else {
            return x.shallow_clone();
        };
        let l = x.size()[1];
        let d = (x.narrow(1, 1, l - 1) - x.narrow(1, 0, l - 1) - mean) / std;
        Tensor::cat(&[&x.narrow(1, 0, 1), &d], 1)
    }

    /// The inverse of [`Self::encode`]: each state is the first one plus the steps before it.
    pub fn decode(&self, z: &Tensor) -> Tensor {
        let Some((mean, std, _)) = &self.steps else {
            return z.shallow_clone();
        };
        let l = z.size()[1];
        let first = z.narrow(1, 0, 1);
        let moved = (z.narrow(1, 1, l - 1) * std + mean).cumsum(1, Kind::Float);
        Tensor::cat(&[&first, &(&first + moved)], 1)
    }

    /// Trainable parameters: (noise models of every level, inverse dynamics).
    pub fn param_counts(&self) -> (usize, usize) {
        let mut unet = 0;
        let mut inv = 0;
        for (name, t) in self.vs.variables() {
            let n = t.numel();
            if name.starts_with("inv.") {
                inv += n;
            } else {
                unet += n;
            }
        }
        (unet, inv)
    }

    /// The normalizer and return scale of `ds` under `cfg` (the model's [`ModelMeta`]).
    pub fn fit_meta(ds: &Dataset, cfg: &D3dConfig) -> ModelMeta {
        let seq = SequenceData::new(ds, 1, &cfg.returns);
        let normalizer = Normalizer::fit(cfg.normalizer, &ds.observations, ds.obs_dim);
        let differences =
            (cfg.plan_space == PlanSpace::Differences).then(|| step_stats(ds, &seq, &normalizer));
        ModelMeta {
            env: cfg.env.clone(),
            obs_dim: ds.obs_dim,
            act_dim: ds.act_dim,
            normalizer,
            return_scale: seq.return_scale,
            step: 0,
            differences,
        }
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Training steps done.
    pub fn step(&self) -> usize {
        self.meta.step
    }

    /// One gradient step on L = ½ (‖ε − ε_θ(x_k, (1−β)R, k)‖² + ‖a − f_φ(s, s')‖²), the first
    /// b.history states of each window inpainted with loss weight 0; then the EMA update (every
    /// `ema_every` steps: a copy before `ema_start`, Polyak averaging after).
    pub fn train_step(&mut self, b: &SequenceBatch) -> Result<Losses, NnError> {
        let c = self.cfg.history as i64;
        let h = self.cfg.horizon as i64;
        let bsz = b.states.size()[0];
        let x0 = match (&b.actions, self.cfg.plan_actions) {
            (Some(a), true) => Tensor::cat(&[&b.states, a], 2),
            (None, false) => self.encode(&b.states),
            _ => {
                return Err(NnError::Invalid(
                    "a batch with window actions for a model that plans states only, or none \
                     for one that plans actions"
                        .into(),
                ))
            }
        };
        let history = x0.narrow(1, 0, c);
        let history = if self.cfg.history_noise > 0.0 {
            noised_history(&history, &b.history, self.cfg.history_noise)
        } else {
            history
        };
        let inpaint =
            Inpaint::prefix(&history, &b.history, h)?.with_next_weight(self.cfg.next_state_weight);
        let inpaint = if self.cfg.plan_actions {
            inpaint.states_only(self.meta.obs_dim as i64, self.cfg.action_weight)?
        } else {
            inpaint
        };
        let inpaint = match &self.cfg.coarse {
            // the fine plan's end point: the state `stride` steps after the current one
            Some(k) => {
                let pos = &b.history - 1 + k.stride as i64;
                let goal = states_at(&b.states, &pos.unsqueeze(1)).squeeze_dim(1);
                inpaint.with_goal(&goal, &pos)?
            }
            None => inpaint,
        };
        let t = self.schedule.sample_t(bsz);
        let diffusion = {
            let unet = &self.unet;
            let r = &b.returns;
            let model = |x: &Tensor, t: &Tensor| unet.forward(x, t, Some(r), false, true);
            self.schedule
                .p_losses(&model, self.cfg.prediction, &x0, &t, Some(&inpaint))
        };
        let coarse = match (&self.coarse, &b.coarse) {
            (Some((unet, _)), Some((states, r))) => {
                let n = states.size()[0];
                let first = Inpaint::first_state(&states.select(1, 0), states.size()[1])?;
                let t = self.schedule.sample_t(n);
                let model = |x: &Tensor, t: &Tensor| unet.forward(x, t, Some(r), false, true);
                Some(
                    self.schedule
                        .p_losses(&model, self.cfg.prediction, states, &t, Some(&first)),
                )
            }
            (None, None) => None,
            _ => {
                return Err(NnError::Invalid(
                    "a coarse batch for a one-level model, or none for a two-level one".into(),
                ))
            }
        };
        // drawn after the diffusion terms, so their noise is that of a run without it
        let inverse = if self.cfg.inverse_noise > 0.0 {
            let noised = &b.s_next + b.s_next.randn_like() * self.cfg.inverse_noise;
            self.inv.loss(&b.s, &noised, &b.a)
        } else {
            self.inv.loss(&b.s, &b.s_next, &b.a)
        };
        let loss = match &coarse {
            Some(c) => (&diffusion + c + &inverse) * 0.5,
            None => (&diffusion + &inverse) * 0.5,
        };
        self.opt.zero_grad();
        loss.backward();
        self.opt.step(self.cfg.lr, 0.0, self.cfg.grad_clip);
        self.meta.step += 1;
        if self.meta.step.is_multiple_of(self.cfg.ema_every) {
            let tau = if self.meta.step < self.cfg.ema_start {
                1.0
            } else {
                1.0 - self.cfg.ema_decay
            };
            soft_update(&mut self.ema_vs, &self.vs, tau);
        }
        let losses = Losses {
            diffusion: diffusion.double_value(&[]),
            inverse: inverse.double_value(&[]),
            coarse: coarse.map_or(0.0, |c| c.double_value(&[])),
        };
        if !losses.diffusion.is_finite()
            || !losses.inverse.is_finite()
            || !losses.coarse.is_finite()
        {
            return Err(NnError::Invalid(format!(
                "training diverged at step {}: loss {losses:?}",
                self.meta.step
            )));
        }
        Ok(losses)
    }

    /// Draws plans in the normalized space with the EMA networks, conditioned on `returns`.
    /// history: [N, C, obs] normalized (rows past each length ignored), lengths: [N] int64 in
    /// 1..=C, returns: [N, 1] -> [N, L, obs] with L the config's [`D3dConfig::plan_length`].
    /// `seed` seeds libtorch's generator first. With `warm` ([N, L, obs] normalized: the
    /// previous plans moved to these positions) and the config's `sampler.warm_start`, sampling
    /// starts from `warm` noised to its k0; without either, from noise. With a coarse level the
    /// coarse plan is drawn first and sets the fine plan's end point (see [`CoarseConfig`]).
    /// With `plan_actions` the rows are [s, a] (obs + act wide; `warm` too), the history fixing
    /// the states only.
    pub fn sample_normalized(
        &self,
        history: &Tensor,
        lengths: &Tensor,
        returns: &Tensor,
        warm: Option<&Tensor>,
        seed: Option<i64>,
    ) -> Result<Tensor, NnError> {
        let n = history.size()[0];
        let h = self.cfg.horizon as i64;
        let obs = self.meta.obs_dim as i64;
        if self.cfg.plan_actions {
            let act = self.meta.act_dim as i64;
            let [_, c, _] = history.size()[..] else {
                return Err(NnError::Invalid(format!(
                    "history {:?} must be [N, C, obs]",
                    history.size()
                )));
            };
            let blank = Tensor::zeros([n, c, act], (history.kind(), history.device()));
            let rows = Tensor::cat(&[history, &blank], 2);
            let inpaint = Inpaint::prefix(&rows, lengths, h)?.states_only(obs, 1.0)?;
            let shape = [n, h, obs + act];
            return self.sample_level(&self.ema_unet, &inpaint, shape, returns, warm, seed);
        }
        let inpaint = Inpaint::prefix(history, lengths, h)?;
        if self.steps.is_some() {
            // in the space of steps: the history and the warm plan encoded, the plan summed
            let steps = Inpaint::prefix(&self.encode(history), lengths, h)?;
            let warm = warm.map(|w| self.encode(w));
            let z = self.sample_level(
                &self.ema_unet,
                &steps,
                [n, h, obs],
                returns,
                warm.as_ref(),
                seed,
            )?;
            let x = self.decode(&z);
            let x = if self.cfg.sampler.clip_denoised {
                x.clamp(-1.0, 1.0)
            } else {
                x
            };
            return Ok(inpaint.apply(&x));
        }
        let (Some(k), Some((_, coarse_unet))) = (&self.cfg.coarse, &self.coarse) else {
            return self.sample_level(&self.ema_unet, &inpaint, [n, h, obs], returns, warm, seed);
        };
        let dev = history.device();
        let (stride, tokens) = (k.stride as i64, k.tokens as i64);
        let len = self.cfg.plan_length() as i64;
        let lengths = lengths.to_device(dev).to_kind(Kind::Int64);
        let cur = &lengths - 1;
        if let Some(w) = warm {
            if w.size() != [n, len, obs] {
                return Err(NnError::Invalid(format!(
                    "warm plans of shape {:?}, expected [{n}, {len}, {obs}]",
                    w.size()
                )));
            }
        }
        // the coarse level, from the current state: tokens at cur, cur + stride, ...
        let steps = Tensor::arange(tokens, (Kind::Int64, dev)).unsqueeze(0) * stride;
        let coarse_pos = (cur.unsqueeze(1) + steps).clamp_max(len - 1);
        let current = states_at(history, &cur.unsqueeze(1)).squeeze_dim(1);
        let first = Inpaint::first_state(&current, tokens)?;
        let coarse_warm = warm.map(|w| states_at(w, &coarse_pos));
        let coarse = self.sample_level(
            coarse_unet,
            &first,
            [n, tokens, obs],
            returns,
            coarse_warm.as_ref(),
            seed,
        )?;
        // the fine level, from the history to the coarse plan's next state
        let goal_pos = &cur + stride;
        let inpaint = inpaint.with_goal(&coarse.select(1, 1), &goal_pos)?;
        let fine_warm = warm.map(|w| w.narrow(1, 0, h));
        let fine = self.sample_level(
            &self.ema_unet,
            &inpaint,
            [n, h, obs],
            returns,
            fine_warm.as_ref(),
            None,
        )?;
        // the plan: the fine states up to the end point, then the coarse plan interpolated
        let pos = Tensor::arange(len, (Kind::Float, dev)).unsqueeze(0);
        let rel = ((&pos - cur.unsqueeze(1).to_kind(Kind::Float)) / stride as f64)
            .clamp(0.0, (tokens - 1) as f64);
        let i0 = rel.floor().clamp_max((tokens - 2) as f64);
        let frac = (&rel - &i0).unsqueeze(-1);
        let i0 = i0.to_kind(Kind::Int64);
        let interp =
            states_at(&coarse, &i0) * (1.0 - &frac) + states_at(&coarse, &(&i0 + 1)) * &frac;
        let fine_pos = Tensor::arange(len, (Kind::Int64, dev))
            .unsqueeze(0)
            .clamp_max(h - 1)
            .expand([n, len], false);
        let use_fine = pos.le_tensor(&goal_pos.unsqueeze(1).to_kind(Kind::Float));
        Ok(states_at(&fine, &fine_pos).where_self(&use_fine.unsqueeze(-1), &interp))
    }

    /// One level's sampling with `unet` (EMA) under `inpaint`, guided as the config says.
    fn sample_level(
        &self,
        unet: &Denoiser,
        inpaint: &Inpaint,
        shape: [i64; 3],
        returns: &Tensor,
        warm: Option<&Tensor>,
        seed: Option<i64>,
    ) -> Result<Tensor, NnError> {
        let mut sampler = self.cfg.sampler.clone();
        let warm_start = match (warm, self.cfg.sampler.warm_start) {
            (Some(plan), Some(w)) => {
                sampler.sampler = w.sampler(&sampler.sampler);
                Some(WarmStart { plan, k0: w.k0 })
            }
            _ => None,
        };
        let opts = SampleOpts {
            inpaint: Some(inpaint),
            warm_start,
            seed,
            prediction: self.cfg.prediction,
            // steps are bounded by the data's largest, not by the states' ±1
            clip_bound: self.steps.as_ref().map(|(_, _, max)| max),
            ..SampleOpts::new(shape)
        };
        tch::no_grad(|| match sampler.guidance {
            Guidance::Cfg { .. } => {
                let eps = unet.guided_eps(returns);
                self.schedule.sample(&eps, &sampler, &opts)
            }
            Guidance::Plain => {
                let eps = |x: &Tensor, t: &Tensor| unet.forward(x, t, Some(returns), false, false);
                self.schedule.sample(&eps, &sampler, &opts)
            }
        })
    }

    /// f_φ (EMA) on normalized states: s, s_next [N, obs] -> [N, act]
    pub fn inverse_normalized(&self, s: &Tensor, s_next: &Tensor) -> Tensor {
        tch::no_grad(|| self.ema_inv.act(s, s_next))
    }

    /// f_φ (trained weights, not the EMA) on normalized states: s, s_next [N, obs] -> [N, act]
    pub fn inverse_raw(&self, s: &Tensor, s_next: &Tensor) -> Tensor {
        tch::no_grad(|| self.inv.act(s, s_next))
    }

    /// Writes `model.safetensors` (weights `model.*`, EMA `ema.*`), `optim.safetensors` (Adam
    /// moments) and `model.json` (meta) into `dir`, each atomically (a training run commits
    /// them together with its resume state: [`checkpoint::commit`]).
    pub fn save(&self, dir: &Path) -> Result<(), NnError> {
        checkpoint::save(
            &dir.join(MODEL_FILE),
            &[("model", &self.vs), ("ema", &self.ema_vs)],
        )?;
        checkpoint::write_tensors(&dir.join(OPTIM_FILE), &self.opt.named())?;
        let meta = dir.join(META_FILE);
        let text = serde_json::to_string(&self.meta).map_err(|e| NnError::file(&meta, e))?;
        d3d_core::fsx::write_atomic(&meta, text.as_bytes()).map_err(|e| NnError::file(&meta, e))?;
        Ok(())
    }

    /// Rebuilds a saved model from its run folder: `config.toml`, `model.json`,
    /// `model.safetensors` (and the optimizer moments when `with_optimizer`).
    pub fn load(dir: &Path, device: Device, with_optimizer: bool) -> Result<Self, NnError> {
        let cfg = read_config(dir)?;
        let meta_path = checkpoint::file(dir, META_FILE);
        let text = std::fs::read_to_string(&meta_path)
            .map_err(|e| NnError::file(&meta_path, format!("cannot read ({e})")))?;
        let meta: ModelMeta = serde_json::from_str(&text)
            .map_err(|e| NnError::file(&meta_path, format!("bad model metadata ({e})")))?;
        let step = meta.step;
        let mut m = Self::new(&cfg, meta, device)?;
        checkpoint::load(
            &checkpoint::file(dir, MODEL_FILE),
            &mut [("model", &mut m.vs), ("ema", &mut m.ema_vs)],
        )?;
        if with_optimizer {
            m.opt.load(&checkpoint::file(dir, OPTIM_FILE), step)?;
        }
        Ok(m)
    }
}

/// Mean and std of s_{k+1} − s_k per dimension over consecutive normalized states of `ds`'s
/// episodes (std at least [`MIN_STEP_STD`]), and the largest standardized step. One pass, each
/// state normalized once; the largest |step − mean| is at the smallest or the largest step.
fn step_stats(ds: &Dataset, seq: &SequenceData, normalizer: &Normalizer) -> StepStats {
    let d = ds.obs_dim;
    let row = |i: usize| -> Vec<f64> {
        (0..d)
            .map(|j| normalizer.normalize_one(j, f64::from(ds.observation(i)[j])))
            .collect()
    };
    let (mut sum, mut sq, mut n) = (vec![0.0; d], vec![0.0; d], 0usize);
    let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
    for e in seq.episodes.iter().filter(|e| e.end >= e.start + 2) {
        let mut prev = row(e.start);
        for i in e.start + 1..e.end {
            let cur = row(i);
            for j in 0..d {
                let step = cur[j] - prev[j];
                sum[j] += step;
                sq[j] += step * step;
                lo[j] = lo[j].min(step);
                hi[j] = hi[j].max(step);
            }
            n += 1;
            prev = cur;
        }
    }
    let count = n.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / count).collect();
    let std: Vec<f64> = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| (q / count - m * m).max(0.0).sqrt().max(MIN_STEP_STD))
        .collect();
    let max = (0..d)
        .map(|j| {
            if n == 0 {
                0.0
            } else {
                ((hi[j] - mean[j]) / std[j])
                    .abs()
                    .max(((lo[j] - mean[j]) / std[j]).abs())
            }
        })
        .collect();
    StepStats { mean, std, max }
}

/// `history` [B, C, obs] with N(0, σ²) noise on each row's states before its current one (the
/// positions below `lengths` − 1); the current state and the padding unchanged.
pub fn noised_history(history: &Tensor, lengths: &Tensor, sigma: f64) -> Tensor {
    let c = history.size()[1];
    let pos = Tensor::arange(c, (Kind::Int64, history.device())).unsqueeze(0);
    let before = pos
        .lt_tensor(&(lengths - 1).unsqueeze(1))
        .unsqueeze(-1)
        .to_kind(history.kind());
    history + history.randn_like() * before * sigma
}

/// The states of each sequence at its own positions: x [B, H, obs], pos [B, M] int64 ->
/// [B, M, obs] with row b, m = x[b, pos[b, m]].
fn states_at(x: &Tensor, pos: &Tensor) -> Tensor {
    let (b, m, obs) = (x.size()[0], pos.size()[1], x.size()[2]);
    x.gather(1, &pos.unsqueeze(-1).expand([b, m, obs], false), false)
}

/// Reads and validates a run folder's `config.toml`.
pub fn read_config(dir: &Path) -> Result<D3dConfig, NnError> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| NnError::file(&path, format!("cannot read ({e})")))?;
    let cfg: D3dConfig = crate::run::parse_config(&text)
        .map_err(|e| NnError::file(&path, format!("not a D3D config ({e})")))?;
    cfg.validate()?;
    Ok(cfg)
}

/// PREDICT and f_φ of Algorithm 1 on a trained model, batched over envs.
pub struct DiffusionPlanner {
    pub model: D3dModel,
    /// R(τ) every plan is conditioned on (normalized, in [0, 1.5]).
    pub target_return: f64,
    /// Clamp actions to these bounds (the env's), when set.
    pub action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    /// States inpainted at most (1..=C; the config's C unless [`Self::with_history`] set it).
    history: usize,
    /// With `plan_actions`: the actions of the last `plan_warm` call's plans (clamped to
    /// `action_bounds`), until [`Planner::take_actions`] takes them.
    actions: Option<Vec<Vec<Vec<f32>>>>,
}

fn planner_err(e: impl std::fmt::Display) -> EnvError {
    EnvError::Invalid(format!("d3d planner: {e}"))
}

impl DiffusionPlanner {
    /// A planner on `model` with its config's target return.
    pub fn new(model: D3dModel) -> Self {
        let target_return = model.cfg.target_return;
        let history = model.cfg.history;
        Self {
            model,
            target_return,
            action_bounds: None,
            history,
            actions: None,
        }
    }

    /// Inpaints at most `c` states (the current one and c − 1 before it) instead of the
    /// config's C. Training draws each window's history length from 1..=C, so any c in that
    /// range is one the model has seen (errors outside it).
    pub fn with_history(mut self, c: usize) -> Result<Self, NnError> {
        let max = self.model.cfg.history;
        if !(1..=max).contains(&c) {
            return Err(NnError::Invalid(format!(
                "history {c} must lie in 1..={max} (the run's C: training saw lengths 1..={max})"
            )));
        }
        self.history = c;
        Ok(self)
    }

    /// Overrides the target return (errors outside [0, 1.5]).
    pub fn with_target_return(mut self, r: f64) -> Result<Self, NnError> {
        if !(0.0..=1.5).contains(&r) {
            return Err(NnError::Invalid(format!(
                "target return {r} must lie in [0, 1.5] (returns are normalized to [0, 1))"
            )));
        }
        self.target_return = r;
        Ok(self)
    }

    fn normalized(&self, states: &[&Vec<f64>]) -> Result<Tensor, EnvError> {
        self.normalized_rows(states, 0)
    }

    /// Rows of a state and `extra` trailing entries (a planned action, kept raw) -> [N, obs +
    /// extra] with the state normalized.
    fn normalized_rows(&self, rows: &[&Vec<f64>], extra: usize) -> Result<Tensor, EnvError> {
        let d = self.model.meta.obs_dim;
        let w = d + extra;
        let mut flat = Vec::with_capacity(rows.len() * w);
        for s in rows {
            if s.len() != w {
                return Err(EnvError::Dimension {
                    what: "d3d planner state".into(),
                    expected: w,
                    got: s.len(),
                });
            }
            flat.extend(s.iter().enumerate().map(|(j, x)| {
                if j < d {
                    self.model.meta.normalizer.normalize_one(j, *x) as f32
                } else {
                    *x as f32
                }
            }));
        }
        Ok(Tensor::from_slice(&flat)
            .reshape([rows.len() as i64, w as i64])
            .to_device(self.model.device()))
    }

    /// An action clamped to `action_bounds` where set.
    fn bounded(&self, row: &[f32]) -> Vec<f32> {
        match &self.action_bounds {
            Some((lo, hi)) => row
                .iter()
                .zip(lo.iter().zip(hi))
                .map(|(x, (l, u))| x.clamp(*l, *u))
                .collect(),
            None => row.to_vec(),
        }
    }
}

impl Planner for DiffusionPlanner {
    fn horizon(&self) -> usize {
        self.model.cfg.plan_length()
    }

    fn history(&self) -> usize {
        self.history
    }

    fn plan(&mut self, hist: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        self.plan_warm(hist, &vec![None; hist.len()])
    }

    /// Warm-starts (with the config's `sampler.warm_start`) when every entry has a hint; a
    /// batch with an episode's first plan in it starts from noise. With `plan_actions` a hint's
    /// rows carry the previous plan's action after its state (as [`D3dAgent`] passes them),
    /// and the plans' actions wait for [`Planner::take_actions`].
    ///
    /// [`D3dAgent`]: d3d_core::planning::D3dAgent
    fn plan_warm(
        &mut self,
        hist: &[Vec<Vec<f64>>],
        warm: &[Option<Vec<Vec<f64>>>],
    ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        let (h, c, d) = (self.horizon(), self.history(), self.model.meta.obs_dim);
        let act = self.model.meta.act_dim;
        let extra = if self.model.cfg.plan_actions { act } else { 0 };
        self.actions = None;
        // the model's history tensor has C rows; a shorter history cap only shortens lengths
        let rows_c = self.model.cfg.history;
        let n = hist.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let pad = vec![0.0; d];
        let mut rows: Vec<&Vec<f64>> = Vec::with_capacity(n * rows_c);
        let mut lengths = Vec::with_capacity(n);
        for hs in hist {
            if hs.is_empty() || hs.len() > c {
                return Err(planner_err(format!(
                    "a history of {} states (expected 1..={c})",
                    hs.len()
                )));
            }
            rows.extend(hs.iter());
            rows.extend(std::iter::repeat_n(&pad, rows_c - hs.len()));
            lengths.push(hs.len() as i64);
        }
        let dev = self.model.device();
        let history = self
            .normalized(&rows)?
            .reshape([n as i64, rows_c as i64, d as i64]);
        let lengths = Tensor::from_slice(&lengths).to_device(dev);
        let returns = Tensor::full([n as i64, 1], self.target_return, (Kind::Float, dev));
        let warm = match self.model.cfg.sampler.warm_start {
            Some(_)
                if warm.len() == n
                    && warm
                        .iter()
                        .all(|w| w.as_ref().is_some_and(|p| p.len() == h)) =>
            {
                let rows: Vec<&Vec<f64>> = warm.iter().flatten().flatten().collect();
                Some(self.normalized_rows(&rows, extra)?.reshape([
                    n as i64,
                    h as i64,
                    (d + extra) as i64,
                ]))
            }
            _ => None,
        };
        // guidance doubles the rows
        let x = crate::with_threads_for(2 * n, || {
            self.model
                .sample_normalized(&history, &lengths, &returns, warm.as_ref(), None)
        })
        .map_err(planner_err)?;
        let flat: Vec<f32> =
            Vec::<f32>::try_from(x.to_device(Device::Cpu).flatten(0, -1)).map_err(planner_err)?;
        let w = d + extra;
        if extra > 0 {
            let actions = (0..n)
                .map(|i| {
                    (0..h)
                        .map(|k| self.bounded(&flat[(i * h + k) * w + d..(i * h + k + 1) * w]))
                        .collect()
                })
                .collect();
            self.actions = Some(actions);
        }
        let norm = &self.model.meta.normalizer;
        Ok(hist
            .iter()
            .enumerate()
            .map(|(i, hs)| {
                (0..h)
                    .map(|k| match hs.get(k) {
                        // the inpainted history, exactly as given
                        Some(s) => s.clone(),
                        None => (0..d)
                            .map(|j| norm.unnormalize_one(j, f64::from(flat[(i * h + k) * w + j])))
                            .collect(),
                    })
                    .collect()
            })
            .collect())
    }

    fn take_actions(&mut self) -> Option<Vec<Vec<Vec<f32>>>> {
        self.actions.take()
    }

    fn inverse(&mut self, pairs: &[(Vec<f64>, Vec<f64>)]) -> Result<Vec<Vec<f32>>, EnvError> {
        if pairs.is_empty() {
            return Ok(Vec::new());
        }
        let s = self.normalized(&pairs.iter().map(|p| &p.0).collect::<Vec<_>>())?;
        let s2 = self.normalized(&pairs.iter().map(|p| &p.1).collect::<Vec<_>>())?;
        let a = crate::with_threads_for(pairs.len(), || self.model.inverse_normalized(&s, &s2))
            .to_device(Device::Cpu);
        let act = self.model.meta.act_dim;
        let flat: Vec<f32> = Vec::<f32>::try_from(a.flatten(0, -1)).map_err(planner_err)?;
        Ok(flat.chunks(act).map(|row| self.bounded(row)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_bad_values_are_named() {
        for p in [Preset::Paper, Preset::Cpu, Preset::Tiny] {
            for env in ["Hopper-v4", "AdroitHandPen-v1", "AdroitHandDoor-v1"] {
                p.config(env).validate().expect("preset is valid");
            }
        }
        let mut c = Preset::Tiny.config("Hopper-v4");
        c.target_return = 2.0;
        assert!(c.validate().is_err());
        let mut c = Preset::Tiny.config("Hopper-v4");
        c.history = 8;
        let e = c.validate().expect_err("H = C");
        assert!(
            e.to_string().contains("horizon shorter than the history"),
            "{e}"
        );
        let mut c = Preset::Tiny.config("Hopper-v4");
        c.horizon = 9;
        assert!(c.validate().is_err());
    }

    #[test]
    fn config_round_trips_through_toml() {
        for p in [Preset::Paper, Preset::Cpu, Preset::Tiny] {
            let c = p.config("Hopper-v4");
            let text = toml::to_string(&c).expect("toml");
            let back: D3dConfig = toml::from_str(&text).expect("parse");
            assert_eq!(back, c);
        }
    }
}
