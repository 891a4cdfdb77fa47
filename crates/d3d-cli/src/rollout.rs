//! `d3d envs` and `d3d rollout`: a simple policy run under the RDMDP frame-drop protocol
//! (paper eq. 1-2) through the batched evaluator, with a summary per drop rate: true return,
//! D4RL normalized score (mean ± 95% CI), observed drop fraction and longest dropped run.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_core::{
    mean_ci, run_episodes, scores, Agent, DropConfig, DropModel, EpisodeResult, FrameDrop,
    HoldLast, RandomAgent,
};
use d3d_mujoco::{EnvOptions, MujocoTask};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args)]
pub struct EnvsArgs {
    /// Print one JSON object per line instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn envs(args: &EnvsArgs) -> Result<()> {
    if !args.json {
        println!(
            "{:<24} {:>7} {:>7} {:>10}",
            "env", "obs_dim", "act_dim", "time_limit"
        );
    }
    for id in d3d_mujoco::env_ids() {
        let env = d3d_mujoco::make(id, &EnvOptions::default())?;
        let s = env.spec();
        if args.json {
            println!("{}", serde_json::to_string(s)?);
        } else {
            println!(
                "{:<24} {:>7} {:>7} {:>10}",
                s.id, s.obs_dim, s.act_dim, s.max_episode_steps
            );
        }
    }
    Ok(())
}

/// The drop models of the CLI.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum DropModelArg {
    /// i.i.d. drops, d_t ~ Bern(μ) (the paper's).
    Bernoulli,
    /// Bursty drops: Gilbert–Elliott chain with mean drop rate μ and mean burst length L.
    GilbertElliott,
}

/// Policies the foundation can run without a trained model.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum PolicyArg {
    /// Uniform random actions within the action bounds.
    Random,
}

/// Drop-protocol flags shared by every command that evaluates under drops.
#[derive(Args, Clone)]
pub struct DropArgs {
    /// Comma-separated drop rates μ, each in [0, 1).
    #[arg(long, value_delimiter = ',', default_value = "0,0.2,0.4,0.6,0.8")]
    pub drop_rates: Vec<f64>,
    /// How drops are drawn.
    #[arg(long, value_enum, default_value_t = DropModelArg::Bernoulli)]
    pub drop_model: DropModelArg,
    /// Gilbert–Elliott mean burst length L (≥ 1, and ≥ μ/(1−μ)).
    #[arg(long, default_value_t = 4.0)]
    pub burst_length: f64,
}

impl DropArgs {
    /// The drop model for rate `rate`, validated (a bad rate names the flag).
    pub fn model(&self, rate: f64) -> Result<DropModel> {
        let model = match self.drop_model {
            DropModelArg::Bernoulli => DropModel::bernoulli(rate),
            DropModelArg::GilbertElliott => DropModel::GilbertElliott {
                rate,
                mean_burst: self.burst_length,
            },
        };
        let flag = match self.drop_model {
            DropModelArg::GilbertElliott if rate.is_finite() && (0.0..1.0).contains(&rate) => {
                "--burst-length"
            }
            _ => "--drop-rates",
        };
        model.validate().with_context(|| flag.to_string())?;
        Ok(model)
    }
}

#[derive(Args)]
pub struct RolloutArgs {
    /// Gymnasium ID of the task.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// The policy to roll out.
    #[arg(long, value_enum, default_value_t = PolicyArg::Random)]
    policy: PolicyArg,
    #[command(flatten)]
    drops: DropArgs,
    /// Episodes per drop rate (run batched across threads).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the episodes (episode i uses seed + i) and of the drop pattern.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ant: observe the contact forces (Ant-v4: 111 dims).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// Write the results (per rate: episodes and summary) as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Summary of one drop rate.
#[derive(serde::Serialize)]
struct RateSummary {
    drop_rate: f64,
    return_mean: f64,
    return_ci95: f64,
    normalized_mean: Option<f64>,
    normalized_ci95: Option<f64>,
    drop_fraction: f64,
    longest_dropped_run: usize,
    episodes: Vec<EpisodeResult>,
}

pub fn run(args: &RolloutArgs) -> Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes: must be at least 1");
    let opts = EnvOptions {
        use_contact_forces: args.use_contact_forces,
    };
    let models = args
        .drops
        .drop_rates
        .iter()
        .map(|r| args.drops.model(*r))
        .collect::<Result<Vec<_>>>()?;
    let probe = d3d_mujoco::make(&args.env, &opts).context("--env")?;
    let spec = probe.spec().clone();
    let seeds: Vec<u64> = (0..args.episodes as u64).map(|i| args.seed + i).collect();
    let bar = ProgressBar::new((models.len() * args.episodes * spec.max_episode_steps) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {human_pos}/{human_len} env steps, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let mut summaries = Vec::new();
    for model in models {
        let rate = model.rate();
        bar.set_message(format!("{} μ={rate}", spec.id));
        let mut envs: Vec<FrameDrop<Box<dyn MujocoTask>>> = seeds
            .iter()
            .map(|_| {
                let env = d3d_mujoco::make(&args.env, &opts)?;
                Ok(FrameDrop::new(
                    env,
                    DropConfig {
                        model: model.clone(),
                        seed: args.seed,
                    },
                )?)
            })
            .collect::<Result<_>>()?;
        let mut agent: Box<dyn Agent> = match args.policy {
            PolicyArg::Random => Box::new(HoldLast::new(RandomAgent::new(&spec))),
        };
        let episodes = run_episodes(&mut envs, agent.as_mut(), &seeds, |running| {
            bar.inc(running as u64);
        })?;
        let returns: Vec<f64> = episodes.iter().map(|e| e.drops.true_return).collect();
        let r = mean_ci(&returns);
        let norm: Option<Vec<f64>> = returns
            .iter()
            .map(|x| scores::normalized_score(&spec.id, *x))
            .collect();
        let n = norm.as_deref().map(mean_ci);
        let steps: usize = episodes.iter().map(|e| e.steps).sum();
        let dropped: usize = episodes.iter().map(|e| e.drops.dropped).sum();
        summaries.push(RateSummary {
            drop_rate: rate,
            return_mean: r.mean,
            return_ci95: r.ci95,
            normalized_mean: n.map(|m| m.mean),
            normalized_ci95: n.map(|m| m.ci95),
            drop_fraction: dropped as f64 / steps.max(1) as f64,
            longest_dropped_run: episodes
                .iter()
                .map(|e| e.drops.longest_dropped_run)
                .max()
                .unwrap_or(0),
            episodes,
        });
    }
    bar.finish_and_clear();
    println!(
        "{} — policy {:?}, {} episodes per rate, drop model {:?}",
        spec.id, args.policy, args.episodes, args.drops.drop_model
    );
    println!(
        "{:>6} {:>20} {:>18} {:>10} {:>12}",
        "μ", "true return", "normalized", "dropped", "longest run"
    );
    for s in &summaries {
        let norm = match (s.normalized_mean, s.normalized_ci95) {
            (Some(m), Some(c)) => format!("{m:.1} ± {c:.1}"),
            _ => "-".into(),
        };
        println!(
            "{:>6.2} {:>20} {:>18} {:>10.3} {:>12}",
            s.drop_rate,
            format!("{:.1} ± {:.1}", s.return_mean, s.return_ci95),
            norm,
            s.drop_fraction,
            s.longest_dropped_run
        );
    }
    if let Some(path) = &args.json {
        let body = serde_json::json!({
            "env": spec.id,
            "policy": format!("{:?}", args.policy).to_lowercase(),
            "drop_model": format!("{:?}", args.drops.drop_model).to_lowercase(),
            "seed": args.seed,
            "results": summaries,
        });
        crate::out::write_atomic(path, serde_json::to_string_pretty(&body)?.as_bytes())
            .with_context(|| format!("--json {}", path.display()))?;
    }
    Ok(())
}
