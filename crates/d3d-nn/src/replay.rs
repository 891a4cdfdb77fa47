//! The replay buffer of online agents (TD3): a ring of transitions (s, a, r, s', not_done,
//! timeout) in flat `f32` arrays, uniformly sampled into tensors; saved beside the checkpoint so
//! a killed run resumes with the data it had, and exported in order as a D4RL dataset (the
//! "replay" datasets: everything an online run collected).

use std::path::Path;

use rand::Rng;
use tch::Tensor;

use d3d_core::Dataset;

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
    /// 1 where the transition ended its episode by truncation (time limit), else 0.
    timeouts: Vec<f32>,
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
            timeouts: Vec::new(),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores one transition (obs and next_obs as the env gives them, in f64); `terminal` and
    /// `truncated` are the step's `terminated` / `truncated`.
    pub fn push(
        &mut self,
        obs: &[f64],
        action: &[f32],
        reward: f64,
        next_obs: &[f64],
        terminal: bool,
        truncated: bool,
    ) {
        let (o, a) = (self.obs_dim, self.act_dim);
        let cast = |x: &[f64]| x.iter().map(|v| *v as f32).collect::<Vec<f32>>();
        if self.len < self.capacity && self.ptr == self.len {
            self.obs.extend(cast(obs));
            self.actions.extend_from_slice(action);
            self.rewards.push(reward as f32);
            self.next_obs.extend(cast(next_obs));
            self.not_done.push(if terminal { 0.0 } else { 1.0 });
            self.timeouts.push(if truncated { 1.0 } else { 0.0 });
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
            self.timeouts[i] = if truncated { 1.0 } else { 0.0 };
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
            ("timeouts".to_string(), Tensor::from_slice(&self.timeouts)),
        ];
        crate::checkpoint::write_tensors(path, &named)
    }

    /// Loads a buffer saved by [`ReplayBuffer::save`]; its dims must match.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, NnError> {
        let buf = Self::read(path)?;
        if buf.obs_dim != obs_dim || buf.act_dim != act_dim {
            return Err(NnError::file(
                path,
                format!(
                    "replay buffer dims {}/{}, the run has {obs_dim}/{act_dim}",
                    buf.obs_dim, buf.act_dim
                ),
            ));
        }
        Ok(buf)
    }

    /// Loads a buffer saved by [`ReplayBuffer::save`] with the dims it was saved with. Files
    /// from before `timeouts` was recorded read as having no truncations.
    pub fn read(path: &Path) -> Result<Self, NnError> {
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
        let field = |v: i64, what: &str| {
            usize::try_from(v)
                .map_err(|_| NnError::file(path, format!("bad `meta` tensor ({what} {v})")))
        };
        let (capacity, ptr, len) = (
            field(capacity, "capacity")?,
            field(ptr, "ptr")?,
            field(len, "len")?,
        );
        let (obs_dim, act_dim) = (field(o, "obs dim")?, field(a, "action dim")?);
        if capacity == 0 || len > capacity || ptr >= capacity || (len < capacity && ptr != len) {
            return Err(NnError::file(
                path,
                format!("bad `meta` tensor (capacity {capacity}, ptr {ptr}, len {len})"),
            ));
        }
        let flat = |k: &str| -> Result<Vec<f32>, NnError> {
            Vec::try_from(get(k)?.flatten(0, -1)).map_err(|e| NnError::file(path, e))
        };
        let timeouts = if map.contains_key("timeouts") {
            flat("timeouts")?
        } else {
            vec![0.0; len]
        };
        let buf = Self {
            obs_dim,
            act_dim,
            capacity,
            ptr,
            len,
            obs: flat("obs")?,
            actions: flat("actions")?,
            rewards: flat("rewards")?,
            next_obs: flat("next_obs")?,
            not_done: flat("not_done")?,
            timeouts,
        };
        if buf.rewards.len() != len
            || buf.not_done.len() != len
            || buf.timeouts.len() != len
            || buf.obs.len() != len * obs_dim
            || buf.next_obs.len() != len * obs_dim
            || buf.actions.len() != len * act_dim
        {
            return Err(NnError::file(
                path,
                "replay buffer arrays have inconsistent lengths",
            ));
        }
        Ok(buf)
    }

    /// The transitions, oldest first, as a D4RL dataset (observations, actions, rewards,
    /// terminals where `not_done` is 0, timeouts, next_observations; no metadata). A
    /// non-terminal transition whose `next_obs` is not the next transition's `obs` also gets a
    /// timeout: its episode was cut there without a recorded truncation (a resume restarts the
    /// env; buffers saved before `timeouts` was recorded). The last transition keeps its own
    /// flags, so an episode still running when the buffer was saved stays unfinished (readers
    /// mark it truncated).
    pub fn to_dataset(&self) -> Result<Dataset, NnError> {
        let (o, a, n) = (self.obs_dim, self.act_dim, self.len);
        // the ring's oldest slot is `ptr` once it is full, else 0
        let order: Vec<usize> = if n == self.capacity {
            (0..n).map(|k| (self.ptr + k) % n).collect()
        } else {
            (0..n).collect()
        };
        let rows = |v: &[f32], d: usize| -> Vec<f32> {
            order
                .iter()
                .flat_map(|&i| v[i * d..(i + 1) * d].iter().copied())
                .collect()
        };
        let observations = rows(&self.obs, o);
        let next = rows(&self.next_obs, o);
        let terminals: Vec<bool> = order.iter().map(|&i| self.not_done[i] == 0.0).collect();
        let timeouts: Vec<bool> = (0..n)
            .map(|k| {
                let i = order[k];
                self.timeouts[i] != 0.0
                    || (!terminals[k]
                        && k + 1 < n
                        && next[k * o..(k + 1) * o] != observations[(k + 1) * o..(k + 2) * o])
            })
            .collect();
        let mut ds = Dataset::new(
            o,
            a,
            observations,
            rows(&self.actions, a),
            rows(&self.rewards, 1),
            terminals,
            timeouts,
        )
        .map_err(|e| NnError::Invalid(format!("replay buffer as a dataset: {e}")))?;
        ds.next_observations = Some(next);
        ds.validate()
            .map_err(|e| NnError::Invalid(format!("replay buffer as a dataset: {e}")))?;
        Ok(ds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pushes `n` transitions of a chain of 1-d observations 0, 1, 2, ... with episodes of
    /// `ep` steps ending by truncation, and terminals at multiples of 7.
    fn fill(buf: &mut ReplayBuffer, n: usize, ep: usize) {
        let mut o = 0.0;
        for t in 0..n {
            let terminal = t % 7 == 6;
            let truncated = !terminal && t % ep == ep - 1;
            let next = o + 1.0;
            buf.push(&[o], &[t as f32], t as f64, &[next], terminal, truncated);
            // a new episode starts far away
            o = if terminal || truncated {
                1000.0 * (t + 1) as f64
            } else {
                next
            };
        }
    }

    #[test]
    fn dataset_is_in_order_with_flags_and_survives_save_load() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("replay.safetensors");
        let mut buf = ReplayBuffer::new(1, 1, 100);
        fill(&mut buf, 20, 5);
        buf.save(&path).expect("save");
        let back = ReplayBuffer::read(&path).expect("read");
        assert_eq!((back.obs_dim(), back.act_dim(), back.len()), (1, 1, 20));
        assert!(ReplayBuffer::load(&path, 2, 1).is_err());
        let ds = back.to_dataset().expect("dataset");
        assert_eq!(ds, buf.to_dataset().expect("dataset"));
        assert_eq!(ds.len(), 20);
        assert_eq!(ds.actions, (0..20).map(|t| t as f32).collect::<Vec<_>>());
        for t in 0..20 {
            assert_eq!(ds.terminals[t], t % 7 == 6, "terminal {t}");
            assert_eq!(ds.timeouts[t], t % 7 != 6 && t % 5 == 4, "timeout {t}");
        }
        let next = ds.next_observations.as_ref().expect("next");
        for e in ds.episodes() {
            assert_eq!(
                next[e.start..e.end - 1],
                ds.observations[e.start + 1..e.end]
            );
        }
        // the last transition (t = 19) ended its episode by the time limit
        assert!(ds.timeouts[19]);
    }

    #[test]
    fn full_ring_exports_oldest_first() {
        let mut buf = ReplayBuffer::new(1, 1, 8);
        fill(&mut buf, 13, 1000);
        let ds = buf.to_dataset().expect("dataset");
        assert_eq!(ds.actions, (5..13).map(|t| t as f32).collect::<Vec<_>>());
        assert_eq!(
            ds.terminals,
            (5..13).map(|t| t % 7 == 6).collect::<Vec<_>>()
        );
        // t = 12 ended nothing: the trailing episode is left open
        assert!(!ds.terminals[7] && !ds.timeouts[7]);
        assert!(ds.timeouts.iter().all(|t| !t));
    }

    #[test]
    fn cuts_without_a_recorded_truncation_become_timeouts() {
        // as after a resume (the env restarts) or in a buffer saved before timeouts existed
        let mut buf = ReplayBuffer::new(1, 1, 10);
        buf.push(&[0.0], &[0.0], 0.0, &[1.0], false, false);
        buf.push(&[1.0], &[0.0], 0.0, &[2.0], false, false);
        buf.push(&[50.0], &[0.0], 0.0, &[51.0], false, false);
        let ds = buf.to_dataset().expect("dataset");
        assert_eq!(ds.timeouts, [false, true, false]);
        assert_eq!(ds.episodes().len(), 2);
    }

    #[test]
    fn files_without_timeouts_still_load() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("old.safetensors");
        let mut buf = ReplayBuffer::new(2, 1, 10);
        buf.push(&[0.0, 0.0], &[0.5], 1.0, &[1.0, 1.0], true, false);
        buf.save(&path).expect("save");
        // drop the `timeouts` tensor, as files written before it was added
        let kept: Vec<(String, Tensor)> = Tensor::read_safetensors(&path)
            .expect("read")
            .into_iter()
            .filter(|(k, _)| k != "timeouts")
            .collect();
        crate::checkpoint::write_tensors(&path, &kept).expect("write");
        let back = ReplayBuffer::load(&path, 2, 1).expect("load");
        let ds = back.to_dataset().expect("dataset");
        assert_eq!(
            (ds.terminals.clone(), ds.timeouts.clone()),
            (vec![true], vec![false])
        );
    }
}
