//! The RDMDP frame-drop protocol of the D3D paper (section III-A, eq. (1)-(2); after DeFog,
//! Hu et al. 2023) as a wrapper around any [`Env`].
//!
//! After `reset` (whose observation is never dropped), every step draws a drop flag d_t from the
//! wrapper's own seeded RNG, so every algorithm sees the same drop pattern for the same seed. A
//! dropped step hands the agent no observation and no reward; the rewards of dropped steps
//! accumulate "remotely" and are handed over, summed with the current reward, at the next observed
//! step (eq. 2). `terminated` / `truncated` still arrive on a dropped step, carrying the pending
//! reward, so the delivered rewards of an episode always add up to its true return.
//!
//! Drop models: i.i.d. Bernoulli(μ) (the paper's), a bursty Gilbert–Elliott two-state chain with
//! stationary drop rate μ and mean burst length L, and an explicit mask (tests, replaying a
//! recorded pattern).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::Dataset;
use crate::env::{Env, EnvError, Step};

/// How drop flags are drawn.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum DropModel {
    /// d_t ~ Bern(rate), i.i.d. (paper eq. 1).
    Bernoulli { rate: f64 },
    /// Two-state Markov chain (good = observed, bad = dropped) with stationary drop probability
    /// `rate` and mean dropped-run length `mean_burst` (≥ 1): P(bad→good) = 1/L,
    /// P(good→bad) = μ / (L (1 − μ)). Each episode starts in the good state (its reset
    /// observation is received).
    GilbertElliott { rate: f64, mean_burst: f64 },
    /// `mask[t]` says whether step t + 1 of every episode is dropped; steps past its end are
    /// observed.
    Mask { mask: Vec<bool> },
}

impl DropModel {
    pub fn bernoulli(rate: f64) -> Self {
        Self::Bernoulli { rate }
    }

    /// The nominal drop rate μ (for a mask: its fraction of dropped steps).
    pub fn rate(&self) -> f64 {
        match self {
            Self::Bernoulli { rate } | Self::GilbertElliott { rate, .. } => *rate,
            Self::Mask { mask } if mask.is_empty() => 0.0,
            Self::Mask { mask } => mask.iter().filter(|d| **d).count() as f64 / mask.len() as f64,
        }
    }

    /// Checks the parameters: μ ∈ [0, 1), L ≥ 1 and a chain that can reach μ with that L.
    pub fn validate(&self) -> Result<(), DropError> {
        let check_rate = |rate: f64| {
            if rate.is_finite() && (0.0..1.0).contains(&rate) {
                Ok(())
            } else {
                Err(DropError::Rate(rate))
            }
        };
        match self {
            Self::Bernoulli { rate } => check_rate(*rate),
            Self::GilbertElliott { rate, mean_burst } => {
                check_rate(*rate)?;
                if !(mean_burst.is_finite() && *mean_burst >= 1.0) {
                    return Err(DropError::Burst(format!(
                        "mean burst length must be a number >= 1, got {mean_burst}"
                    )));
                }
                if ge_enter_prob(*rate, *mean_burst) > 1.0 + 1e-12 {
                    return Err(DropError::Burst(format!(
                        "drop rate {rate} needs a mean burst length of at least {:.3}, got {mean_burst}",
                        rate / (1.0 - rate)
                    )));
                }
                Ok(())
            }
            Self::Mask { .. } => Ok(()),
        }
    }
}

/// P(good → bad) of the Gilbert–Elliott chain with stationary rate μ and mean burst L.
fn ge_enter_prob(rate: f64, mean_burst: f64) -> f64 {
    rate / (mean_burst * (1.0 - rate))
}

/// Bad drop-model parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DropError {
    #[error("drop rate must be in [0, 1), got {0}")]
    Rate(f64),
    #[error("{0}")]
    Burst(String),
}

/// The drop model plus the seed of its own RNG.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DropConfig {
    pub model: DropModel,
    pub seed: u64,
}

/// The drop-flag process alone: one flag per step after a reset. Kept apart from the env so
/// the same seed gives the same pattern whatever the agent does.
#[derive(Debug, Clone)]
pub struct DropProcess {
    config: DropConfig,
    rng: ChaCha8Rng,
    /// Gilbert–Elliott: currently in the bad (dropping) state.
    bad: bool,
    /// Steps since reset.
    t: usize,
}

impl DropProcess {
    pub fn new(config: DropConfig) -> Result<Self, DropError> {
        config.model.validate()?;
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(Self {
            config,
            rng,
            bad: false,
            t: 0,
        })
    }

    pub fn config(&self) -> &DropConfig {
        &self.config
    }

    /// Starts an episode. With an episode seed the pattern is a function of (drop seed,
    /// episode seed) only; without one the RNG stream continues.
    pub fn reset(&mut self, episode_seed: Option<u64>) {
        if let Some(s) = episode_seed {
            self.rng = ChaCha8Rng::seed_from_u64(mix(self.config.seed, s));
        }
        self.bad = false;
        self.t = 0;
    }

    /// The drop flag of the next step (true = dropped).
    pub fn next_flag(&mut self) -> bool {
        self.t += 1;
        match &self.config.model {
            DropModel::Bernoulli { rate } => *rate > 0.0 && self.rng.random_bool(*rate),
            DropModel::GilbertElliott { rate, mean_burst } => {
                let p = if self.bad {
                    1.0 - 1.0 / mean_burst
                } else {
                    ge_enter_prob(*rate, *mean_burst)
                };
                self.bad = p > 0.0 && self.rng.random_bool(p.min(1.0));
                self.bad
            }
            DropModel::Mask { mask } => mask.get(self.t - 1).copied().unwrap_or(false),
        }
    }
}

/// SplitMix64-style mix of the drop seed and an episode seed.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0x6A09_E667_F3BC_C909);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What the agent gets from one step under drops, plus the truth kept aside for evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct DroppedStep {
    /// `None` on a dropped step (paper eq. 1).
    pub obs: Option<Vec<f64>>,
    /// The reward handed to the agent: 0 on a dropped step; on an observed step (or at episode
    /// end) the rewards pending since the last observed step plus this one (paper eq. 2).
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub dropped: bool,
    /// Ground truth, for evaluation only (substitution error, true return); agents never see it.
    pub true_obs: Vec<f64>,
    pub true_reward: f64,
    pub success: Option<bool>,
}

/// Per-episode drop statistics.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DropStats {
    /// Sum of the env's rewards.
    pub true_return: f64,
    /// Sum of the rewards handed to the agent.
    pub delivered_return: f64,
    /// Rewards accumulated on dropped steps and not handed over yet.
    pub pending_reward: f64,
    /// Steps since reset.
    pub steps: usize,
    pub dropped: usize,
    /// dropped / steps (0 for an episode with no step).
    pub drop_fraction: f64,
    /// Longest run of consecutive dropped steps.
    pub longest_dropped_run: usize,
}

/// An env seen through random frame drops.
pub struct FrameDrop<E: Env> {
    env: E,
    process: DropProcess,
    stats: DropStats,
    run: usize,
}

impl<E: Env> FrameDrop<E> {
    pub fn new(env: E, config: DropConfig) -> Result<Self, DropError> {
        Ok(Self {
            env,
            process: DropProcess::new(config)?,
            stats: DropStats::default(),
            run: 0,
        })
    }

    pub fn inner(&self) -> &E {
        &self.env
    }

    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.env
    }

    pub fn config(&self) -> &DropConfig {
        self.process.config()
    }

    /// Resets env and drop process with the same episode seed; the reset observation is always
    /// delivered.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let obs = self.env.reset(seed)?;
        self.process.reset(seed);
        self.stats = DropStats::default();
        self.run = 0;
        Ok(obs)
    }

    /// One env step seen through drops.
    pub fn step(&mut self, action: &[f32]) -> Result<DroppedStep, EnvError> {
        let Step {
            obs,
            reward,
            terminated,
            truncated,
            success,
        } = self.env.step(action)?;
        let dropped = self.process.next_flag();
        let s = &mut self.stats;
        s.steps += 1;
        s.true_return += reward;
        s.pending_reward += reward;
        if dropped {
            s.dropped += 1;
            self.run += 1;
            s.longest_dropped_run = s.longest_dropped_run.max(self.run);
        } else {
            self.run = 0;
        }
        s.drop_fraction = s.dropped as f64 / s.steps as f64;
        let deliver = !dropped || terminated || truncated;
        let delivered = if deliver {
            std::mem::take(&mut s.pending_reward)
        } else {
            0.0
        };
        s.delivered_return += delivered;
        Ok(DroppedStep {
            obs: (!dropped).then(|| obs.clone()),
            reward: delivered,
            terminated,
            truncated,
            dropped,
            true_obs: obs,
            true_reward: reward,
            success,
        })
    }

    /// Statistics of the current (or just finished) episode.
    pub fn stats(&self) -> &DropStats {
        &self.stats
    }
}

/// A dataset as an agent under drops would have recorded it (the paper's protocol for offline
/// baselines: "we apply masking to the offline datasets to align with the frame drop rates
/// before the start of training"). Episode k's flags come from `config`'s process reset with
/// episode seed k; its first observation is never dropped. A dropped observation is replaced
/// by the last received one (so is a dropped next observation); a row's reward is held back
/// while the observation after it is dropped and handed over, summed, at the next received
/// one or at the episode's end (eq. 2), so every episode keeps its return. Actions, flags and
/// other arrays are kept. Returns the masked dataset and the fraction of observations dropped.
pub fn mask_dataset(ds: &Dataset, config: &DropConfig) -> Result<(Dataset, f64), DropError> {
    let mut process = DropProcess::new(config.clone())?;
    let mut out = ds.clone();
    let dim = ds.obs_dim;
    let (mut dropped, mut flags_drawn) = (0usize, 0usize);
    for (k, ep) in ds.episodes().iter().enumerate() {
        process.reset(Some(k as u64));
        // flag[i]: the observation after row i (o_{t+1}) is dropped
        let flags: Vec<bool> = (ep.start..ep.end).map(|_| process.next_flag()).collect();
        flags_drawn += flags.len();
        dropped += flags.iter().filter(|f| **f).count();
        let mut pending = 0f32;
        for t in ep.start..ep.end {
            let i = t - ep.start;
            if i > 0 && flags[i - 1] {
                out.observations
                    .copy_within((t - 1) * dim..t * dim, t * dim);
            }
            pending += ds.rewards[t];
            let last = t + 1 == ep.end;
            out.rewards[t] = if flags[i] && !last {
                0.0
            } else {
                std::mem::take(&mut pending)
            };
            if let Some(next) = out.next_observations.as_mut() {
                if flags[i] {
                    next[t * dim..(t + 1) * dim]
                        .copy_from_slice(&out.observations[t * dim..(t + 1) * dim]);
                }
            }
        }
    }
    let fraction = if flags_drawn == 0 {
        0.0
    } else {
        dropped as f64 / flags_drawn as f64
    };
    Ok((out, fraction))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::EnvSpec;

    /// A cheap env: obs = [t, action sum], random reward, terminates with probability p_term.
    struct ToyEnv {
        spec: EnvSpec,
        rng: ChaCha8Rng,
        t: usize,
        p_term: f64,
    }

    impl ToyEnv {
        fn new(max_steps: usize, p_term: f64) -> Self {
            Self {
                spec: EnvSpec {
                    id: "Toy-v0".into(),
                    obs_dim: 2,
                    act_dim: 1,
                    max_episode_steps: max_steps,
                    action_low: vec![-1.0],
                    action_high: vec![1.0],
                },
                rng: ChaCha8Rng::seed_from_u64(0),
                t: 0,
                p_term,
            }
        }
    }

    impl Env for ToyEnv {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
            if let Some(s) = seed {
                self.rng = ChaCha8Rng::seed_from_u64(s);
            }
            self.t = 0;
            Ok(vec![0.0, 0.0])
        }
        fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
            self.t += 1;
            let a = action.iter().map(|x| f64::from(*x)).sum::<f64>();
            Ok(Step {
                obs: vec![self.t as f64, a],
                reward: self.rng.random_range(-1.0..2.0) + a,
                terminated: self.rng.random_bool(self.p_term),
                truncated: self.t >= self.spec.max_episode_steps,
                success: None,
            })
        }
    }

    fn run_episode(
        w: &mut FrameDrop<ToyEnv>,
        seed: u64,
        action: f32,
    ) -> (Vec<bool>, DropStats, f64) {
        let first = w.reset(Some(seed)).expect("reset");
        assert_eq!(first, vec![0.0, 0.0], "the reset observation is delivered");
        let mut flags = Vec::new();
        let mut delivered = 0.0;
        loop {
            let st = w.step(&[action]).expect("step");
            assert_eq!(st.obs.is_none(), st.dropped);
            if st.dropped && !(st.terminated || st.truncated) {
                assert_eq!(st.reward, 0.0, "a dropped step hands over no reward");
            }
            delivered += st.reward;
            flags.push(st.dropped);
            if st.terminated || st.truncated {
                return (flags, w.stats().clone(), delivered);
            }
        }
    }

    fn config(model: DropModel, seed: u64) -> DropConfig {
        DropConfig { model, seed }
    }

    #[test]
    fn bernoulli_fraction_within_3_sigma() {
        for rate in [0.2, 0.5, 0.8] {
            let mut w = FrameDrop::new(
                ToyEnv::new(1000, 0.0),
                config(DropModel::bernoulli(rate), 7),
            )
            .expect("valid");
            let (mut steps, mut dropped) = (0usize, 0usize);
            let mut ep = 0;
            while steps < 100_000 {
                let (_, s, _) = run_episode(&mut w, ep, 0.1);
                steps += s.steps;
                dropped += s.dropped;
                ep += 1;
            }
            let frac = dropped as f64 / steps as f64;
            let sigma = (rate * (1.0 - rate) / steps as f64).sqrt();
            assert!(
                (frac - rate).abs() < 3.0 * sigma,
                "rate {rate}: {frac} (σ {sigma})"
            );
        }
    }

    #[test]
    fn rewards_are_conserved_on_every_episode() {
        for rate in [0.0, 0.3, 0.8, 0.95] {
            let mut w = FrameDrop::new(
                ToyEnv::new(300, 0.01),
                config(DropModel::bernoulli(rate), 3),
            )
            .expect("valid");
            for ep in 0..200 {
                let (flags, s, delivered) = run_episode(&mut w, ep, 0.5);
                assert!((delivered + s.pending_reward - s.true_return).abs() < 1e-9);
                assert!((s.delivered_return - delivered).abs() < 1e-9);
                // the episode's end hands over whatever was pending
                assert_eq!(s.pending_reward, 0.0);
                assert_eq!(s.steps, flags.len());
            }
        }
    }

    #[test]
    fn pending_rewards_arrive_summed_at_next_observed_step() {
        let mask = vec![false, true, true, false, true];
        let mut w = FrameDrop::new(ToyEnv::new(6, 0.0), config(DropModel::Mask { mask }, 0))
            .expect("valid");
        w.reset(Some(1)).expect("reset");
        let steps: Vec<DroppedStep> = (0..6).map(|_| w.step(&[0.0]).expect("step")).collect();
        let r: Vec<f64> = steps.iter().map(|s| s.true_reward).collect();
        let got: Vec<f64> = steps.iter().map(|s| s.reward).collect();
        let want = [r[0], 0.0, 0.0, r[1] + r[2] + r[3], 0.0, r[4] + r[5]];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        let dropped: Vec<bool> = steps.iter().map(|s| s.dropped).collect();
        assert_eq!(dropped, [false, true, true, false, true, false]);
        assert_eq!(w.stats().longest_dropped_run, 2);
        assert!(steps[5].truncated);
    }

    #[test]
    fn terminal_flags_arrive_on_dropped_step_with_pending_reward() {
        let mask = vec![true; 10];
        let mut w = FrameDrop::new(ToyEnv::new(4, 0.0), config(DropModel::Mask { mask }, 0))
            .expect("valid");
        w.reset(Some(0)).expect("reset");
        let mut total = 0.0;
        for i in 0..4 {
            let st = w.step(&[0.0]).expect("step");
            total += st.true_reward;
            assert!(st.dropped && st.obs.is_none());
            if i < 3 {
                assert_eq!(st.reward, 0.0);
            } else {
                assert!(st.truncated);
                assert!((st.reward - total).abs() < 1e-12);
            }
        }
        assert_eq!(w.stats().longest_dropped_run, 4);
        assert_eq!(w.stats().drop_fraction, 1.0);
    }

    #[test]
    fn same_seed_same_mask_for_different_agents() {
        let model = DropModel::bernoulli(0.4);
        let mut a = FrameDrop::new(ToyEnv::new(500, 0.0), config(model.clone(), 11)).expect("ok");
        let mut b = FrameDrop::new(ToyEnv::new(500, 0.0), config(model.clone(), 11)).expect("ok");
        for ep in [0u64, 5, 99] {
            let (fa, _, _) = run_episode(&mut a, ep, 1.0);
            let (fb, _, _) = run_episode(&mut b, ep, -0.7);
            assert_eq!(fa, fb, "episode seed {ep}");
        }
        // a different drop seed or episode seed gives a different pattern
        let mut c = FrameDrop::new(ToyEnv::new(500, 0.0), config(model, 12)).expect("ok");
        let (fc, _, _) = run_episode(&mut c, 0, 1.0);
        let (fa, _, _) = run_episode(&mut a, 0, 1.0);
        let (fa1, _, _) = run_episode(&mut a, 1, 1.0);
        assert_ne!(fa, fc);
        assert_ne!(fa, fa1);
    }

    fn burst_lengths(rate: f64, mean_burst: f64, steps: usize) -> (f64, f64) {
        let mut p = DropProcess::new(config(DropModel::GilbertElliott { rate, mean_burst }, 5))
            .expect("valid");
        p.reset(Some(0));
        let (mut runs, mut run, mut dropped) = (Vec::new(), 0usize, 0usize);
        for _ in 0..steps {
            if p.next_flag() {
                run += 1;
                dropped += 1;
            } else if run > 0 {
                runs.push(run);
                run = 0;
            }
        }
        let mean = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
        (mean, dropped as f64 / steps as f64)
    }

    #[test]
    fn gilbert_elliott_burst_length_and_rate() {
        for (rate, l) in [(0.5, 4.0), (0.3, 10.0), (0.8, 8.0), (0.2, 1.5)] {
            let (mean, frac) = burst_lengths(rate, l, 100_000);
            assert!(
                (mean - l).abs() < 0.1 * l,
                "μ {rate} L {l}: mean burst {mean}"
            );
            assert!(
                (frac - rate).abs() < 0.1 * rate,
                "μ {rate} L {l}: rate {frac}"
            );
        }
    }

    #[test]
    fn bad_parameters_are_rejected() {
        for rate in [-0.1, 1.0, 1.5, f64::NAN] {
            let err = DropModel::bernoulli(rate)
                .validate()
                .map_err(|e| e.to_string());
            assert!(err.is_err_and(|e| e.contains("drop rate")), "{rate}");
        }
        assert!(DropModel::GilbertElliott {
            rate: 0.8,
            mean_burst: 2.0
        }
        .validate()
        .is_err());
        assert!(DropModel::GilbertElliott {
            rate: 0.5,
            mean_burst: 0.5
        }
        .validate()
        .is_err());
        assert!(DropModel::GilbertElliott {
            rate: 0.8,
            mean_burst: 4.0
        }
        .validate()
        .is_ok());
        assert!(FrameDrop::new(ToyEnv::new(5, 0.0), config(DropModel::bernoulli(1.0), 0)).is_err());
    }

    #[test]
    fn zero_rate_never_drops() {
        let mut w = FrameDrop::new(ToyEnv::new(1000, 0.0), config(DropModel::bernoulli(0.0), 1))
            .expect("valid");
        let (flags, s, _) = run_episode(&mut w, 0, 0.0);
        assert!(flags.iter().all(|d| !d));
        assert_eq!(s.longest_dropped_run, 0);
    }

    /// Two episodes (5 and 4 rows, the first cut by a time limit) with next_observations.
    fn two_episodes() -> Dataset {
        let obs: Vec<f32> = (0..9).flat_map(|t| [t as f32, -(t as f32)]).collect();
        let next: Vec<f32> = (1..10).flat_map(|t| [t as f32, -(t as f32)]).collect();
        let mut ds = Dataset::new(
            2,
            1,
            obs,
            (0..9).map(|t| t as f32 * 0.1).collect(),
            (1..10).map(|t| t as f32).collect(),
            vec![false, false, false, false, false, false, false, false, true],
            vec![false, false, false, false, true, false, false, false, false],
        )
        .expect("dataset");
        ds.next_observations = Some(next);
        ds
    }

    #[test]
    fn a_masked_dataset_is_what_an_agent_under_drops_records() {
        let ds = two_episodes();
        // drop o_1, o_2 of the first episode and o_4 (the next state of its last row) ...
        let mask = DropConfig {
            model: DropModel::Mask {
                mask: vec![true, true, false, true],
            },
            seed: 0,
        };
        let (m, fraction) = mask_dataset(&ds, &mask).expect("mask");
        let o = |d: &Dataset, t: usize| d.observation(t)[0];
        // episode 1 shows o_0 o_0 o_0 o_3 o_3: o_1, o_2 and o_4 were dropped
        assert_eq!(
            (0..5).map(|t| o(&m, t)).collect::<Vec<_>>(),
            [0., 0., 0., 3., 3.]
        );
        // rewards 1 2 3 4 5: r_0, r_1 held while o_1, o_2 are dropped, paid with r_2 at o_3
        assert_eq!(&m.rewards[..5], &[0., 0., 6., 0., 9.]);
        // the next state of row 3 (o_4) is dropped: the last received, o_3
        let next = m.next_observations.as_ref().expect("next");
        assert_eq!(next[3 * 2], 3.0);
        assert_eq!(
            next[4 * 2],
            5.0,
            "row 4's next state o_5 (flag 5 is past the mask)"
        );
        // ... and the same pattern at the second episode's start
        assert_eq!(
            (5..9).map(|t| o(&m, t)).collect::<Vec<_>>(),
            [5., 5., 5., 8.]
        );
        assert_eq!(&m.rewards[5..], &[0., 0., 21., 9.]);
        assert_eq!(m.actions, ds.actions);
        assert_eq!((&m.terminals, &m.timeouts), (&ds.terminals, &ds.timeouts));
        assert!((fraction - 6.0 / 9.0).abs() < 1e-12, "{fraction}");
        // every episode keeps its return
        assert_eq!(m.episode_returns(), ds.episode_returns());
    }

    #[test]
    fn bernoulli_masks_are_seeded_and_keep_returns() {
        let ds = two_episodes();
        let cfg = |rate: f64, seed: u64| DropConfig {
            model: DropModel::bernoulli(rate),
            seed,
        };
        let (none, f0) = mask_dataset(&ds, &cfg(0.0, 3)).expect("mask");
        assert_eq!((none, f0), (ds.clone(), 0.0));
        let (a, fa) = mask_dataset(&ds, &cfg(0.6, 3)).expect("mask");
        let (b, _) = mask_dataset(&ds, &cfg(0.6, 3)).expect("mask");
        assert_eq!(a, b, "same seed, same mask");
        assert!(fa > 0.0);
        let differs = (4..12).any(|s| mask_dataset(&ds, &cfg(0.6, s)).expect("mask").0 != a);
        assert!(differs, "other seeds, other masks");
        assert_eq!(a.episode_returns(), ds.episode_returns());
        assert_eq!(a.observation(0), ds.observation(0));
        assert_eq!(
            a.observation(5),
            ds.observation(5),
            "episode starts are received"
        );
        assert!(mask_dataset(&ds, &cfg(1.0, 0)).is_err());
    }
}
