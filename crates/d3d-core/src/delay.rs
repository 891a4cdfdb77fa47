//! Random delays as RLRD sees them (Bouteiller et al., ICLR 2021, `rmst/rlrd`
//! `RandomDelayWrapper`), and frame drops seen the same way, for the RLRD baseline.
//!
//! The agent ("brain") sends an action every step; the remote actor applies the most recent
//! action that has arrived, and sends back the observation it produced, which reaches the brain
//! after a random observation delay. Because the remote applies an action one step after it is
//! sent at the earliest, the action delay is 1 + κ with κ drawn from `0..sup_act`. The brain's
//! augmented state ([`Augmented`]) is the most recent observation that has arrived, the last K
//! actions it sent (newest first, K = sup_obs + sup_act − 1), the observation's delay α, and
//! the action indices κ (the action applied next when the observation was made) and β (the
//! action that produced it). The reward handed over is the remote's reward accumulated up to the
//! arrived observation minus what was handed over before, as in the reference.
//!
//! [`ObsDelay::Drops`] is the D3D paper's protocol for RLRD: the RDMDP drop process decides
//! which observations arrive (at once) and which never do; α is then the steps since the last
//! received observation, capped at sup_obs − 1, past which the last received one stands. Its
//! flags and rewards are those of [`crate::FrameDrop`] with the same config and seeds, so
//! [`DropTracker`] rebuilds the same augmented states from what the evaluator hands an agent.
//!
//! Where this differs from the reference: an episode ends when the env's does (the reference
//! keeps stepping until the terminal observation has arrived), with every pending reward handed
//! over, as the drop protocol does; the action buffer starts filled with the zero (mid-range)
//! action instead of random ones.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::drop::{DropConfig, DropError, DropProcess};
use crate::env::{Env, EnvError, EnvSpec, Step};

/// Which observations arrive, and when.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ObsDelay {
    /// α ~ U{min, …, sup − 1} for every observation (the reference's RandomDelayEnv).
    Uniform { min: usize },
    /// Frame drops: an observation arrives at once or never (the D3D paper's RLRD protocol).
    Drops(DropConfig),
}

/// The delays of a [`DelayEnv`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DelayConfig {
    pub obs: ObsDelay,
    /// Observation delays are below this (the reference's `sup_observation_delay`); with drops,
    /// α is capped at `sup_obs - 1`.
    pub sup_obs: usize,
    /// κ ~ U{min_act, …, sup_act − 1}; the action delay is 1 + κ (the reference's
    /// `min_action_delay` / `sup_action_delay`).
    pub min_act: usize,
    pub sup_act: usize,
    /// Seed of the delay draws (uniform mode), mixed with each episode's seed.
    pub seed: u64,
}

/// Errors in a delay config.
#[derive(Debug, thiserror::Error)]
pub enum DelayError {
    #[error("observation delays: min {min} must be below sup {sup}")]
    ObsRange { min: usize, sup: usize },
    #[error("action delays: min {min} must be below sup {sup}")]
    ActRange { min: usize, sup: usize },
    #[error("{0}")]
    Drop(#[from] DropError),
}

impl DelayConfig {
    /// K: how many of the last sent actions the augmented state holds.
    pub fn buffer_len(&self) -> usize {
        self.sup_obs + self.sup_act - 1
    }

    pub fn validate(&self) -> Result<(), DelayError> {
        let min_obs = match &self.obs {
            ObsDelay::Uniform { min } => *min,
            ObsDelay::Drops(d) => {
                d.model.validate()?;
                0
            }
        };
        if min_obs >= self.sup_obs {
            return Err(DelayError::ObsRange {
                min: min_obs,
                sup: self.sup_obs,
            });
        }
        if self.min_act >= self.sup_act {
            return Err(DelayError::ActRange {
                min: self.min_act,
                sup: self.sup_act,
            });
        }
        Ok(())
    }
}

/// What the brain knows at a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Augmented {
    /// The most recent observation that has arrived.
    pub obs: Vec<f64>,
    /// The last K actions sent, newest first, each in [−1, 1] (the action space scaled to it).
    pub actions: Vec<Vec<f32>>,
    /// α: how many steps old `obs` is.
    pub obs_delay: usize,
    /// κ: the index (into the buffer when `obs` was made) of the action applied next.
    pub kappa: usize,
    /// β: the index of the action that produced `obs`, as of the step after it (≥ 1); α + β
    /// is the buffer index of the last action known to have influenced `obs`.
    pub beta: usize,
}

/// One step of a [`DelayEnv`].
#[derive(Debug, Clone, PartialEq)]
pub struct DelayedStep {
    pub state: Augmented,
    /// The reward handed over with this step.
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Ground truth, for statistics only.
    pub true_reward: f64,
    pub success: Option<bool>,
    /// The observation of this step did not arrive (drops) or has not arrived yet.
    pub late: bool,
}

#[derive(Debug, Clone)]
struct Packet {
    obs: Vec<f64>,
    cum_reward: f64,
    kappa: usize,
    beta: usize,
}

/// An env seen through random observation and action delays ([`DelayConfig`]); its actions
/// are in [−1, 1] per dimension, mapped to the env's bounds.
pub struct DelayEnv<E: Env> {
    env: E,
    cfg: DelayConfig,
    spec: EnvSpec,
    rng: ChaCha8Rng,
    drops: Option<DropProcess>,
    past_actions: VecDeque<Vec<f32>>,
    action_arrivals: VecDeque<i64>,
    past_obs: VecDeque<Packet>,
    /// `None`: never arrives (a dropped frame).
    obs_arrivals: VecDeque<Option<i64>>,
    last_received: Option<Packet>,
    t: i64,
    next_action: Vec<f32>,
    prev_action_idx: usize,
    cum_reward_remote: f64,
    cum_reward_brain: f64,
    /// Draws to replay instead of the seeded ones ([`DelayEnv::replay_draws`]).
    script: Option<VecDeque<usize>>,
}

/// SplitMix64-style mix of a seed and an episode seed.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0x243F_6A88_85A3_08D3);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `a` in [−1, 1] mapped to the bounds (the reference's NormalizeActionWrapper).
pub fn to_bounds(a: &[f32], low: &[f32], high: &[f32]) -> Vec<f32> {
    a.iter()
        .zip(low.iter().zip(high))
        .map(|(x, (l, h))| l + (x.clamp(-1.0, 1.0) + 1.0) * 0.5 * (h - l))
        .collect()
}

impl<E: Env> DelayEnv<E> {
    pub fn new(env: E, cfg: DelayConfig) -> Result<Self, DelayError> {
        cfg.validate()?;
        let drops = match &cfg.obs {
            ObsDelay::Drops(d) => Some(DropProcess::new(d.clone())?),
            ObsDelay::Uniform { .. } => None,
        };
        let spec = env.spec().clone();
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            next_action: vec![0.0; spec.act_dim],
            spec,
            env,
            drops,
            past_actions: VecDeque::new(),
            action_arrivals: VecDeque::new(),
            past_obs: VecDeque::new(),
            obs_arrivals: VecDeque::new(),
            last_received: None,
            t: 0,
            prev_action_idx: 0,
            cum_reward_remote: 0.0,
            cum_reward_brain: 0.0,
            script: None,
            cfg,
        })
    }

    /// Replays `draws` as the delays instead of drawing them: each κ (one per action sent
    /// after reset) and each uniform α (one per observation sent, the reset's filling ones
    /// included), in the order the reference's `RandomDelayWrapper` draws them, so a run can be
    /// compared step by step with `wrappers_rd.py` fed the same draws. Past their end the
    /// seeded draws resume.
    pub fn replay_draws(&mut self, draws: impl IntoIterator<Item = usize>) {
        self.script = Some(draws.into_iter().collect());
    }

    /// The next delay in `range`: a replayed draw (clamped into it) or a seeded one.
    fn draw(&mut self, range: std::ops::Range<usize>) -> usize {
        match self.script.as_mut().and_then(VecDeque::pop_front) {
            Some(d) => d.clamp(range.start, range.end.saturating_sub(1)),
            None => self.rng.random_range(range),
        }
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    pub fn config(&self) -> &DelayConfig {
        &self.cfg
    }

    pub fn inner(&self) -> &E {
        &self.env
    }

    fn send_action(&mut self, action: Vec<f32>, init: bool) {
        let kappa = if init {
            0
        } else {
            self.draw(self.cfg.min_act..self.cfg.sup_act)
        };
        self.action_arrivals.push_front(self.t + kappa as i64);
        self.action_arrivals.truncate(self.cfg.sup_act);
        self.past_actions.push_front(action);
        self.past_actions
            .truncate(self.cfg.sup_obs + self.cfg.sup_act);
    }

    /// (κ, β) of the action applied next, as the reference's `receive_action`.
    fn receive_action(&mut self) -> (usize, usize) {
        let beta = self.prev_action_idx + 1;
        let next = self
            .action_arrivals
            .iter()
            .position(|a| *a <= self.t)
            .unwrap_or(self.action_arrivals.len().saturating_sub(1));
        self.prev_action_idx = next;
        self.next_action = self.past_actions[next].clone();
        (next, beta)
    }

    fn send_observation(&mut self, packet: Packet, init: bool) {
        let arrival = match (&self.cfg.obs, self.drops.as_mut()) {
            (ObsDelay::Uniform { min }, _) => {
                let range = *min..self.cfg.sup_obs;
                Some(self.t + self.draw(range) as i64)
            }
            (ObsDelay::Drops(_), Some(p)) => {
                let dropped = !init && p.next_flag();
                (!dropped).then_some(self.t)
            }
            (ObsDelay::Drops(_), None) => Some(self.t),
        };
        self.obs_arrivals.push_front(arrival);
        self.obs_arrivals.truncate(self.cfg.sup_obs);
        self.past_obs.push_front(packet);
        self.past_obs.truncate(self.cfg.sup_obs);
    }

    /// The newest arrived observation and its α; with drops, the last received one (α capped)
    /// when none of the last sup_obs arrived.
    fn receive_observation(&mut self) -> (Packet, usize) {
        let t = self.t;
        match self
            .obs_arrivals
            .iter()
            .position(|a| a.is_some_and(|a| a <= t))
        {
            Some(alpha) => {
                let p = self.past_obs[alpha].clone();
                self.last_received = Some(p.clone());
                (p, alpha)
            }
            None => {
                let p = self
                    .last_received
                    .clone()
                    .or_else(|| self.past_obs.back().cloned())
                    .expect("an observation was sent at reset");
                (p, self.cfg.sup_obs - 1)
            }
        }
    }

    fn augmented(&self, p: &Packet, alpha: usize) -> Augmented {
        Augmented {
            obs: p.obs.clone(),
            actions: self
                .past_actions
                .iter()
                .take(self.cfg.buffer_len())
                .cloned()
                .collect(),
            obs_delay: alpha,
            kappa: p.kappa,
            beta: p.beta,
        }
    }

    /// Starts an episode: the env and the drop process with `seed`, the delay draws with
    /// (config seed, `seed`).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<Augmented, EnvError> {
        let first = self.env.reset(seed)?;
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(mix(self.cfg.seed, s));
        }
        if let Some(p) = self.drops.as_mut() {
            p.reset(seed);
        }
        self.past_actions.clear();
        self.action_arrivals.clear();
        self.past_obs.clear();
        self.obs_arrivals.clear();
        self.last_received = None;
        self.prev_action_idx = 0;
        self.cum_reward_remote = 0.0;
        self.cum_reward_brain = 0.0;
        let fill = self.cfg.sup_obs + self.cfg.sup_act;
        self.t = -(fill as i64);
        let zero = vec![0.0f32; self.spec.act_dim];
        while self.t < 0 {
            self.send_action(zero.clone(), true);
            let packet = Packet {
                obs: first.clone(),
                cum_reward: 0.0,
                kappa: 0,
                beta: 1,
            };
            self.send_observation(packet, true);
            self.t += 1;
        }
        self.receive_action();
        let (p, alpha) = self.receive_observation();
        Ok(self.augmented(&p, alpha))
    }

    /// Sends `action` (in [−1, 1]); the remote applies the most recent action that has arrived.
    pub fn step(&mut self, action: &[f32]) -> Result<DelayedStep, EnvError> {
        EnvError::check_vector("action", action, self.spec.act_dim)?;
        self.send_action(action.to_vec(), false);
        let applied = to_bounds(
            &self.next_action,
            &self.spec.action_low,
            &self.spec.action_high,
        );
        let Step {
            obs,
            reward,
            terminated,
            truncated,
            success,
        } = self.env.step(&applied)?;
        let (kappa, beta) = self.receive_action();
        self.cum_reward_remote += reward;
        let packet = Packet {
            obs,
            cum_reward: self.cum_reward_remote,
            kappa,
            beta,
        };
        self.send_observation(packet, false);
        let (p, alpha) = self.receive_observation();
        let handed = if terminated || truncated {
            self.cum_reward_remote
        } else {
            p.cum_reward
        };
        let delivered = handed - self.cum_reward_brain;
        self.cum_reward_brain = handed;
        self.t += 1;
        Ok(DelayedStep {
            state: self.augmented(&p, alpha),
            reward: delivered,
            terminated,
            truncated,
            true_reward: reward,
            success,
            late: alpha > 0,
        })
    }
}

/// The augmented state of one episode under frame drops, rebuilt from what an agent is handed
/// (the observation or `None`), with κ = 0 and β = 1: the brain side of
/// [`DelayEnv`] with [`ObsDelay::Drops`] and `sup_act = 1`, which it equals step for step.
#[derive(Debug, Clone)]
pub struct DropTracker {
    sup_obs: usize,
    last: Vec<f64>,
    since: usize,
    actions: VecDeque<Vec<f32>>,
}

impl DropTracker {
    /// A new episode whose reset observation is `first`; K = `buffer_len` actions, all zero.
    pub fn new(first: &[f64], act_dim: usize, sup_obs: usize, buffer_len: usize) -> Self {
        Self {
            sup_obs: sup_obs.max(1),
            last: first.to_vec(),
            since: 0,
            actions: std::iter::repeat_n(vec![0.0; act_dim], buffer_len).collect(),
        }
    }

    /// A step's observation (`None`: dropped).
    pub fn observe(&mut self, obs: Option<&[f64]>) {
        match obs {
            Some(o) => {
                self.last = o.to_vec();
                self.since = 0;
            }
            None => self.since += 1,
        }
    }

    pub fn state(&self) -> Augmented {
        Augmented {
            obs: self.last.clone(),
            actions: self.actions.iter().cloned().collect(),
            obs_delay: self.since.min(self.sup_obs - 1),
            kappa: 0,
            beta: 1,
        }
    }

    /// Sends `chosen` (in [−1, 1]); returns the action the env applies now (in [−1, 1]): the
    /// one sent a step before.
    pub fn send(&mut self, chosen: Vec<f32>) -> Vec<f32> {
        let applied = self.actions.front().cloned().unwrap_or_default();
        self.actions.push_front(chosen);
        self.actions.pop_back();
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drop::{DropModel, FrameDrop};

    /// A 1-D env whose observation is (step count, last action applied) and whose reward is
    /// the step count.
    struct Counter {
        spec: EnvSpec,
        t: usize,
    }

    impl Counter {
        fn new(limit: usize) -> Self {
            Self {
                spec: EnvSpec {
                    id: "Counter".into(),
                    obs_dim: 2,
                    act_dim: 1,
                    max_episode_steps: limit,
                    action_low: vec![-2.0],
                    action_high: vec![2.0],
                },
                t: 0,
            }
        }
    }

    impl Env for Counter {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, _: Option<u64>) -> Result<Vec<f64>, EnvError> {
            self.t = 0;
            Ok(vec![0.0, 0.0])
        }
        fn step(&mut self, a: &[f32]) -> Result<Step, EnvError> {
            self.t += 1;
            Ok(Step {
                obs: vec![self.t as f64, f64::from(a[0])],
                reward: self.t as f64,
                terminated: false,
                truncated: self.t >= self.spec.max_episode_steps,
                success: None,
            })
        }
    }

    fn drops(rate: f64, sup_obs: usize) -> DelayConfig {
        DelayConfig {
            obs: ObsDelay::Drops(DropConfig {
                model: DropModel::bernoulli(rate),
                seed: 7,
            }),
            sup_obs,
            min_act: 0,
            sup_act: 1,
            seed: 0,
        }
    }

    #[test]
    fn without_delays_the_action_sent_is_applied_one_step_later() {
        let mut env = DelayEnv::new(Counter::new(100), drops(0.0, 1)).expect("env");
        let s0 = env.reset(Some(0)).expect("reset");
        assert_eq!((s0.actions.len(), s0.obs_delay, s0.beta), (1, 0, 1));
        let a = env.step(&[0.5]).expect("step");
        // the zero action of the filled buffer was applied first (bounds ±2: zero is 0)
        assert_eq!(a.state.obs, vec![1.0, 0.0]);
        assert_eq!(a.state.actions, vec![vec![0.5]]);
        assert_eq!(a.reward, 1.0);
        let b = env.step(&[-1.0]).expect("step");
        assert_eq!(
            b.state.obs,
            vec![2.0, 1.0],
            "0.5 in [-1, 1] is 1.0 in [-2, 2]"
        );
        assert_eq!((b.state.obs_delay, b.state.kappa, b.state.beta), (0, 0, 1));
    }

    #[test]
    fn drops_equal_frame_drop_and_the_tracker() {
        let cfg = drops(0.5, 8);
        let mut env = DelayEnv::new(Counter::new(60), cfg.clone()).expect("env");
        let ObsDelay::Drops(dc) = &cfg.obs else {
            unreachable!()
        };
        let mut fd = FrameDrop::new(Counter::new(60), dc.clone()).expect("fd");
        for seed in [3u64, 4] {
            let s0 = env.reset(Some(seed)).expect("reset");
            let first = fd.reset(Some(seed)).expect("reset");
            let mut tr = DropTracker::new(&first, 1, 8, cfg.buffer_len());
            assert_eq!(tr.state(), s0);
            let mut longest = 0;
            for t in 0..60 {
                let chosen = vec![(t as f32 * 0.37).sin()];
                let applied = tr.send(chosen.clone());
                let d = env.step(&chosen).expect("step");
                let f = fd
                    .step(&to_bounds(&applied, &[-2.0], &[2.0]))
                    .expect("step");
                if !f.dropped {
                    assert_eq!(d.state.obs, f.true_obs);
                }
                tr.observe(f.obs.as_deref());
                assert_eq!(tr.state(), d.state, "step {t}");
                assert_eq!(f.reward, d.reward, "step {t}");
                assert_eq!(f.dropped, d.late);
                longest = longest.max(d.state.obs_delay);
                if d.truncated {
                    break;
                }
            }
            assert_eq!(longest, 7.min(fd.stats().longest_dropped_run));
            assert_eq!(
                fd.stats().delivered_return,
                fd.stats().true_return,
                "every reward handed over"
            );
        }
    }

    #[test]
    fn uniform_delays_follow_the_reference_timing() {
        let cfg = DelayConfig {
            obs: ObsDelay::Uniform { min: 0 },
            sup_obs: 4,
            min_act: 0,
            sup_act: 2,
            seed: 1,
        };
        let mut env = DelayEnv::new(Counter::new(500), cfg.clone()).expect("env");
        env.reset(Some(0)).expect("reset");
        let (mut delivered, mut truth) = (0.0, 0.0);
        let mut seen = std::collections::BTreeSet::new();
        for t in 1..=500usize {
            let d = env.step(&[0.0]).expect("step");
            assert_eq!(d.state.actions.len(), cfg.buffer_len());
            assert!(d.state.obs_delay < 4 && d.state.kappa < 2 && d.state.beta >= 1);
            // the observation is α steps old: its step counter says so
            if t >= 4 {
                let age = t as i64 - d.state.obs[0] as i64;
                assert_eq!(age, d.state.obs_delay as i64, "step {t}");
            }
            seen.insert((d.state.obs_delay, d.state.kappa));
            delivered += d.reward;
            truth += d.true_reward;
            // the reward handed over is what accrued up to the arrived observation
            if !d.truncated {
                let k = d.state.obs[0];
                assert_eq!(delivered, k * (k + 1.0) / 2.0, "step {t}");
            }
        }
        assert_eq!(delivered, truth);
        assert!(seen.len() >= 6, "delays vary: {seen:?}");
    }

    #[test]
    fn bad_ranges_are_refused() {
        let mut c = drops(0.1, 0);
        assert!(DelayEnv::new(Counter::new(5), c.clone()).is_err());
        c.sup_obs = 2;
        c.sup_act = 0;
        assert!(matches!(c.validate(), Err(DelayError::ActRange { .. })));
        c.sup_act = 1;
        c.obs = ObsDelay::Drops(DropConfig {
            model: DropModel::bernoulli(1.0),
            seed: 0,
        });
        assert!(matches!(c.validate(), Err(DelayError::Drop(_))));
    }
}
