//! `d3d envs` and `d3d eval`: flags to an evaluation under the RDMDP frame-drop protocol
//! (paper eq. 1-2) through d3d-algos' [`evaluate`]: a policy (frozen TD3, random), or a run
//! folder of any registered algorithm (`--run DIR`: D3D with each `--estimation` mode, the
//! others holding the last received observation), at each drop rate; a table, and with
//! `--json` the [`d3d_algos::EvalReport`]. MKL's code path is pinned
//! ([`d3d_algos::runtime::pin_mkl_path`], `mkl_cbwr` in the JSON), so a score does not depend
//! on which x86-64 CPU ran it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_algos::evaluate::{evaluate, EnvBinding, EvalProgress, EvalSpec, LoadOptions, LoadedAgent};
use d3d_algos::policies::{resolve_policy, PolicyChoice};
use d3d_algos::runtime;
use d3d_core::{DropModel, Estimation, SettingResult};
use d3d_mujoco::EnvOptions;
use d3d_nn::diffusion::{Sampler, WarmStartConfig};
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

impl DropModelArg {
    /// The drop model's name in reports.
    pub fn name(self) -> &'static str {
        match self {
            DropModelArg::Bernoulli => "bernoulli",
            DropModelArg::GilbertElliott => "gilbertelliott",
        }
    }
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
pub struct EvalArgs {
    /// Gymnasium ID of the task (a policy file's own env by default).
    #[arg(long)]
    env: Option<String>,
    /// `random`, `expert` or `medium` (the shipped TD3 policies of the env, policies/ENV/),
    /// `dapg` or `dapg-sample` (an Adroit task's DAPG expert, its mean or sampled action;
    /// needs --env), or a policy file (NAME.safetensors with NAME.json beside it, e.g. from
    /// train-online).
    #[arg(long, default_value = "random")]
    policy: String,
    #[command(flatten)]
    drops: DropArgs,
    /// Episodes per drop rate (run batched across threads).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the episodes (episode i uses seed + i) and of the drop pattern.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ant: observe the contact forces (Ant-v4: 111 dims; a policy file's own setting by default).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// Write the results (per rate: episodes and summary) as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The method's name in the JSON and in `d3d plot` legends (default: the algorithm).
    #[arg(long)]
    label: Option<String>,
    /// The dataset's name in the JSON, for `d3d plot` titles (e.g. medium-expert).
    #[arg(long)]
    dataset: Option<String>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// A run folder of any registered algorithm (`d3d train`: D3D, DT, DeFog, BC;
    /// `d3d train-online td3`: its last policy checkpoint on disk) to evaluate instead of --policy.
    #[arg(long, conflicts_with = "policy")]
    run: Option<PathBuf>,
    /// D3D with --run: comma-separated estimation modes, each evaluated at every drop rate.
    #[arg(long, value_delimiter = ',', default_value = "iterative,direct,hold")]
    estimation: Vec<Estimation>,
    /// D3D with --run: the normalized return R(τ) to condition on, in [0, 1.5] (the run's
    /// config: 0.9).
    #[arg(long)]
    target_return: Option<f64>,
    /// D3D with --run: the sampler, `ddpm` (all K steps), `ddim:STEPS` or `ddim:STEPS:ETA`
    /// (the run's config by default).
    #[arg(long)]
    sampler: Option<Sampler>,
    /// D3D with --run: warm-start every plan after an episode's first from the previous one
    /// (Decision Diffuser App. E): `K0:STEPS` noises it to diffusion index K0 and denoises in
    /// STEPS (DDPM: K0 + 1) steps; `off` plans from noise (the run's config by default).
    #[arg(long, value_parser = parse_warm_start)]
    warm_start: Option<WarmStartArg>,
    /// D3D with --run: inpaint at most N states (the current one and N − 1 before it), N in
    /// 1..=C; training saw every length up to C (the run's config's `history` by default).
    #[arg(long, value_name = "N")]
    history: Option<usize>,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

/// `--warm-start`: a setting or `off`.
#[derive(Clone, Copy, Debug)]
pub struct WarmStartArg(Option<WarmStartConfig>);

fn parse_warm_start(text: &str) -> Result<WarmStartArg, String> {
    if text == "off" {
        return Ok(WarmStartArg(None));
    }
    text.parse()
        .map(|w| WarmStartArg(Some(w)))
        .map_err(|e| format!("{e} or off"))
}

/// A progress bar over env steps, its message the setting that runs.
struct Bar(ProgressBar);

impl Bar {
    fn new(len: usize) -> Result<Self> {
        let bar = ProgressBar::new(len as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} {msg} [{bar:30}] {human_pos}/{human_len} env steps, {per_sec}, ETA {eta}",
            )?
            .progress_chars("=> "),
        );
        Ok(Self(bar))
    }
}

impl EvalProgress for Bar {
    fn setting(&mut self, what: &str) {
        self.0.set_message(what.to_string());
    }
    fn steps(&mut self, n: usize) {
        self.0.inc(n as u64);
    }
}

/// The table of results, one row per setting; on Adroit also the success rates (the episodes
/// that ended in success, and those with success on more than 25 steps, pen 20: DAPG's and
/// D4RL's criterion).
fn print_results(results: &[SettingResult]) {
    let adroit = results.iter().any(|s| s.success_rate.is_some());
    let success = |s: &SettingResult| match (s.success_rate, s.episode_success_rate) {
        (Some(end), Some(long)) => format!(" {:>7.0}% {:>7.0}%", 100.0 * end, 100.0 * long),
        (Some(end), None) => format!(" {:>7.0}% {:>8}", 100.0 * end, "-"),
        _ => format!(" {:>8} {:>8}", "-", "-"),
    };
    println!(
        "{:>6} {:>9} {:>20} {:>16} {:>9} {:>8} {:>9}{}",
        "μ",
        "estim.",
        "true return",
        "normalized",
        "dropped",
        "longest",
        "subst.MAE",
        if adroit { "  success  success>" } else { "" }
    );
    for s in results {
        let norm = match (s.normalized_mean, s.normalized_ci95) {
            (Some(m), Some(c)) => format!("{m:.1} ± {c:.1}"),
            _ => "-".into(),
        };
        println!(
            "{:>6.2} {:>9} {:>20} {:>16} {:>9.3} {:>8} {:>9}{}",
            s.drop_rate,
            s.estimation.to_string(),
            format!("{:.1} ± {:.1}", s.return_mean, s.return_ci95),
            norm,
            s.drop_fraction,
            s.longest_dropped_run,
            s.substitution_mae.map_or("-".into(), |m| format!("{m:.4}")),
            if adroit { success(s) } else { String::new() }
        );
    }
}

/// The agent `--run` or `--policy` names.
fn load(args: &EvalArgs, device: tch::Device) -> Result<LoadedAgent> {
    let opts = LoadOptions {
        device,
        target_return: args.target_return,
        sampler: args.sampler.clone(),
        warm_start: args.warm_start.map(|WarmStartArg(w)| w),
        history: args.history,
    };
    if let Some(dir) = &args.run {
        return Ok(d3d_algos::registry::load_run(dir, &opts)?);
    }
    opts.no_planner_options("the --policy agents have no planner")?;
    let env_guess = args.env.clone().unwrap_or_else(|| "Hopper-v4".into());
    let choice = resolve_policy(&args.policy, &env_guess)
        .with_context(|| format!("--policy {}", args.policy))?;
    Ok(match choice {
        PolicyChoice::Random => LoadedAgent::random(),
        PolicyChoice::File(path) => {
            LoadedAgent::policy_file(&path, "td3", "TD3", "--policy", device)?
        }
        PolicyChoice::Dapg { path, action } => LoadedAgent::dapg(&path, action, &env_guess)?,
    })
}

pub fn run(args: &EvalArgs) -> Result<()> {
    runtime::pin_mkl_path();
    anyhow::ensure!(args.episodes > 0, "--episodes: must be at least 1");
    d3d_nn::set_threads(args.threads).context("--threads")?;
    let device = runtime::parse_device(&args.device)?;
    let drops = args
        .drops
        .drop_rates
        .iter()
        .map(|r| args.drops.model(*r))
        .collect::<Result<Vec<DropModel>>>()?;
    let mut agent = load(args, device)?;
    let env = EnvBinding::new(&mut agent, args.env.as_deref(), args.use_contact_forces)?;
    let spec = EvalSpec {
        env,
        drops,
        drop_model: args.drops.drop_model.name().into(),
        estimations: args.estimation.clone(),
        episodes: args.episodes,
        seed: args.seed,
        label: args.label.clone(),
        dataset: args.dataset.clone(),
    };
    let mut bar = Bar::new(spec.max_steps(&agent))?;
    let report = evaluate(&mut agent, &spec, &mut bar)?;
    bar.0.finish_and_clear();
    let per = if spec.modes(&agent).len() > 1 || agent.agent.estimations().len() > 1 {
        "setting"
    } else {
        "rate"
    };
    println!(
        "{} — {}, {} episodes per {per}, drop model {:?}",
        report.env, agent.summary, args.episodes, args.drops.drop_model
    );
    print_results(&report.results);
    if let Some(path) = &args.json {
        report
            .write(path)
            .with_context(|| format!("--json {}", path.display()))?;
    }
    Ok(())
}
