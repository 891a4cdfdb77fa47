//! RLRD: DC/AC, the delay-correcting actor-critic of Bouteiller et al. (ICLR 2021,
//! "Reinforcement Learning with Random Delays"; reference code `rmst/rlrd`, `dcac.py`,
//! `dcac_models.py`, `sac.py`), on the augmented state of [`d3d_core::delay`].
//!
//! - Networks (`dcac_models.Mlp`): a tanh-Gaussian actor and two state-value critics V(x), each
//!   2 × 256 ReLU over the augmented state encoded as [observation, the K buffered actions
//!   (newest first), one-hot α over K, one-hot κ over K]; PyTorch's default init, the actor's
//!   log-std layer U(−1e-3, 1e-3), log σ clamped to [−20, 2], log π with rlkit's ε = 1e-6.
//! - Update (`dcac.Agent.train`): a replayed sub-trajectory x₀ … x_K with the K rewards that
//!   arrived with x₁ … x_K. The actions it sent are resampled with the current policy, one
//!   state after another, each new action written into the following states' buffers. The
//!   backup is cut at n, the last step whose reward the first state's buffered actions still
//!   decide (n = i − 1 for the first i with α + β of x_{i+1} ≤ i, else K − 1), and bootstraps
//!   from the smaller target critic at x_{n+1} (resampled buffer). Critic loss: Σ MSE(V(x₀),
//!   target); actor loss: the same backup of −entropy · log π through the current critics (their
//!   weights fixed); one Adam on 0.2 · actor + 0.8 · critic loss; Polyak targets.
//! - [`Backup::Reference`] is `dcac.py`'s target exactly. For a sample cut below the batch's
//!   longest cut, its loop keeps the reward and −log π of step n + 1, so the target has one
//!   reward term more than the n-step backup; it also zeroes the bootstrap of every sample whose
//!   last state is terminal, wherever the cut is. [`Backup::NStep`] is the n-step backup as
//!   the paper writes it.
//! - Acting: sampled actions from the start (no uniform warm-up; updates begin after
//!   `start_steps`), the deterministic tanh(mean) at evaluation.
//!
//! A run folder holds `config.toml`, `metrics.jsonl`, `checkpoints.jsonl` with the evaluated
//! return of each `policy_<step>.safetensors`, and `state/` (networks, Adam moments, the
//! replay and the RNG) from which a killed run resumes; the episode in progress restarts.

use std::path::Path;
use std::time::Instant;

use d3d_core::delay::{to_bounds, Augmented, DelayConfig, DelayEnv, DropTracker, ObsDelay};
use d3d_core::{scores, Agent, DropConfig, DropModel, Env, EnvError, MeanCi};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
/// The checkpoint records of a run folder are TD3's ([`crate::online`]).
pub use crate::online::{read_checkpoints, CheckpointRecord};
pub use crate::training::TrainError;
use crate::training::{
    append_jsonl, run_err, soft_update, truncate_jsonl, write_atomic, ControlFlow,
};
use crate::NnError;

/// The `algo` tag of an RLRD run folder's `config.toml`.
pub const ALGO: &str = "rlrd";

/// Which value target the critic regresses on (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backup {
    Reference,
    NStep,
}

/// DC/AC hyper-parameters (the reference's `DcacTraining` defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RlrdConfig {
    /// Hidden widths of the actor and each critic.
    pub hidden: Vec<i64>,
    pub lr: f64,
    pub gamma: f64,
    /// Polyak averaging of the target critics.
    pub tau: f64,
    pub reward_scale: f64,
    /// Fixed entropy weight (no temperature tuning).
    pub entropy_scale: f64,
    /// Weight of the actor loss; the critic loss gets 1 − this.
    pub loss_alpha: f64,
    pub batch_size: usize,
    /// Environment steps before the first update.
    pub start_steps: usize,
    /// Replay capacity in steps.
    pub buffer_size: usize,
    pub backup: Backup,
}

impl Default for RlrdConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            reward_scale: 5.0,
            entropy_scale: 1.0,
            loss_alpha: 0.2,
            batch_size: 128,
            start_steps: 10_000,
            buffer_size: 1_000_000,
            backup: Backup::Reference,
        }
    }
}

/// What the agent is trained under.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DelaySettings {
    /// Frame drops at this rate (the D3D paper's protocol); 0: none.
    pub drop_rate: f64,
    /// The reference's uniform random observation delays instead of drops.
    pub random_obs_delays: bool,
    /// The largest observation delay: the cap on α under drops (the last received state stands
    /// past it), or the top of the random delays.
    pub max_obs_delay: usize,
    /// The largest extra action delay κ: the action delay is 1 + U{0, …, this}.
    pub max_act_delay: usize,
}

impl Default for DelaySettings {
    fn default() -> Self {
        Self {
            drop_rate: 0.0,
            random_obs_delays: false,
            max_obs_delay: 0,
            max_act_delay: 0,
        }
    }
}

/// Largest delay (in steps) a run may ask for.
pub const MAX_DELAY: usize = 64;

impl DelaySettings {
    /// The paper's protocol at drop rate μ: no delays at μ = 0, else α capped at 7 (the
    /// reference's observation delays are 0–7).
    pub fn paper(rate: f64) -> Self {
        Self {
            drop_rate: rate,
            random_obs_delays: false,
            max_obs_delay: if rate > 0.0 { 7 } else { 0 },
            max_act_delay: 0,
        }
    }

    /// The reference's RandomDelayEnv: observation delays 0–7, action delays 1–2, no drops.
    pub fn reference_random() -> Self {
        Self {
            drop_rate: 0.0,
            random_obs_delays: true,
            max_obs_delay: 7,
            max_act_delay: 1,
        }
    }

    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Invalid(m));
        if !(self.drop_rate.is_finite() && (0.0..1.0).contains(&self.drop_rate)) {
            return bad(format!(
                "delays.drop_rate = {}: must be in [0, 1)",
                self.drop_rate
            ));
        }
        if self.random_obs_delays && self.drop_rate > 0.0 {
            return bad(
                "delays: random_obs_delays and drop_rate > 0 are exclusive (drops are the \
                 paper's protocol, random delays the reference's)"
                    .into(),
            );
        }
        for (what, v) in [
            ("max_obs_delay", self.max_obs_delay),
            ("max_act_delay", self.max_act_delay),
        ] {
            if v > MAX_DELAY {
                return bad(format!(
                    "delays.{what} = {v}: more than d3d allows ({MAX_DELAY})"
                ));
            }
        }
        Ok(())
    }

    /// The env-side config, its drop and delay draws seeded by `seed`.
    pub fn delay_config(&self, seed: u64) -> DelayConfig {
        DelayConfig {
            obs: if self.random_obs_delays {
                ObsDelay::Uniform { min: 0 }
            } else {
                ObsDelay::Drops(DropConfig {
                    model: DropModel::bernoulli(self.drop_rate),
                    seed,
                })
            },
            sup_obs: self.max_obs_delay + 1,
            min_act: 0,
            sup_act: self.max_act_delay + 1,
            seed,
        }
    }

    /// K, the actions of the augmented state.
    pub fn buffer_len(&self) -> usize {
        self.max_obs_delay + self.max_act_delay + 1
    }
}

/// Everything that defines an RLRD run (its `config.toml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlrdRunConfig {
    pub env: String,
    pub use_contact_forces: Option<bool>,
    /// Total environment steps.
    pub steps: usize,
    pub seed: u64,
    /// Evaluate (deterministic policy, the run's own delays) every this many steps.
    pub eval_interval: usize,
    pub eval_episodes: usize,
    /// Save a policy and the resume state every this many steps.
    pub checkpoint_interval: usize,
    pub delays: DelaySettings,
    pub rlrd: RlrdConfig,
}

impl RlrdRunConfig {
    /// A new run of `preset` on `env` at drop rate `rate` (the paper's protocol): `paper` is the
    /// reference's 1M steps, `cpu` the same agent for 150k steps (≈ 1 h on one core under
    /// drops), `tiny` a 32-wide agent for 600 steps (tests).
    pub fn preset(preset: crate::Preset, env: &str, rate: f64) -> Self {
        use crate::Preset;
        let (steps, eval_interval, eval_episodes, checkpoint_interval) = match preset {
            Preset::Paper => (1_000_000, 5_000, 10, 50_000),
            Preset::Cpu => (150_000, 5_000, 10, 50_000),
            Preset::Tiny => (600, 300, 2, 300),
        };
        let rlrd = match preset {
            Preset::Paper | Preset::Cpu => RlrdConfig::default(),
            Preset::Tiny => RlrdConfig {
                hidden: vec![32, 32],
                batch_size: 16,
                start_steps: 200,
                buffer_size: 10_000,
                ..RlrdConfig::default()
            },
        };
        Self {
            env: env.to_string(),
            use_contact_forces: None,
            steps,
            seed: 0,
            eval_interval,
            eval_episodes,
            checkpoint_interval,
            delays: DelaySettings::paper(rate),
            rlrd,
        }
    }

    pub fn validate(&self) -> Result<(), NnError> {
        self.delays.validate()?;
        let c = &self.rlrd;
        let bad = |m: String| Err(NnError::Invalid(m));
        if c.hidden.is_empty() || c.hidden.iter().any(|h| *h < 1) {
            return bad(format!(
                "rlrd.hidden = {:?}: needs at least one positive width",
                c.hidden
            ));
        }
        for h in &c.hidden {
            crate::limits::at_most("rlrd.hidden", *h as usize, crate::limits::WIDTH)?;
        }
        crate::limits::at_most("rlrd.hidden layers", c.hidden.len(), crate::limits::DEPTH)?;
        if c.batch_size == 0 {
            return bad("rlrd.batch_size: must be at least 1".into());
        }
        crate::limits::at_most("rlrd.batch_size", c.batch_size, crate::limits::BATCH)?;
        if c.buffer_size <= self.delays.buffer_len() {
            return bad(format!(
                "rlrd.buffer_size = {}: must hold more than a sub-trajectory",
                c.buffer_size
            ));
        }
        crate::limits::at_most("rlrd.buffer_size", c.buffer_size, 1 << 26)?;
        for (what, v, lo, hi) in [
            ("lr", c.lr, 0.0, 1.0),
            ("gamma", c.gamma, 0.0, 1.0),
            ("tau", c.tau, 0.0, 1.0),
            ("loss_alpha", c.loss_alpha, 0.0, 1.0),
        ] {
            if !(v.is_finite() && v > lo && v <= hi) {
                return bad(format!("rlrd.{what} = {v}: must be in ({lo}, {hi}]"));
            }
        }
        for (what, v) in [
            ("reward_scale", c.reward_scale),
            ("entropy_scale", c.entropy_scale),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("rlrd.{what} = {v}: must be finite and ≥ 0"));
            }
        }
        if self.eval_episodes == 0 || self.eval_interval == 0 || self.checkpoint_interval == 0 {
            return bad(
                "eval_episodes, eval_interval and checkpoint_interval must be at least 1".into(),
            );
        }
        Ok(())
    }
}

/// Dimensions of the encoded augmented state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub obs: usize,
    pub act: usize,
    /// K.
    pub buffer: usize,
}

impl Dims {
    /// Width of the network input.
    pub fn input(&self) -> usize {
        self.obs + (self.act + 2) * self.buffer
    }
}

/// One encoded row: [obs, actions newest first, one-hot α, one-hot κ].
pub fn encode(x: &Augmented, d: Dims, out: &mut Vec<f32>) {
    out.extend(x.obs.iter().map(|v| *v as f32));
    for a in x.actions.iter().take(d.buffer) {
        out.extend_from_slice(a);
    }
    for k in [x.obs_delay, x.kappa] {
        out.extend((0..d.buffer).map(|i| if i == k { 1.0f32 } else { 0.0 }));
    }
}

/// Linear layers through ReLUs (none after the last), the weights optionally detached.
fn forward(layers: &[nn::Linear], x: &Tensor, detach: bool) -> Tensor {
    let mut h = x.shallow_clone();
    let last = layers.len().saturating_sub(1);
    for (i, l) in layers.iter().enumerate() {
        h = if detach {
            h.linear(&l.ws.detach(), l.bs.as_ref().map(|b| b.detach()).as_ref())
        } else {
            l.forward(&h)
        };
        if i < last {
            h = h.relu();
        }
    }
    h
}

/// The two critics of a store.
struct Critics(Vec<Vec<nn::Linear>>);

impl Critics {
    fn new(p: &nn::Path, dims: &[i64]) -> Self {
        Self(
            (0..2)
                .map(|c| {
                    dims.windows(2)
                        .enumerate()
                        .map(|(i, w)| {
                            crate::init::linear(
                                p / format!("critic{c}") / format!("l{i}"),
                                w[0],
                                w[1],
                            )
                        })
                        .collect()
                })
                .collect(),
        )
    }

    /// [B] values of each critic.
    fn values(&self, x: &Tensor, detach: bool) -> Vec<Tensor> {
        self.0
            .iter()
            .map(|c| forward(c, x, detach).squeeze_dim(-1))
            .collect()
    }

    fn min(&self, x: &Tensor, detach: bool) -> Tensor {
        let v = self.values(x, detach);
        v[0].minimum(&v[1])
    }
}

/// The actor: a ReLU trunk, then the mean and log-std heads.
struct Actor {
    trunk: Vec<nn::Linear>,
    mean: nn::Linear,
    log_std: nn::Linear,
}

impl Actor {
    fn new(p: &nn::Path, input: i64, hidden: &[i64], act: i64) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        let trunk = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| crate::init::linear(p / "actor" / format!("l{i}"), w[0], w[1]))
            .collect();
        let h = *hidden.last().unwrap_or(&input);
        let mean = crate::init::linear(p / "actor" / "mean", h, act);
        let small = nn::Init::Uniform {
            lo: -1e-3,
            up: 1e-3,
        };
        let log_std = nn::linear(
            p / "actor" / "log_std",
            h,
            act,
            nn::LinearConfig {
                ws_init: small,
                bs_init: Some(small),
                bias: true,
            },
        );
        Self {
            trunk,
            mean,
            log_std,
        }
    }

    /// (mean, σ) of the pre-tanh Gaussian.
    fn dist(&self, x: &Tensor) -> (Tensor, Tensor) {
        let mut h = x.shallow_clone();
        for l in &self.trunk {
            h = l.forward(&h).relu();
        }
        let mean = self.mean.forward(&h);
        let std = self.log_std.forward(&h).clamp(-20.0, 2.0).exp();
        (mean, std)
    }
}

/// tanh(mean + σ·ε) and its log-density (rlkit's TanhNormal, summed over dims).
fn tanh_sample(mean: &Tensor, std: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let z = mean + std * eps;
    let a = z.tanh();
    let var = std * std;
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let normal: Tensor = -(&z - mean).square() / (&var * 2.0) - std.log() - half_log_2pi;
    let squash: Tensor = (-(&a * &a) + 1.0 + 1e-6).log();
    let lp = (normal - squash).sum_dim_intlist(-1, false, Kind::Float);
    (a, lp)
}

/// One replayed batch of sub-trajectories, on the model's device.
pub struct TrajBatch {
    /// [K + 1, B, obs].
    pub obs: Tensor,
    /// [K + 1, B, K, act], newest first.
    pub actions: Tensor,
    /// [K + 1, B] one-hots of α and κ, [K + 1, B, K] each.
    pub alpha: Tensor,
    pub kappa: Tensor,
    /// [K, B]: the rewards that arrived with x₁ … x_K.
    pub rewards: Tensor,
    /// [B]: x_K is terminal.
    pub terminal: Tensor,
    /// The cut n of each sample.
    pub nstep: Vec<i64>,
}

/// The cut of a sub-trajectory whose states have total delays `total[i]` = α + β of x_i.
pub fn nstep_len(total: &[usize]) -> i64 {
    let k = total.len() - 1;
    (0..k)
        .find(|&i| total[i + 1] <= i)
        .map_or(k as i64 - 1, |i| i as i64 - 1)
        .max(0)
}

/// Losses and statistics of one update.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct RlrdLosses {
    pub critic: f64,
    pub actor: f64,
    pub value: f64,
    pub log_prob: f64,
}

/// The DC/AC learner.
pub struct Dcac {
    pub cfg: RlrdConfig,
    pub dims: Dims,
    device: Device,
    pub vs: nn::VarStore,
    actor: Actor,
    critics: Critics,
    target_vs: nn::VarStore,
    target: Critics,
    opt: Adam,
    pub updates: usize,
}

impl Dcac {
    /// Fresh networks; libtorch's generator is seeded with `seed` first.
    pub fn new(cfg: RlrdConfig, dims: Dims, seed: u64, device: Device) -> Result<Self, NnError> {
        tch::manual_seed(seed as i64);
        let vs = nn::VarStore::new(device);
        let input = dims.input() as i64;
        let actor = Actor::new(&vs.root(), input, &cfg.hidden, dims.act as i64);
        let mut cdims = vec![input];
        cdims.extend_from_slice(&cfg.hidden);
        cdims.push(1);
        let critics = Critics::new(&vs.root(), &cdims);
        let mut target_vs = nn::VarStore::new(device);
        let target = Critics::new(&target_vs.root(), &cdims);
        // the target store holds the critics only: τ = 1 copies them by name
        soft_update(&mut target_vs, &vs, 1.0);
        let opt = Adam::new(&vs, |_, _| false);
        Ok(Self {
            cfg,
            dims,
            device,
            vs,
            actor,
            critics,
            target_vs,
            target,
            opt,
            updates: 0,
        })
    }

    /// The networks by store name (`model`: actor and critics, `target`: target critics).
    pub fn stores(&self) -> [(&'static str, &nn::VarStore); 2] {
        [("model", &self.vs), ("target", &self.target_vs)]
    }

    /// Encoded rows as a [B, input] tensor.
    pub fn input(&self, xs: &[&Augmented]) -> Tensor {
        let mut rows = Vec::with_capacity(xs.len() * self.dims.input());
        for x in xs {
            encode(x, self.dims, &mut rows);
        }
        Tensor::from_slice(&rows)
            .view([xs.len() as i64, self.dims.input() as i64])
            .to_device(self.device)
    }

    /// Actions in [−1, 1]: tanh(mean), or sampled with `noise` ([B, act] standard normal).
    pub fn act(&self, xs: &[&Augmented], noise: Option<&[f32]>) -> Result<Vec<Vec<f32>>, NnError> {
        let x = self.input(xs);
        let a = tch::no_grad(|| {
            let (mean, std) = self.actor.dist(&x);
            match noise {
                None => mean.tanh(),
                Some(n) => {
                    let eps = Tensor::from_slice(n).view_as(&mean).to_device(self.device);
                    (mean + std * eps).tanh()
                }
            }
        });
        let a = a.to_device(Device::Cpu).contiguous();
        let flat: Vec<f32> = Vec::<f32>::try_from(a.view(-1))?;
        Ok(flat.chunks(self.dims.act).map(<[f32]>::to_vec).collect())
    }

    /// The loss terms of one update on `batch`, with `noise` [K, B, act] the reparameterized
    /// draws of the resampled actions: (critic loss, actor loss, statistics).
    pub fn losses(&self, b: &TrajBatch, noise: &Tensor) -> (Tensor, Tensor, RlrdLosses) {
        let k = self.dims.buffer as i64;
        let bsz = b.obs.size()[1];
        let cfg = &self.cfg;
        let mut xs: Vec<Tensor> = Vec::with_capacity(k as usize + 1);
        let mut new_actions: Vec<Tensor> = Vec::with_capacity(k as usize);
        let mut log_probs: Vec<Tensor> = Vec::with_capacity(k as usize);
        for i in 0..=k {
            let mut buf = b.actions.get(i);
            if i > 0 {
                let newest: Vec<&Tensor> = new_actions.iter().rev().collect();
                let newest = Tensor::stack(&newest, 1);
                buf = Tensor::cat(&[newest, buf.narrow(1, i, k - i)], 1);
            }
            let x = Tensor::cat(
                &[
                    b.obs.get(i),
                    buf.flatten(1, -1),
                    b.alpha.get(i),
                    b.kappa.get(i),
                ],
                1,
            );
            if i < k {
                let (mean, std) = self.actor.dist(&x);
                let (a, lp) = tanh_sample(&mean, &std, &noise.get(i));
                new_actions.push(a);
                log_probs.push(lp);
            }
            xs.push(x);
        }
        let nstep = Tensor::from_slice(&b.nstep).to_device(self.device);
        let nmax = b.nstep.iter().copied().max().unwrap_or(0);
        let onehot = nstep.one_hot(nmax + 1).to_kind(Kind::Float);
        // x_{n+1} of each sample
        let later = Tensor::stack(&xs[1..], 1);
        let idx = nstep
            .view([bsz, 1, 1])
            .expand([bsz, 1, later.size()[2]], false);
        let boot = later.gather(1, &idx, false).squeeze_dim(1);
        let done = match cfg.backup {
            Backup::Reference => b.terminal.shallow_clone(),
            Backup::NStep => &b.terminal * nstep.eq(k - 1).to_kind(Kind::Float),
        };
        let keep = 1.0 - &done;
        let backup = |terms: &dyn Fn(usize) -> Tensor, boot_value: &Tensor| {
            let mut acc = Tensor::zeros([bsz], (Kind::Float, self.device));
            let mut started = Tensor::zeros([bsz], (Kind::Float, self.device));
            for i in (0..=nmax as usize).rev() {
                let start = onehot.select(1, i as i64);
                started = &started + &start;
                let inner = cfg.gamma * (&acc + &start * boot_value);
                acc = match cfg.backup {
                    Backup::Reference => terms(i) + &started * inner,
                    Backup::NStep => &started * (terms(i) + inner),
                };
            }
            acc
        };
        let target_boot = tch::no_grad(|| self.target.min(&boot.detach(), false) * &keep);
        let target = tch::no_grad(|| {
            backup(
                &|i| {
                    cfg.reward_scale * b.rewards.get(i as i64)
                        - cfg.entropy_scale * log_probs[i].detach()
                },
                &target_boot,
            )
        });
        let values = self.critics.values(&xs[0], false);
        let critic_loss = values
            .iter()
            .map(|v| (v - &target).square().mean(Kind::Float))
            .fold(Tensor::zeros([], (Kind::Float, self.device)), |a, l| a + l);
        let model_boot = self.critics.min(&boot, true) * &keep;
        let actor_value = backup(&|i| -cfg.entropy_scale * &log_probs[i], &model_boot);
        let actor_loss = -actor_value.mean(Kind::Float);
        let stats = RlrdLosses {
            critic: critic_loss.double_value(&[]),
            actor: actor_loss.double_value(&[]),
            value: values[0].mean(Kind::Float).double_value(&[]),
            log_prob: log_probs[0].mean(Kind::Float).double_value(&[]),
        };
        (critic_loss, actor_loss, stats)
    }

    /// One update: the losses, one Adam step on both, the target critics' Polyak step.
    pub fn update(&mut self, b: &TrajBatch, noise: &Tensor) -> Result<RlrdLosses, NnError> {
        let (critic, actor, stats) = self.losses(b, noise);
        let total = actor * self.cfg.loss_alpha + critic * (1.0 - self.cfg.loss_alpha);
        self.opt.zero_grad();
        total.backward();
        self.opt.step(self.cfg.lr, 0.0, None);
        soft_update(&mut self.target_vs, &self.vs, self.cfg.tau);
        self.updates += 1;
        Ok(stats)
    }

    /// The noise of an update, from libtorch's generator seeded for `step`.
    pub fn update_noise(&self, bsz: usize, seed: u64, step: usize) -> Tensor {
        tch::manual_seed(crate::training::step_seed(0x5EED_DCAC, seed, step));
        Tensor::randn(
            [self.dims.buffer as i64, bsz as i64, self.dims.act as i64],
            (Kind::Float, self.device),
        )
    }

    /// Saves the model (actor and critics).
    pub fn save_model(&self, path: &Path) -> Result<(), NnError> {
        crate::checkpoint::save(path, &[("model", &self.vs)])
    }

    pub fn load_model(&mut self, path: &Path) -> Result<(), NnError> {
        crate::checkpoint::load(path, &mut [("model", &mut self.vs)])
    }

    fn save_state(&self, dir: &Path) -> Result<(), NnError> {
        crate::checkpoint::save(
            &dir.join("nets.safetensors"),
            &[("model", &self.vs), ("target", &self.target_vs)],
        )?;
        crate::checkpoint::write_tensors(&dir.join(OPTIM_FILE), &self.opt.named())
    }

    fn load_state(&mut self, dir: &Path) -> Result<(), NnError> {
        crate::checkpoint::load(
            &dir.join("nets.safetensors"),
            &mut [("model", &mut self.vs), ("target", &mut self.target_vs)],
        )?;
        self.opt.load(&dir.join(OPTIM_FILE), self.updates)
    }

    /// Makes `batch` from `replay` (tensors on this learner's device).
    pub fn batch(&self, replay: &TrajReplay, starts: &[usize]) -> TrajBatch {
        replay.batch(starts, self.device)
    }
}

const OPTIM_FILE: &str = "optim.safetensors";

/// The replay: a ring of the brain's states in the order they came, sub-trajectories of K + 1
/// consecutive states of one episode sampled from it (as the reference's `TrajMemoryNoHidden`:
/// none crosses an episode end; one ending on a truncated state is not used).
pub struct TrajReplay {
    dims: Dims,
    capacity: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    alpha: Vec<u8>,
    kappa: Vec<u8>,
    beta: Vec<u8>,
    reward: Vec<f32>,
    /// bit 0: terminal, bit 1: truncated.
    flags: Vec<u8>,
    episode: Vec<u32>,
}

impl TrajReplay {
    pub fn new(dims: Dims, capacity: usize) -> Self {
        Self {
            dims,
            capacity,
            len: 0,
            head: 0,
            obs: vec![0.0; capacity * dims.obs],
            actions: vec![0.0; capacity * dims.buffer * dims.act],
            alpha: vec![0; capacity],
            kappa: vec![0; capacity],
            beta: vec![0; capacity],
            reward: vec![0.0; capacity],
            flags: vec![0; capacity],
            episode: vec![0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends the state `x` of episode `episode`, with the reward that arrived with it.
    pub fn push(
        &mut self,
        x: &Augmented,
        reward: f64,
        terminal: bool,
        truncated: bool,
        episode: u32,
    ) {
        let d = self.dims;
        let h = self.head;
        for (dst, src) in self.obs[h * d.obs..(h + 1) * d.obs].iter_mut().zip(&x.obs) {
            *dst = *src as f32;
        }
        let w = d.buffer * d.act;
        let row = &mut self.actions[h * w..(h + 1) * w];
        for (j, a) in x.actions.iter().take(d.buffer).enumerate() {
            row[j * d.act..(j + 1) * d.act].copy_from_slice(a);
        }
        self.alpha[h] = x.obs_delay as u8;
        self.kappa[h] = x.kappa as u8;
        self.beta[h] = x.beta as u8;
        self.reward[h] = reward as f32;
        self.flags[h] = u8::from(terminal) | (u8::from(truncated) << 1);
        self.episode[h] = episode;
        self.head = (h + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Ring index of the `i`-th oldest state.
    fn at(&self, i: usize) -> usize {
        (self.head + self.capacity - self.len + i) % self.capacity
    }

    /// Whether the sub-trajectory starting at the `i`-th oldest state can be used.
    fn valid(&self, i: usize) -> bool {
        let k = self.dims.buffer;
        if i + k >= self.len {
            return false;
        }
        let ep = self.episode[self.at(i)];
        (0..=k).all(|j| {
            let r = self.at(i + j);
            let f = self.flags[r];
            self.episode[r] == ep && (if j < k { f == 0 } else { f & 2 == 0 })
        })
    }

    /// `n` valid starts drawn uniformly by rejection (`None` if too few are valid).
    pub fn sample_starts(&self, n: usize, rng: &mut impl Rng) -> Option<Vec<usize>> {
        if self.len <= self.dims.buffer {
            return None;
        }
        let mut out = Vec::with_capacity(n);
        let mut tries = 0usize;
        while out.len() < n {
            tries += 1;
            if tries > 100 * n + 1000 {
                return None;
            }
            let i = rng.random_range(0..self.len - self.dims.buffer);
            if self.valid(i) {
                out.push(i);
            }
        }
        Some(out)
    }

    /// The batch of sub-trajectories starting at `starts`.
    pub fn batch(&self, starts: &[usize], device: Device) -> TrajBatch {
        let d = self.dims;
        let (k, b) = (d.buffer, starts.len());
        let w = k * d.act;
        let mut obs = Vec::with_capacity((k + 1) * b * d.obs);
        let mut acts = Vec::with_capacity((k + 1) * b * w);
        let mut alpha = vec![0f32; (k + 1) * b * k];
        let mut kappa = vec![0f32; (k + 1) * b * k];
        let mut rewards = Vec::with_capacity(k * b);
        for j in 0..=k {
            for (s, &i) in starts.iter().enumerate() {
                let r = self.at(i + j);
                obs.extend_from_slice(&self.obs[r * d.obs..(r + 1) * d.obs]);
                acts.extend_from_slice(&self.actions[r * w..(r + 1) * w]);
                let base = (j * b + s) * k;
                alpha[base + (self.alpha[r] as usize).min(k - 1)] = 1.0;
                kappa[base + (self.kappa[r] as usize).min(k - 1)] = 1.0;
                if j > 0 {
                    rewards.push(self.reward[r]);
                }
            }
        }
        let mut terminal = Vec::with_capacity(b);
        let mut nstep = Vec::with_capacity(b);
        for &i in starts {
            terminal.push(f32::from(self.flags[self.at(i + k)] & 1));
            let total: Vec<usize> = (0..=k)
                .map(|j| {
                    let r = self.at(i + j);
                    self.alpha[r] as usize + self.beta[r] as usize
                })
                .collect();
            nstep.push(nstep_len(&total));
        }
        let (k1, bb) = (k as i64 + 1, b as i64);
        let t = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).view(shape).to_device(device);
        TrajBatch {
            obs: t(&obs, &[k1, bb, d.obs as i64]),
            actions: t(&acts, &[k1, bb, k as i64, d.act as i64]),
            alpha: t(&alpha, &[k1, bb, k as i64]),
            kappa: t(&kappa, &[k1, bb, k as i64]),
            rewards: t(&rewards, &[k as i64, bb]),
            terminal: t(&terminal, &[bb]),
            nstep,
        }
    }

    fn save(&self, path: &Path) -> Result<(), NnError> {
        let n = self.len;
        // oldest first, so a load is a plain refill
        let order: Vec<usize> = (0..n).map(|i| self.at(i)).collect();
        let d = self.dims;
        let w = d.buffer * d.act;
        let pick_f = |v: &[f32], width: usize| -> Vec<f32> {
            order
                .iter()
                .flat_map(|&r| v[r * width..(r + 1) * width].iter().copied())
                .collect()
        };
        let pick_u = |v: &[u8]| -> Vec<u8> { order.iter().map(|&r| v[r]).collect() };
        let ep: Vec<i64> = order.iter().map(|&r| i64::from(self.episode[r])).collect();
        let n = n as i64;
        let named = vec![
            (
                "obs".to_string(),
                Tensor::from_slice(&pick_f(&self.obs, d.obs)).view([n, d.obs as i64]),
            ),
            (
                "actions".to_string(),
                Tensor::from_slice(&pick_f(&self.actions, w)).view([n, w as i64]),
            ),
            (
                "alpha".to_string(),
                Tensor::from_slice(&pick_u(&self.alpha)),
            ),
            (
                "kappa".to_string(),
                Tensor::from_slice(&pick_u(&self.kappa)),
            ),
            ("beta".to_string(), Tensor::from_slice(&pick_u(&self.beta))),
            (
                "reward".to_string(),
                Tensor::from_slice(&pick_f(&self.reward, 1)),
            ),
            (
                "flags".to_string(),
                Tensor::from_slice(&pick_u(&self.flags)),
            ),
            ("episode".to_string(), Tensor::from_slice(&ep)),
        ];
        crate::checkpoint::write_tensors(path, &named)
    }

    fn load(&mut self, path: &Path) -> Result<(), NnError> {
        let map: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(|e| NnError::file(path, format!("not a readable replay ({e})")))?
            .into_iter()
            .collect();
        let get = |k: &str| {
            map.get(k)
                .ok_or_else(|| NnError::file(path, format!("missing tensor `{k}`")))
        };
        let f =
            |k: &str| -> Result<Vec<f32>, NnError> { Ok(Vec::<f32>::try_from(get(k)?.view(-1))?) };
        let u =
            |k: &str| -> Result<Vec<u8>, NnError> { Ok(Vec::<u8>::try_from(get(k)?.view(-1))?) };
        let (obs, acts, reward) = (f("obs")?, f("actions")?, f("reward")?);
        let (alpha, kappa, beta, flags) = (u("alpha")?, u("kappa")?, u("beta")?, u("flags")?);
        let ep: Vec<i64> = Vec::<i64>::try_from(get("episode")?.view(-1))?;
        let d = self.dims;
        let w = d.buffer * d.act;
        let n = reward.len();
        let per_state = [alpha.len(), kappa.len(), beta.len(), flags.len(), ep.len()];
        if obs.len() != n * d.obs
            || acts.len() != n * w
            || n > self.capacity
            || per_state.iter().any(|l| *l != n)
        {
            return Err(NnError::file(
                path,
                "replay shapes do not fit the run's dims",
            ));
        }
        *self = Self::new(d, self.capacity);
        for i in 0..n {
            self.obs[i * d.obs..(i + 1) * d.obs].copy_from_slice(&obs[i * d.obs..(i + 1) * d.obs]);
            self.actions[i * w..(i + 1) * w].copy_from_slice(&acts[i * w..(i + 1) * w]);
            self.alpha[i] = alpha[i];
            self.kappa[i] = kappa[i];
            self.beta[i] = beta[i];
            self.reward[i] = reward[i];
            self.flags[i] = flags[i];
            self.episode[i] = ep[i] as u32;
        }
        self.len = n;
        self.head = n % self.capacity;
        Ok(())
    }
}

/// What a progress callback sees.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub step: usize,
    pub total: usize,
    pub last_eval: Option<f64>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct ResumeState {
    step: usize,
    updates: usize,
    episodes: usize,
    rng: ChaCha8Rng,
}

/// Deterministic episodes in `envs` (their own delays), batched: the true returns' mean and
/// 95% CI, and the success rate where the task has one.
pub fn evaluate<E: Env>(
    dcac: &Dcac,
    envs: &mut [DelayEnv<E>],
) -> Result<(MeanCi, Option<f64>), TrainError> {
    let seeds = crate::online::eval_seeds(envs.len());
    let mut states: Vec<Augmented> = envs
        .iter_mut()
        .zip(&seeds)
        .map(|(e, s)| e.reset(Some(*s)))
        .collect::<Result<_, _>>()?;
    let n = envs.len();
    let mut active = vec![true; n];
    let mut returns = vec![0.0; n];
    let mut success_steps = vec![0usize; n];
    let mut success: Vec<Option<bool>> = vec![None; n];
    while active.iter().any(|a| *a) {
        let idx: Vec<usize> = (0..n).filter(|i| active[*i]).collect();
        let xs: Vec<&Augmented> = idx.iter().map(|i| &states[*i]).collect();
        let acts = dcac.act(&xs, None)?;
        for (i, a) in idx.into_iter().zip(acts) {
            let st = envs[i].step(&a)?;
            returns[i] += st.true_reward;
            success_steps[i] += usize::from(st.success == Some(true));
            if st.success.is_some() {
                success[i] = Some(scores::episode_succeeded(
                    &envs[i].spec().id,
                    success_steps[i],
                ));
            }
            states[i] = st.state;
            if st.terminated || st.truncated {
                active[i] = false;
            }
        }
    }
    let rate = success
        .iter()
        .all(Option::is_some)
        .then(|| success.iter().filter(|s| **s == Some(true)).count() as f64 / n.max(1) as f64);
    Ok((
        d3d_core::mean_ci(&returns),
        rate.filter(|_| success.iter().any(Option::is_some)),
    ))
}

/// Trains DC/AC online into `dir` (resuming from `dir/state` when `resume`); `make_env` builds
/// one env of the task.
pub fn train_rlrd<E: Env>(
    cfg: &RlrdRunConfig,
    dir: &Path,
    resume: bool,
    device: Device,
    make_env: &dyn Fn() -> Result<E, EnvError>,
    on_progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Vec<CheckpointRecord>, TrainError> {
    cfg.validate()?;
    let state_dir = dir.join("state");
    std::fs::create_dir_all(&state_dir).map_err(|e| run_err(&state_dir, e))?;
    let _lock = crate::run::lock_run(dir)?;
    crate::checkpoint::recover(&state_dir)?;
    d3d_core::fsx::remove_stale_temps(dir).map_err(|e| run_err(dir, e))?;
    let config_path = dir.join("config.toml");
    let metrics = dir.join("metrics.jsonl");
    let ckpts = dir.join("checkpoints.jsonl");
    let delay_cfg = cfg.delays.delay_config(cfg.seed);
    let mut env = DelayEnv::new(make_env()?, delay_cfg.clone())
        .map_err(|e| NnError::Invalid(format!("delays: {e}")))?;
    let spec = env.spec().clone();
    let dims = Dims {
        obs: spec.obs_dim,
        act: spec.act_dim,
        buffer: cfg.delays.buffer_len(),
    };
    let mut dcac = Dcac::new(cfg.rlrd.clone(), dims, cfg.seed, device)?;
    // every step pushes one state, every episode one more (its reset state)
    let capacity = cfg.rlrd.buffer_size.min(2 * cfg.steps + 2);
    let mut replay = TrajReplay::new(dims, capacity);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xD_CAC);
    let mut step = 0usize;
    let mut episodes = 0usize;
    let state_json = state_dir.join("state.json");
    if resume && config_path.is_file() {
        let saved: RlrdRunConfig = crate::run::parse_config(
            &std::fs::read_to_string(&config_path).map_err(|e| run_err(&config_path, e))?,
        )
        .map_err(|e| run_err(&config_path, format!("bad config ({e})")))?;
        let same = RlrdRunConfig {
            steps: saved.steps,
            ..cfg.clone()
        };
        if saved != same {
            return Err(run_err(
                &config_path,
                "the run folder holds a different run (env, seed, delays or RLRD settings \
                 differ); use another --out",
            ));
        }
    }
    if resume && state_json.is_file() {
        let st: ResumeState = serde_json::from_str(
            &std::fs::read_to_string(&state_json).map_err(|e| run_err(&state_json, e))?,
        )
        .map_err(|e| run_err(&state_json, format!("bad resume state ({e})")))?;
        dcac.updates = st.updates;
        dcac.load_state(&state_dir)?;
        replay.load(&state_dir.join("replay.safetensors"))?;
        rng = st.rng;
        step = st.step;
        episodes = st.episodes;
        truncate_jsonl(&metrics, step)?;
        truncate_jsonl(&ckpts, step)?;
    } else if config_path.exists() && !resume {
        return Err(run_err(
            dir,
            "already holds a run; pass --resume to continue it, or use another --out",
        ));
    } else {
        // killed before its first checkpoint: it starts again, its logs with it
        truncate_jsonl(&metrics, 0)?;
        truncate_jsonl(&ckpts, 0)?;
    }
    write_atomic(
        &config_path,
        &crate::run::tagged_toml(ALGO, cfg).map_err(|e| run_err(&config_path, e))?,
    )?;
    let mut records: Vec<CheckpointRecord> = std::fs::read_to_string(&ckpts)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let mut x = env.reset(Some(cfg.seed.wrapping_add(episodes as u64)))?;
    replay.push(&x, 0.0, false, false, episodes as u32);
    let mut ep_return = 0.0;
    let mut recent: Vec<f64> = Vec::new();
    let mut losses = RlrdLosses::default();
    let mut last_eval = records.last().map(|r| r.eval_return_mean);
    let t0 = Instant::now();
    let start_step = step;
    // the step of the resume state on disk
    let mut saved_at = step;
    let mut noise = vec![0f32; dims.act];
    while step < cfg.steps {
        for v in noise.iter_mut() {
            *v = StandardNormal.sample(&mut rng);
        }
        let a = dcac.act(&[&x], Some(&noise))?.pop().unwrap_or_default();
        let st = env.step(&a)?;
        step += 1;
        ep_return += st.true_reward;
        replay.push(
            &st.state,
            st.reward,
            st.terminated,
            st.truncated,
            episodes as u32,
        );
        if st.terminated || st.truncated {
            episodes += 1;
            recent.push(ep_return);
            ep_return = 0.0;
            x = env.reset(Some(cfg.seed.wrapping_add(episodes as u64)))?;
            replay.push(&x, 0.0, false, false, episodes as u32);
        } else {
            x = st.state;
        }
        if step > cfg.rlrd.start_steps {
            if let Some(starts) = replay.sample_starts(cfg.rlrd.batch_size, &mut rng) {
                let batch = dcac.batch(&replay, &starts);
                let eps = dcac.update_noise(starts.len(), cfg.seed, dcac.updates);
                losses = dcac.update(&batch, &eps)?;
            }
        }
        // the resume state of this step, for a checkpoint or a stop
        let resume_state = || ResumeState {
            step,
            updates: dcac.updates,
            episodes,
            rng: rng.clone(),
        };
        if step.is_multiple_of(cfg.eval_interval) || step == cfg.steps {
            let mut envs = (0..cfg.eval_episodes)
                .map(|_| {
                    DelayEnv::new(make_env()?, delay_cfg.clone())
                        .map_err(|e| EnvError::Invalid(format!("delays: {e}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            let (r, success) = evaluate(&dcac, &mut envs)?;
            let norm = scores::normalized_score(&spec.id, r.mean);
            last_eval = Some(r.mean);
            let train_mean =
                (!recent.is_empty()).then(|| recent.iter().sum::<f64>() / recent.len() as f64);
            recent.clear();
            let elapsed = t0.elapsed().as_secs_f64();
            let mut line = serde_json::json!({
                "step": step,
                "episodes": episodes,
                "eval/return_mean": r.mean,
                "eval/return_ci95": r.ci95,
                "eval/normalized": norm,
                "train/episode_return": train_mean,
                "train/critic_loss": losses.critic,
                "train/actor_loss": losses.actor,
                "train/value_mean": losses.value,
                "train/log_prob": losses.log_prob,
                "train/updates": dcac.updates,
                "time/elapsed_s": elapsed,
                "time/steps_per_sec": (step - start_step) as f64 / elapsed.max(1e-9),
            });
            if let (Some(s), Some(m)) = (success, line.as_object_mut()) {
                m.insert("eval/success_rate".into(), s.into());
            }
            append_jsonl(&metrics, &line)?;
            if step.is_multiple_of(cfg.checkpoint_interval) || step == cfg.steps {
                let file = format!("policy_{step:07}.safetensors");
                dcac.save_model(&dir.join(&file))?;
                let rec = CheckpointRecord {
                    step,
                    file,
                    eval_return_mean: r.mean,
                    eval_return_ci95: r.ci95,
                    eval_normalized: norm,
                    eval_success_rate: success,
                };
                append_jsonl(
                    &ckpts,
                    &serde_json::to_value(&rec).map_err(|e| run_err(&ckpts, e))?,
                )?;
                records.push(rec);
                save_resume(&state_dir, &resume_state(), &dcac, &replay)?;
                saved_at = step;
            }
        }
        let flow = on_progress(&Progress {
            step,
            total: cfg.steps,
            last_eval,
        });
        // stopped: the resume state of this step (no policy file: those come with
        // evaluations); a resume starts the episode in progress afresh, as after any
        // checkpoint
        if flow.is_break() && step < cfg.steps {
            if saved_at != step {
                save_resume(&state_dir, &resume_state(), &dcac, &replay)?;
            }
            return Err(TrainError::Interrupted {
                step,
                checkpoint: Some(step),
            });
        }
    }
    Ok(records)
}

/// Commits DC/AC's resume state (networks, optimizers, replay buffer, counters) as one step:
/// a kill before the commit leaves the previous one.
fn save_resume(
    state_dir: &Path,
    st: &ResumeState,
    dcac: &Dcac,
    replay: &TrajReplay,
) -> Result<(), TrainError> {
    let state_json = state_dir.join("state.json");
    let text = serde_json::to_string(st).map_err(|e| run_err(&state_json, e))?;
    crate::checkpoint::commit(state_dir, |stage: &Path| -> Result<(), TrainError> {
        dcac.save_state(stage)?;
        replay.save(&stage.join("replay.safetensors"))?;
        write_atomic(&stage.join("state.json"), &text)
    })
}

/// The config of an RLRD run folder.
pub fn read_config(dir: &Path) -> Result<RlrdRunConfig, TrainError> {
    let p = dir.join("config.toml");
    let text = std::fs::read_to_string(&p).map_err(|e| run_err(&p, e))?;
    let cfg: RlrdRunConfig =
        crate::run::parse_config(&text).map_err(|e| run_err(&p, format!("bad config ({e})")))?;
    cfg.validate().map_err(|e| run_err(&p, e))?;
    Ok(cfg)
}

/// A trained RLRD policy as a batched evaluation agent under frame drops: each env's augmented
/// state is rebuilt from what it is handed ([`DropTracker`]); the action it sends is applied
/// one step later, as in training.
pub struct RlrdAgent {
    dcac: Dcac,
    sup_obs: usize,
    low: Vec<f32>,
    high: Vec<f32>,
    trackers: Vec<DropTracker>,
}

impl RlrdAgent {
    /// The policy `file` of the run `cfg` describes; its observation and action widths are
    /// read off the file. Actions stay in [−1, 1] until [`Self::set_action_bounds`].
    pub fn load(cfg: &RlrdRunConfig, file: &Path, device: Device) -> Result<Self, NnError> {
        let dims = model_dims(file, cfg.delays.buffer_len())?;
        let mut dcac = Dcac::new(cfg.rlrd.clone(), dims, 0, device)?;
        dcac.load_model(file)?;
        Ok(Self {
            dcac,
            sup_obs: cfg.delays.max_obs_delay + 1,
            low: vec![-1.0; dims.act],
            high: vec![1.0; dims.act],
            trackers: Vec::new(),
        })
    }

    /// The observation / action widths of the policy.
    pub fn dims(&self) -> (usize, usize) {
        (self.dcac.dims.obs, self.dcac.dims.act)
    }

    /// The env's action bounds, which the policy's [−1, 1] actions are scaled to.
    pub fn set_action_bounds(&mut self, low: &[f32], high: &[f32]) {
        self.low = low.to_vec();
        self.high = high.to_vec();
    }
}

/// The dims of a saved DC/AC model with `buffer` buffered actions, from its tensors' shapes.
pub fn model_dims(file: &Path, buffer: usize) -> Result<Dims, NnError> {
    let tensors = Tensor::read_safetensors(file)
        .map_err(|e| NnError::file(file, format!("not a readable RLRD policy ({e})")))?;
    let shape = |name: &str| {
        tensors
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t.size())
            .ok_or_else(|| NnError::file(file, format!("not an RLRD policy (no `{name}`)")))
    };
    let first = shape("model.actor.l0.weight")?;
    let mean = shape("model.actor.mean.weight")?;
    let (input, act) = (first[1] as usize, mean[0] as usize);
    let obs = input
        .checked_sub((act + 2) * buffer)
        .filter(|o| *o > 0)
        .ok_or_else(|| {
            NnError::file(
                file,
                format!("its input width {input} does not fit {buffer} buffered actions of {act}"),
            )
        })?;
    Ok(Dims { obs, act, buffer })
}

impl Agent for RlrdAgent {
    fn reset(&mut self, _: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        let d = self.dcac.dims;
        self.trackers = first_obs
            .iter()
            .map(|o| DropTracker::new(o, d.act, self.sup_obs, d.buffer))
            .collect();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _: &[f64],
        active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let n = self.trackers.len();
        if obs.len() != n {
            return Err(EnvError::Dimension {
                what: "RLRD agent observations".into(),
                expected: n,
                got: obs.len(),
            });
        }
        for (t, (o, on)) in self.trackers.iter_mut().zip(obs.iter().zip(active)) {
            if *on {
                t.observe(o.as_deref());
            }
        }
        let states: Vec<Augmented> = self.trackers.iter().map(DropTracker::state).collect();
        let refs: Vec<&Augmented> = states.iter().collect();
        let chosen = self
            .dcac
            .act(&refs, None)
            .map_err(|e| EnvError::Invalid(format!("RLRD policy: {e}")))?;
        Ok(self
            .trackers
            .iter_mut()
            .zip(chosen)
            .map(|(t, c)| to_bounds(&t.send(c), &self.low, &self.high))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nstep_cut_follows_the_total_delays() {
        // no delays (α = 0, β = 1): x₂'s observation already depends on x₀'s action → n = 0
        assert_eq!(nstep_len(&[1, 1, 1, 1]), 0);
        // α of x₂ = 1: the first i with α + β of x_{i+1} ≤ i is i = 2 → n = 1
        assert_eq!(nstep_len(&[1, 1, 2, 2, 1]), 1);
        // delays that never allow it: n = K − 1
        assert_eq!(nstep_len(&[8, 8, 8, 8]), 2);
    }

    fn dims() -> Dims {
        Dims {
            obs: 3,
            act: 2,
            buffer: 3,
        }
    }

    fn state(t: usize, alpha: usize) -> Augmented {
        Augmented {
            obs: vec![t as f64, 0.5, -1.0],
            actions: (0..3).map(|j| vec![0.1 * (t + j) as f32, -0.2]).collect(),
            obs_delay: alpha,
            kappa: 0,
            beta: 1,
        }
    }

    #[test]
    fn replay_never_crosses_an_episode_or_a_truncation() {
        let mut r = TrajReplay::new(dims(), 64);
        // episode 0: 6 states ending terminal; episode 1: 5 states ending truncated
        for t in 0..6 {
            r.push(&state(t, 0), t as f64, t == 5, false, 0);
        }
        for t in 0..5 {
            r.push(&state(10 + t, 0), 1.0, false, t == 4, 1);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let starts = r.sample_starts(200, &mut rng).expect("starts");
        for s in &starts {
            // episode 0: starts 0..=2 (the last ends on the terminal state); episode 1: starts
            // 6 only (7 would end on the truncated state)
            assert!([0, 1, 2, 6].contains(s), "start {s}");
        }
        let b = r.batch(&[2, 6], Device::Cpu);
        assert_eq!(b.obs.size(), vec![4, 2, 3]);
        assert_eq!(Vec::<f32>::try_from(b.terminal).expect("v"), vec![1.0, 0.0]);
        // the rewards that arrived with x₁ … x₃ of the start-2 trajectory
        let rw = Vec::<f32>::try_from(b.rewards.select(1, 0)).expect("v");
        assert_eq!(rw, vec![3.0, 4.0, 5.0]);
        // wrapping: a small ring keeps only the newest states
        let mut small = TrajReplay::new(dims(), 5);
        for t in 0..9 {
            small.push(&state(t, 0), t as f64, false, false, 0);
        }
        let b = small.batch(&[0], Device::Cpu);
        let first = Vec::<f32>::try_from(b.obs.get(0).get(0)).expect("v");
        assert_eq!(first[0], 4.0);
    }

    #[test]
    fn backup_matches_a_hand_computed_target() {
        let d = dims();
        let cfg = RlrdConfig {
            hidden: vec![8],
            gamma: 0.5,
            reward_scale: 2.0,
            entropy_scale: 0.0,
            ..RlrdConfig::default()
        };
        for backup in [Backup::Reference, Backup::NStep] {
            let dcac = Dcac::new(
                RlrdConfig {
                    backup,
                    ..cfg.clone()
                },
                d,
                3,
                Device::Cpu,
            )
            .expect("net");
            let mut r = TrajReplay::new(d, 16);
            // sample A: α = 0 throughout → n = 0; sample B: α grows → n = 2 (K − 1)
            for t in 0..4 {
                r.push(&state(t, 0), 1.0 + t as f64, false, false, 0);
            }
            for t in 0..4 {
                r.push(&state(t, t), 10.0 * t as f64, false, false, 1);
            }
            let b = r.batch(&[0, 4], Device::Cpu);
            assert_eq!(b.nstep, vec![0, 2]);
            let noise = Tensor::zeros([3, 2, 2], (Kind::Float, Device::Cpu));
            let (critic, _, _) = dcac.losses(&b, &noise);
            // rebuild: V' at x_{n+1} of each sample with the resampled buffers
            let (vals, vprime) = tch::no_grad(|| {
                let mut xs = Vec::new();
                let mut news: Vec<Tensor> = Vec::new();
                for i in 0..=3i64 {
                    let mut buf = b.actions.get(i);
                    if i > 0 {
                        let nw: Vec<&Tensor> = news.iter().rev().collect();
                        buf = Tensor::cat(&[Tensor::stack(&nw, 1), buf.narrow(1, i, 3 - i)], 1);
                    }
                    let x = Tensor::cat(
                        &[
                            b.obs.get(i),
                            buf.flatten(1, -1),
                            b.alpha.get(i),
                            b.kappa.get(i),
                        ],
                        1,
                    );
                    if i < 3 {
                        news.push(dcac.actor.dist(&x).0.tanh());
                    }
                    xs.push(x);
                }
                let v0 = dcac.critics.values(&xs[0], false);
                let va = dcac.target.min(&xs[1], false).double_value(&[0]);
                let vb = dcac.target.min(&xs[3], false).double_value(&[1]);
                (v0, (va, vb))
            });
            let (g, rs) = (0.5, 2.0);
            // A: n = 0, rewards of x₁ …: 2, 3, 4; B: n = 2, rewards 10, 20, 30
            let ta = match backup {
                // the reference keeps the reward of step n + 1 (the batch's longest cut is 2)
                Backup::Reference => rs * 2.0 + g * (rs * 3.0 + vprime.0),
                Backup::NStep => rs * 2.0 + g * vprime.0,
            };
            let tb = rs * 10.0 + g * (rs * 20.0 + g * (rs * 30.0 + g * vprime.1));
            let target = Tensor::from_slice(&[ta as f32, tb as f32]);
            let want: f64 = vals
                .iter()
                .map(|v| (v - &target).square().mean(Kind::Float).double_value(&[]))
                .sum();
            let got = critic.double_value(&[]);
            assert!(
                (got - want).abs() < 1e-4 * want.abs().max(1.0),
                "{backup:?}: {got} vs {want}"
            );
        }
    }
}
