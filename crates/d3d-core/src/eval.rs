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
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub steps: usize,
    pub terminated: bool,
    /// Adroit: success at the last step, where the task defines it.
    pub success: Option<bool>,
    #[serde(flatten)]
    pub drops: DropStats,
}

/// Runs one episode in every env of `envs` (env i with seed `seeds[i]`) until each terminates
/// or truncates. `on_step` is called after every batched step with the number of envs still
/// running (for progress bars).
pub fn run_episodes<E: Env>(
    envs: &mut [FrameDrop<E>],
    agent: &mut dyn Agent,
    seeds: &[u64],
    mut on_step: impl FnMut(usize),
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
    let mut obs: Vec<Option<Vec<f64>>> = first.into_iter().map(Some).collect();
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
            obs[i] = st.obs;
            if st.terminated || st.truncated {
                active[i] = false;
                obs[i] = None;
                let drops = envs[i].stats().clone();
                results[i] = Some(EpisodeResult {
                    seed: seeds[i],
                    steps: drops.steps,
                    terminated: st.terminated,
                    success: st.success,
                    drops,
                });
            }
        }
        on_step(active.iter().filter(|a| **a).count());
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
}

impl<A: Agent> HoldLast<A> {
    pub fn new(inner: A) -> Self {
        Self {
            inner,
            last: Vec::new(),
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
        self.inner.act(&held, reward, active)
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
