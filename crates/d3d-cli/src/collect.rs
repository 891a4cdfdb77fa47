//! `d3d collect`: D4RL-layout datasets made by rolling a policy out (reference-facts.md,
//! "Datasets": D4RL's MuJoCo data are rollouts of online agents; `medium-expert` is medium +
//! expert concatenated). Episodes run batched over vectorized envs (one policy forward for all
//! envs per step, the simulators stepped in parallel) and are written in a fixed order, so the
//! same seed gives identical arrays. Output keys: observations, actions, rewards, terminals,
//! timeouts, next_observations, infos/qpos, infos/qvel, metadata/* (env, policy, seed, noise,
//! d3d version, mkl_cbwr); on Adroit also infos/success (the task's flag at each step), and with
//! a DAPG policy D4RL's infos/action_mean and infos/action_log_std. The last episode is cut at
//! `--transitions` (kept, read back as truncated).
//!
//! Same arrays on every x86-64 CPU, not only on one machine: `run` pins MKL's code path
//! ([`d3d_algos::runtime::pin_mkl_path`]) and records it as metadata/mkl_cbwr. Without it a
//! batched policy forward that differs in its last bit changes the rollouts from there on
//! (docs/notes/mkl-reproducibility.md); the pin costs no measurable time here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use d3d_algos::policies::PolicyChoice;
use d3d_core::dataset::{Array, ArrayData, MetaValue};
use d3d_core::{Dataset, Env};
use d3d_mujoco::{EnvOptions, MujocoTask};
use d3d_nn::dapg::{self, DapgAction, DapgPolicy};
use d3d_nn::policy::ActorPolicy;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

#[derive(Args)]
pub struct CollectArgs {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// `expert`, `medium` (shipped TD3 policies of the env), `random`, `dapg` / `dapg-sample`
    /// (an Adroit task's DAPG expert, mean or sampled action; D4RL's expert data: sampled), or
    /// a policy file.
    #[arg(long, default_value = "expert")]
    policy: String,
    /// Comma-separated policies whose datasets are concatenated (e.g. `medium,expert` makes
    /// medium-expert); each contributes --transitions. A part `dataset:PATH` contributes an
    /// existing dataset's transitions instead, repeated (and cut) to --transitions (D4RL's
    /// Adroit `cloned`: a BC policy's rollouts and the demonstrations repeated). Overrides
    /// --policy.
    #[arg(long, value_delimiter = ',')]
    mix: Vec<String>,
    /// Transitions per policy.
    #[arg(long, default_value_t = 1_000_000)]
    transitions: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Gaussian action noise σ, as a fraction of the action half-range (clipped to the bounds).
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Ant: the contact-force observation (Ant-v4: 111 dims, as D4RL's ant).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// Threads stepping the envs, also libtorch's intra-op threads (0: one per core). Use 1
    /// beside other busy jobs: the envs and the policy synchronise every step, and a thread
    /// that waits for a descheduled one idles. The arrays do not depend on it.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output HDF5 file (written atomically).
    #[arg(long)]
    out: PathBuf,
}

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

/// The most envs `collect` steps together (each holds a MuJoCo model and data).
const MAX_ENVS: usize = 4096;

/// What rolls out.
enum Policy {
    /// Uniform random actions.
    Random,
    /// A frozen actor (TD3's, BC's).
    Actor(ActorPolicy),
    /// An Adroit task's DAPG expert.
    Dapg(DapgPolicy, DapgAction),
}

/// The prefix of a `--mix` part that names an existing dataset.
const DATASET_PART: &str = "dataset:";

/// The transitions of the dataset at `path` (for `spec`'s task: its dims; it must have
/// next_observations and infos/qpos, infos/qvel, as collect's own files), repeated in order
/// until `n` are taken (the last copy cut there, its cut episode read back as truncated).
fn repeat_dataset(
    path: &Path,
    spec: &d3d_core::EnvSpec,
    dims: (usize, usize, usize, usize),
    n: usize,
    bar: &ProgressBar,
) -> Result<Episode> {
    let flag = || format!("--mix {DATASET_PART}{}", path.display());
    let (ds, _) = d3d_data::read_any(path).with_context(flag)?;
    let (o, a, q, v) = dims;
    anyhow::ensure!(
        ds.obs_dim == o && ds.act_dim == a,
        "{}: {}/{} obs/act dims, {} has {o}/{a}",
        flag(),
        ds.obs_dim,
        ds.act_dim,
        spec.id
    );
    anyhow::ensure!(!ds.is_empty(), "{}: no transitions", flag());
    let next = ds
        .next_observations
        .clone()
        .with_context(|| format!("{}: no next_observations", flag()))?;
    let info = |key: &str, width: usize| -> Result<Vec<f64>> {
        let arr = ds
            .infos
            .get(key)
            .with_context(|| format!("{}: no infos/{key}", flag()))?;
        anyhow::ensure!(
            arr.row_len() == width,
            "{}: infos/{key} has rows of {}, {} has {width}",
            flag(),
            arr.row_len(),
            spec.id
        );
        match &arr.data {
            ArrayData::F64(x) => Ok(x.clone()),
            ArrayData::F32(x) => Ok(x.iter().map(|v| f64::from(*v)).collect()),
            _ => anyhow::bail!("{}: infos/{key} is not a float array", flag()),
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
        bar.inc(take as u64);
    }
    Ok(out)
}

/// Rolls `policy` out until `n` transitions are collected.
fn collect_one(
    args: &CollectArgs,
    opts: &EnvOptions,
    policy: &Policy,
    seed: u64,
    bar: &ProgressBar,
) -> Result<(Episode, (usize, usize, usize, usize))> {
    let n_envs = args.envs;
    let mut envs: Vec<Box<dyn MujocoTask>> = (0..n_envs)
        .map(|_| d3d_mujoco::make(&args.env, opts))
        .collect::<Result<_, _>>()
        .context("--env")?;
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
    let normal = Normal::new(0.0, 1.0)?;
    let half: Vec<f64> = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(l, h)| 0.5 * f64::from(h - l))
        .collect();
    let mut eps: Vec<Episode> = (0..n_envs).map(|_| Episode::default()).collect();
    let mut out = Episode::default();
    while out.len() < args.transitions {
        let mut means: Vec<Vec<f64>> = Vec::new();
        let mut actions: Vec<Vec<f32>> = match policy {
            Policy::Actor(p) => p.act_batch(&obs)?,
            Policy::Dapg(p, how) => {
                means = obs.iter().map(|o| p.mean(o)).collect::<Result<_, _>>()?;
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
            .collect::<Result<Vec<_>, _>>()?;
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
                bar.inc(take as u64);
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

pub fn run(args: &CollectArgs) -> Result<()> {
    d3d_algos::runtime::pin_mkl_path();
    anyhow::ensure!(
        (1..=MAX_ENVS).contains(&args.envs),
        "--envs: must be 1 to {MAX_ENVS}"
    );
    let threads = match args.threads {
        0 => d3d_algos::runtime::cores(),
        n => n,
    };
    d3d_nn::set_threads(threads).context("--threads")?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("--threads")?
        .install(|| collect(args))
}

/// `--out` is checked before minutes of rollouts, not when they are written: a folder in the
/// way or one that cannot be made (or written to) is an error now; a missing folder is made.
fn check_out(out: &Path) -> Result<()> {
    let flag = || format!("--out {}", out.display());
    anyhow::ensure!(!out.is_dir(), "{}: is a folder, not a file path", flag());
    let dir = d3d_core::fsx::folder_of(out);
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the folder {}", flag(), dir.display()))?;
    d3d_core::fsx::temp_in(dir, ".d3d-collect.", ".probe")
        .with_context(|| format!("{}: cannot write in {}", flag(), dir.display()))?;
    Ok(())
}

fn collect(args: &CollectArgs) -> Result<()> {
    anyhow::ensure!(args.transitions > 0, "--transitions: must be at least 1");
    anyhow::ensure!(
        args.noise.is_finite() && args.noise >= 0.0,
        "--noise: must be a number >= 0, got {}",
        args.noise
    );
    check_out(&args.out)?;
    let opts = EnvOptions {
        use_contact_forces: args.use_contact_forces,
    };
    let probe = d3d_mujoco::make(&args.env, &opts).context("--env")?;
    let spec = probe.spec().clone();
    let parts: Vec<String> = if args.mix.is_empty() {
        vec![args.policy.clone()]
    } else {
        args.mix.clone()
    };
    let bar = ProgressBar::new((parts.len() * args.transitions) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} collect {msg} [{bar:30}] {human_pos}/{human_len} transitions, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let mut all = Episode::default();
    let mut dims = (spec.obs_dim, spec.act_dim, 0, 0);
    for (j, name) in parts.iter().enumerate() {
        bar.set_message(format!("{} {name}", args.env));
        if let Some(path) = name.strip_prefix(DATASET_PART) {
            let st = probe.get_state();
            dims = (spec.obs_dim, spec.act_dim, st.qpos.len(), st.qvel.len());
            let part = repeat_dataset(Path::new(path), &spec, dims, args.transitions, &bar)?;
            let n = part.len();
            all.end_episode();
            all.extend(&part, n, dims);
            continue;
        }
        let choice = d3d_algos::policies::resolve_policy(name, &args.env)
            .with_context(|| format!("--policy {name}"))?;
        let policy = match choice {
            PolicyChoice::Random => Policy::Random,
            PolicyChoice::File(p) => {
                let actor = ActorPolicy::load(&p, tch::Device::Cpu)
                    .with_context(|| format!("--policy {}", p.display()))?;
                let m = &actor.meta;
                anyhow::ensure!(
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
                    .with_context(|| format!("--policy {}", path.display()))?;
                anyhow::ensure!(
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
        let (part, d) = collect_one(args, &opts, &policy, args.seed + j as u64, &bar)?;
        dims = d;
        let n = part.len();
        // the previous part's last episode, cut at --transitions, ends there, not in this part
        all.end_episode();
        all.extend(&part, n, dims);
    }
    bar.finish_and_clear();
    let (o, a, q, v) = dims;
    let n = all.len();
    let mut ds = Dataset::new(o, a, all.obs, all.act, all.rew, all.term, all.timeout)?;
    ds.next_observations = Some(all.next);
    ds.infos.insert(
        "qpos".into(),
        Array::new(vec![n, q], ArrayData::F64(all.qpos))?,
    );
    ds.infos.insert(
        "qvel".into(),
        Array::new(vec![n, v], ArrayData::F64(all.qvel))?,
    );
    if all.success.len() == n {
        ds.infos.insert(
            "success".into(),
            Array::new(vec![n], ArrayData::Bool(all.success))?,
        );
    }
    // a mix with other policies has no DAPG statistics for their steps: none are written
    if all.act_mean.len() == n * a {
        ds.infos.insert(
            "action_mean".into(),
            Array::new(vec![n, a], ArrayData::F32(all.act_mean))?,
        );
        ds.infos.insert(
            "action_log_std".into(),
            Array::new(vec![n, a], ArrayData::F32(all.act_log_std))?,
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
    if let Some(v) = d3d_algos::runtime::mkl_cbwr() {
        meta.insert("mkl_cbwr".to_string(), MetaValue::Str(v));
    }
    if let Some(c) = args.use_contact_forces {
        meta.insert("use_contact_forces".to_string(), MetaValue::Bool(c));
    }
    ds.metadata = meta;
    d3d_data::write_d4rl(&args.out, &ds)
        .with_context(|| format!("--out {}", args.out.display()))?;
    let s = ds.stats();
    println!(
        "{}: {} transitions, {} episodes, return {:.1} ± {:.1} -> {}",
        args.env,
        s.transitions,
        s.episodes,
        s.return_mean,
        s.return_std,
        args.out.display()
    );
    Ok(())
}
