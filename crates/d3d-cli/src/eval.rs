//! `d3d envs` and `d3d eval`: a policy run under the RDMDP frame-drop protocol (paper eq. 1-2)
//! through the batched evaluator (the episodes of one setting run together, one network batch
//! per step), with a table and JSON per drop rate: returns, mean ± 95% CI, D4RL normalized
//! mean ± CI, observed drop fraction, longest dropped run and the substitution error.
//! Baseline policies (frozen TD3, random) see the last received observation when a frame is
//! dropped (`hold`). `--run DIR` evaluates a trained D3D run folder (Algorithm 1) with each
//! `--estimation` mode (iterative, direct, hold) at each drop rate, or a DT / DeFog run folder
//! (last received observation; DeFog also sees the drop span). MKL's code path is pinned
//! ([`crate::pin_mkl_path`], `mkl_cbwr` in the JSON), so a score does not depend on which
//! x86-64 CPU ran it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_core::planning::{D3dAgent, Estimation};
use d3d_core::{
    run_episodes, Agent, DropConfig, DropModel, EnvSpec, FrameDrop, HoldLast, RandomAgent,
    SettingResult,
};
use d3d_mujoco::{EnvOptions, MujocoTask};
use d3d_nn::d3d::{D3dModel, DiffusionPlanner};
use d3d_nn::diffusion::{Sampler, WarmStartConfig};
use d3d_nn::dt::{DtAgent, DtModel};
use d3d_nn::policy::ActorPolicy;
use indicatif::{ProgressBar, ProgressStyle};

use crate::train::Algo;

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

/// How D3D replaces a dropped frame (paper §III-C).
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum EstimationArg {
    /// s_{t+1} of the plan made at the previous step (real or estimated).
    Iterative,
    /// s_{τ+d} of the plan made at the last real state (regenerated past its end).
    Direct,
    /// The last received observation.
    Hold,
}

impl From<EstimationArg> for Estimation {
    fn from(e: EstimationArg) -> Self {
        match e {
            EstimationArg::Iterative => Estimation::Iterative,
            EstimationArg::Direct => Estimation::Direct,
            EstimationArg::Hold => Estimation::Hold,
        }
    }
}

/// Where the shipped policies are: `$D3D_POLICIES`, else `policies/` of the source tree the
/// binary was built from, else `policies/` above the executable.
fn policies_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("D3D_POLICIES") {
        return PathBuf::from(d);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../policies");
    if built.is_dir() {
        return built;
    }
    std::env::current_exe()
        .ok()
        .and_then(|exe| {
            exe.ancestors()
                .skip(1)
                .take(4)
                .map(|a| a.join("policies"))
                .find(|p| p.is_dir())
        })
        .unwrap_or(built)
}

/// `--policy`: `random` (`None`), a shipped level (`expert`, `medium`) of the env, or a policy
/// file (not checked here). A level the env does not ship is an error naming the envs that
/// ship it (or, for an unknown env, the known IDs).
pub(crate) fn resolve_policy(policy: &str, env: &str) -> Result<Option<PathBuf>> {
    let level = |dir: &Path, env: &str| dir.join(env).join(format!("{policy}.safetensors"));
    match policy {
        "random" => Ok(None),
        "expert" | "medium" => {
            let dir = policies_dir();
            let path = level(&dir, env);
            if path.is_file() {
                return Ok(Some(path));
            }
            // an unknown ID is the likelier mistake: say that first
            d3d_mujoco::make(env, &EnvOptions::default())?;
            let shipped: Vec<_> = d3d_mujoco::env_ids()
                .filter(|e| level(&dir, e).is_file())
                .collect();
            anyhow::bail!(
                "no shipped {policy} policy for {env} ({} has none; shipped for: {}); give a \
                 policy file instead",
                dir.display(),
                shipped.join(", ")
            )
        }
        path => Ok(Some(PathBuf::from(path))),
    }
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
pub struct EvalArgs {
    /// Gymnasium ID of the task (a policy file's own env by default).
    #[arg(long)]
    env: Option<String>,
    /// `random`, `expert` or `medium` (the shipped TD3 policies of the env, policies/ENV/), or
    /// a policy file (NAME.safetensors with NAME.json beside it, e.g. from train-online).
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
    /// A run folder of `d3d train` (D3D, DT, DeFog or BC) to evaluate instead of --policy.
    #[arg(long, conflicts_with = "policy")]
    run: Option<PathBuf>,
    /// D3D with --run: comma-separated estimation modes, each evaluated at every drop rate.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "iterative,direct,hold"
    )]
    estimation: Vec<EstimationArg>,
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

/// The episodes' envs of one drop setting.
fn make_envs(
    env_id: &str,
    opts: &EnvOptions,
    model: &DropModel,
    seed: u64,
    n: usize,
) -> Result<Vec<FrameDrop<Box<dyn MujocoTask>>>> {
    (0..n)
        .map(|_| {
            let env = d3d_mujoco::make(env_id, opts)?;
            Ok(FrameDrop::new(
                env,
                DropConfig {
                    model: model.clone(),
                    seed,
                },
            )?)
        })
        .collect()
}

fn progress_bar(len: usize) -> Result<ProgressBar> {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {human_pos}/{human_len} env steps, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    Ok(bar)
}

/// The table of results, one row per setting.
fn print_results(results: &[SettingResult]) {
    println!(
        "{:>6} {:>9} {:>20} {:>16} {:>9} {:>8} {:>9}",
        "μ", "estim.", "true return", "normalized", "dropped", "longest", "subst.MAE"
    );
    for s in results {
        let norm = match (s.normalized_mean, s.normalized_ci95) {
            (Some(m), Some(c)) => format!("{m:.1} ± {c:.1}"),
            _ => "-".into(),
        };
        println!(
            "{:>6.2} {:>9} {:>20} {:>16} {:>9.3} {:>8} {:>9}",
            s.drop_rate,
            s.estimation,
            format!("{:.1} ± {:.1}", s.return_mean, s.return_ci95),
            norm,
            s.drop_fraction,
            s.longest_dropped_run,
            s.substitution_mae.map_or("-".into(), |m| format!("{m:.4}"))
        );
    }
}

/// Every drop rate with one agent that sees the last received observation at a dropped frame
/// (`hold`), the episodes of a rate batched.
fn run_rates(
    args: &EvalArgs,
    env_id: &str,
    opts: &EnvOptions,
    spec: &EnvSpec,
    models: &[DropModel],
    agent: &mut dyn Agent,
    name: &str,
) -> Result<Vec<SettingResult>> {
    let seeds: Vec<u64> = (0..args.episodes as u64).map(|i| args.seed + i).collect();
    let bar = progress_bar(models.len() * args.episodes * spec.max_episode_steps)?;
    let mut results = Vec::new();
    for model in models {
        let rate = model.rate();
        bar.set_message(format!("{} {name} μ={rate}", spec.id));
        let mut envs = make_envs(env_id, opts, model, args.seed, args.episodes)?;
        let episodes = run_episodes(&mut envs, agent, &seeds, |running| {
            bar.inc(running as u64);
        })?;
        results.push(SettingResult::new(&spec.id, rate, "hold", episodes));
    }
    bar.finish_and_clear();
    Ok(results)
}

/// `--json`: the results with what produced them (`extra`: the algorithm's own keys).
fn write_results(
    path: &Path,
    args: &EvalArgs,
    spec: &EnvSpec,
    algo: &str,
    extra: serde_json::Value,
    results: &[SettingResult],
) -> Result<()> {
    let mut body = serde_json::json!({
        "env": spec.id,
        "algo": algo,
        "label": args.label,
        "dataset": args.dataset,
        "drop_model": format!("{:?}", args.drops.drop_model).to_lowercase(),
        "seed": args.seed,
        "episodes": args.episodes,
        "mkl_cbwr": crate::mkl_cbwr(),
        "results": results,
    });
    if let (Some(b), serde_json::Value::Object(e)) = (body.as_object_mut(), extra) {
        b.extend(e);
    }
    crate::out::write_atomic(path, serde_json::to_string_pretty(&body)?.as_bytes())
        .with_context(|| format!("--json {}", path.display()))
}

/// The env of a run folder's model: --env (which must be the run's own, its default) with the
/// env options of the flags, checked against the model's dims.
fn run_env(
    args: &EvalArgs,
    dir: &Path,
    run_env: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(String, EnvOptions, EnvSpec)> {
    let env_id = args.env.clone().unwrap_or_else(|| run_env.to_string());
    anyhow::ensure!(
        env_id == run_env,
        "--run {}: the run is for {run_env}, not --env {env_id}",
        dir.display()
    );
    let flag = EnvOptions {
        use_contact_forces: args.use_contact_forces,
    };
    // a model of an Ant trained on contact-force observations runs in that layout
    let opts = d3d_mujoco::options_for_dims(&env_id, &flag, obs_dim, act_dim)
        .context("--env")?
        .unwrap_or(flag);
    let spec: EnvSpec = d3d_mujoco::make(&env_id, &opts)
        .context("--env")?
        .spec()
        .clone();
    anyhow::ensure!(
        obs_dim == spec.obs_dim && act_dim == spec.act_dim,
        "--run {}: the model has {obs_dim}/{act_dim} obs/act dims, {} has {}/{}",
        dir.display(),
        spec.id,
        spec.obs_dim,
        spec.act_dim
    );
    Ok((env_id, opts, spec))
}

/// libtorch's seed for the D3D sampler in one setting: a hash of (eval seed, drop rate,
/// estimation), so every setting is reproducible on its own.
fn setting_seed(seed: u64, rate: f64, estimation: &str) -> i64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    for b in rate
        .to_bits()
        .to_le_bytes()
        .iter()
        .chain(estimation.as_bytes())
    {
        h = (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
    }
    (h & (i64::MAX as u64)) as i64
}

/// `d3d eval --run DIR`: D3D's Algorithm 1 per (drop rate, estimation), batched over episodes.
fn run_d3d(args: &EvalArgs, dir: &Path, models: Vec<DropModel>, device: tch::Device) -> Result<()> {
    let model =
        D3dModel::load(dir, device, false).with_context(|| format!("--run {}", dir.display()))?;
    let (env_id, opts, spec) = run_env(
        args,
        dir,
        &model.cfg.env,
        model.meta.obs_dim,
        model.meta.act_dim,
    )?;
    let mut model = model;
    if let Some(s) = &args.sampler {
        model.cfg.sampler.sampler = s.clone();
    }
    if let Some(WarmStartArg(w)) = args.warm_start {
        model.cfg.sampler.warm_start = w;
    }
    model.cfg.validate().context("--sampler/--warm-start")?;
    let sampler = model.cfg.sampler.clone();
    let mut planner = DiffusionPlanner::new(model);
    if let Some(r) = args.target_return {
        planner = planner.with_target_return(r).context("--target-return")?;
    }
    planner.action_bounds = Some((spec.action_low.clone(), spec.action_high.clone()));
    let target_return = planner.target_return;
    let seeds: Vec<u64> = (0..args.episodes as u64).map(|i| args.seed + i).collect();
    let settings = models.len() * args.estimation.len();
    let bar = progress_bar(settings * args.episodes * spec.max_episode_steps)?;
    let mut results = Vec::new();
    for model in &models {
        let rate = model.rate();
        for est in &args.estimation {
            let est = Estimation::from(*est);
            bar.set_message(format!("{} D3D {} μ={rate}", spec.id, est.name()));
            let mut envs = make_envs(&env_id, &opts, model, args.seed, args.episodes)?;
            let mut agent = D3dAgent::new(planner, est)?;
            // the sampler's noise comes from libtorch's generator: seeded per setting, so a
            // setting's result does not depend on which settings ran before it
            tch::manual_seed(setting_seed(args.seed, rate, est.name()));
            let episodes = run_episodes(&mut envs, &mut agent, &seeds, |running| {
                bar.inc(running as u64);
            })?;
            planner = agent.planner;
            results.push(SettingResult::new(&spec.id, rate, est.name(), episodes));
        }
    }
    bar.finish_and_clear();
    let warm = sampler
        .warm_start
        .map_or("off".into(), |w| format!("{}:{}", w.k0, w.steps));
    println!(
        "{} — D3D run {}, target return {target_return}, sampler {} (warm start {warm}), {} episodes per setting, drop model {:?}",
        spec.id,
        dir.display(),
        sampler.sampler,
        args.episodes,
        args.drops.drop_model
    );
    print_results(&results);
    if let Some(path) = &args.json {
        let extra = serde_json::json!({
            "run": dir.display().to_string(),
            "target_return": target_return,
            "sampler": sampler.sampler.to_string(),
            "warm_start": sampler.warm_start,
        });
        write_results(path, args, &spec, "d3d", extra, &results)?;
    }
    Ok(())
}

/// Which algorithm trained the run folder `dir` (from its config.toml's keys).
pub(crate) fn run_kind(dir: &Path) -> Result<Algo> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{}: cannot read (not a `d3d train` run folder)",
            path.display()
        )
    })?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not a run config", path.display()))?;
    if table.get("algo").and_then(toml::Value::as_str) == Some("bc") {
        Ok(Algo::Bc)
    } else if table.contains_key("horizon") && table.contains_key("diffusion_steps") {
        Ok(Algo::D3d)
    } else if table.contains_key("context") {
        Ok(match table.get("drop_span_embedding") {
            Some(toml::Value::Boolean(true)) => Algo::Defog,
            _ => Algo::Dt,
        })
    } else {
        anyhow::bail!("{}: not a D3D, DT/DeFog or BC run config", path.display())
    }
}

/// Refuses D3D's sampling flags for another algorithm (`why` says which).
fn no_d3d_flags(args: &EvalArgs, why: String) -> Result<()> {
    anyhow::ensure!(
        args.target_return.is_none() && args.sampler.is_none() && args.warm_start.is_none(),
        "--target-return/--sampler/--warm-start: D3D's; {why}"
    );
    Ok(())
}

/// `d3d eval --run DIR` of a DT / DeFog run: the batched agent sees the last received
/// observation at a dropped frame (DeFog also the drop span); its return-to-go falls only by
/// the rewards delivered.
fn run_dt(
    args: &EvalArgs,
    dir: &Path,
    models: Vec<DropModel>,
    algo: Algo,
    device: tch::Device,
) -> Result<()> {
    no_d3d_flags(
        args,
        format!(
            "the {} run in {} conditions on its config's target_return",
            algo.name(),
            dir.display()
        ),
    )?;
    let model =
        DtModel::load(dir, device, false).with_context(|| format!("--run {}", dir.display()))?;
    let (env_id, opts, spec) = run_env(
        args,
        dir,
        &model.cfg.env,
        model.meta.obs_dim,
        model.meta.act_dim,
    )?;
    let name = algo.name();
    let target_return = model.cfg.target_return;
    let mut agent = DtAgent::new(model);
    let results = run_rates(args, &env_id, &opts, &spec, &models, &mut agent, name)?;
    println!(
        "{} — {name} run {}, target return {target_return}, {} episodes per rate, drop model {:?}",
        spec.id,
        dir.display(),
        args.episodes,
        args.drops.drop_model
    );
    print_results(&results);
    if let Some(path) = &args.json {
        let extra = serde_json::json!({
            "run": dir.display().to_string(),
            "target_return": target_return,
        });
        write_results(path, args, &spec, &name.to_lowercase(), extra, &results)?;
    }
    Ok(())
}

pub fn run(args: &EvalArgs) -> Result<()> {
    crate::pin_mkl_path();
    anyhow::ensure!(args.episodes > 0, "--episodes: must be at least 1");
    d3d_nn::set_threads(args.threads);
    let device = crate::train_online::parse_device(&args.device)?;
    let models = args
        .drops
        .drop_rates
        .iter()
        .map(|r| args.drops.model(*r))
        .collect::<Result<Vec<_>>>()?;
    if let Some(dir) = &args.run {
        return match run_kind(dir).with_context(|| format!("--run {}", dir.display()))? {
            Algo::D3d => run_d3d(args, dir, models, device),
            Algo::Bc => {
                no_d3d_flags(args, format!("{} is a BC run", dir.display()))?;
                run_policy(args, models, device, Some(dir))
            }
            algo => run_dt(args, dir, models, algo, device),
        };
    }
    run_policy(args, models, device, None)
}

/// A frozen actor (--policy: a TD3 policy file, or the policy of the BC run `bc_run`) or the
/// random agent, holding the last received observation at a dropped frame.
fn run_policy(
    args: &EvalArgs,
    models: Vec<DropModel>,
    device: tch::Device,
    bc_run: Option<&Path>,
) -> Result<()> {
    let env_guess = args.env.clone().unwrap_or_else(|| "Hopper-v4".into());
    let (flag, policy_path) = match bc_run {
        Some(dir) => ("--run", Some(dir.join(d3d_nn::bc::POLICY_FILE))),
        None => (
            "--policy",
            resolve_policy(&args.policy, &env_guess)
                .with_context(|| format!("--policy {}", args.policy))?,
        ),
    };
    let policy = policy_path
        .as_deref()
        .map(|p| ActorPolicy::load(p, device).with_context(|| format!("{flag} {}", p.display())))
        .transpose()?;
    let env_id = match (&args.env, &policy) {
        (Some(e), _) => e.clone(),
        (None, Some(p)) => p.meta.env.clone(),
        (None, None) => env_guess,
    };
    let opts = EnvOptions {
        use_contact_forces: args
            .use_contact_forces
            .or(policy.as_ref().and_then(|p| p.meta.use_contact_forces)),
    };
    let probe = d3d_mujoco::make(&env_id, &opts).context("--env")?;
    let spec = probe.spec().clone();
    if let Some(p) = &policy {
        anyhow::ensure!(
            p.meta.obs_dim == spec.obs_dim && p.meta.act_dim == spec.act_dim,
            "{flag}: made for {} ({}/{} dims), not {} ({}/{})",
            p.meta.env,
            p.meta.obs_dim,
            p.meta.act_dim,
            spec.id,
            spec.obs_dim,
            spec.act_dim
        );
    }
    let has_policy = policy.is_some();
    let mut agent: Box<dyn Agent> = match policy {
        Some(p) => Box::new(HoldLast::new(p)),
        None => Box::new(HoldLast::new(RandomAgent::new(&spec))),
    };
    let name = match (bc_run, has_policy) {
        (Some(_), _) => "BC",
        (None, true) => "TD3",
        (None, false) => "random",
    };
    let results = run_rates(args, &env_id, &opts, &spec, &models, agent.as_mut(), name)?;
    let policy_name = policy_path
        .as_ref()
        .map_or("random".to_string(), |p| p.display().to_string());
    println!(
        "{} — {name} policy {policy_name}, {} episodes per rate, drop model {:?}",
        spec.id, args.episodes, args.drops.drop_model
    );
    print_results(&results);
    if let Some(path) = &args.json {
        let mut extra = serde_json::json!({ "policy": policy_name });
        if let (Some(dir), Some(m)) = (bc_run, extra.as_object_mut()) {
            m.insert("run".into(), dir.display().to_string().into());
        }
        write_results(path, args, &spec, &name.to_lowercase(), extra, &results)?;
    }
    Ok(())
}
