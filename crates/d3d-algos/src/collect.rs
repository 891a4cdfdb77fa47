//! Datasets in D4RL layout made by rolling a policy out (D4RL's MuJoCo data are rollouts of
//! online agents; `medium-expert` is medium + expert concatenated), as one library call:
//! [`collect`] takes a [`CollectSpec`] and returns the [`Dataset`]. Episodes run batched over
//! vectorized envs (one policy forward for all envs per step, the simulators stepped in
//! parallel on the caller's rayon pool) and are kept in a fixed order, so the same seed gives
//! identical arrays whatever the thread count. Keys: observations, actions, rewards,
//! terminals, timeouts, next_observations, infos/qpos, infos/qvel, metadata/* (env, policy,
//! seed, noise, d3d version, mkl_cbwr); on Adroit also infos/success (the task's flag at each
//! step), and with a DAPG policy D4RL's infos/action_mean and infos/action_log_std. The last
//! episode is cut at `transitions` (kept, read back as truncated).
//!
//! A batched policy forward that differs in its last bit changes the rollouts from there on, so
//! arrays equal across x86-64 CPUs need MKL's code path pinned
//! ([`crate::runtime::pin_mkl_path`], as `d3d collect` does); it is recorded as
//! metadata/mkl_cbwr.

use std::collections::BTreeMap;
use std::path::Path;

use d3d_core::dataset::{Array, ArrayData, MetaValue};
use d3d_core::{Dataset, Env};
use d3d_mujoco::{EnvOptions, MujocoTask};
use d3d_nn::dapg::{self, DapgAction, DapgPolicy};
use d3d_nn::policy::ActorPolicy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::policies::PolicyChoice;
use crate::{AlgoError, Context, Result};

/// What to collect: `d3d collect`'s flags.
#[derive(Debug, Clone, PartialEq)]
pub struct CollectSpec {
    /// Gymnasium ID of the task.
    pub env: String,
    /// The parts, concatenated: each a `--policy` value (`expert`, `medium`, `random`, `dapg`,
    /// `dapg-sample`, a policy file) rolled out for `transitions`, or `dataset:PATH`, an
    /// existing dataset's transitions repeated (and cut) to `transitions`.
    pub parts: Vec<String>,
    /// Transitions per part.
    pub transitions: usize,
    pub seed: u64,
    /// Gaussian action noise σ, as a fraction of the action half-range (clipped to the bounds).
    pub noise: f64,
    /// Envs stepped together.
    pub envs: usize,
    /// Ant: the contact-force observation.
    pub use_contact_forces: Option<bool>,
}

/// What a progress display sees of a collection.
pub trait CollectProgress {
    /// A part starts (`what`: e.g. `Hopper-v4 expert`).
    fn part(&mut self, _what: &str) {}
    /// `n` more transitions are kept.
    fn transitions(&mut self, _n: usize) {}
    /// Checked at every batched step: `Some(why)` stops the collection with an error (an
    /// interrupt the front end saw).
    fn stop(&mut self) -> Option<String> {
        None
    }
}

/// No progress display.
impl CollectProgress for () {}

/// The transitions of one episode in progress.
#[derive(Default)]
struct Episode {
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    term: Vec<bool>,
    timeout: Vec<bool>,
    next: Vec<f32>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    /// The task's success flag per step (Adroit).
    success: Vec<bool>,
    /// DAPG: the Gaussian's mean and log std per step ([n, act]).
    act_mean: Vec<f32>,
    act_log_std: Vec<f32>,
}

impl Episode {
    fn len(&self) -> usize {
        self.rew.len()
    }

    /// Marks the last transition as a time-limit cut where it ends no episode, so that what is
    /// appended after it starts an episode of its own (a no-op on an empty episode; the last
    /// part's cut episode stays unmarked, read back as truncated).
    fn end_episode(&mut self) {
        let last = self.len().checked_sub(1);
        if let Some(i) = last.filter(|i| !self.term[*i]) {
            self.timeout[i] = true;
        }
    }

    /// Appends the first `n` transitions of `other`.
    fn extend(&mut self, other: &Episode, n: usize, dims: (usize, usize, usize, usize)) {
        let (o, a, q, v) = dims;
        self.obs.extend_from_slice(&other.obs[..n * o]);
        self.act.extend_from_slice(&other.act[..n * a]);
        self.rew.extend_from_slice(&other.rew[..n]);
        self.term.extend_from_slice(&other.term[..n]);
        self.timeout.extend_from_slice(&other.timeout[..n]);
        self.next.extend_from_slice(&other.next[..n * o]);
        self.qpos.extend_from_slice(&other.qpos[..n * q]);
        self.qvel.extend_from_slice(&other.qvel[..n * v]);
        self.success
            .extend_from_slice(&other.success[..n.min(other.success.len())]);
        let m = (n * a).min(other.act_mean.len());
        self.act_mean.extend_from_slice(&other.act_mean[..m]);
        self.act_log_std.extend_from_slice(&other.act_log_std[..m]);
    }
}

fn f32s(x: &[f64]) -> impl Iterator<Item = f32> + '_ {
    x.iter().map(|v| *v as f32)
}

/// The most envs [`collect`] steps together (each holds a MuJoCo model and data).
pub const MAX_ENVS: usize = 4096;

/// What rolls out.
enum Policy {
    /// Uniform random actions.
    Random,
    /// A frozen actor (TD3's, BC's).
    Actor(ActorPolicy),
    /// An Adroit task's DAPG expert.
    Dapg(DapgPolicy, DapgAction),
}

/// The prefix of a part that names an existing dataset.
pub const DATASET_PART: &str = "dataset:";

/// The transitions of the dataset at `path` (for `spec`'s task: its dims; it must have
/// next_observations and infos/qpos, infos/qvel, as collect's own files), repeated in order
/// until `n` are taken (the last copy cut there, its cut episode read back as truncated).
fn repeat_dataset(
    path: &Path,
    spec: &d3d_core::EnvSpec,
    dims: (usize, usize, usize, usize),
    n: usize,
    progress: &mut dyn CollectProgress,
) -> Result<Episode> {
    let flag = || format!("--mix {DATASET_PART}{}", path.display());
    let (ds, _) =
        d3d_data::read_any(path).map_err(|e| AlgoError::input(format!("{}: {e}", flag())))?;
    let (o, a, q, v) = dims;
    crate::ensure!(
        ds.obs_dim == o && ds.act_dim == a,
        "{}: {}/{} obs/act dims, {} has {o}/{a}",
        flag(),
        ds.obs_dim,
        ds.act_dim,
        spec.id
    );
    crate::ensure!(!ds.is_empty(), "{}: no transitions", flag());
    let next = ds
        .next_observations
        .clone()
        .ok_or_else(|| AlgoError::input(format!("{}: no next_observations", flag())))?;
    let info = |key: &str, width: usize| -> Result<Vec<f64>> {
        let arr = ds
            .infos
            .get(key)
            .ok_or_else(|| AlgoError::input(format!("{}: no infos/{key}", flag())))?;
        crate::ensure!(
            arr.row_len() == width,
            "{}: infos/{key} has rows of {}, {} has {width}",
            flag(),
            arr.row_len(),
            spec.id
        );
        match &arr.data {
            ArrayData::F64(x) => Ok(x.clone()),
            ArrayData::F32(x) => Ok(x.iter().map(|v| f64::from(*v)).collect()),
            _ => Err(AlgoError::input(format!(
                "{}: infos/{key} is not a float array",
                flag()
            ))),
        }
    };
    let one = Episode {
        obs: ds.observations.clone(),
        act: ds.actions.clone(),
        rew: ds.rewards.clone(),
        term: ds.terminals.clone(),
        timeout: ds.timeouts.clone(),
        next,
        qpos: info("qpos", q)?,
        qvel: info("qvel", v)?,
        success: match ds.infos.get("success").map(|a| &a.data) {
            Some(ArrayData::Bool(x)) => x.clone(),
            _ => Vec::new(),
        },
        act_mean: Vec::new(),
        act_log_std: Vec::new(),
    };
    let mut out = Episode::default();
    while out.len() < n {
        let take = one.len().min(n - out.len());
        out.end_episode();
        out.extend(&one, take, dims);
        progress.transitions(take);
    }
    Ok(out)
}

/// Rolls `policy` out until `n` transitions are collected.
fn collect_one(
    args: &CollectSpec,
    opts: &EnvOptions,
    policy: &Policy,
    seed: u64,
    progress: &mut dyn CollectProgress,
) -> Result<(Episode, (usize, usize, usize, usize))> {
    let n_envs = args.envs;
    let mut envs: Vec<Box<dyn MujocoTask>> = (0..n_envs)
        .map(|_| d3d_mujoco::make(&args.env, opts))
        .collect::<std::result::Result<_, _>>()
        .context_with(|| "--env")?;
    let spec = envs[0].spec().clone();
    let st0 = envs[0].get_state();
    let dims = (spec.obs_dim, spec.act_dim, st0.qpos.len(), st0.qvel.len());
    let mut next_seed = seed.wrapping_mul(1_000_003);
    let mut obs = Vec::with_capacity(n_envs);
    for e in envs.iter_mut() {
        obs.push(e.reset(Some(next_seed))?);
        next_seed += 1;
    }
    let mut rngs: Vec<ChaCha8Rng> = (0..n_envs as u64)
        .map(|i| ChaCha8Rng::seed_from_u64(seed ^ (0xc011_ec70 + i)))
        .collect();
    let normal = Normal::new(0.0, 1.0).map_err(|e| AlgoError::input(e.to_string()))?;
    let half: Vec<f64> = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(l, h)| 0.5 * f64::from(h - l))
        .collect();
    let mut eps: Vec<Episode> = (0..n_envs).map(|_| Episode::default()).collect();
    let mut out = Episode::default();
    while out.len() < args.transitions {
        if let Some(why) = progress.stop() {
            return Err(AlgoError::input(why));
        }
        let mut means: Vec<Vec<f64>> = Vec::new();
        let mut actions: Vec<Vec<f32>> = match policy {
            Policy::Actor(p) => p.act_batch(&obs)?,
            Policy::Dapg(p, how) => {
                means = obs
                    .iter()
                    .map(|o| p.mean(o))
                    .collect::<std::result::Result<_, _>>()?;
                means
                    .iter()
                    .zip(rngs.iter_mut())
                    .map(|(m, r)| {
                        let a = match how {
                            DapgAction::Mean => m.clone(),
                            DapgAction::Sample => p.noised(m, r),
                        };
                        dapg::clipped(&a, &spec.action_low, &spec.action_high)
                    })
                    .collect()
            }
            Policy::Random => rngs
                .iter_mut()
                .map(|r| {
                    spec.action_low
                        .iter()
                        .zip(&spec.action_high)
                        .map(|(l, h)| if l < h { r.random_range(*l..*h) } else { *l })
                        .collect()
                })
                .collect(),
        };
        if args.noise > 0.0 {
            for (a, r) in actions.iter_mut().zip(rngs.iter_mut()) {
                for (i, x) in a.iter_mut().enumerate() {
                    let y = f64::from(*x) + args.noise * half[i] * normal.sample(r);
                    *x = (y as f32).clamp(spec.action_low[i], spec.action_high[i]);
                }
            }
        }
        let states: Vec<_> = envs.iter().map(|e| e.get_state()).collect();
        let steps = envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(e, a)| e.step(a))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        for (i, st) in steps.into_iter().enumerate() {
            let ep = &mut eps[i];
            ep.obs.extend(f32s(&obs[i]));
            ep.act.extend_from_slice(&actions[i]);
            ep.rew.push(st.reward as f32);
            ep.term.push(st.terminated);
            ep.timeout.push(st.truncated && !st.terminated);
            ep.next.extend(f32s(&st.obs));
            ep.qpos.extend_from_slice(&states[i].qpos);
            ep.qvel.extend_from_slice(&states[i].qvel);
            if let Some(ok) = st.success {
                ep.success.push(ok);
            }
            if let (Some(m), Policy::Dapg(p, _)) = (means.get(i), policy) {
                ep.act_mean.extend(f32s(m));
                ep.act_log_std.extend(f32s(p.log_std()));
            }
            if st.terminated || st.truncated {
                let room = args.transitions - out.len().min(args.transitions);
                let take = ep.len().min(room);
                out.extend(ep, take, dims);
                progress.transitions(take);
                *ep = Episode::default();
                obs[i] = envs[i].reset(Some(next_seed))?;
                next_seed += 1;
            } else {
                obs[i] = st.obs;
            }
        }
    }
    Ok((out, dims))
}

/// Rolls out `args`'s parts and returns their transitions, concatenated, as a dataset.
pub fn collect(args: &CollectSpec, progress: &mut dyn CollectProgress) -> Result<Dataset> {
    crate::ensure!(
        (1..=MAX_ENVS).contains(&args.envs),
        "--envs: must be 1 to {MAX_ENVS}"
    );
    crate::ensure!(args.transitions > 0, "--transitions: must be at least 1");
    crate::ensure!(
        args.noise.is_finite() && args.noise >= 0.0,
        "--noise: must be a number >= 0, got {}",
        args.noise
    );
    crate::ensure!(
        !args.parts.is_empty(),
        "--policy: no policy to collect with"
    );
    let opts = EnvOptions {
        use_contact_forces: args.use_contact_forces,
    };
    let probe = d3d_mujoco::make(&args.env, &opts).context_with(|| "--env")?;
    let spec = probe.spec().clone();
    let parts = &args.parts;
    let mut all = Episode::default();
    let mut dims = (spec.obs_dim, spec.act_dim, 0, 0);
    for (j, name) in parts.iter().enumerate() {
        progress.part(&format!("{} {name}", args.env));
        if let Some(path) = name.strip_prefix(DATASET_PART) {
            let st = probe.get_state();
            dims = (spec.obs_dim, spec.act_dim, st.qpos.len(), st.qvel.len());
            let part = repeat_dataset(Path::new(path), &spec, dims, args.transitions, progress)?;
            let n = part.len();
            all.end_episode();
            all.extend(&part, n, dims);
            continue;
        }
        let choice = crate::policies::resolve_policy(name, &args.env)
            .context_with(|| format!("--policy {name}"))?;
        let policy = match choice {
            PolicyChoice::Random => Policy::Random,
            PolicyChoice::File(p) => {
                let actor = ActorPolicy::load(&p, tch::Device::Cpu)
                    .context_with(|| format!("--policy {}", p.display()))?;
                let m = &actor.meta;
                crate::ensure!(
                    m.obs_dim == spec.obs_dim && m.act_dim == spec.act_dim,
                    "--policy {name}: made for {} ({}/{} dims), not {} ({}/{})",
                    m.env,
                    m.obs_dim,
                    m.act_dim,
                    spec.id,
                    spec.obs_dim,
                    spec.act_dim
                );
                Policy::Actor(actor)
            }
            PolicyChoice::Dapg { path, action } => {
                let p = DapgPolicy::load(&path)
                    .context_with(|| format!("--policy {}", path.display()))?;
                crate::ensure!(
                    p.obs_dim == spec.obs_dim && p.act_dim == spec.act_dim,
                    "--policy {name}: a DAPG policy of {}/{} dims, {} has {}/{}",
                    p.obs_dim,
                    p.act_dim,
                    spec.id,
                    spec.obs_dim,
                    spec.act_dim
                );
                Policy::Dapg(p, action)
            }
        };
        let (part, d) = collect_one(args, &opts, &policy, args.seed + j as u64, progress)?;
        dims = d;
        let n = part.len();
        // the previous part's last episode, cut at --transitions, ends there, not in this part
        all.end_episode();
        all.extend(&part, n, dims);
    }
    let (o, a, q, v) = dims;
    let n = all.len();
    let bad = |e: d3d_core::DatasetError| AlgoError::input(e.to_string());
    let mut ds =
        Dataset::new(o, a, all.obs, all.act, all.rew, all.term, all.timeout).map_err(bad)?;
    ds.next_observations = Some(all.next);
    ds.infos.insert(
        "qpos".into(),
        Array::new(vec![n, q], ArrayData::F64(all.qpos)).map_err(bad)?,
    );
    ds.infos.insert(
        "qvel".into(),
        Array::new(vec![n, v], ArrayData::F64(all.qvel)).map_err(bad)?,
    );
    if all.success.len() == n {
        ds.infos.insert(
            "success".into(),
            Array::new(vec![n], ArrayData::Bool(all.success)).map_err(bad)?,
        );
    }
    // a mix with other policies has no DAPG statistics for their steps: none are written
    if all.act_mean.len() == n * a {
        ds.infos.insert(
            "action_mean".into(),
            Array::new(vec![n, a], ArrayData::F32(all.act_mean)).map_err(bad)?,
        );
        ds.infos.insert(
            "action_log_std".into(),
            Array::new(vec![n, a], ArrayData::F32(all.act_log_std)).map_err(bad)?,
        );
    }
    let mut meta = BTreeMap::new();
    meta.insert("env".to_string(), MetaValue::Str(args.env.clone()));
    meta.insert("policy".to_string(), MetaValue::Str(parts.join(",")));
    meta.insert("seed".to_string(), MetaValue::Int(args.seed as i64));
    meta.insert("noise".to_string(), MetaValue::Float(args.noise));
    meta.insert(
        "d3d_version".to_string(),
        MetaValue::Str(env!("CARGO_PKG_VERSION").to_string()),
    );
    if let Some(v) = crate::runtime::mkl_cbwr() {
        meta.insert("mkl_cbwr".to_string(), MetaValue::Str(v));
    }
    if let Some(c) = args.use_contact_forces {
        meta.insert("use_contact_forces".to_string(), MetaValue::Bool(c));
    }
    ds.metadata = meta;
    Ok(ds)
}
