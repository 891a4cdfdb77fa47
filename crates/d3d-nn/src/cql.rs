//! CQL: Conservative Q-Learning (Kumar, Zhou, Tucker & Levine, NeurIPS 2020), the continuous
//! SAC-based variant CQL(H) with CORL's defaults (`algorithms/offline/cql.py`), the paper's CQL
//! baseline:
//! - a tanh-Gaussian actor: an MLP gives (mean, log σ) per action dim, log σ ← m·log σ + o with
//!   two learned scalars (m = 1, o = −1 at the start), clamped to [−20, 2]; actions are
//!   u = tanh(mean + σ·ε), log π(u|s) = Σ [log N(x; mean, σ) − 2(log 2 − x − softplus(−2x))];
//! - twin critics and their Polyak targets; the backup r + γ(1 − d)·min Q'(s', u'), u' ~ π(s'),
//!   without an entropy term;
//! - the conservative penalty α_cql · (logsumexp_j Q(s, u_j) − Q(s, a)) per critic over N random
//!   uniform actions, N policy actions at s and N at s' (all scored at s), each minus the log
//!   of its density (importance sampling: log 0.5^A for the uniform ones, log π for the others);
//! - SAC's entropy temperature tuned to the target entropy −A (its Adam at the policy's lr);
//! - states normalized by the dataset's mean and std (+ 1e-3); at evaluation the action is
//!   tanh(mean).
//!
//! Actions are in u-space [−1, 1]^A inside CQL (the dataset's actions are mapped there through
//! the task's bounds, so the random actions' density is the one above); on tasks with bounds
//! ±1 (the locomotion tasks) this is CORL's `max_action` scaling exactly.
//!
//! A run folder holds `config.toml` ([`CqlConfig`], `algo = "cql"`), `metrics.jsonl` and at every
//! checkpoint `cql.safetensors` (actor, critics, targets, temperature, state normalizer),
//! `optim.safetensors` (the three Adams' moments), `state.json`, and `policy.safetensors` +
//! `policy.json`: the deterministic policy tanh(mean) with the normalizer folded into its first
//! layer, a plain actor file that `d3d eval --policy` and `d3d collect --policy` load like a
//! TD3 one. Batches come from a seeded stream and the noise of step i from libtorch seeded by
//! (seed, i), so a resumed run repeats the uninterrupted one (same device and thread count).

use std::path::Path;
use std::time::Instant;

use d3d_core::dataset::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Init, Module};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint;
use crate::mlp::Mlp;
use crate::policy::{write_meta, PolicyMeta};
use crate::run::RunFolder;
use crate::training::{run_err, soft_update, step_seed, uniform_rows, ControlFlow, TrainError};
use crate::{NnError, Preset};

/// The `algo` tag of a CQL run folder's `config.toml`.
pub const ALGO: &str = "cql";
/// The run's config file.
pub const CONFIG_FILE: &str = "config.toml";
/// The deterministic policy a CQL run makes (and `policy.json` beside it).
pub const POLICY_FILE: &str = "policy.safetensors";
const MODEL_FILE: &str = "cql.safetensors";
const OPTIM_FILE: &str = "optim.safetensors";
/// Added to the dataset's state std (CORL's `compute_mean_std` eps).
const STD_EPS: f64 = 1e-3;
const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;
const STEP_SALT: u64 = 0xC01_5EED_0C9F_u64;

/// A CQL run's settings (defaults: CORL's `cql.py`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CqlConfig {
    /// Gymnasium ID of the task.
    pub env: String,
    pub preset: Preset,
    pub seed: u64,
    /// Hidden widths of the actor's MLP (CORL: 3 × 256).
    pub actor_hidden: Vec<i64>,
    /// Hidden widths of each critic (CORL: 3 × 256).
    pub critic_hidden: Vec<i64>,
    /// Adam's learning rate of the actor and of the entropy temperature (CORL: 3e-5).
    pub policy_lr: f64,
    /// Adam's learning rate of the critics (CORL: 3e-4).
    pub critic_lr: f64,
    pub batch_size: usize,
    /// Discount γ.
    pub gamma: f64,
    /// Polyak rate of the target critics, every step.
    pub tau: f64,
    /// Weight α_cql of the conservative penalty (CORL: 10).
    pub cql_alpha: f64,
    /// Sampled actions N per kind (random, policy at s, policy at s').
    pub cql_n_actions: usize,
    /// Temperature of the logsumexp.
    pub cql_temp: f64,
    /// Subtract each sampled action's log density inside the logsumexp (CORL: true); without
    /// it, the logsumexp also takes Q(s, a) of the data and the densities are left out.
    pub importance_sample: bool,
    /// Orthogonal init of the critics (gain √2, last layer 1e-2, zero biases; CORL: true).
    pub orthogonal_init: bool,
    /// Normalize states by the dataset's mean and std (CORL: true).
    pub normalize_states: bool,
    pub train_steps: usize,
    /// Steps between metrics lines.
    pub log_every: usize,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
}

impl CqlConfig {
    /// `paper`: CORL's CQL (1M steps); `cpu`: the same algorithm and networks with batch 64
    /// and 100k steps (55 ms an update on one core: about 1.6 h); `tiny`: tests.
    pub fn preset(preset: Preset, env: &str) -> Self {
        let (hidden, batch_size, n_actions, train_steps, log_every, checkpoint_every) = match preset
        {
            Preset::Paper => (vec![256; 3], 256, 10, 1_000_000, 1000, 50_000),
            Preset::Cpu => (vec![256; 3], 64, 10, 100_000, 1000, 10_000),
            Preset::Tiny => (vec![32, 32], 32, 4, 200, 20, 100),
        };
        Self {
            env: env.to_string(),
            preset,
            seed: 0,
            actor_hidden: hidden.clone(),
            critic_hidden: hidden,
            policy_lr: 3e-5,
            critic_lr: 3e-4,
            batch_size,
            gamma: 0.99,
            tau: 5e-3,
            cql_alpha: 10.0,
            cql_n_actions: n_actions,
            cql_temp: 1.0,
            importance_sample: true,
            orthogonal_init: true,
            normalize_states: true,
            train_steps,
            log_every,
            checkpoint_every,
        }
    }

    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: &str| Err(NnError::Invalid(m.to_string()));
        use crate::limits::{at_most, BATCH, DEPTH, WIDTH};
        for (what, hidden) in [
            ("actor_hidden", &self.actor_hidden),
            ("critic_hidden", &self.critic_hidden),
        ] {
            at_most(what, hidden.len(), DEPTH)?;
            if hidden.is_empty() || hidden.iter().any(|h| *h < 1) {
                return Err(NnError::Invalid(format!(
                    "{what} must list at least one positive width"
                )));
            }
            for h in hidden {
                at_most(what, *h as usize, WIDTH)?;
            }
        }
        at_most("batch_size", self.batch_size, BATCH)?;
        at_most("cql_n_actions", self.cql_n_actions, 1024)?;
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(positive(self.policy_lr) && positive(self.critic_lr)) {
            return bad("policy_lr and critic_lr must be positive numbers");
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return bad("gamma must be in [0, 1)");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau must be in (0, 1]");
        }
        if !(self.cql_alpha.is_finite() && self.cql_alpha >= 0.0) {
            return bad("cql_alpha must be a number ≥ 0");
        }
        if !positive(self.cql_temp) {
            return bad("cql_temp must be a positive number");
        }
        if self.batch_size == 0 || self.train_steps == 0 || self.cql_n_actions == 0 {
            return bad("batch_size, cql_n_actions and train_steps must be at least 1");
        }
        Ok(())
    }
}

/// Reads a CQL run's `config.toml`.
pub fn read_config(dir: &Path) -> Result<CqlConfig, TrainError> {
    let path = dir.join(CONFIG_FILE);
    let text =
        std::fs::read_to_string(&path).map_err(|e| run_err(&path, format!("cannot read ({e})")))?;
    let cfg: CqlConfig = crate::run::parse_config(&text)
        .map_err(|e| run_err(&path, format!("not a CQL config ({e})")))?;
    cfg.validate().map_err(|e| run_err(&path, e))?;
    Ok(cfg)
}

// ------------------------------------------------------------------------------------ networks

/// `nn.init.xavier_uniform_(w, gain)`: U(−b, b), b = gain·√(6 / (fan_in + fan_out)).
fn xavier(gain: f64, fan_in: i64, fan_out: i64) -> Init {
    let b = gain * (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// The tanh-Gaussian actor: MLP(s) → (mean, log σ); hidden layers with PyTorch's default
/// init, the last with Xavier-uniform gain 1e-2 and zero bias (CORL's actor).
pub struct TanhGaussian {
    net: Mlp,
    log_std_mult: Tensor,
    log_std_offset: Tensor,
    act_dim: i64,
}

impl TanhGaussian {
    pub fn new(p: nn::Path, obs_dim: usize, act_dim: usize, hidden: &[i64]) -> Self {
        let a = act_dim as i64;
        let mut dims = vec![obs_dim as i64];
        dims.extend_from_slice(hidden);
        dims.push(2 * a);
        let last = dims.len() - 2;
        let net = Mlp::with_init(&p / "net", &dims, |i, fan_in, fan_out| {
            (i == last).then(|| (xavier(1e-2, fan_in, fan_out), Init::Const(0.0)))
        });
        Self {
            net,
            log_std_mult: p.var("log_std_mult", &[], Init::Const(1.0)),
            log_std_offset: p.var("log_std_offset", &[], Init::Const(-1.0)),
            act_dim: a,
        }
    }

    /// (mean, log σ clamped) for obs [..., obs_dim], each [..., act_dim].
    pub fn dist(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(obs);
        let mean = out.narrow(-1, 0, self.act_dim);
        let log_std =
            out.narrow(-1, self.act_dim, self.act_dim) * &self.log_std_mult + &self.log_std_offset;
        (mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX))
    }

    /// The reparameterized sample u = tanh(mean + σ·ε) and its log-density Σ log π(u|s)
    /// ([..., act_dim] and [...]), for noise ε of the shape of the mean.
    /// With obs [B, obs] and ε [B, N, A], N actions per state.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.dist(&repeat_for(obs, eps));
        let std = log_std.exp();
        let x = &mean + &std * eps;
        // torch.distributions: Normal.log_prob(x) − TanhTransform.log_abs_det_jacobian(x)
        let normal = -(&x - &mean).square() / (std.square() * 2.0)
            - std.log()
            - (2.0 * std::f64::consts::PI).sqrt().ln();
        let ladj = (-&x - (&x * -2.0).softplus() + std::f64::consts::LN_2) * 2.0;
        let log_prob = (normal - ladj).sum_dim_intlist(-1, false, Kind::Float);
        (x.tanh(), log_prob)
    }

    /// The evaluation action tanh(mean).
    pub fn deterministic(&self, obs: &Tensor) -> Tensor {
        self.dist(obs).0.tanh()
    }
}

/// States [B, obs] as [B, N, obs] when `per` is [B, N, ·] (N actions per state), else as is.
fn repeat_for(obs: &Tensor, per: &Tensor) -> Tensor {
    if per.dim() == 3 && obs.dim() == 2 {
        let s = per.size();
        obs.unsqueeze(1).expand([s[0], s[1], obs.size()[1]], false)
    } else {
        obs.shallow_clone()
    }
}

/// One critic Q(s, u): s [B, obs] with u [B, A] → [B], or with u [B, N, A] → [B, N].
pub struct QNet {
    net: Mlp,
}

impl QNet {
    pub fn new(p: nn::Path, obs_dim: usize, act_dim: usize, hidden: &[i64], ortho: bool) -> Self {
        let mut dims = vec![(obs_dim + act_dim) as i64];
        dims.extend_from_slice(hidden);
        dims.push(1);
        let last = dims.len() - 2;
        let net = Mlp::with_init(&p / "net", &dims, |i, fan_in, fan_out| {
            let gain = if i == last { 1e-2 } else { 2f64.sqrt() };
            match (ortho, i == last) {
                (true, _) => Some((Init::Orthogonal { gain }, Init::Const(0.0))),
                (false, true) => Some((xavier(1e-2, fan_in, fan_out), Init::Const(0.0))),
                (false, false) => None,
            }
        });
        Self { net }
    }

    pub fn forward(&self, obs: &Tensor, u: &Tensor) -> Tensor {
        self.net
            .forward(&Tensor::cat(&[repeat_for(obs, u), u.shallow_clone()], -1))
            .squeeze_dim(-1)
    }
}

/// Twin critics under one path (`q1`, `q2`).
pub struct Twin {
    pub q1: QNet,
    pub q2: QNet,
}

impl Twin {
    fn new(p: nn::Path, obs_dim: usize, act_dim: usize, cfg: &CqlConfig) -> Self {
        let h = &cfg.critic_hidden;
        Self {
            q1: QNet::new(&p / "q1", obs_dim, act_dim, h, cfg.orthogonal_init),
            q2: QNet::new(&p / "q2", obs_dim, act_dim, h, cfg.orthogonal_init),
        }
    }

    fn both(&self, obs: &Tensor, u: &Tensor) -> (Tensor, Tensor) {
        (self.q1.forward(obs, u), self.q2.forward(obs, u))
    }

    fn min(&self, obs: &Tensor, u: &Tensor) -> Tensor {
        let (a, b) = self.both(obs, u);
        a.minimum(&b)
    }
}

// --------------------------------------------------------------------------------- the update

/// A mini-batch in CQL's spaces: normalized states, u-space actions.
pub struct CqlBatch {
    /// [B, obs]
    pub obs: Tensor,
    /// [B, A] in [−1, 1]
    pub actions: Tensor,
    /// [B]
    pub rewards: Tensor,
    /// [B, obs]
    pub next_obs: Tensor,
    /// [B]: 1 where the transition ended in a terminal state.
    pub dones: Tensor,
}

/// The random draws of one update, so that a reference can repeat it exactly.
pub struct CqlNoise {
    /// ε of the policy action at s, [B, A].
    pub pi: Tensor,
    /// ε of the backup's action at s', [B, A].
    pub next: Tensor,
    /// The uniform actions of the penalty, [B, N, A] in [−1, 1].
    pub random: Tensor,
    /// ε of the penalty's N policy actions at s, [B, N, A].
    pub current: Tensor,
    /// ε of the penalty's N policy actions at s', [B, N, A].
    pub next_n: Tensor,
}

impl CqlNoise {
    /// Draws from libtorch's generator, in the field order.
    pub fn draw(batch: i64, n: i64, act_dim: i64, device: Device) -> Self {
        let opts = (Kind::Float, device);
        Self {
            pi: Tensor::randn([batch, act_dim], opts),
            next: Tensor::randn([batch, act_dim], opts),
            random: Tensor::rand([batch, n, act_dim], opts) * 2.0 - 1.0,
            current: Tensor::randn([batch, n, act_dim], opts),
            next_n: Tensor::randn([batch, n, act_dim], opts),
        }
    }
}

/// The values of one update (before its optimizer steps).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct CqlLosses {
    pub policy: f64,
    pub alpha_loss: f64,
    /// The entropy temperature the policy loss used.
    pub alpha: f64,
    pub q1: f64,
    pub q2: f64,
    /// α_cql · (logsumexp − Q(s, a)), per critic.
    pub cql1: f64,
    pub cql2: f64,
    /// Mean Q1(s, a) over the batch.
    pub q_mean: f64,
    /// Mean backup target.
    pub target_mean: f64,
    pub log_pi: f64,
}

/// The conservative penalty of one critic: mean over the batch of
/// temp · logsumexp_j(q_j / temp) − Q(s, a), where `ood` [B, M] are the scores inside the
/// logsumexp and `q_data` [B] the dataset actions' Q.
pub fn cql_penalty(ood: &Tensor, q_data: &Tensor, temp: f64) -> Tensor {
    ((ood / temp).logsumexp([1i64].as_slice(), false) * temp - q_data).mean(Kind::Float)
}

/// The actor, critics, targets and temperature with their optimizers.
pub struct CqlModel {
    pub cfg: CqlConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    step: usize,
    actor_vs: nn::VarStore,
    critic_vs: nn::VarStore,
    target_vs: nn::VarStore,
    alpha_vs: nn::VarStore,
    norm_vs: nn::VarStore,
    pub actor: TanhGaussian,
    critic: Twin,
    target: Twin,
    log_alpha: Tensor,
    /// State normalizer (mean, std), [obs] each; (0, 1) without normalization.
    mean: Tensor,
    std: Tensor,
    opt_actor: Adam,
    opt_critic: Adam,
    opt_alpha: Adam,
}

impl CqlModel {
    /// A fresh model (libtorch seeded by the config's seed) with the normalizer (mean, std).
    pub fn new(cfg: &CqlConfig, obs_dim: usize, act_dim: usize, mean: &[f32], std: &[f32]) -> Self {
        Self::on(cfg, obs_dim, act_dim, mean, std, Device::Cpu)
    }

    fn on(
        cfg: &CqlConfig,
        obs_dim: usize,
        act_dim: usize,
        mean: &[f32],
        std: &[f32],
        device: Device,
    ) -> Self {
        tch::manual_seed(cfg.seed as i64);
        let actor_vs = nn::VarStore::new(device);
        let actor = TanhGaussian::new(actor_vs.root() / "pi", obs_dim, act_dim, &cfg.actor_hidden);
        let critic_vs = nn::VarStore::new(device);
        let critic = Twin::new(critic_vs.root(), obs_dim, act_dim, cfg);
        let mut target_vs = nn::VarStore::new(device);
        let target = Twin::new(target_vs.root(), obs_dim, act_dim, cfg);
        target_vs
            .copy(&critic_vs)
            .expect("target critics have the critics' variables");
        target_vs.freeze();
        let alpha_vs = nn::VarStore::new(device);
        let log_alpha = alpha_vs.root().var("log_alpha", &[], Init::Const(0.0));
        let mut norm_vs = nn::VarStore::new(device);
        let o = obs_dim as i64;
        let m = norm_vs
            .root()
            .var_copy("mean", &Tensor::from_slice(mean).view([o]));
        let s = norm_vs
            .root()
            .var_copy("std", &Tensor::from_slice(std).view([o]));
        norm_vs.freeze();
        let no_decay = |_: &str, _: &Tensor| false;
        Self {
            opt_actor: Adam::new(&actor_vs, no_decay),
            opt_critic: Adam::new(&critic_vs, no_decay),
            opt_alpha: Adam::new(&alpha_vs, no_decay),
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            step: 0,
            actor_vs,
            critic_vs,
            target_vs,
            alpha_vs,
            norm_vs,
            actor,
            critic,
            target,
            log_alpha,
            mean: m,
            std: s,
        }
    }

    /// Updates taken.
    pub fn step(&self) -> usize {
        self.step
    }

    /// The variables of the trained stores, by store (`actor`, `critic`, `target`, `alpha`).
    pub fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [
            ("actor", &self.actor_vs),
            ("critic", &self.critic_vs),
            ("target", &self.target_vs),
            ("alpha", &self.alpha_vs),
        ]
    }

    /// Loads every store's variables from a safetensors file written by [`checkpoint::save`]
    /// with the names of [`CqlModel::stores`] (the targets included).
    pub fn load_weights(&mut self, path: &Path) -> Result<(), NnError> {
        checkpoint::load(
            path,
            &mut [
                ("actor", &mut self.actor_vs),
                ("critic", &mut self.critic_vs),
                ("target", &mut self.target_vs),
                ("alpha", &mut self.alpha_vs),
            ],
        )
    }

    /// Observations [.., obs] → normalized.
    pub fn normalize(&self, obs: &Tensor) -> Tensor {
        (obs - &self.mean) / &self.std
    }

    /// The policy, temperature and critic losses of `b` with the draws `noise`, before any
    /// step: (policy loss, temperature loss, critic loss, the logged values).
    fn losses(&self, b: &CqlBatch, noise: &CqlNoise) -> (Tensor, Tensor, Tensor, CqlLosses) {
        let a = self.act_dim as f64;
        let (new_u, log_pi) = self.actor.sample(&b.obs, &noise.pi);
        // target entropy −A
        let alpha_loss = -(&self.log_alpha * (log_pi.detach() - a)).mean(Kind::Float);
        let alpha = self.log_alpha.exp().detach();
        let policy_loss = (&alpha * &log_pi - self.critic.min(&b.obs, &new_u)).mean(Kind::Float);

        let (q1, q2) = self.critic.both(&b.obs, &b.actions);
        let (target, ood_u) = tch::no_grad(|| {
            let (next_u, _) = self.actor.sample(&b.next_obs, &noise.next);
            let next_q = self.target.min(&b.next_obs, &next_u);
            let target = &b.rewards + (1.0 - &b.dones) * self.cfg.gamma * next_q;
            let (cur_u, cur_lp) = self.actor.sample(&b.obs, &noise.current);
            let (nxt_u, nxt_lp) = self.actor.sample(&b.next_obs, &noise.next_n);
            (target, [(cur_u, cur_lp), (nxt_u, nxt_lp)])
        });
        let q1_loss = q1.mse_loss(&target, tch::Reduction::Mean);
        let q2_loss = q2.mse_loss(&target, tch::Reduction::Mean);
        let random_density = a * 0.5f64.ln();
        let penalty = |q: &QNet, q_data: &Tensor| {
            let rand = q.forward(&b.obs, &noise.random);
            let [(cur_u, cur_lp), (nxt_u, nxt_lp)] = &ood_u;
            let cur = q.forward(&b.obs, cur_u);
            let nxt = q.forward(&b.obs, nxt_u);
            let ood = if self.cfg.importance_sample {
                Tensor::cat(&[rand - random_density, nxt - nxt_lp, cur - cur_lp], 1)
            } else {
                Tensor::cat(&[rand, q_data.unsqueeze(1), nxt, cur], 1)
            };
            cql_penalty(&ood, q_data, self.cfg.cql_temp) * self.cfg.cql_alpha
        };
        let cql1 = penalty(&self.critic.q1, &q1);
        let cql2 = penalty(&self.critic.q2, &q2);
        let qf_loss = &q1_loss + &q2_loss + &cql1 + &cql2;
        let v = |t: &Tensor| t.double_value(&[]);
        let stats = CqlLosses {
            policy: v(&policy_loss),
            alpha_loss: v(&alpha_loss),
            alpha: v(&alpha),
            q1: v(&q1_loss),
            q2: v(&q2_loss),
            cql1: v(&cql1),
            cql2: v(&cql2),
            q_mean: v(&q1.mean(Kind::Float)),
            target_mean: v(&target.mean(Kind::Float)),
            log_pi: v(&log_pi.mean(Kind::Float)),
        };
        (policy_loss, alpha_loss, qf_loss, stats)
    }

    /// One update with the draws `noise`: the temperature, actor and critic steps from losses
    /// all computed before any step (as CORL orders them), then the targets' Polyak step. The
    /// gradients of the update stay on the variables until the next one.
    pub fn update_with(&mut self, b: &CqlBatch, noise: &CqlNoise) -> CqlLosses {
        let (policy_loss, alpha_loss, qf_loss, stats) = self.losses(b, noise);
        self.opt_alpha.zero_grad();
        alpha_loss.backward();
        self.opt_alpha.step(self.cfg.policy_lr, 0.0, None);
        self.opt_actor.zero_grad();
        policy_loss.backward();
        self.opt_actor.step(self.cfg.policy_lr, 0.0, None);
        // the policy loss also left gradients on the critics: cleared before their own
        self.opt_critic.zero_grad();
        qf_loss.backward();
        self.opt_critic.step(self.cfg.critic_lr, 0.0, None);
        soft_update(&mut self.target_vs, &self.critic_vs, self.cfg.tau);
        self.step += 1;
        stats
    }

    /// One update with noise drawn from libtorch's generator.
    pub fn update(&mut self, b: &CqlBatch) -> CqlLosses {
        let s = b.actions.size();
        let noise = CqlNoise::draw(s[0], self.cfg.cql_n_actions as i64, s[1], b.obs.device());
        self.update_with(b, &noise)
    }

    /// The deterministic policy with the normalizer folded into its first layer: tensors
    /// `actor.pi.l*` of an [`crate::actor::Actor`] with the actor's hidden widths.
    pub fn policy_tensors(&self) -> Vec<(String, Tensor)> {
        let vars = self.actor_vs.variables();
        let n = self.cfg.actor_hidden.len() + 1;
        let a = self.act_dim as i64;
        (0..n)
            .flat_map(|i| {
                let w = &vars[&format!("pi.net.l{i}.weight")];
                let b = &vars[&format!("pi.net.l{i}.bias")];
                let (w, b) = if i == 0 {
                    // W((x − μ)/σ) + b = (W/σ) x + (b − (W/σ) μ)
                    let w = w / self.std.unsqueeze(0);
                    let b = b - w.matmul(&self.mean);
                    (w, b)
                } else if i == n - 1 {
                    // the mean's rows of the last layer
                    (w.narrow(0, 0, a), b.narrow(0, 0, a))
                } else {
                    (w.shallow_clone(), b.shallow_clone())
                };
                let cpu = |t: Tensor| t.detach().to_device(Device::Cpu).contiguous();
                [
                    (format!("actor.pi.l{i}.weight"), cpu(w)),
                    (format!("actor.pi.l{i}.bias"), cpu(b)),
                ]
            })
            .collect()
    }

    /// Writes the model, the optimizers' moments and the policy file into `dir`.
    fn save(&self, dir: &Path, meta: &PolicyMeta) -> Result<(), NnError> {
        let [a, c, t, al] = self.stores();
        checkpoint::save(
            &dir.join(MODEL_FILE),
            &[a, c, t, al, ("norm", &self.norm_vs)],
        )?;
        let mut moments = Vec::new();
        for (prefix, opt) in [
            ("actor", &self.opt_actor),
            ("critic", &self.opt_critic),
            ("alpha", &self.opt_alpha),
        ] {
            moments.extend(
                opt.named()
                    .into_iter()
                    .map(|(k, v)| (format!("{prefix}.{k}"), v)),
            );
        }
        checkpoint::write_tensors(&dir.join(OPTIM_FILE), &moments)?;
        let weights = dir.join(POLICY_FILE);
        checkpoint::write_tensors(&weights, &tch::no_grad(|| self.policy_tensors()))?;
        write_meta(
            &weights,
            &PolicyMeta {
                step: self.step,
                ..meta.clone()
            },
        )
    }

    /// The model of the last checkpoint in `dir`.
    fn load(
        cfg: &CqlConfig,
        dir: &Path,
        obs_dim: usize,
        act_dim: usize,
        step: usize,
        device: Device,
    ) -> Result<Self, NnError> {
        let o = vec![0f32; obs_dim];
        let mut m = Self::on(cfg, obs_dim, act_dim, &o, &o, device);
        let path = checkpoint::file(dir, MODEL_FILE);
        m.load_weights(&path)?;
        checkpoint::load(&path, &mut [("norm", &mut m.norm_vs)])?;
        let opt_path = checkpoint::file(dir, OPTIM_FILE);
        let tensors = Tensor::read_safetensors(&opt_path).map_err(|e| {
            NnError::file(&opt_path, format!("not a readable safetensors file ({e})"))
        })?;
        for (prefix, opt) in [
            ("actor.", &mut m.opt_actor),
            ("critic.", &mut m.opt_critic),
            ("alpha.", &mut m.opt_alpha),
        ] {
            let mine: Vec<(String, Tensor)> = tensors
                .iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix(prefix)
                        .map(|k| (k.to_string(), v.shallow_clone()))
                })
                .collect();
            opt.set_moments(&mine, step)
                .map_err(|e| NnError::file(&opt_path, e))?;
        }
        m.step = step;
        Ok(m)
    }
}

// ------------------------------------------------------------------------------------ the data

/// The dataset as CQL's transitions on `device`: normalized states, u-space actions, rewards,
/// next states and terminal flags. Next states are the file's `next_observations` where it
/// has them, else the following row (D4RL's `qlearning_dataset`: time-limit rows, whose next
/// state is not in the file, and the last row are left out).
pub struct Transitions {
    obs: Tensor,
    actions: Tensor,
    rewards: Tensor,
    next_obs: Tensor,
    dones: Tensor,
    len: usize,
}

/// The state mean and std (+ 1e-3, population std) over the rows of `obs` [N·dim].
pub fn state_stats(obs: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let (mean, std) = d3d_core::sequence::mean_std(obs, dim);
    (
        mean.iter().map(|m| *m as f32).collect(),
        std.iter().map(|s| (s + STD_EPS) as f32).collect(),
    )
}

impl Transitions {
    /// The transitions of `ds` (actions mapped to u-space through `low`/`high`) and the
    /// normalizer (mean, std) their states were normalized with.
    pub fn new(
        ds: &Dataset,
        low: &[f32],
        high: &[f32],
        normalize: bool,
        device: Device,
    ) -> Result<(Self, Vec<f32>, Vec<f32>), NnError> {
        let (od, ad) = (ds.obs_dim, ds.act_dim);
        let keep: Vec<usize> = (0..ds.len())
            .filter(|&i| {
                ds.next_observations.is_some()
                    || (ds.terminals[i] || (!ds.timeouts[i] && i + 1 < ds.len()))
            })
            .collect();
        if keep.is_empty() {
            return Err(NnError::Invalid(
                "the dataset has no transition with a next state".into(),
            ));
        }
        let mut obs = Vec::with_capacity(keep.len() * od);
        let mut next = Vec::with_capacity(keep.len() * od);
        let mut acts = Vec::with_capacity(keep.len() * ad);
        let (mut rew, mut done) = (Vec::new(), Vec::new());
        for &i in &keep {
            obs.extend_from_slice(ds.observation(i));
            match ds.next_observation(i) {
                Some(n) => next.extend_from_slice(n),
                // a terminal last row has no next state: its backup does not use one
                None if i + 1 == ds.len() => next.extend_from_slice(ds.observation(i)),
                None => next.extend_from_slice(ds.observation(i + 1)),
            }
            for ((x, l), h) in ds.action(i).iter().zip(low).zip(high) {
                let half = 0.5 * (h - l);
                let u = if half > 0.0 {
                    (x - 0.5 * (l + h)) / half
                } else {
                    0.0
                };
                acts.push(u.clamp(-1.0, 1.0));
            }
            rew.push(ds.rewards[i]);
            done.push(if ds.terminals[i] { 1f32 } else { 0.0 });
        }
        let (mean, std) = if normalize {
            state_stats(&obs, od)
        } else {
            (vec![0.0; od], vec![1.0; od])
        };
        let rows = |v: &[f32], dim: usize| {
            Tensor::from_slice(v)
                .view([keep.len() as i64, dim as i64])
                .to_device(device)
        };
        let m = Tensor::from_slice(&mean).to_device(device);
        let s = Tensor::from_slice(&std).to_device(device);
        let t = Self {
            obs: (rows(&obs, od) - &m) / &s,
            next_obs: (rows(&next, od) - &m) / &s,
            actions: rows(&acts, ad),
            rewards: Tensor::from_slice(&rew).to_device(device),
            dones: Tensor::from_slice(&done).to_device(device),
            len: keep.len(),
        };
        Ok((t, mean, std))
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The rows `idx`.
    pub fn batch(&self, idx: &Tensor) -> CqlBatch {
        CqlBatch {
            obs: self.obs.index_select(0, idx),
            actions: self.actions.index_select(0, idx),
            rewards: self.rewards.index_select(0, idx),
            next_obs: self.next_obs.index_select(0, idx),
            dones: self.dones.index_select(0, idx),
        }
    }
}

// -------------------------------------------------------------------------------- the training

/// What the progress callback sees after every step.
#[derive(Debug, Clone, Default)]
pub struct CqlProgress {
    pub step: usize,
    pub total: usize,
    pub losses: CqlLosses,
}

/// Trains CQL on `ds` into `dir` (continuing its last checkpoint when `resume`; `cfg` may
/// then change `train_steps` only). `meta` describes the policy file (env, dims, bounds); its
/// `step`, `seed` and `hidden` are set here. Returns the trained model.
pub fn train_cql(
    cfg: &CqlConfig,
    meta: PolicyMeta,
    ds: &Dataset,
    dir: &Path,
    resume: bool,
    device: Device,
    on_progress: &mut dyn FnMut(&CqlProgress) -> ControlFlow<()>,
) -> Result<CqlModel, TrainError> {
    cfg.validate()?;
    if ds.is_empty() || ds.obs_dim != meta.obs_dim || ds.act_dim != meta.act_dim {
        return Err(TrainError::Nn(NnError::Invalid(format!(
            "CQL needs a non-empty dataset of {}/{} obs/act dims, got {} transitions of {}/{}",
            meta.obs_dim,
            meta.act_dim,
            ds.len(),
            ds.obs_dim,
            ds.act_dim
        ))));
    }
    let meta = PolicyMeta {
        seed: cfg.seed,
        hidden: cfg.actor_hidden.clone(),
        eval_return: None,
        ..meta
    };
    let run = RunFolder::create(dir, CONFIG_FILE)?;
    let (data, mean, std) = Transitions::new(
        ds,
        &meta.action_low,
        &meta.action_high,
        cfg.normalize_states,
        device,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xc01_0000);
    let mut model = if run.resumable(resume) {
        let saved = read_config(dir)?;
        if saved
            != (CqlConfig {
                train_steps: saved.train_steps,
                ..cfg.clone()
            })
        {
            return Err(run.different_run(&saved.env, saved.seed));
        }
        let step = crate::policy::read_meta(&checkpoint::file(dir, POLICY_FILE))?.step;
        let model = CqlModel::load(cfg, dir, meta.obs_dim, meta.act_dim, step, device)?;
        rng = run.resume_rng(model.step())?;
        model
    } else {
        run.start_fresh(resume)?;
        CqlModel::on(cfg, meta.obs_dim, meta.act_dim, &mean, &std, device)
    };
    run.write_config(ALGO, cfg)?;
    let mut sum = CqlSums::default();
    let mut t_log = Instant::now();
    while model.step() < cfg.train_steps {
        tch::manual_seed(step_seed(STEP_SALT, cfg.seed, model.step()));
        let batch = data.batch(&uniform_rows(&mut rng, data.len(), cfg.batch_size, device));
        let l = model.update(&batch);
        sum.add(&l);
        let step = model.step();
        let last = step == cfg.train_steps;
        if step.is_multiple_of(cfg.log_every.max(1)) || last {
            let secs = t_log.elapsed().as_secs_f64();
            run.log(&sum.line(step, secs))?;
            sum = CqlSums::default();
            t_log = Instant::now();
        }
        let checkpointed = step.is_multiple_of(cfg.checkpoint_every.max(1)) || last;
        if checkpointed {
            run.checkpoint(step, &rng, |stage| model.save(stage, &meta))?;
        }
        let flow = on_progress(&CqlProgress {
            step,
            total: cfg.train_steps,
            losses: l,
        });
        if flow.is_break() && !last {
            return Err(run.interrupt(step, checkpointed, &rng, |stage| model.save(stage, &meta)));
        }
    }
    Ok(model)
}

/// Sums of the logged values over a logging interval.
#[derive(Default)]
struct CqlSums {
    sum: [f64; 8],
    n: usize,
}

impl CqlSums {
    const KEYS: [&'static str; 8] = [
        "loss/policy",
        "loss/alpha",
        "loss/q",
        "loss/cql",
        "alpha",
        "q/data",
        "q/target",
        "log_pi",
    ];

    fn add(&mut self, l: &CqlLosses) {
        let v = [
            l.policy,
            l.alpha_loss,
            0.5 * (l.q1 + l.q2),
            0.5 * (l.cql1 + l.cql2),
            l.alpha,
            l.q_mean,
            l.target_mean,
            l.log_pi,
        ];
        for (s, x) in self.sum.iter_mut().zip(v) {
            *s += x;
        }
        self.n += 1;
    }

    fn line(&self, step: usize, secs: f64) -> serde_json::Value {
        let mut line = serde_json::json!({ "step": step });
        let n = self.n.max(1) as f64;
        for (k, s) in Self::KEYS.iter().zip(self.sum) {
            line[*k] = (s / n).into();
        }
        line["time/it_per_sec"] = (self.n as f64 / secs.max(1e-9)).into();
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The penalty against values worked by hand: for Q = [[1, 2, 3], [0, 0, 0]] over the
    /// sampled actions and Q(s, a) = [2, −1], temp 1: logsumexp = [3 + ln(1 + e⁻¹ + e⁻²),
    /// ln 3]; minus the data's Q and averaged.
    #[test]
    fn penalty_matches_the_hand_computed_value() {
        let ood = Tensor::from_slice(&[1f32, 2., 3., 0., 0., 0.]).view([2, 3]);
        let data = Tensor::from_slice(&[2f32, -1.]);
        let e = std::f64::consts::E;
        let lse0 = 3.0 + (1.0 + 1.0 / e + 1.0 / (e * e)).ln();
        let lse1 = 3f64.ln();
        let want = 0.5 * ((lse0 - 2.0) + (lse1 + 1.0));
        let got = cql_penalty(&ood, &data, 1.0).double_value(&[]);
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        // temp 2: 2·ln Σ exp(q/2)
        let lse0 = 2.0 * ((0.5f64).exp() + 1f64.exp() + 1.5f64.exp()).ln();
        let lse1 = 2.0 * 3f64.ln();
        let want = 0.5 * ((lse0 - 2.0) + (lse1 + 1.0));
        let got = cql_penalty(&ood, &data, 2.0).double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn log_prob_is_the_tanh_gaussians() {
        // against the change of variables on u = tanh(x): log N(x) − log(1 − u²)
        let vs = nn::VarStore::new(Device::Cpu);
        let pi = TanhGaussian::new(vs.root(), 2, 1, &[4]);
        let obs = Tensor::from_slice(&[0.5f32, -0.2]).view([1, 2]);
        let (mean, log_std) = pi.dist(&obs);
        let (m, ls) = (mean.double_value(&[0, 0]), log_std.double_value(&[0, 0]));
        assert!(
            (ls + 1.0).abs() < 0.1,
            "log σ starts near the offset −1: {ls}"
        );
        let eps = Tensor::from_slice(&[0.7f32]).view([1, 1]);
        let (u, lp) = pi.sample(&obs, &eps);
        let x = m + ls.exp() * 0.7;
        let want = -0.5 * 0.49
            - ls
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - x.tanh().powi(2)).ln();
        assert!((u.double_value(&[0, 0]) - x.tanh()).abs() < 1e-6);
        assert!(
            (lp.double_value(&[0]) - want).abs() < 1e-5,
            "{lp} vs {want}"
        );
    }

    #[test]
    fn critics_start_orthogonal_with_zero_biases() {
        let cfg = CqlConfig::preset(Preset::Tiny, "Hopper-v4");
        let vs = nn::VarStore::new(Device::Cpu);
        let _twin = Twin::new(vs.root(), 11, 3, &cfg);
        let v = vs.variables();
        let w = &v["q1.net.l1.weight"]; // 32×32, gain √2
        let gram = w.matmul(&w.tr());
        let eye = Tensor::eye(32, (Kind::Float, Device::Cpu)) * 2.0;
        assert!((gram - eye).abs().max().double_value(&[]) < 1e-4);
        for k in ["q1.net.l0.bias", "q2.net.l2.bias"] {
            assert_eq!(v[k].abs().max().double_value(&[]), 0.0, "{k}");
        }
        // the last layer: one row of norm 1e-2
        let last = &v["q2.net.l2.weight"];
        let n = last.square().sum(Kind::Float).sqrt().double_value(&[]);
        assert!((n - 1e-2).abs() < 1e-6, "{n}");
    }

    #[test]
    fn stats_and_transitions_follow_qlearning_dataset() {
        // two episodes: a timeout after 2 rows, then a terminal after 2
        let ds = Dataset::new(
            1,
            1,
            vec![0., 1., 10., 11.],
            vec![0.5, -2., 3., 1.],
            vec![1., 2., 3., 4.],
            vec![false, false, false, true],
            vec![false, true, false, false],
        )
        .expect("dataset");
        let (t, mean, std) =
            Transitions::new(&ds, &[-1.0], &[1.0], false, Device::Cpu).expect("transitions");
        assert_eq!(t.len(), 3, "the timeout row is left out");
        assert_eq!((mean, std), (vec![0.0], vec![1.0]));
        let b = t.batch(&Tensor::from_slice(&[0i64, 1, 2]));
        let v = |x: &Tensor| Vec::<f32>::try_from(x.flatten(0, -1)).expect("f32");
        assert_eq!(v(&b.obs), [0., 10., 11.]);
        assert_eq!(v(&b.next_obs), [1., 11., 11.]);
        assert_eq!(v(&b.actions), [0.5, 1., 1.], "clamped to the box");
        assert_eq!(v(&b.dones), [0., 0., 1.]);
        let (m, s) = state_stats(&[0., 2., 4., 6.], 2);
        assert_eq!(m, vec![2.0, 4.0]);
        assert!((s[0] - 2.001).abs() < 1e-6 && (s[1] - 2.001).abs() < 1e-6);
    }
}
