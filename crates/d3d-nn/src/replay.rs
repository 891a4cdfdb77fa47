//! The replay buffer of online agents (TD3): a ring of transitions (s, a, r, s', not_done)
//! in flat `f32` arrays, uniformly sampled into tensors; saved beside the checkpoint so a killed
//! run resumes with the data it had.

use std::path::Path;

use rand::Rng;
use tch::Tensor;

use crate::NnError;

/// A sampled mini-batch, each [batch, ·] on the CPU.
pub struct TransitionBatch {
    pub obs: Tensor,
    pub actions: Tensor,
    /// [batch, 1]
    pub rewards: Tensor,
    pub next_obs: Tensor,
    /// [batch, 1]: 0 where the transition ended in a terminal state (not a time limit).
    pub not_done: Tensor,
}

pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    /// Next slot to write.
    ptr: usize,
    len: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    not_done: Vec<f32>,
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity: capacity.max(1),
            ptr: 0,
            len: 0,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            not_done: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores one transition (obs and next_obs as the env gives them, in f64).
    pub fn push(
        &mut self,
        obs: &[f64],
        action: &[f32],
        reward: f64,
        next_obs: &[f64],
        terminal: bool,
    ) {
        let (o, a) = (self.obs_dim, self.act_dim);
        let cast = |x: &[f64]| x.iter().map(|v| *v as f32).collect::<Vec<f32>>();
        if self.len < self.capacity && self.ptr == self.len {
            self.obs.extend(cast(obs));
            self.actions.extend_from_slice(action);
            self.rewards.push(reward as f32);
            self.next_obs.extend(cast(next_obs));
            self.not_done.push(if terminal { 0.0 } else { 1.0 });
        } else {
            let i = self.ptr;
            for (d, s) in self.obs[i * o..(i + 1) * o].iter_mut().zip(obs) {
                *d = *s as f32;
            }
            self.actions[i * a..(i + 1) * a].copy_from_slice(action);
            self.rewards[i] = reward as f32;
            for (d, s) in self.next_obs[i * o..(i + 1) * o].iter_mut().zip(next_obs) {
                *d = *s as f32;
            }
            self.not_done[i] = if terminal { 0.0 } else { 1.0 };
        }
        self.ptr = (self.ptr + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `batch` transitions drawn uniformly with replacement.
    pub fn sample(&self, batch: usize, rng: &mut impl Rng) -> Option<TransitionBatch> {
        if self.len == 0 {
            return None;
        }
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut obs = Vec::with_capacity(batch * o);
        let mut act = Vec::with_capacity(batch * a);
        let mut rew = Vec::with_capacity(batch);
        let mut next = Vec::with_capacity(batch * o);
        let mut nd = Vec::with_capacity(batch);
        for _ in 0..batch {
            let i = rng.random_range(0..self.len);
            obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            act.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            rew.push(self.rewards[i]);
            next.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            nd.push(self.not_done[i]);
        }
        let b = batch as i64;
        Some(TransitionBatch {
            obs: Tensor::from_slice(&obs).view([b, o as i64]),
            actions: Tensor::from_slice(&act).view([b, a as i64]),
            rewards: Tensor::from_slice(&rew).view([b, 1]),
            next_obs: Tensor::from_slice(&next).view([b, o as i64]),
            not_done: Tensor::from_slice(&nd).view([b, 1]),
        })
    }

    /// Saves the buffer (atomically) as safetensors.
    pub fn save(&self, path: &Path) -> Result<(), NnError> {
        let n = self.len as i64;
        let (o, a) = (self.obs_dim as i64, self.act_dim as i64);
        let meta = [self.capacity as i64, self.ptr as i64, n, o, a];
        let named = vec![
            ("meta".to_string(), Tensor::from_slice(&meta)),
            (
                "obs".to_string(),
                Tensor::from_slice(&self.obs).view([n, o]),
            ),
            (
                "actions".to_string(),
                Tensor::from_slice(&self.actions).view([n, a]),
            ),
            ("rewards".to_string(), Tensor::from_slice(&self.rewards)),
            (
                "next_obs".to_string(),
                Tensor::from_slice(&self.next_obs).view([n, o]),
            ),
            ("not_done".to_string(), Tensor::from_slice(&self.not_done)),
        ];
        crate::checkpoint::write_tensors(path, &named)
    }

    /// Loads a buffer saved by [`ReplayBuffer::save`]; its dims must match.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, NnError> {
        let tensors = Tensor::read_safetensors(path).map_err(|e| NnError::file(path, e))?;
        let map: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
        let get = |k: &str| -> Result<&Tensor, NnError> {
            map.get(k)
                .ok_or_else(|| NnError::file(path, format!("missing tensor `{k}`")))
        };
        let meta: Vec<i64> = Vec::try_from(get("meta")?).map_err(|e| NnError::file(path, e))?;
        let [capacity, ptr, len, o, a] = meta[..] else {
            return Err(NnError::file(path, "bad `meta` tensor"));
        };
        if o as usize != obs_dim || a as usize != act_dim {
            return Err(NnError::file(
                path,
                format!("replay buffer dims {o}/{a}, the run has {obs_dim}/{act_dim}"),
            ));
        }
        let flat = |k: &str| -> Result<Vec<f32>, NnError> {
            Vec::try_from(get(k)?.flatten(0, -1)).map_err(|e| NnError::file(path, e))
        };
        let buf = Self {
            obs_dim,
            act_dim,
            capacity: capacity as usize,
            ptr: ptr as usize,
            len: len as usize,
            obs: flat("obs")?,
            actions: flat("actions")?,
            rewards: flat("rewards")?,
            next_obs: flat("next_obs")?,
            not_done: flat("not_done")?,
        };
        if buf.rewards.len() != buf.len || buf.obs.len() != buf.len * obs_dim {
            return Err(NnError::file(
                path,
                "replay buffer arrays have inconsistent lengths",
            ));
        }
        Ok(buf)
    }
}
