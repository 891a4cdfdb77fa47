//! `d3d train-online td3`: TD3 trained online on a MuJoCo task (d3d-nn `online`), with a
//! progress bar, `metrics.jsonl`, periodic evaluation, policy checkpoints at fixed intervals
//! (each with its evaluated return, `checkpoints.jsonl`) and `--resume` after a kill;
//! `--save-replay` writes every transition the run collected as a D4RL dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use d3d_core::MetaValue;
use d3d_mujoco::EnvOptions;
use d3d_nn::online::{check_replay_complete, export_replay, train_td3, OnlineConfig};
use d3d_nn::td3::Td3Config;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Subcommand)]
pub enum TrainOnlineCommand {
    /// TD3 (Fujimoto et al. 2018) with the reference code's defaults.
    Td3(Td3Args),
}

#[derive(Args)]
pub struct Td3Args {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// Total environment steps.
    #[arg(long, default_value_t = 1_000_000)]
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
    let records = train_td3(&cfg, &a.out, a.resume, device, &command, &make, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(1000) {
            let eval = p.last_eval.map_or("-".into(), |r| format!("{r:.0}"));
            bar.set_message(format!("{env_id} eval {eval}"));
        }
    })
    .with_context(|| format!("--out {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "{} TD3 seed {}: {} checkpoints in {}",
        a.env,
        a.seed,
        records.len(),
        a.out.display()
    );
    for r in &records {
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
