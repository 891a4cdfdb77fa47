//! `d3d train-online td3` and `d3d train-online rlrd`: TD3 (d3d-nn `online`) and RLRD's DC/AC
//! (d3d-nn `rlrd`) trained online on a MuJoCo task, with a progress bar, `metrics.jsonl`,
//! periodic evaluation, policy checkpoints at fixed intervals (each with its evaluated return,
//! `checkpoints.jsonl`) and `--resume` after a kill; TD3's `--save-replay` writes every
//! transition the run collected as a D4RL dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use d3d_core::stop::StopSignal;
use d3d_core::MetaValue;
use d3d_mujoco::EnvOptions;
use d3d_nn::online::{check_replay_complete, export_replay, train_td3, OnlineConfig};
use d3d_nn::td3::Td3Config;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Subcommand)]
pub enum TrainOnlineCommand {
    /// TD3 (Fujimoto et al. 2018) with the reference code's defaults.
    Td3(Td3Args),
    /// RLRD (Bouteiller et al. 2021): DC/AC on the delay-augmented state, trained under frame
    /// drops (the D3D paper's protocol) or the reference's random delays.
    Rlrd(RlrdArgs),
}

#[derive(Args)]
pub struct Td3Args {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// Total environment steps.
    #[arg(long, default_value_t = d3d_nn::online::DEFAULT_STEPS)]
    steps: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run folder (config.toml, metrics.jsonl, checkpoints.jsonl, policy_*.safetensors, state/).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Evaluate every this many steps (10 episodes, no drops, deterministic policy).
    #[arg(long, default_value_t = 5_000)]
    eval_interval: usize,
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// Save a policy and the resume state every this many steps.
    #[arg(long, default_value_t = 50_000)]
    checkpoint_interval: usize,
    /// Uniform random actions for the first steps (TD3's start_timesteps).
    #[arg(long, default_value_t = 25_000)]
    start_steps: usize,
    /// Ant: observe the contact forces (Ant-v4: 111 dims, as D4RL's ant).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// cpu, cuda or cuda:N (auto: cuda when available).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// After training, write every transition the run collected, in order, as a D4RL HDF5
    /// dataset (metadata policy = td3-replay). With --steps at the step where the policy
    /// reaches medium level, this is D4RL's medium-replay. Needs the whole run in the replay
    /// buffer: not resumed without state/replay.safetensors, --steps at most its size (1M).
    #[arg(long, value_name = "FILE")]
    save_replay: Option<PathBuf>,
}

pub fn run(cmd: &TrainOnlineCommand) -> Result<()> {
    match cmd {
        TrainOnlineCommand::Td3(a) => td3(a),
        TrainOnlineCommand::Rlrd(a) => rlrd(a),
    }
}

fn td3(a: &Td3Args) -> Result<()> {
    anyhow::ensure!(a.steps > 0, "--steps: must be at least 1");
    let device = d3d_algos::runtime::parse_device(&a.device)?;
    // a run folder of another algorithm is not overwritten
    d3d_algos::registry::check_folder_algo(
        &a.out,
        d3d_algos::Algo::Td3,
        "--out",
        "a TD3 run (train-online td3)",
    )?;
    d3d_nn::set_threads(a.threads).context("--threads")?;
    let opts = EnvOptions {
        use_contact_forces: a.use_contact_forces,
    };
    d3d_mujoco::make(&a.env, &opts).context("--env")?;
    let cfg = OnlineConfig {
        env: a.env.clone(),
        use_contact_forces: a.use_contact_forces,
        steps: a.steps,
        seed: a.seed,
        eval_interval: a.eval_interval,
        eval_episodes: a.eval_episodes,
        checkpoint_interval: a.checkpoint_interval,
        td3: Td3Config {
            start_steps: a.start_steps,
            ..Td3Config::default()
        },
    };
    if let Some(file) = &a.save_replay {
        // refuse before training, not after it
        let ctx = || format!("--save-replay {}", file.display());
        anyhow::ensure!(
            a.steps <= cfg.td3.buffer_size,
            "{}: --steps {} is more than the replay buffer holds ({}), the oldest transitions \
             would be overwritten",
            ctx(),
            a.steps,
            cfg.td3.buffer_size
        );
        if a.resume {
            check_replay_complete(&a.out).with_context(ctx)?;
        }
    }
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let bar = ProgressBar::new(a.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} TD3 {msg} [{bar:30}] {human_pos}/{human_len} steps, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let make = || d3d_mujoco::make(&a.env, &opts);
    let env_id = a.env.clone();
    let stop = StopSignal::install().context("cannot install the signal handlers")?;
    let records = train_td3(&cfg, &a.out, a.resume, device, &command, &make, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(1000) {
            let eval = p.last_eval.map_or("-".into(), |r| format!("{r:.0}"));
            bar.set_message(format!("{env_id} eval {eval}"));
        }
        crate::stop_flow(&stop)
    })
    .with_context(|| format!("--out {}", a.out.display()));
    bar.finish_and_clear();
    let records = records.map_err(|e| crate::interrupted_or(e, &stop))?;
    println!(
        "{} TD3 seed {}: {} checkpoints in {}",
        a.env,
        a.seed,
        records.len(),
        a.out.display()
    );
    print_records(&records);
    if let Some(file) = &a.save_replay {
        save_replay(&a.out, file).with_context(|| format!("--save-replay {}", file.display()))?;
    }
    Ok(())
}

/// Writes the run's replay buffer (every transition, in order) as a D4RL dataset.
fn save_replay(run: &Path, file: &Path) -> Result<()> {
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
    d3d_data::write_d4rl(file, &ds)?;
    let s = ds.stats();
    println!(
        "replay: {} transitions, {} episodes, return {:.1} ± {:.1} -> {}",
        s.transitions,
        s.episodes,
        s.return_mean,
        s.return_std,
        file.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct RlrdArgs {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// `paper` (the reference's agent, 1M steps), `cpu` (the same agent, 150k steps) or `tiny`
    /// (a 32-wide agent, 600 steps: tests); a new run's settings start from it.
    #[arg(long, value_enum, default_value = "paper", conflicts_with = "config")]
    preset: d3d_nn::Preset,
    /// Total environment steps (the preset's unless given).
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run folder (config.toml, metrics.jsonl, checkpoints.jsonl, policy_*.safetensors, state/).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint (its own settings; --steps may raise
    /// its length, other flags must agree with it).
    #[arg(long)]
    resume: bool,
    /// Train under frame drops at this rate (the D3D paper's protocol): a dropped frame is one
    /// step more of observation delay, capped at --max-obs-delay (7 when μ > 0), past which
    /// the last received observation stands. 0: no drops, no delays.
    #[arg(long)]
    drop_rate: Option<f64>,
    /// The reference's RandomDelayEnv instead of drops: observation delays uniform in
    /// 0..=--max-obs-delay (7), action delays 1 + 0..=--max-act-delay (1).
    #[arg(long, conflicts_with = "drop_rate")]
    random_delays: bool,
    /// The largest observation delay (the cap under drops; the top of random delays).
    #[arg(long)]
    max_obs_delay: Option<usize>,
    /// The largest extra action delay (the action delay is 1 + uniform 0..=this).
    #[arg(long)]
    max_act_delay: Option<usize>,
    /// DC/AC hyper-parameters as TOML: a `[rlrd]` table (hidden, lr, gamma, tau, reward_scale,
    /// entropy_scale, loss_alpha, batch_size, start_steps, buffer_size, backup) and/or a
    /// `[delays]` table (drop_rate, random_obs_delays, max_obs_delay, max_act_delay); flags
    /// override it.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Environment steps before the first update (the reference's 10000).
    #[arg(long)]
    start_steps: Option<usize>,
    /// The value target: `reference` (dcac.py's, one reward term past the cut) or `n-step`.
    #[arg(long, value_enum)]
    backup: Option<BackupArg>,
    /// Evaluate every this many steps (deterministic policy, under the run's own drops or
    /// delays; the preset's: 5000).
    #[arg(long)]
    eval_interval: Option<usize>,
    /// Episodes per evaluation (the preset's: 10).
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Save a policy and the resume state every this many steps (the preset's: 50000).
    #[arg(long)]
    checkpoint_interval: Option<usize>,
    /// Ant: observe the contact forces (Ant-v4: 111 dims, as D4RL's ant).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// cpu, cuda or cuda:N (auto: cuda when available).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BackupArg {
    Reference,
    NStep,
}

/// The `--config` file of `train-online rlrd`.
#[derive(serde::Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RlrdFile {
    delays: Option<d3d_nn::rlrd::DelaySettings>,
    rlrd: Option<d3d_nn::rlrd::RlrdConfig>,
}

/// The run's settings: a resumed run's own, else the config file's and the defaults, with
/// the flags on top.
fn rlrd_config(a: &RlrdArgs) -> Result<d3d_nn::rlrd::RlrdRunConfig> {
    use d3d_nn::rlrd::{Backup, DelaySettings, RlrdRunConfig};
    let resumed = a.resume && a.out.join("config.toml").is_file();
    let mut cfg = if resumed {
        d3d_nn::rlrd::read_config(&a.out).with_context(|| format!("--out {}", a.out.display()))?
    } else {
        let file = match &a.config {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| {
                    d3d_algos::AlgoError::input(format!("--config {}: {e}", p.display()))
                })?;
                toml::from_str::<RlrdFile>(&text).map_err(|e| {
                    d3d_algos::AlgoError::input(format!(
                        "--config {}: {}",
                        p.display(),
                        e.message().trim()
                    ))
                })?
            }
            None => RlrdFile::default(),
        };
        let rate = a.drop_rate.unwrap_or(0.0);
        let base = RlrdRunConfig::preset(a.preset, &a.env, rate);
        let delays = file.delays.unwrap_or_else(|| {
            if a.random_delays {
                DelaySettings::reference_random()
            } else {
                base.delays.clone()
            }
        });
        let mut cfg = RlrdRunConfig {
            use_contact_forces: a.use_contact_forces,
            seed: a.seed,
            delays,
            rlrd: file.rlrd.unwrap_or(base.rlrd.clone()),
            ..base
        };
        for (field, flag) in [
            (&mut cfg.eval_interval, a.eval_interval),
            (&mut cfg.eval_episodes, a.eval_episodes),
            (&mut cfg.checkpoint_interval, a.checkpoint_interval),
        ] {
            if let Some(v) = flag {
                *field = v;
            }
        }
        cfg
    };
    if let Some(s) = a.steps {
        cfg.steps = s;
    }
    if let Some(r) = a.drop_rate {
        // drops without a delay cap given: the paper's cap
        if r > 0.0 && cfg.delays.max_obs_delay == 0 && a.max_obs_delay.is_none() && !resumed {
            cfg.delays.max_obs_delay = DelaySettings::paper(r).max_obs_delay;
        }
        cfg.delays.drop_rate = r;
    }
    if a.random_delays && !cfg.delays.random_obs_delays && !resumed {
        cfg.delays = DelaySettings::reference_random();
    }
    if let Some(m) = a.max_obs_delay {
        cfg.delays.max_obs_delay = m;
    }
    if let Some(m) = a.max_act_delay {
        cfg.delays.max_act_delay = m;
    }
    if let Some(s) = a.start_steps {
        cfg.rlrd.start_steps = s;
    }
    if let Some(b) = a.backup {
        cfg.rlrd.backup = match b {
            BackupArg::Reference => Backup::Reference,
            BackupArg::NStep => Backup::NStep,
        };
    }
    Ok(cfg)
}

fn rlrd(a: &RlrdArgs) -> Result<()> {
    if let Some(s) = a.steps {
        anyhow::ensure!(s > 0, "--steps: must be at least 1");
    }
    let device = d3d_algos::runtime::parse_device(&a.device)?;
    d3d_algos::registry::check_folder_algo(
        &a.out,
        d3d_algos::Algo::Rlrd,
        "--out",
        "an RLRD run (train-online rlrd)",
    )?;
    d3d_nn::set_threads(a.threads).context("--threads")?;
    let cfg = rlrd_config(a)?;
    anyhow::ensure!(
        cfg.env == a.env,
        "--env {}: the run in --out {} is on {}",
        a.env,
        a.out.display(),
        cfg.env
    );
    if let Some(r) = a.drop_rate {
        anyhow::ensure!(
            r.is_finite() && (0.0..1.0).contains(&r),
            "--drop-rate {r}: must be in [0, 1)"
        );
    }
    for (flag, v) in [
        ("--max-obs-delay", a.max_obs_delay),
        ("--max-act-delay", a.max_act_delay),
    ] {
        if let Some(v) = v {
            anyhow::ensure!(
                v <= d3d_nn::rlrd::MAX_DELAY,
                "{flag} {v}: more than d3d allows ({})",
                d3d_nn::rlrd::MAX_DELAY
            );
        }
    }
    // what is left to check came from the config file (a new run) or the run itself
    let source = match (&a.config, a.out.join("config.toml").is_file() && a.resume) {
        (Some(p), false) => format!("--config {}", p.display()),
        _ => format!("--out {}", a.out.display()),
    };
    cfg.validate()
        .map_err(|e| d3d_algos::AlgoError::input(format!("{source}: {e}")))?;
    let opts = EnvOptions {
        use_contact_forces: cfg.use_contact_forces,
    };
    d3d_mujoco::make(&a.env, &opts).context("--env")?;
    let bar = ProgressBar::new(cfg.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} RLRD {msg} [{bar:30}] {human_pos}/{human_len} steps, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let make = || d3d_mujoco::make(&a.env, &opts);
    let env_id = a.env.clone();
    let stop = StopSignal::install().context("cannot install the signal handlers")?;
    let records = d3d_nn::rlrd::train_rlrd(&cfg, &a.out, a.resume, device, &make, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(1000) {
            let eval = p.last_eval.map_or("-".into(), |r| format!("{r:.0}"));
            bar.set_message(format!("{env_id} eval {eval}"));
        }
        crate::stop_flow(&stop)
    })
    .with_context(|| format!("--out {}", a.out.display()));
    bar.finish_and_clear();
    let records = records.map_err(|e| crate::interrupted_or(e, &stop))?;
    let d = &cfg.delays;
    println!(
        "{} RLRD seed {} ({}): {} checkpoints in {}",
        a.env,
        a.seed,
        if d.random_obs_delays {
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
        },
        records.len(),
        a.out.display()
    );
    print_records(&records);
    Ok(())
}

/// One line per saved policy: its step and evaluated return.
fn print_records(records: &[d3d_nn::online::CheckpointRecord]) {
    for r in records {
        println!(
            "  step {:>8}  eval return {:>8.1} ± {:<6.1} normalized {}{}",
            r.step,
            r.eval_return_mean,
            r.eval_return_ci95,
            r.eval_normalized.map_or("-".into(), |n| format!("{n:.1}")),
            r.eval_success_rate
                .map_or(String::new(), |s| format!("  success {:.0}%", 100.0 * s))
        );
    }
}
