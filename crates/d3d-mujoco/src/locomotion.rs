//! Gymnasium's MuJoCo locomotion tasks, reproduced step for step (gymnasium 1.4.0):
//! `gymnasium/envs/mujoco/{hopper_v4,hopper_v5,walker2d_v4,walker2d_v5,half_cheetah_v4,
//! half_cheetah_v5,ant_v4,ant_v5}.py` on top of `mujoco_env.py` (see [`crate::sim`]), with the
//! `TimeLimit(max_episode_steps=1000)` that `gymnasium.make` adds (`wrappers/common.py`).
//!
//! One [`Locomotion`] env serves all four robots and both versions; a `Config` holds what the
//! eight source files set differently (model file, frame skip, weights, health rule, observation
//! layout, reset noise). Rewards follow the sources' arithmetic, including NumPy's float32
//! control cost for a float32 action (`w * np.sum(np.square(a))` stays float32 under NumPy 2,
//! summed in NumPy's pairwise order, see `numpy_sum`). The reset noise uses this env's own
//! ChaCha8 stream (same distributions as the sources, not NumPy's numbers): `reset(Some(seed))`
//! reseeds it, `reset(None)` continues it, and before the first seeded reset it is seeded from
//! the OS, as Gymnasium's unseeded `np_random` is.

use std::ops::Add;

use d3d_core::{Env, EnvError, EnvSpec, Step};
use mujoco_rs::prelude::MjtObjBase;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, Uniform};

use crate::sim::Sim;
use crate::{EnvOptions, EnvState, MujocoTask};

/// `max_episode_steps` of every locomotion registration (`gymnasium/envs/__init__.py`).
pub const MAX_EPISODE_STEPS: usize = 1000;

/// The locomotion IDs this module builds.
pub const IDS: &[&str] = &[
    "Hopper-v4",
    "Walker2d-v4",
    "HalfCheetah-v4",
    "Ant-v4",
    "Hopper-v5",
    "Walker2d-v5",
    "HalfCheetah-v5",
    "Ant-v5",
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Robot {
    Hopper,
    Walker2d,
    HalfCheetah,
    Ant,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Version {
    V4,
    V5,
}

/// The `is_healthy` property of each source.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Health {
    /// HalfCheetah: no health condition, never terminates, no healthy reward.
    None,
    /// Hopper / Walker2d: `min_z < qpos[1] < max_z` and `min_angle < qpos[2] < max_angle`
    /// (strict), and for Hopper `min < s < max` for every `s` of `state_vector()[2:]`.
    Planar {
        z: (f64, f64),
        angle: (f64, f64),
        state: Option<(f64, f64)>,
    },
    /// Ant: `state_vector()` all finite and `min_z <= qpos[2] <= max_z` (inclusive).
    Upright { z: (f64, f64) },
}

/// How the healthy reward depends on health.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum HealthyReward {
    /// v4: `float(is_healthy or terminate_when_unhealthy) * healthy_reward`, i.e. always paid
    /// (terminate_when_unhealthy is True), also on the terminating step.
    Always,
    /// v5: `is_healthy * healthy_reward`.
    WhenHealthy,
}

/// Distribution of the reset noise on `qvel` (qpos always gets `uniform(-scale, scale)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum VelNoise {
    /// Hopper, Walker2d: `uniform(-scale, scale)`.
    Uniform,
    /// HalfCheetah, Ant: `scale * standard_normal()`.
    Normal,
}

/// Which rows of `cfrc_ext` (one per body, 6 values) the observation ends with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ContactObs {
    None,
    /// Ant-v4 `use_contact_forces=True`: every body, the world included (14 × 6 = 84).
    AllBodies,
    /// Ant-v5 `include_cfrc_ext_in_observation=True`: `cfrc_ext[1:]` (13 × 6 = 78).
    SkipWorld,
}

/// Where the forward progress is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Progress {
    /// `data.qpos[0]` (Hopper, Walker2d, HalfCheetah).
    RootX,
    /// `data.body("torso").xpos[0]` (Ant; v5's `main_body=1` is the same body).
    TorsoX,
}

/// What one Gymnasium locomotion source file fixes (its constructor defaults).
#[derive(Debug, Clone, PartialEq)]
struct Config {
    id: &'static str,
    xml: &'static str,
    frame_skip: usize,
    forward_reward_weight: f64,
    /// A Python float multiplied by a float32 sum: NumPy 2 rounds it to float32 first.
    ctrl_cost_weight: f64,
    healthy_reward: f64,
    healthy_reward_rule: HealthyReward,
    health: Health,
    /// qpos entries left out of the observation (exclude_current_positions_from_observation).
    skip_qpos: usize,
    /// `np.clip(qvel, -c, c)` in the observation (Hopper, Walker2d: 10).
    qvel_clip: Option<f64>,
    progress: Progress,
    /// Ant: `contact_cost_weight * sum(clip(cfrc_ext)^2)` subtracted from the reward.
    contact_cost_weight: Option<f64>,
    contact_force_range: (f64, f64),
    contact_obs: ContactObs,
    reset_noise_scale: f64,
    qvel_noise: VelNoise,
}

impl Config {
    /// The constructor defaults of `<robot>_<version>.py`; `use_contact_forces` is Ant-v4's
    /// `use_contact_forces` or Ant-v5's `include_cfrc_ext_in_observation`.
    fn new(
        id: &'static str,
        robot: Robot,
        version: Version,
        use_contact_forces: Option<bool>,
    ) -> Self {
        let healthy_reward_rule = match version {
            Version::V4 => HealthyReward::Always,
            Version::V5 => HealthyReward::WhenHealthy,
        };
        let planar = Config {
            id,
            xml: "gymnasium/hopper.xml",
            frame_skip: 4,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 1e-3,
            healthy_reward: 1.0,
            healthy_reward_rule,
            health: Health::Planar {
                z: (0.7, f64::INFINITY),
                angle: (-0.2, 0.2),
                state: Some((-100.0, 100.0)),
            },
            skip_qpos: 1,
            qvel_clip: Some(10.0),
            progress: Progress::RootX,
            contact_cost_weight: None,
            contact_force_range: (-1.0, 1.0),
            contact_obs: ContactObs::None,
            reset_noise_scale: 5e-3,
            qvel_noise: VelNoise::Uniform,
        };
        match robot {
            Robot::Hopper => planar,
            Robot::Walker2d => Config {
                xml: match version {
                    Version::V4 => "gymnasium/walker2d.xml",
                    Version::V5 => "gymnasium/walker2d_v5.xml",
                },
                health: Health::Planar {
                    z: (0.8, 2.0),
                    angle: (-1.0, 1.0),
                    state: None,
                },
                ..planar
            },
            Robot::HalfCheetah => Config {
                xml: "gymnasium/half_cheetah.xml",
                frame_skip: 5,
                ctrl_cost_weight: 0.1,
                healthy_reward: 0.0,
                health: Health::None,
                qvel_clip: None,
                reset_noise_scale: 0.1,
                qvel_noise: VelNoise::Normal,
                ..planar
            },
            Robot::Ant => {
                let (contact_cost, contact_obs) = match version {
                    Version::V4 if use_contact_forces == Some(true) => {
                        (Some(5e-4), ContactObs::AllBodies)
                    }
                    Version::V4 => (None, ContactObs::None),
                    Version::V5 if use_contact_forces == Some(false) => {
                        (Some(5e-4), ContactObs::None)
                    }
                    Version::V5 => (Some(5e-4), ContactObs::SkipWorld),
                };
                Config {
                    xml: "gymnasium/ant.xml",
                    frame_skip: 5,
                    ctrl_cost_weight: 0.5,
                    health: Health::Upright { z: (0.2, 1.0) },
                    skip_qpos: 2,
                    qvel_clip: None,
                    progress: Progress::TorsoX,
                    contact_cost_weight: contact_cost,
                    contact_obs,
                    reset_noise_scale: 0.1,
                    qvel_noise: VelNoise::Normal,
                    ..planar
                }
            }
        }
    }
}

/// Builds the locomotion task `id`, or `Ok(None)` when `id` is not a locomotion ID.
pub fn make(id: &str, opts: &EnvOptions) -> Result<Option<Box<dyn MujocoTask>>, EnvError> {
    match Locomotion::new(id, opts)? {
        Some(env) => Ok(Some(Box::new(env))),
        None => Ok(None),
    }
}

/// Splits a Gymnasium ID into robot and version (`None` if it is not one of [`IDS`]).
fn parse_id(id: &str) -> Option<(&'static str, Robot, Version)> {
    let (name, version) = id.split_once('-')?;
    let robot = match name {
        "Hopper" => Robot::Hopper,
        "Walker2d" => Robot::Walker2d,
        "HalfCheetah" => Robot::HalfCheetah,
        "Ant" => Robot::Ant,
        _ => return None,
    };
    let version = match version {
        "v4" => Version::V4,
        "v5" => Version::V5,
        _ => return None,
    };
    let known = IDS.iter().find(|k| **k == id)?;
    Some((known, robot, version))
}

/// A Gymnasium locomotion env (Hopper, Walker2d, HalfCheetah, Ant; v4 or v5) with its
/// `TimeLimit`.
pub struct Locomotion {
    cfg: Config,
    spec: EnvSpec,
    sim: Sim,
    /// Body index of the torso (Ant's progress body).
    torso: usize,
    rng: ChaCha8Rng,
    /// `TimeLimit._elapsed_steps`: set to 0 by `reset`, `truncated` once it reaches the limit.
    elapsed_steps: usize,
    ctrl: Vec<f64>,
}

impl Locomotion {
    /// `gymnasium.make(id, **opts)`; `Ok(None)` if `id` is not a locomotion ID.
    pub fn new(id: &str, opts: &EnvOptions) -> Result<Option<Self>, EnvError> {
        let Some((id, robot, version)) = parse_id(id) else {
            return Ok(None);
        };
        if robot != Robot::Ant && opts.use_contact_forces == Some(true) {
            return Err(EnvError::Invalid(format!(
                "{id}: `use_contact_forces` is an Ant option"
            )));
        }
        let cfg = Config::new(id, robot, version, opts.use_contact_forces);
        let sim = Sim::load(cfg.xml, cfg.frame_skip)?;
        let torso = match cfg.progress {
            Progress::RootX => 0,
            Progress::TorsoX => sim
                .model()
                .name_to_id(MjtObjBase::mjOBJ_BODY, "torso")
                .ok_or_else(|| EnvError::Asset {
                    path: cfg.xml.to_string(),
                    message: "no body named `torso`".into(),
                })?,
        };
        if sim.nq() < cfg.skip_qpos.max(3) {
            return Err(EnvError::Asset {
                path: cfg.xml.to_string(),
                message: format!("expected at least 3 qpos entries, found {}", sim.nq()),
            });
        }
        let nbody = sim.data().cfrc_ext().len();
        let contact_dims = match cfg.contact_obs {
            ContactObs::None => 0,
            ContactObs::AllBodies => 6 * nbody,
            ContactObs::SkipWorld => 6 * nbody.saturating_sub(1),
        };
        let (action_low, action_high) = sim.ctrl_range();
        let spec = EnvSpec {
            id: id.to_string(),
            obs_dim: sim.nq() - cfg.skip_qpos + sim.nv() + contact_dims,
            act_dim: sim.nu(),
            max_episode_steps: MAX_EPISODE_STEPS,
            action_low,
            action_high,
        };
        let ctrl = vec![0.0; sim.nu()];
        Ok(Some(Self {
            cfg,
            spec,
            sim,
            torso,
            rng: ChaCha8Rng::from_rng(&mut rand::rng()),
            elapsed_steps: 0,
            ctrl,
        }))
    }

    /// `_get_obs`: qpos[skip..] ++ (clipped) qvel ++ clipped `cfrc_ext` rows.
    fn observation(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(self.spec.obs_dim);
        obs.extend_from_slice(&self.sim.qpos()[self.cfg.skip_qpos..]);
        match self.cfg.qvel_clip {
            Some(c) => obs.extend(self.sim.qvel().iter().map(|v| v.clamp(-c, c))),
            None => obs.extend_from_slice(self.sim.qvel()),
        }
        let skip_bodies = match self.cfg.contact_obs {
            ContactObs::None => return obs,
            ContactObs::AllBodies => 0,
            ContactObs::SkipWorld => 1,
        };
        let (lo, hi) = self.cfg.contact_force_range;
        let rows = self.sim.data().cfrc_ext().iter().skip(skip_bodies);
        obs.extend(rows.flatten().map(|f| f.clamp(lo, hi)));
        obs
    }

    /// The x coordinate whose change over a step is the forward velocity.
    fn progress_x(&self) -> f64 {
        match self.cfg.progress {
            Progress::RootX => self.sim.qpos()[0],
            Progress::TorsoX => self.sim.data().xpos()[self.torso][0],
        }
    }

    /// `is_healthy` of the source (HalfCheetah: always).
    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.sim.qpos(), self.sim.qvel());
        let inside = |(lo, hi): (f64, f64), v: f64| lo < v && v < hi;
        match self.cfg.health {
            Health::None => true,
            Health::Planar { z, angle, state } => {
                let state_ok = state
                    .is_none_or(|range| qpos[2..].iter().chain(qvel).all(|v| inside(range, *v)));
                state_ok && inside(z, qpos[1]) && inside(angle, qpos[2])
            }
            Health::Upright { z: (lo, hi) } => {
                qpos.iter().chain(qvel).all(|v| v.is_finite()) && lo <= qpos[2] && qpos[2] <= hi
            }
        }
    }

    /// `contact_cost`: weight · Σ clip(cfrc_ext)² over every body (the world included), f64.
    fn contact_cost(&self, weight: f64) -> f64 {
        let (lo, hi) = self.cfg.contact_force_range;
        let squares: Vec<f64> = self
            .sim
            .data()
            .cfrc_ext()
            .iter()
            .flatten()
            .map(|f| {
                let c = f.clamp(lo, hi);
                c * c
            })
            .collect();
        weight * numpy_sum(&squares)
    }
}

/// `control_cost` for a float32 action as NumPy 2 computes it: `np.square` and `np.sum` in f32,
/// and the Python-float weight rounded to f32 before the (f32) product.
fn ctrl_cost(weight: f64, action: &[f32]) -> f32 {
    let squares: Vec<f32> = action.iter().map(|a| a * a).collect();
    weight as f32 * numpy_sum(&squares)
}

/// `np.sum` of a contiguous 1-D array: NumPy's pairwise summation (`pairwise_sum` in
/// numpy/_core/src/umath/loops_utils.h.src): a plain loop below 8 values, 8 interleaved partial
/// sums up to 128, and halves (split at a multiple of 8) above.
fn numpy_sum<T: Copy + Default + Add<Output = T>>(x: &[T]) -> T {
    const BLOCK: usize = 128;
    let n = x.len();
    if n < 8 {
        x.iter().fold(T::default(), |acc, v| acc + *v)
    } else if n <= BLOCK {
        let mut r = [T::default(); 8];
        r.copy_from_slice(&x[..8]);
        let whole = n - n % 8;
        for chunk in x[8..whole].chunks_exact(8) {
            for (acc, v) in r.iter_mut().zip(chunk) {
                *acc = *acc + *v;
            }
        }
        let res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        x[whole..].iter().fold(res, |acc, v| acc + *v)
    } else {
        let half = n / 2;
        let half = half - half % 8;
        numpy_sum(&x[..half]) + numpy_sum(&x[half..])
    }
}

impl Env for Locomotion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// `MujocoEnv.reset`: `mj_resetData`, then `reset_model` (noise on `init_qpos`/`init_qvel`,
    /// `set_state`); also restarts the time limit.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.sim.reset_data();
        let scale = self.cfg.reset_noise_scale;
        let uniform = Uniform::new(-scale, scale)
            .map_err(|e| EnvError::Invalid(format!("reset noise scale {scale}: {e}")))?;
        let rng = &mut self.rng;
        let qpos: Vec<f64> = self
            .sim
            .init_qpos()
            .iter()
            .map(|q| q + uniform.sample(rng))
            .collect();
        let qvel: Vec<f64> = match self.cfg.qvel_noise {
            VelNoise::Uniform => self
                .sim
                .init_qvel()
                .iter()
                .map(|v| v + uniform.sample(rng))
                .collect(),
            VelNoise::Normal => self
                .sim
                .init_qvel()
                .iter()
                .map(|v| {
                    let z: f64 = StandardNormal.sample(rng);
                    v + scale * z
                })
                .collect(),
        };
        self.sim.set_state(&qpos, &qvel)?;
        self.elapsed_steps = 0;
        Ok(self.observation())
    }

    /// The source's `step`, then `TimeLimit.step`. Keeps simulating after `terminated`.
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        EnvError::check_vector("action", action, self.spec.act_dim)?;
        for (c, a) in self.ctrl.iter_mut().zip(action) {
            *c = f64::from(*a);
        }
        let x_before = self.progress_x();
        self.sim.do_simulation(&self.ctrl)?;
        let x_velocity = (self.progress_x() - x_before) / self.sim.dt();

        let healthy = self.is_healthy();
        let healthy_reward = match (self.cfg.health, self.cfg.healthy_reward_rule) {
            (Health::None, _) => 0.0,
            (_, HealthyReward::Always) => self.cfg.healthy_reward,
            (_, HealthyReward::WhenHealthy) => {
                f64::from(u8::from(healthy)) * self.cfg.healthy_reward
            }
        };
        let ctrl_cost = f64::from(ctrl_cost(self.cfg.ctrl_cost_weight, action));
        let contact_cost = self
            .cfg
            .contact_cost_weight
            .map_or(0.0, |w| self.contact_cost(w));
        let rewards = self.cfg.forward_reward_weight * x_velocity + healthy_reward;
        let reward = rewards - (ctrl_cost + contact_cost);

        self.elapsed_steps += 1;
        Ok(Step {
            obs: self.observation(),
            reward,
            terminated: !healthy,
            truncated: self.elapsed_steps >= self.spec.max_episode_steps,
            success: None,
        })
    }
}

impl MujocoTask for Locomotion {
    fn get_state(&self) -> EnvState {
        EnvState {
            qpos: self.sim.qpos().to_vec(),
            qvel: self.sim.qvel().to_vec(),
            extra: Default::default(),
        }
    }

    fn set_state(&mut self, state: &EnvState) -> Result<Vec<f64>, EnvError> {
        self.sim.set_state(&state.qpos, &state.qvel)?;
        Ok(self.observation())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_sum_orders() {
        // Below 8 values: a left-to-right loop.
        let x = [1e8f32, 1.0, -1e8, 1.0];
        assert_eq!(numpy_sum(&x), ((1e8f32 + 1.0) + -1e8) + 1.0);
        // 8 values: ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)).
        // np.sum(np.array(y, dtype=np.float32)) == 0.0 (a left-to-right loop gives 3.0).
        let y = [1e8f32, 1.0, 1.0, 1.0, -1e8, 1.0, 1.0, 1.0];
        assert_eq!(numpy_sum(&y), 0.0);
        let empty: [f64; 0] = [];
        assert_eq!(numpy_sum(&empty), 0.0);
    }

    #[test]
    fn ids_parse() {
        for id in IDS {
            assert!(parse_id(id).is_some(), "{id}");
        }
        for id in [
            "Hopper-v3",
            "Swimmer-v4",
            "hopper-v4",
            "Ant",
            "AdroitHandDoor-v1",
        ] {
            assert!(parse_id(id).is_none(), "{id}");
        }
    }
}
