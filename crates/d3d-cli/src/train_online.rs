//! `d3d train-online td3` and `d3d train-online rlrd`: TD3 (d3d-nn `online`) and RLRD's DC/AC
//! (d3d-nn `rlrd`) trained online on a MuJoCo task, with a progress bar, `metrics.jsonl`,
//! periodic evaluation, policy checkpoints at fixed intervals (each with its evaluated return,
//! `checkpoints.jsonl`) and `--resume` after a kill; TD3's `--save-replay` writes every
//! transition the run collected as a D4RL dataset.

use std::ops::ControlFlow;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use d3d_algos::online::{
    record_line, train_rlrd, train_td3, OnlineProgress, OnlineSummary, RlrdJob, Td3Job,
    TD3_DEFAULTS,
};
use d3d_core::stop::StopSignal;
use d3d_nn::rlrd::Backup;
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
    #[arg(long, default_value_t = TD3_DEFAULTS.steps)]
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
    #[arg(long, default_value_t = TD3_DEFAULTS.eval_interval)]
    eval_interval: usize,
    #[arg(long, default_value_t = TD3_DEFAULTS.eval_episodes)]
    eval_episodes: usize,
    /// Save a policy and the resume state every this many steps.
    #[arg(long, default_value_t = TD3_DEFAULTS.checkpoint_interval)]
    checkpoint_interval: usize,
    /// Uniform random actions for the first steps (TD3's start_timesteps).
    #[arg(long, default_value_t = TD3_DEFAULTS.start_steps)]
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
    let device = d3d_algos::runtime::parse_device(&a.device)?;
    d3d_nn::set_threads(a.threads).context("--threads")?;
    let job = Td3Job {
        resume: a.resume,
        steps: a.steps,
        seed: a.seed,
        eval_interval: a.eval_interval,
        eval_episodes: a.eval_episodes,
        checkpoint_interval: a.checkpoint_interval,
        start_steps: a.start_steps,
        use_contact_forces: a.use_contact_forces,
        device,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        save_replay: a.save_replay.as_deref(),
        ..Td3Job::new(&a.env, &a.out)
    };
    let bar = progress_bar("TD3")?;
    let stop = StopSignal::install().context("cannot install the signal handlers")?;
    let summary = train_td3(&job, &mut |p| show(&bar, &a.env, p, &stop));
    bar.finish_and_clear();
    let summary = summary.map_err(|e| crate::interrupted_or(e, &stop))?;
    print_summary(&summary);
    Ok(())
}

/// A bar over an online run's steps (its length is the run's, which a resumed run or a
/// config file may set).
fn progress_bar(name: &str) -> Result<ProgressBar> {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {name} {{msg}} [{{bar:30}}] {{human_pos}}/{{human_len}} steps, \
             {{per_sec}}, ETA {{eta}}"
        ))?
        .progress_chars("=> "),
    );
    Ok(bar)
}

/// An environment step's progress on the bar (the latest evaluation every 1000 steps), and
/// whether a signal asked the run to stop.
fn show(bar: &ProgressBar, env: &str, p: &OnlineProgress, stop: &StopSignal) -> ControlFlow<()> {
    bar.set_length(p.total as u64);
    bar.set_position(p.step as u64);
    if p.step.is_multiple_of(1000) {
        let eval = p.last_eval.map_or("-".into(), |r| format!("{r:.0}"));
        bar.set_message(format!("{env} eval {eval}"));
    }
    crate::stop_flow(stop)
}

/// The run's line, one line per saved policy, and the replay dataset's.
fn print_summary(s: &OnlineSummary) {
    println!("{}", s.line);
    for r in &s.records {
        println!("{}", record_line(r));
    }
    if let Some(replay) = &s.replay {
        println!("{replay}");
    }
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

fn rlrd(a: &RlrdArgs) -> Result<()> {
    let device = d3d_algos::runtime::parse_device(&a.device)?;
    d3d_nn::set_threads(a.threads).context("--threads")?;
    let job = RlrdJob {
        resume: a.resume,
        preset: a.preset,
        config_file: a.config.as_deref(),
        steps: a.steps,
        seed: a.seed,
        drop_rate: a.drop_rate,
        random_delays: a.random_delays,
        max_obs_delay: a.max_obs_delay,
        max_act_delay: a.max_act_delay,
        start_steps: a.start_steps,
        backup: a.backup.map(|b| match b {
            BackupArg::Reference => Backup::Reference,
            BackupArg::NStep => Backup::NStep,
        }),
        eval_interval: a.eval_interval,
        eval_episodes: a.eval_episodes,
        checkpoint_interval: a.checkpoint_interval,
        use_contact_forces: a.use_contact_forces,
        device,
        ..RlrdJob::new(&a.env, &a.out)
    };
    let bar = progress_bar("RLRD")?;
    let stop = StopSignal::install().context("cannot install the signal handlers")?;
    let summary = train_rlrd(&job, &mut |p| show(&bar, &a.env, p, &stop));
    bar.finish_and_clear();
    let summary = summary.map_err(|e| crate::interrupted_or(e, &stop))?;
    print_summary(&summary);
    Ok(())
}
