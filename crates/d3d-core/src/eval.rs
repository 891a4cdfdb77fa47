//! The evaluator every algorithm plugs into (architecture.md, evaluation flow): N episodes run
//! batched — one [`Agent::act`] call per step for all N envs (one network batch), the N
//! simulators stepped in parallel on rayon's pool — each env seen through the RDMDP
//! [`FrameDrop`] wrapper. [`HoldLast`] turns any agent into the naive reference every baseline
//! uses under drops: a dropped frame is replaced by the last received observation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::drop::{DropStats, DroppedStep, FrameDrop};
use crate::env::{Env, EnvError, EnvSpec};

/// Everything an evaluator needs from an algorithm, batched over envs.
pub trait Agent {
    /// Starts `seeds.len()` new episodes (env i with episode seed `seeds[i]`); `first_obs[i]`
    /// is env i's reset observation (never dropped).
    fn reset(&mut self, seeds: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError>;
    /// One decision for every env: `obs[i]` is `None` where env i's frame was dropped (or the
    /// env's episode is over, `active[i] == false`; its action is ignored). `reward[i]` is the
    /// reward handed over at this step (paper eq. 2). Returns [N][act_dim].
    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        reward: &[f64],
        active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError>;

    /// The states the agent put in place of the dropped observations at its last `act` call
    /// (`Some` for env i where `obs[i]` was `None` and the env was active), for the evaluator's
    /// substitution error. Agents that substitute nothing return `None`.
    fn substitutes(&self) -> Option<&[Option<Vec<f64>>]> {
        None
    }
}

/// How an agent replaces a dropped observation: `hold` (the last received one, every
/// baseline) or D3D's `iterative` / `direct` estimation (paper §III-C, Algorithm 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Estimation {
    Iterative,
    Direct,
    Hold,
}

impl Estimation {
    /// Every mode, in the order reports list them.
    pub const ALL: [Estimation; 3] = [Self::Iterative, Self::Direct, Self::Hold];

    /// The mode's name in reports, configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Iterative => "iterative",
            Self::Direct => "direct",
            Self::Hold => "hold",
        }
    }
}

impl std::fmt::Display for Estimation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Estimation {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| format!("unknown estimation `{s}` (iterative, direct or hold)"))
    }
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub terminated: bool,
    /// Adroit: success at the last step, where the task defines it.
    pub success: Option<bool>,
    /// Adroit: steps on which the task reported success (DAPG's and D4RL's per-episode
    /// criterion counts them, [`crate::scores::episode_succeeded`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_steps: Option<usize>,
    /// Mean absolute error of the substituted states against the true ones, over the dropped
    /// steps of the episode (`None` when nothing was substituted).
    pub substitution_mae: Option<f64>,
    #[serde(flatten)]
    pub drops: DropStats,
}

/// Runs one episode in every env of `envs` (env i with seed `seeds[i]`) until each terminates
/// or truncates. `on_step` is called after every batched step with the number of envs still
/// running (for progress bars); an error from it stops the run (an interrupt) and is returned.
pub fn run_episodes<E: Env>(
    envs: &mut [FrameDrop<E>],
    agent: &mut dyn Agent,
    seeds: &[u64],
    mut on_step: impl FnMut(usize) -> Result<(), EnvError>,
) -> Result<Vec<EpisodeResult>, EnvError> {
    if envs.len() != seeds.len() {
        return Err(EnvError::Dimension {
            what: "run_episodes seeds".into(),
            expected: envs.len(),
            got: seeds.len(),
        });
    }
    let first: Vec<Vec<f64>> = envs
        .par_iter_mut()
        .zip(seeds.par_iter())
        .map(|(e, s)| e.reset(Some(*s)))
        .collect::<Result<_, _>>()?;
    agent.reset(seeds, &first)?;
    let n = envs.len();
    let mut truth: Vec<Vec<f64>> = first.clone();
    let mut obs: Vec<Option<Vec<f64>>> = first.into_iter().map(Some).collect();
    // per env: (sum of |substitute - truth| / dim, number of substituted steps)
    let mut sub_err = vec![(0.0f64, 0usize); n];
    let mut success_steps = vec![0usize; n];
    let mut reward = vec![0.0; n];
    let mut active = vec![true; n];
    let mut results: Vec<Option<EpisodeResult>> = vec![None; n];
    while active.iter().any(|a| *a) {
        let actions = agent.act(&obs, &reward, &active)?;
        if actions.len() != n {
            return Err(EnvError::Dimension {
                what: "agent actions".into(),
                expected: n,
                got: actions.len(),
            });
        }
        if let Some(subs) = agent.substitutes() {
            for (i, s) in subs.iter().enumerate().take(n) {
                if let (Some(s), true, None) = (s, active[i], &obs[i]) {
                    let t = &truth[i];
                    let mae = s.iter().zip(t).map(|(a, b)| (a - b).abs()).sum::<f64>()
                        / t.len().max(1) as f64;
                    sub_err[i].0 += mae;
                    sub_err[i].1 += 1;
                }
            }
        }
        let steps: Vec<Option<DroppedStep>> = envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .zip(active.par_iter())
            .map(|((e, a), on)| if *on { e.step(a).map(Some) } else { Ok(None) })
            .collect::<Result<_, _>>()?;
        for (i, st) in steps.into_iter().enumerate() {
            let Some(st) = st else {
                obs[i] = None;
                reward[i] = 0.0;
                continue;
            };
            reward[i] = st.reward;
            success_steps[i] += usize::from(st.success == Some(true));
            obs[i] = st.obs;
            truth[i] = st.true_obs;
            if st.terminated || st.truncated {
                active[i] = false;
                obs[i] = None;
                let drops = envs[i].stats().clone();
                results[i] = Some(EpisodeResult {
                    seed: seeds[i],
                    terminated: st.terminated,
                    success: st.success,
                    success_steps: st.success.map(|_| success_steps[i]),
                    substitution_mae: (sub_err[i].1 > 0)
                        .then(|| sub_err[i].0 / sub_err[i].1 as f64),
                    drops,
                });
            }
        }
        on_step(active.iter().filter(|a| **a).count())?;
    }
    results
        .into_iter()
        .map(|r| r.ok_or_else(|| EnvError::Invalid("an episode did not finish".into())))
        .collect()
}

/// Replaces each dropped frame by the last received observation before asking `inner`: the
/// naive policy every baseline runs under drops (the paper's DT, DeFog, CQL, TD3 baselines).
pub struct HoldLast<A> {
    pub inner: A,
    last: Vec<Vec<f64>>,
    subs: Vec<Option<Vec<f64>>>,
}

impl<A: Agent> HoldLast<A> {
    pub fn new(inner: A) -> Self {
        Self {
            inner,
            last: Vec::new(),
            subs: Vec::new(),
        }
    }
}

impl<A: Agent> Agent for HoldLast<A> {
    fn reset(&mut self, seeds: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        self.last = first_obs.to_vec();
        self.inner.reset(seeds, first_obs)
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        reward: &[f64],
        active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let held: Vec<Option<Vec<f64>>> = obs
            .iter()
            .zip(self.last.iter_mut())
            .zip(active)
            .map(|((o, last), on)| {
                if let Some(o) = o {
                    last.clone_from(o);
                }
                on.then(|| last.clone())
            })
            .collect();
        self.subs = obs
            .iter()
            .zip(&held)
            .map(|(o, h)| if o.is_none() { h.clone() } else { None })
            .collect();
        self.inner.act(&held, reward, active)
    }

    fn substitutes(&self) -> Option<&[Option<Vec<f64>>]> {
        Some(&self.subs)
    }
}

/// Uniform random actions within the action bounds, one seeded RNG per episode.
pub struct RandomAgent {
    low: Vec<f32>,
    high: Vec<f32>,
    rngs: Vec<ChaCha8Rng>,
}

impl RandomAgent {
    pub fn new(spec: &EnvSpec) -> Self {
        Self {
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            rngs: Vec::new(),
        }
    }
}

impl Agent for RandomAgent {
    fn reset(&mut self, seeds: &[u64], _first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        self.rngs = seeds
            .iter()
            .map(|s| ChaCha8Rng::seed_from_u64(s.wrapping_add(0x5eed)))
            .collect();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _reward: &[f64],
        _active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        Ok(self
            .rngs
            .iter_mut()
            .take(obs.len())
            .map(|rng| {
                self.low
                    .iter()
                    .zip(&self.high)
                    .map(|(l, h)| if l < h { rng.random_range(*l..*h) } else { *l })
                    .collect()
            })
            .collect())
    }
}

/// Mean and 95% confidence half-width (Student t) of a sample.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeanCi {
    pub mean: f64,
    pub ci95: f64,
}

/// Mean ± 95% CI half-width, t-distribution with n − 1 degrees of freedom (0 for n < 2).
pub fn mean_ci(xs: &[f64]) -> MeanCi {
    let n = xs.len();
    if n == 0 {
        return MeanCi {
            mean: f64::NAN,
            ci95: f64::NAN,
        };
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return MeanCi { mean, ci95: 0.0 };
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    MeanCi {
        mean,
        ci95: t95(n - 1) * (var / n as f64).sqrt(),
    }
}

/// Two-sided 95% quantile of Student's t with `df` degrees of freedom.
fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        31..=60 => 2.000 + (2.042 - 2.000) * (60 - df) as f64 / 30.0,
        61..=120 => 1.980 + (2.000 - 1.980) * (120 - df) as f64 / 60.0,
        _ => 1.960,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_ci_matches_closed_form() {
        // scipy.stats.t.ppf(0.975, 4) = 2.7764; sample std of 1..5 = 1.5811
        let m = mean_ci(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!((m.mean - 3.0).abs() < 1e-12);
        assert!(
            (m.ci95 - 2.776 * 1.5811388 / 5f64.sqrt()).abs() < 1e-3,
            "{m:?}"
        );
        assert_eq!(mean_ci(&[2.0]).ci95, 0.0);
    }

    /// Records what it is shown.
    struct Recorder {
        seen: Vec<Vec<Option<Vec<f64>>>>,
    }

    impl Agent for Recorder {
        fn reset(&mut self, _: &[u64], _: &[Vec<f64>]) -> Result<(), EnvError> {
            Ok(())
        }
        fn act(
            &mut self,
            obs: &[Option<Vec<f64>>],
            _: &[f64],
            _: &[bool],
        ) -> Result<Vec<Vec<f32>>, EnvError> {
            self.seen.push(obs.to_vec());
            Ok(vec![vec![0.0]; obs.len()])
        }
    }

    #[test]
    fn hold_last_repeats_the_last_received_observation() {
        let mut h = HoldLast::new(Recorder { seen: vec![] });
        h.reset(&[0], &[vec![0.0]]).expect("reset");
        for o in [Some(vec![1.0]), None, None, Some(vec![4.0]), None] {
            h.act(&[o], &[0.0], &[true]).expect("act");
        }
        let got: Vec<f64> = h
            .inner
            .seen
            .iter()
            .map(|s| s[0].as_ref().map_or(-1.0, |v| v[0]))
            .collect();
        assert_eq!(got, [1.0, 1.0, 1.0, 4.0, 4.0]);
    }
}

/// The summary of one evaluation setting (a drop rate with one estimation mode) over its
/// episodes: what `d3d eval` prints and writes as JSON.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SettingResult {
    pub drop_rate: f64,
    /// How dropped frames are handled: `hold` (last received observation) for the baselines,
    /// `iterative` / `direct` for D3D.
    pub estimation: Estimation,
    /// True (undiscounted) episode returns.
    pub returns: Vec<f64>,
    pub return_mean: f64,
    pub return_ci95: f64,
    /// D4RL normalized score (mean and 95% CI), where the task has reference returns.
    pub normalized_mean: Option<f64>,
    pub normalized_ci95: Option<f64>,
    /// Dropped steps / steps over all episodes.
    pub drop_fraction: f64,
    pub longest_dropped_run: usize,
    /// Mean over episodes of the per-episode substitution MAE (`None` if nothing substituted).
    pub substitution_mae: Option<f64>,
    /// Adroit: fraction of episodes that ended in success.
    pub success_rate: Option<f64>,
    /// Adroit: fraction of episodes that succeeded by DAPG's and D4RL's criterion (success on
    /// more than 25 steps, pen 20: [`crate::scores::episode_succeeded`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_success_rate: Option<f64>,
    pub episodes: Vec<EpisodeResult>,
}

impl SettingResult {
    pub fn new(
        env_id: &str,
        drop_rate: f64,
        estimation: Estimation,
        episodes: Vec<EpisodeResult>,
    ) -> Self {
        let returns: Vec<f64> = episodes.iter().map(|e| e.drops.true_return).collect();
        let r = mean_ci(&returns);
        let norm: Option<Vec<f64>> = returns
            .iter()
            .map(|x| crate::scores::normalized_score(env_id, *x))
            .collect();
        let n = norm.as_deref().map(mean_ci);
        let steps: usize = episodes.iter().map(|e| e.drops.steps).sum();
        let dropped: usize = episodes.iter().map(|e| e.drops.dropped).sum();
        let maes: Vec<f64> = episodes.iter().filter_map(|e| e.substitution_mae).collect();
        let successes: Option<Vec<bool>> = episodes.iter().map(|e| e.success).collect();
        let long_successes: Option<Vec<bool>> = episodes
            .iter()
            .map(|e| {
                e.success_steps
                    .map(|n| crate::scores::episode_succeeded(env_id, n))
            })
            .collect();
        // the share of true flags, where every episode has one
        let share = |flags: Option<Vec<bool>>| {
            flags
                .filter(|s| !s.is_empty())
                .map(|s| s.iter().filter(|x| **x).count() as f64 / s.len() as f64)
        };
        Self {
            drop_rate,
            estimation,
            return_mean: r.mean,
            return_ci95: r.ci95,
            normalized_mean: n.map(|m| m.mean),
            normalized_ci95: n.map(|m| m.ci95),
            drop_fraction: dropped as f64 / steps.max(1) as f64,
            longest_dropped_run: episodes
                .iter()
                .map(|e| e.drops.longest_dropped_run)
                .max()
                .unwrap_or(0),
            substitution_mae: (!maes.is_empty())
                .then(|| maes.iter().sum::<f64>() / maes.len() as f64),
            success_rate: share(successes),
            episode_success_rate: share(long_successes),
            returns,
            episodes,
        }
    }
}

#[cfg(test)]
mod substitution_tests {
    use super::*;
    use crate::drop::{DropConfig, DropModel};
    use crate::env::{EnvSpec, Step};

    /// obs = [t]: the true state at step t is t, so holding obs k at step t errs by t - k.
    struct Counter {
        spec: EnvSpec,
        t: usize,
    }

    impl Env for Counter {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, _: Option<u64>) -> Result<Vec<f64>, EnvError> {
            self.t = 0;
            Ok(vec![0.0])
        }
        fn step(&mut self, _: &[f32]) -> Result<Step, EnvError> {
            self.t += 1;
            Ok(Step {
                obs: vec![self.t as f64],
                reward: 1.0,
                terminated: false,
                truncated: self.t >= self.spec.max_episode_steps,
                success: None,
            })
        }
    }

    #[test]
    fn hold_substitution_error_is_measured_against_the_true_state() {
        let spec = EnvSpec {
            id: "Counter-v0".into(),
            obs_dim: 1,
            act_dim: 1,
            max_episode_steps: 6,
            action_low: vec![-1.0],
            action_high: vec![1.0],
        };
        // steps 1..6; steps 2, 3 and 5 dropped
        let mask = vec![false, true, true, false, true, false];
        let cfg = DropConfig {
            model: DropModel::Mask { mask },
            seed: 0,
        };
        let env = Counter {
            spec: spec.clone(),
            t: 0,
        };
        let mut envs = vec![FrameDrop::new(env, cfg).expect("valid")];
        let mut agent = HoldLast::new(RandomAgent::new(&spec));
        let res = run_episodes(&mut envs, &mut agent, &[0], |_| Ok(())).expect("run");
        // decisions after steps 2, 3 and 5 hold obs 1, 1 and 4: errors 1, 2, 1
        let mae = res[0].substitution_mae.expect("substituted");
        assert!((mae - 4.0 / 3.0).abs() < 1e-12, "{mae}");
        let s = SettingResult::new("Counter-v0", 0.5, Estimation::Hold, res);
        assert_eq!(s.returns, vec![6.0]);
        assert!((s.drop_fraction - 0.5).abs() < 1e-12);
        assert_eq!(s.longest_dropped_run, 2);
        assert!(s.normalized_mean.is_none());
    }
}
