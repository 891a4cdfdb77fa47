//! TD3: Twin Delayed Deep Deterministic policy gradient (Fujimoto, van Hoof & Meger, ICML 2018,
//! "Addressing Function Approximation Error in Actor-Critic Methods"; defaults from the
//! authors' reference code, sfujim/TD3 `main.py`/`TD3.py`):
//! - twin critics Q1, Q2; the target is r + γ·not_done·min(Q1', Q2')(s', ã) (clipped double Q);
//! - target policy smoothing: ã = clip(π'(s') + clip(N(0, σ̃), −c, c), low, high);
//! - delayed updates: the actor (−Q1(s, π(s))) and both target nets (Polyak τ) every d steps.
//!
//! Both optimizers are [`crate::adam::Adam`] (torch's Adam, whose moments can be saved), so a
//! resumed run continues with the moments it stopped with.
//!
//! TD3 is the paper's TD3 baseline (trained without drops, frozen, evaluated under drops seeing
//! the last received observation) and the behaviour policy of d3d's own datasets.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

pub use crate::actor::{Actor, Critic};
use crate::adam::Adam;
use crate::checkpoint;
use crate::replay::TransitionBatch;
pub use crate::training::soft_update;
use crate::NnError;

/// TD3 hyper-parameters (sfujim/TD3 defaults; the D3D paper trains its TD3 baseline with them).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3Config {
    /// Hidden layer widths of actor and each critic.
    pub hidden: Vec<i64>,
    /// Adam learning rate of actor and critics.
    pub lr: f64,
    /// Discount γ.
    pub gamma: f64,
    /// Polyak averaging of the target nets.
    pub tau: f64,
    /// Target policy smoothing noise σ̃, as a fraction of the action half-range.
    pub policy_noise: f64,
    /// Clip c of the smoothing noise, as a fraction of the action half-range.
    pub noise_clip: f64,
    /// Actor and target updates every `policy_freq` critic updates.
    pub policy_freq: usize,
    /// Exploration noise σ while collecting, as a fraction of the action half-range.
    pub expl_noise: f64,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Uniform random actions for the first steps (no updates before).
    pub start_steps: usize,
    /// Replay buffer capacity.
    pub buffer_size: usize,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            expl_noise: 0.1,
            batch_size: 256,
            start_steps: 25_000,
            buffer_size: 1_000_000,
        }
    }
}

/// Losses of one update (the actor loss only on delayed steps).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Td3Losses {
    pub critic: f64,
    pub actor: Option<f64>,
}

/// A TD3 learner: the four networks, their optimizers and the update counter.
pub struct Td3 {
    pub cfg: Td3Config,
    pub obs_dim: usize,
    pub act_dim: usize,
    device: Device,
    pub actor_vs: nn::VarStore,
    pub actor: Actor,
    actor_target_vs: nn::VarStore,
    actor_target: Actor,
    critic_vs: nn::VarStore,
    critic: Critic,
    critic_target_vs: nn::VarStore,
    critic_target: Critic,
    actor_opt: Adam,
    critic_opt: Adam,
    half: Tensor,
    low: Tensor,
    high: Tensor,
    pub updates: usize,
}

impl Td3 {
    /// Fresh networks; libtorch's generator is seeded with `seed` first, so the initial
    /// weights are a function of the seed.
    pub fn new(
        cfg: Td3Config,
        obs_dim: usize,
        low: &[f32],
        high: &[f32],
        seed: u64,
        device: Device,
    ) -> Result<Self, NnError> {
        if low.len() != high.len() || low.is_empty() {
            return Err(NnError::Invalid(
                "action bounds must be non-empty and equal length".into(),
            ));
        }
        tch::manual_seed(seed as i64);
        let act_dim = low.len();
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(actor_vs.root() / "pi", obs_dim, low, high, &cfg.hidden);
        let mut actor_target_vs = nn::VarStore::new(device);
        let actor_target = Actor::new(
            actor_target_vs.root() / "pi",
            obs_dim,
            low,
            high,
            &cfg.hidden,
        );
        actor_target_vs.copy(&actor_vs)?;
        let critic_vs = nn::VarStore::new(device);
        let critic = Critic::new(critic_vs.root() / "q", obs_dim, act_dim, &cfg.hidden);
        let mut critic_target_vs = nn::VarStore::new(device);
        let critic_target =
            Critic::new(critic_target_vs.root() / "q", obs_dim, act_dim, &cfg.hidden);
        critic_target_vs.copy(&critic_vs)?;
        let actor_opt = Adam::new(&actor_vs, |_, _| false);
        let critic_opt = Adam::new(&critic_vs, |_, _| false);
        let half: Vec<f32> = low.iter().zip(high).map(|(l, h)| 0.5 * (h - l)).collect();
        Ok(Self {
            cfg,
            obs_dim,
            act_dim,
            device,
            actor_vs,
            actor,
            actor_target_vs,
            actor_target,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            actor_opt,
            critic_opt,
            half: Tensor::from_slice(&half).to_device(device),
            low: Tensor::from_slice(low).to_device(device),
            high: Tensor::from_slice(high).to_device(device),
            updates: 0,
        })
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// Deterministic actions for a batch: obs [N][obs_dim] -> [N][act_dim].
    pub fn act(&self, obs: &[Vec<f64>]) -> Result<Vec<Vec<f32>>, NnError> {
        crate::actor::actor_forward(&self.actor, obs, self.obs_dim, self.device)
    }

    /// One TD3 update from a mini-batch.
    pub fn update(&mut self, b: &TransitionBatch) -> Result<Td3Losses, NnError> {
        let d = self.device;
        let (obs, act, rew, next, nd) = (
            b.obs.to_device(d),
            b.actions.to_device(d),
            b.rewards.to_device(d),
            b.next_obs.to_device(d),
            b.not_done.to_device(d),
        );
        let target = tch::no_grad(|| {
            let noise = (act.randn_like() * self.cfg.policy_noise * &self.half)
                .maximum(&(-self.cfg.noise_clip * &self.half))
                .minimum(&(self.cfg.noise_clip * &self.half));
            let next_a = (self.actor_target.forward(&next) + noise)
                .maximum(&self.low)
                .minimum(&self.high);
            let (t1, t2) = self.critic_target.forward(&next, &next_a);
            &rew + nd * self.cfg.gamma * t1.minimum(&t2)
        });
        let (q1, q2) = self.critic.forward(&obs, &act);
        let critic_loss =
            q1.mse_loss(&target, tch::Reduction::Mean) + q2.mse_loss(&target, tch::Reduction::Mean);
        self.critic_opt.zero_grad();
        critic_loss.backward();
        self.critic_opt.step(self.cfg.lr, 0.0, None);
        self.updates += 1;
        let mut losses = Td3Losses {
            critic: critic_loss.double_value(&[]),
            actor: None,
        };
        if self.updates.is_multiple_of(self.cfg.policy_freq.max(1)) {
            let actor_loss = -self
                .critic
                .q1(&obs, &self.actor.forward(&obs))
                .mean(Kind::Float);
            self.actor_opt.zero_grad();
            actor_loss.backward();
            self.actor_opt.step(self.cfg.lr, 0.0, None);
            losses.actor = Some(actor_loss.double_value(&[]));
            soft_update(&mut self.critic_target_vs, &self.critic_vs, self.cfg.tau);
            soft_update(&mut self.actor_target_vs, &self.actor_vs, self.cfg.tau);
        }
        Ok(losses)
    }

    /// Saves all four networks (resume state) atomically.
    pub fn save(&self, path: &Path) -> Result<(), NnError> {
        checkpoint::save(
            path,
            &[
                ("actor", &self.actor_vs),
                ("actor_target", &self.actor_target_vs),
                ("critic", &self.critic_vs),
                ("critic_target", &self.critic_target_vs),
            ],
        )
    }

    /// Saves both optimizers' moments (`actor.m.<var>`, `critic.v.<var>`, …) atomically.
    pub fn save_optim(&self, path: &Path) -> Result<(), NnError> {
        let mut named = Vec::new();
        for (prefix, opt) in [("actor", &self.actor_opt), ("critic", &self.critic_opt)] {
            named.extend(
                opt.named()
                    .into_iter()
                    .map(|(k, t)| (format!("{prefix}.{k}"), t)),
            );
        }
        checkpoint::write_tensors(path, &named)
    }

    /// Restores the moments saved by [`Td3::save_optim`]; call after setting `updates` (the
    /// critic has taken `updates` Adam steps, the actor one per `policy_freq`).
    pub fn load_optim(&mut self, path: &Path) -> Result<(), NnError> {
        let tensors = Tensor::read_safetensors(path)
            .map_err(|e| NnError::file(path, format!("not a readable safetensors file ({e})")))?;
        let actor_steps = self.updates / self.cfg.policy_freq.max(1);
        for (prefix, opt, t) in [
            ("actor", &mut self.actor_opt, actor_steps),
            ("critic", &mut self.critic_opt, self.updates),
        ] {
            let p = format!("{prefix}.");
            let own: Vec<(String, Tensor)> = tensors
                .iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix(&p)
                        .map(|k| (k.to_string(), v.shallow_clone()))
                })
                .collect();
            opt.set_moments(&own, t)
                .map_err(|e| NnError::file(path, e))?;
        }
        Ok(())
    }

    /// Loads all four networks saved by [`Td3::save`] (the optimizers' moments are
    /// [`Td3::load_optim`]'s).
    pub fn load(&mut self, path: &Path) -> Result<(), NnError> {
        checkpoint::load(
            path,
            &mut [
                ("actor", &mut self.actor_vs),
                ("actor_target", &mut self.actor_target_vs),
                ("critic", &mut self.critic_vs),
                ("critic_target", &mut self.critic_target_vs),
            ],
        )
    }

    /// Saves the actor alone (a shippable policy).
    pub fn save_actor(&self, path: &Path) -> Result<(), NnError> {
        checkpoint::save(path, &[("actor", &self.actor_vs)])
    }
}

/// A seeded RNG for exploration noise and sampling.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x7d3_0000)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::ReplayBuffer;

    #[test]
    fn soft_update_is_polyak_averaging() {
        let a = nn::VarStore::new(Device::Cpu);
        let _la = nn::linear(a.root() / "l", 2, 2, Default::default());
        let mut b = nn::VarStore::new(Device::Cpu);
        let _lb = nn::linear(b.root() / "l", 2, 2, Default::default());
        let before: Vec<f32> = Vec::try_from(b.variables()["l.weight"].flatten(0, -1)).expect("v");
        let src: Vec<f32> = Vec::try_from(a.variables()["l.weight"].flatten(0, -1)).expect("v");
        soft_update(&mut b, &a, 0.25);
        let after: Vec<f32> = Vec::try_from(b.variables()["l.weight"].flatten(0, -1)).expect("v");
        for ((x, s), y) in before.iter().zip(&src).zip(&after) {
            assert!((0.25 * s + 0.75 * x - y).abs() < 1e-6);
        }
    }

    /// A file without the critic's moments is refused by name (exact continuation after
    /// `save_optim` / `load_optim` is `tests/td3_resume.rs`, in a process of its own).
    #[test]
    fn optimizer_file_without_critic_moments_is_refused() {
        let cfg = Td3Config {
            hidden: vec![16, 16],
            batch_size: 32,
            ..Td3Config::default()
        };
        let make = |seed| Td3::new(cfg.clone(), 3, &[-1.0; 2], &[1.0; 2], seed, Device::Cpu);
        let a = make(0).expect("td3");
        let dir = tempfile::tempdir().expect("tmp");
        let nets = dir.path().join("nets.safetensors");
        a.save(&nets).expect("save");
        let restore = || {
            let mut b = make(9).expect("td3");
            b.load(&nets).expect("load");
            b
        };
        // a file without the critic's moments is refused by name
        let broken = dir.path().join("broken.safetensors");
        let actor_only: Vec<_> = a
            .actor_opt
            .named()
            .into_iter()
            .map(|(k, t)| (format!("actor.{k}"), t))
            .collect();
        checkpoint::write_tensors(&broken, &actor_only).expect("write");
        let err = restore()
            .load_optim(&broken)
            .expect_err("refused")
            .to_string();
        assert!(
            err.contains("broken.safetensors") && err.contains("m.q"),
            "{err}"
        );
    }

    #[test]
    fn critic_fits_a_fixed_bandit_and_actor_climbs_it() {
        // One-step task: r = -(a - 0.5)^2, every transition terminal, so Q(s, a) = r and the
        // best action is 0.5. After training, the critic's error is small and π(s) ≈ 0.5.
        // One libtorch thread, as the integration tests pin it: parallel tests in this
        // process change the global count (`with_threads_for`), and with it the float order
        // (this test once ended at π(s) = 0.617 in a full CI run).
        tch::set_num_threads(1);
        let mut rng = rng(0);
        let mut buf = ReplayBuffer::new(1, 1, 10_000);
        for _ in 0..2000 {
            let a: f32 = rand::Rng::random_range(&mut rng, -1.0..1.0);
            buf.push(
                &[0.0],
                &[a],
                -f64::from((a - 0.5) * (a - 0.5)),
                &[0.0],
                true,
                false,
            );
        }
        let cfg = Td3Config {
            hidden: vec![32, 32],
            lr: 3e-3,
            batch_size: 128,
            ..Td3Config::default()
        };
        let mut td3 = Td3::new(cfg, 1, &[-1.0], &[1.0], 0, Device::Cpu).expect("td3");
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..1500 {
            let batch = buf.sample(128, &mut rng).expect("batch");
            let l = td3.update(&batch).expect("update");
            first.get_or_insert(l.critic);
            last = l.critic;
        }
        assert!(
            last < 0.1 * first.unwrap_or(f64::NAN),
            "critic loss {first:?} -> {last}"
        );
        let a = td3.act(&[vec![0.0]]).expect("act")[0][0];
        assert!((a - 0.5).abs() < 0.1, "π(s) = {a}");
    }
}
