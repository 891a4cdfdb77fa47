//! Online training from arguments: what `d3d train-online` and Python's `d3d.train_online`
//! ask for. TD3 (d3d-nn `online`) and RLRD's DC/AC (d3d-nn `rlrd`) train in the task itself,
//! evaluate at intervals and save a policy and the resume state at fixed intervals
//! (`checkpoints.jsonl`); a run stopped by its progress callback saves the resume state of
//! the step it reached, and resumes from there.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::MetaValue;
use d3d_mujoco::EnvOptions;
use d3d_nn::online::{check_replay_complete, export_replay, CheckpointRecord, OnlineConfig};
use d3d_nn::rlrd::{Backup, DelaySettings, RlrdConfig, RlrdRunConfig};
use d3d_nn::td3::Td3Config;
use d3d_nn::Preset;

use crate::registry::check_folder_algo;
use crate::{Algo, AlgoError, Context, Result};

/// What a progress display sees after every environment step.
#[derive(Debug, Clone, Default)]
pub struct OnlineProgress {
    pub step: usize,
    pub total: usize,
    /// The mean return of the latest evaluation.
    pub last_eval: Option<f64>,
}

/// The end of an online run.
#[derive(Debug, Clone)]
pub struct OnlineSummary {
    /// Every policy checkpoint of the run, with its evaluation.
    pub records: Vec<CheckpointRecord>,
    /// One line for the user (task, algorithm, seed, settings, where).
    pub line: String,
    /// TD3's `save_replay`: what the replay dataset holds.
    pub replay: Option<String>,
}

/// TD3's settings that `train-online td3` and `d3d.train_online` default alike.
#[derive(Debug, Clone, Copy)]
pub struct Td3Defaults {
    pub steps: usize,
    pub eval_interval: usize,
    pub eval_episodes: usize,
    pub checkpoint_interval: usize,
    pub start_steps: usize,
}

/// The reference's TD3 run: 1M steps, 25k random ones first; evaluated every 5000 steps,
/// checkpointed every 50k.
pub const TD3_DEFAULTS: Td3Defaults = Td3Defaults {
    steps: d3d_nn::online::DEFAULT_STEPS,
    eval_interval: 5_000,
    eval_episodes: 10,
    checkpoint_interval: 50_000,
    start_steps: 25_000,
};

/// A TD3 run (its settings come from these fields only; there is no config file).
#[derive(Debug, Clone)]
pub struct Td3Job<'a> {
    pub env: &'a str,
    pub out: &'a Path,
    pub resume: bool,
    pub steps: usize,
    pub seed: u64,
    /// Evaluate every this many steps (no drops, deterministic policy).
    pub eval_interval: usize,
    pub eval_episodes: usize,
    /// Save a policy and the resume state every this many steps.
    pub checkpoint_interval: usize,
    /// Uniform random actions for the first steps (TD3's start_timesteps).
    pub start_steps: usize,
    /// Ant: observe the contact forces.
    pub use_contact_forces: Option<bool>,
    pub device: tch::Device,
    /// How the run was started, for its policy files.
    pub command: String,
    /// After training, every transition the run collected, in order, as a D4RL dataset.
    pub save_replay: Option<&'a Path>,
}

impl<'a> Td3Job<'a> {
    /// A new run with [`TD3_DEFAULTS`], seed 0, on the CPU.
    pub fn new(env: &'a str, out: &'a Path) -> Self {
        let d = TD3_DEFAULTS;
        Self {
            env,
            out,
            resume: false,
            steps: d.steps,
            seed: 0,
            eval_interval: d.eval_interval,
            eval_episodes: d.eval_episodes,
            checkpoint_interval: d.checkpoint_interval,
            start_steps: d.start_steps,
            use_contact_forces: None,
            device: tch::Device::Cpu,
            command: String::new(),
            save_replay: None,
        }
    }
}

/// Trains TD3 as `job` asks, after checking its arguments and that `job.out` holds no other
/// algorithm's run; writes the replay dataset after training when asked.
pub fn train_td3(
    job: &Td3Job,
    progress: &mut dyn FnMut(&OnlineProgress) -> ControlFlow<()>,
) -> Result<OnlineSummary> {
    crate::ensure!(job.steps > 0, "--steps: must be at least 1");
    check_folder_algo(job.out, Algo::Td3, "--out", "a TD3 run (train-online td3)")?;
    let opts = EnvOptions {
        use_contact_forces: job.use_contact_forces,
    };
    d3d_mujoco::make(job.env, &opts).context_with(|| "--env")?;
    let cfg = OnlineConfig {
        env: job.env.to_string(),
        use_contact_forces: job.use_contact_forces,
        steps: job.steps,
        seed: job.seed,
        eval_interval: job.eval_interval,
        eval_episodes: job.eval_episodes,
        checkpoint_interval: job.checkpoint_interval,
        td3: Td3Config {
            start_steps: job.start_steps,
            ..Td3Config::default()
        },
    };
    if let Some(file) = job.save_replay {
        // refused before training, not after it
        let flag = || format!("--save-replay {}", file.display());
        crate::ensure!(
            job.steps <= cfg.td3.buffer_size,
            "{}: --steps {} is more than the replay buffer holds ({}), the oldest transitions \
             would be overwritten",
            flag(),
            job.steps,
            cfg.td3.buffer_size
        );
        if job.resume {
            check_replay_complete(job.out).context_with(flag)?;
        }
    }
    let make = || d3d_mujoco::make(job.env, &opts);
    let records = d3d_nn::online::train_td3(
        &cfg,
        job.out,
        job.resume,
        job.device,
        &job.command,
        &make,
        &mut |p| {
            progress(&OnlineProgress {
                step: p.step,
                total: p.total,
                last_eval: p.last_eval,
            })
        },
    )
    .context_with(|| format!("--out {}", job.out.display()))?;
    let line = format!(
        "{} TD3 seed {}: {} checkpoints in {}",
        job.env,
        job.seed,
        records.len(),
        job.out.display()
    );
    let replay = match job.save_replay {
        Some(file) => Some(
            save_replay(job.out, file)
                .context_with(|| format!("--save-replay {}", file.display()))?,
        ),
        None => None,
    };
    Ok(OnlineSummary {
        records,
        line,
        replay,
    })
}

/// Writes the TD3 run's replay buffer (every transition, in order) as a D4RL dataset, and
/// says what it holds.
fn save_replay(run: &Path, file: &Path) -> Result<String> {
    let (mut ds, info) = export_replay(run)?;
    let mut meta = BTreeMap::new();
    meta.insert("env".to_string(), MetaValue::Str(info.config.env.clone()));
    meta.insert("policy".to_string(), MetaValue::Str("td3-replay".into()));
    meta.insert("seed".to_string(), MetaValue::Int(info.config.seed as i64));
    meta.insert("steps".to_string(), MetaValue::Int(info.step as i64));
    meta.insert(
        "d3d_version".to_string(),
        MetaValue::Str(env!("CARGO_PKG_VERSION").to_string()),
    );
    if let Some(c) = info.config.use_contact_forces {
        meta.insert("use_contact_forces".to_string(), MetaValue::Bool(c));
    }
    ds.metadata = meta;
    d3d_data::write_d4rl(file, &ds).map_err(|e| AlgoError::input(e.to_string()))?;
    let s = ds.stats();
    Ok(format!(
        "replay: {} transitions, {} episodes, return {:.1} ± {:.1} -> {}",
        s.transitions,
        s.episodes,
        s.return_mean,
        s.return_std,
        file.display()
    ))
}

/// An RLRD run. A new run starts from `config_file` (a `[rlrd]` and/or `[delays]` table) or
/// `preset`, with the other fields on top; a resumed run keeps its own settings (`steps` may
/// raise its length, the rest must agree with it).
#[derive(Debug, Clone)]
pub struct RlrdJob<'a> {
    pub env: &'a str,
    pub out: &'a Path,
    pub resume: bool,
    pub preset: Preset,
    pub config_file: Option<&'a Path>,
    pub steps: Option<usize>,
    pub seed: u64,
    /// Train under frame drops at this rate (the D3D paper's protocol): a dropped frame is one
    /// step more of observation delay, capped at `max_obs_delay` (7 when μ > 0).
    pub drop_rate: Option<f64>,
    /// The reference's RandomDelayEnv instead of drops.
    pub random_delays: bool,
    pub max_obs_delay: Option<usize>,
    pub max_act_delay: Option<usize>,
    pub start_steps: Option<usize>,
    pub backup: Option<Backup>,
    pub eval_interval: Option<usize>,
    pub eval_episodes: Option<usize>,
    pub checkpoint_interval: Option<usize>,
    pub use_contact_forces: Option<bool>,
    pub device: tch::Device,
}

impl<'a> RlrdJob<'a> {
    /// A new run of the `paper` preset, no drops, seed 0, on the CPU.
    pub fn new(env: &'a str, out: &'a Path) -> Self {
        Self {
            env,
            out,
            resume: false,
            preset: Preset::Paper,
            config_file: None,
            steps: None,
            seed: 0,
            drop_rate: None,
            random_delays: false,
            max_obs_delay: None,
            max_act_delay: None,
            start_steps: None,
            backup: None,
            eval_interval: None,
            eval_episodes: None,
            checkpoint_interval: None,
            use_contact_forces: None,
            device: tch::Device::Cpu,
        }
    }
}

/// The `config_file` of an RLRD run.
#[derive(serde::Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RlrdFile {
    delays: Option<DelaySettings>,
    rlrd: Option<RlrdConfig>,
}

/// The run's settings: a resumed run's own, else the config file's or the preset's, with the
/// job's fields on top.
pub fn rlrd_config(job: &RlrdJob) -> Result<RlrdRunConfig> {
    let resumed = job.resume && job.out.join("config.toml").is_file();
    let mut cfg = if resumed {
        d3d_nn::rlrd::read_config(job.out)
            .context_with(|| format!("--out {}", job.out.display()))?
    } else {
        let file = match job.config_file {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| AlgoError::input(format!("--config {}: {e}", p.display())))?;
                toml::from_str::<RlrdFile>(&text).map_err(|e| {
                    AlgoError::input(format!("--config {}: {}", p.display(), e.message().trim()))
                })?
            }
            None => RlrdFile::default(),
        };
        let base = RlrdRunConfig::preset(job.preset, job.env, job.drop_rate.unwrap_or(0.0));
        let delays = file.delays.unwrap_or_else(|| {
            if job.random_delays {
                DelaySettings::reference_random()
            } else {
                base.delays.clone()
            }
        });
        let mut cfg = RlrdRunConfig {
            use_contact_forces: job.use_contact_forces,
            seed: job.seed,
            delays,
            rlrd: file.rlrd.unwrap_or(base.rlrd.clone()),
            ..base
        };
        for (field, value) in [
            (&mut cfg.eval_interval, job.eval_interval),
            (&mut cfg.eval_episodes, job.eval_episodes),
            (&mut cfg.checkpoint_interval, job.checkpoint_interval),
        ] {
            if let Some(v) = value {
                *field = v;
            }
        }
        cfg
    };
    if let Some(s) = job.steps {
        cfg.steps = s;
    }
    if let Some(r) = job.drop_rate {
        // drops without a delay cap given: the paper's cap
        if r > 0.0 && cfg.delays.max_obs_delay == 0 && job.max_obs_delay.is_none() && !resumed {
            cfg.delays.max_obs_delay = DelaySettings::paper(r).max_obs_delay;
        }
        cfg.delays.drop_rate = r;
    }
    if job.random_delays && !cfg.delays.random_obs_delays && !resumed {
        cfg.delays = DelaySettings::reference_random();
    }
    if let Some(m) = job.max_obs_delay {
        cfg.delays.max_obs_delay = m;
    }
    if let Some(m) = job.max_act_delay {
        cfg.delays.max_act_delay = m;
    }
    if let Some(s) = job.start_steps {
        cfg.rlrd.start_steps = s;
    }
    if let Some(b) = job.backup {
        cfg.rlrd.backup = b;
    }
    Ok(cfg)
}

/// Trains RLRD as `job` asks, after checking its arguments, the settings they resolve to
/// ([`rlrd_config`]) and that `job.out` holds no other algorithm's run.
pub fn train_rlrd(
    job: &RlrdJob,
    progress: &mut dyn FnMut(&OnlineProgress) -> ControlFlow<()>,
) -> Result<OnlineSummary> {
    if let Some(s) = job.steps {
        crate::ensure!(s > 0, "--steps: must be at least 1");
    }
    crate::ensure!(
        !(job.random_delays && job.drop_rate.is_some()),
        "--random-delays: not with --drop-rate (random delays are the reference's setting, \
         without drops)"
    );
    check_folder_algo(
        job.out,
        Algo::Rlrd,
        "--out",
        "an RLRD run (train-online rlrd)",
    )?;
    if let Some(r) = job.drop_rate {
        crate::ensure!(
            r.is_finite() && (0.0..1.0).contains(&r),
            "--drop-rate {r}: must be in [0, 1)"
        );
    }
    for (flag, v) in [
        ("--max-obs-delay", job.max_obs_delay),
        ("--max-act-delay", job.max_act_delay),
    ] {
        if let Some(v) = v {
            crate::ensure!(
                v <= d3d_nn::rlrd::MAX_DELAY,
                "{flag} {v}: more than d3d allows ({})",
                d3d_nn::rlrd::MAX_DELAY
            );
        }
    }
    let cfg = rlrd_config(job)?;
    crate::ensure!(
        cfg.env == job.env,
        "--env {}: the run in --out {} is on {}",
        job.env,
        job.out.display(),
        cfg.env
    );
    // what is left to check came from the config file (a new run) or the run itself
    let source = match (
        job.config_file,
        job.out.join("config.toml").is_file() && job.resume,
    ) {
        (Some(p), false) => format!("--config {}", p.display()),
        _ => format!("--out {}", job.out.display()),
    };
    cfg.validate()
        .map_err(|e| AlgoError::input(format!("{source}: {e}")))?;
    let opts = EnvOptions {
        use_contact_forces: cfg.use_contact_forces,
    };
    d3d_mujoco::make(job.env, &opts).context_with(|| "--env")?;
    let make = || d3d_mujoco::make(job.env, &opts);
    let records =
        d3d_nn::rlrd::train_rlrd(&cfg, job.out, job.resume, job.device, &make, &mut |p| {
            progress(&OnlineProgress {
                step: p.step,
                total: p.total,
                last_eval: p.last_eval,
            })
        })
        .context_with(|| format!("--out {}", job.out.display()))?;
    let d = &cfg.delays;
    let setting = if d.random_obs_delays {
        format!(
            "random delays, observation 0-{}, action 1-{}",
            d.max_obs_delay,
            d.max_act_delay + 1
        )
    } else {
        format!(
            "drop rate {}, observation delay cap {}",
            d.drop_rate, d.max_obs_delay
        )
    };
    let line = format!(
        "{} RLRD seed {} ({setting}): {} checkpoints in {}",
        job.env,
        cfg.seed,
        records.len(),
        job.out.display()
    );
    Ok(OnlineSummary {
        records,
        line,
        replay: None,
    })
}

/// One line per saved policy: its step and evaluated return (and success rate, on Adroit).
pub fn record_line(r: &CheckpointRecord) -> String {
    format!(
        "  step {:>8}  eval return {:>8.1} ± {:<6.1} normalized {}{}",
        r.step,
        r.eval_return_mean,
        r.eval_return_ci95,
        r.eval_normalized.map_or("-".into(), |n| format!("{n:.1}")),
        r.eval_success_rate
            .map_or(String::new(), |s| format!("  success {:.0}%", 100.0 * s))
    )
}
