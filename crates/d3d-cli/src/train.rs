//! `d3d train --algo d3d|dt|defog|bc`: offline training on a D4RL-layout dataset into a run
//! folder (config.toml, metrics.jsonl, model.safetensors, optimizer state), with a progress bar
//! and `--resume` after a stop. D3D: paper §III-B, eq. (8) (d3d-nn `d3d_train`); DT and DeFog
//! (the paper's transformer baselines): d3d-nn `dt_train`; BC (a TD3-shaped actor file, the
//! policy behind D4RL's Adroit `cloned` data): d3d-nn `bc`. `d3d eval --run DIR` evaluates any
//! of these folders under frame drops.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_core::dataset::Dataset;
use d3d_core::sequence::{narrow_dims, NormalizerKind};
use d3d_core::EnvSpec;
use d3d_mujoco::EnvOptions;
use d3d_nn::bc::{train_bc, BcConfig};
use d3d_nn::d3d::{read_config, D3dConfig, Preset, CONFIG_FILE};
use d3d_nn::d3d_train::train_d3d;
use d3d_nn::diffusion::Prediction;
use d3d_nn::dt::DtConfig;
use d3d_nn::dt_train::train_dt;
use d3d_nn::policy::PolicyMeta;
use indicatif::{ProgressBar, ProgressStyle};

/// Offline algorithms `d3d train` knows.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum Algo {
    /// D3D: diffusion planner over states + inverse dynamics (the paper's method).
    D3d,
    /// Decision Transformer (Chen et al. 2021; CORL's defaults): sees the last received
    /// observation when a frame is dropped.
    Dt,
    /// DeFog (Hu et al. 2023): DT with a drop-span embedding, trained on randomly dropped
    /// frames, then fine-tuned with all but the span embedding and the head frozen.
    Defog,
    /// Behaviour cloning (CORL's BC): an MLP actor fitted to the dataset's actions; its
    /// `policy.safetensors` is a policy file for `d3d eval --policy` / `d3d collect --policy`.
    Bc,
}

impl Algo {
    /// The algorithm's name as the papers write it.
    pub fn name(self) -> &'static str {
        match self {
            Algo::D3d => "D3D",
            Algo::Dt => "DT",
            Algo::Defog => "DeFog",
            Algo::Bc => "BC",
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// Algorithm to train.
    #[arg(long, value_enum)]
    algo: Algo,
    /// Gymnasium ID of the task (the dataset's obs/act dims must match it; Ant-v4 takes either
    /// observation layout, 27 dims or 111 with contact forces, from the dataset).
    #[arg(long)]
    env: String,
    /// Offline dataset: a D4RL HDF5 file or a Minari dataset folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Model size: `paper` (D3D: Table II; DT and BC: CORL's; DeFog: its reference), `cpu`
    /// (sized for a CPU), `tiny` (tests). Default cpu; on --resume the run's own.
    #[arg(long, value_enum, conflicts_with = "config")]
    preset: Option<Preset>,
    /// A full config of the algorithm (TOML, the layout of a run's config.toml: start from one
    /// and edit it) instead of a preset; its env must be --env. --steps and --seed override
    /// its values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training steps (the preset's by default; on --resume, raise it to train longer). DeFog:
    /// the masked-training phase; its fine-tuning steps come after.
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of weights, data sampling and diffusion noise (default 0; on --resume the run's).
    #[arg(long)]
    seed: Option<u64>,
    /// Run folder.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
}

pub fn run(a: &TrainArgs) -> Result<()> {
    let device = crate::train_online::parse_device(&a.device)?;
    d3d_nn::set_threads(a.threads);
    if let Some(s) = a.steps {
        anyhow::ensure!(s > 0, "--steps: must be at least 1");
    }
    let (ds, _) = d3d_data::read_any(&a.dataset)
        .with_context(|| format!("--dataset {}", a.dataset.display()))?;
    // Ant: the observation layout of the dataset (D4RL's ant: contact forces, 111 dims)
    let opts = d3d_mujoco::options_for_dims(&a.env, &EnvOptions::default(), ds.obs_dim, ds.act_dim)
        .context("--env")?
        .unwrap_or_default();
    let env = d3d_mujoco::make(&a.env, &opts).context("--env")?;
    let spec = env.spec().clone();
    anyhow::ensure!(
        ds.obs_dim == spec.obs_dim && ds.act_dim == spec.act_dim,
        "--dataset {}: {}/{} obs/act dims, but {} has {}/{}",
        a.dataset.display(),
        ds.obs_dim,
        ds.act_dim,
        spec.id,
        spec.obs_dim,
        spec.act_dim
    );
    if a.out.join(CONFIG_FILE).is_file() {
        let kind = crate::eval::run_kind(&a.out)?;
        anyhow::ensure!(
            kind == a.algo,
            "--out {}: holds a {} run, not --algo {}",
            a.out.display(),
            kind.name(),
            a.algo.name()
        );
    }
    match a.algo {
        Algo::D3d => d3d(a, &spec, &ds, device),
        Algo::Dt | Algo::Defog => dt(a, &spec, &ds, device),
        Algo::Bc => bc(a, &spec, &ds, opts.use_contact_forces, device),
    }
}

/// What `d3d train` needs to know of an algorithm's config to resolve it from the flags.
trait RunConfig: serde::de::DeserializeOwned {
    /// The algorithm's name in messages.
    const WHAT: &'static str;
    fn env(&self) -> &str;
    fn preset(&self) -> Preset;
    fn seed(&self) -> u64;
    fn set_seed(&mut self, seed: u64);
    fn set_steps(&mut self, steps: usize);
    /// The preset's config for `env` (`algo` tells DeFog from DT).
    fn from_preset(preset: Preset, env: &str, algo: Algo) -> Self;
    /// The saved config of a run folder.
    fn read_run(dir: &Path) -> Result<Self>;
    /// A --config file's own checks (validation, the algorithm it makes).
    fn check(&self, algo: Algo) -> Result<()>;
}

/// The accessors of a config with `env`, `preset`, `seed` and `train_steps` fields.
macro_rules! run_config_fields {
    () => {
        fn env(&self) -> &str {
            &self.env
        }
        fn preset(&self) -> Preset {
            self.preset
        }
        fn seed(&self) -> u64 {
            self.seed
        }
        fn set_seed(&mut self, seed: u64) {
            self.seed = seed;
        }
        fn set_steps(&mut self, steps: usize) {
            self.train_steps = steps;
        }
    };
}

impl RunConfig for D3dConfig {
    const WHAT: &'static str = "D3D";
    run_config_fields!();
    fn from_preset(preset: Preset, env: &str, _: Algo) -> Self {
        preset.config(env)
    }
    fn read_run(dir: &Path) -> Result<Self> {
        Ok(read_config(dir)?)
    }
    fn check(&self, _: Algo) -> Result<()> {
        Ok(self.validate()?)
    }
}

impl RunConfig for DtConfig {
    const WHAT: &'static str = "DT/DeFog";
    run_config_fields!();
    fn from_preset(preset: Preset, env: &str, algo: Algo) -> Self {
        DtConfig::preset(preset, env, algo == Algo::Defog)
    }
    fn read_run(dir: &Path) -> Result<Self> {
        Ok(d3d_nn::dt_train::read_config(dir)?)
    }
    fn check(&self, algo: Algo) -> Result<()> {
        anyhow::ensure!(
            self.drop_span_embedding == (algo == Algo::Defog),
            "drop_span_embedding = {} does not make a {} model",
            self.drop_span_embedding,
            algo.name()
        );
        Ok(self.validate()?)
    }
}

impl RunConfig for BcConfig {
    const WHAT: &'static str = "BC";
    run_config_fields!();
    fn from_preset(preset: Preset, env: &str, _: Algo) -> Self {
        BcConfig::preset(preset, env)
    }
    fn read_run(dir: &Path) -> Result<Self> {
        Ok(d3d_nn::bc::read_config(dir)?)
    }
    fn check(&self, _: Algo) -> Result<()> {
        Ok(self.validate()?)
    }
}

/// A config file for `algo` on `env`: read, parsed, made for `env`, and passing the config's
/// own checks (the errors name no flag: the caller adds it).
fn read_config_file<C: RunConfig>(algo: Algo, env: &str, path: &Path) -> Result<C> {
    let text = std::fs::read_to_string(path).context("cannot read")?;
    let cfg: C = toml::from_str(&text).with_context(|| format!("not a {} config", C::WHAT))?;
    anyhow::ensure!(
        cfg.env() == env,
        "the config is for {}, not {env}",
        cfg.env()
    );
    cfg.check(algo)?;
    Ok(cfg)
}

/// Checks a config file as `d3d train --algo ALGO --env ENV --config PATH` would take it
/// (`d3d sweep`'s per-env `configs`), before anything runs.
pub fn check_config_file(algo: Algo, env: &str, path: &Path) -> Result<()> {
    match algo {
        Algo::D3d => read_config_file::<D3dConfig>(algo, env, path).map(drop),
        Algo::Dt | Algo::Defog => read_config_file::<DtConfig>(algo, env, path).map(drop),
        Algo::Bc => read_config_file::<BcConfig>(algo, env, path).map(drop),
    }
}

/// Whether the run in `dir` has the config `d3d train --algo ALGO --env ENV` would give it from
/// `config` (a --config file) or else `preset`, with `seed` and `steps` (when given): what
/// `d3d sweep` checks a finished or partial cell's run against. Compared after parsing, so a
/// file that leaves keys to their defaults matches the run's written-out config.
pub fn run_has_config(
    algo: Algo,
    env: &str,
    dir: &Path,
    config: Option<&Path>,
    preset: Preset,
    seed: u64,
    steps: Option<usize>,
) -> Result<bool> {
    match algo {
        Algo::D3d => same_config::<D3dConfig>(algo, env, dir, config, preset, seed, steps),
        Algo::Dt | Algo::Defog => {
            same_config::<DtConfig>(algo, env, dir, config, preset, seed, steps)
        }
        Algo::Bc => same_config::<BcConfig>(algo, env, dir, config, preset, seed, steps),
    }
}

fn same_config<C: RunConfig + serde::Serialize>(
    algo: Algo,
    env: &str,
    dir: &Path,
    config: Option<&Path>,
    preset: Preset,
    seed: u64,
    steps: Option<usize>,
) -> Result<bool> {
    let run = C::read_run(dir)?;
    let mut want = new_config::<C>(algo, env, config, preset, Some(seed))?;
    if let Some(s) = steps {
        want.set_steps(s);
    }
    Ok(toml::Value::try_from(&run)? == toml::Value::try_from(&want)?)
}

/// The config of a new run: the --config file, else the preset's (seed 0 unless given); a
/// given seed replaces the file's.
fn new_config<C: RunConfig>(
    algo: Algo,
    env: &str,
    config: Option<&Path>,
    preset: Preset,
    seed: Option<u64>,
) -> Result<C> {
    let mut cfg = match config {
        Some(path) => read_config_file::<C>(algo, env, path)
            .with_context(|| format!("--config {}", path.display()))?,
        None => C::from_preset(preset, env, algo),
    };
    if let Some(s) = seed {
        cfg.set_seed(s);
    } else if config.is_none() {
        cfg.set_seed(0);
    }
    Ok(cfg)
}

/// The run's config on --resume (checked against --preset/--seed), else --config or the
/// preset; then --steps and --seed.
fn resolve_config<C: RunConfig>(a: &TrainArgs, spec: &EnvSpec) -> Result<C> {
    let out = a.out.display();
    let resuming = a.resume && a.out.join(CONFIG_FILE).is_file();
    anyhow::ensure!(
        !(resuming && a.config.is_some()),
        "--config: a resumed run keeps the config.toml in --out {out}"
    );
    let mut cfg = if resuming {
        let cfg = C::read_run(&a.out).with_context(|| format!("--out {out}"))?;
        anyhow::ensure!(
            cfg.env() == spec.id,
            "--out {out}: the run is for {}, not {}",
            cfg.env(),
            spec.id
        );
        if let Some(p) = a.preset {
            anyhow::ensure!(
                p == cfg.preset(),
                "--preset: the run in {out} uses {:?}",
                cfg.preset()
            );
        }
        if let Some(s) = a.seed {
            anyhow::ensure!(
                s == cfg.seed(),
                "--seed: the run in {out} uses seed {}",
                cfg.seed()
            );
        }
        cfg
    } else {
        let preset = a.preset.unwrap_or(Preset::Cpu);
        new_config(a.algo, &spec.id, a.config.as_deref(), preset, a.seed)?
    };
    if let Some(s) = a.steps {
        cfg.set_steps(s);
    }
    Ok(cfg)
}

/// A training progress bar: `{name} {msg} [bar] pos/len steps, rate, ETA`.
fn train_bar(name: &str, len: usize) -> Result<ProgressBar> {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {name} {{msg}} [{{bar:30}}] {{human_pos}}/{{human_len}} steps, \
             {{per_sec}}, ETA {{eta}}"
        ))?
        .progress_chars("=> "),
    );
    Ok(bar)
}

fn d3d(a: &TrainArgs, spec: &EnvSpec, ds: &Dataset, device: tch::Device) -> Result<()> {
    let cfg: D3dConfig = resolve_config(a, spec)?;
    // with x₀-prediction the stretched dims did no harm (docs/results.md, Walker2d expert)
    if cfg.normalizer == NormalizerKind::Cdf && cfg.prediction == Prediction::Epsilon {
        warn_narrow_dims(&a.dataset, ds);
    }
    let bar = train_bar("D3D", cfg.train_steps)?;
    let model = train_d3d(&cfg, ds, &a.out, a.resume, device, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(50) || p.step == p.total {
            bar.set_message(format!(
                "{} diffusion {:.4} inverse {:.4}",
                spec.id, p.losses.diffusion, p.losses.inverse
            ));
        }
    })
    .with_context(|| format!("--out {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "{} D3D ({:?} preset, seed {}): {} steps in {}",
        spec.id,
        cfg.preset,
        cfg.seed,
        model.step(),
        a.out.display()
    );
    Ok(())
}

/// Dimensions the `cdf` normalizer stretches from a tiny range over most of [−1, 1]
/// ([`narrow_dims`]: central 90% within 5% of the range) get a warning naming them, for an
/// ε-predicting model.
fn warn_narrow_dims(path: &Path, ds: &Dataset) {
    let narrow = narrow_dims(&ds.observations, ds.obs_dim, 0.05);
    if narrow.is_empty() {
        return;
    }
    let dims: Vec<String> = narrow
        .iter()
        .map(|(j, share)| format!("{j} ({:.1}%)", 100.0 * share))
        .collect();
    eprintln!(
        "warning: --dataset {}: 90% of the values of dims {} lie in under 5% of their range; the \
         `cdf` normalizer stretches them (and their jitter) over most of [-1, 1], which made our \
         ε-predicting Walker2d expert model plan worse than holding the state; \
         `prediction = \"x0\"` in a --config fixed that (docs/results.md, Walker2d-v4 — expert)",
        path.display(),
        dims.join(", ")
    );
}

fn dt(a: &TrainArgs, spec: &EnvSpec, ds: &Dataset, device: tch::Device) -> Result<()> {
    let cfg: DtConfig = resolve_config(a, spec)?;
    let name = a.algo.name();
    let bar = train_bar(name, cfg.train_steps + cfg.finetune_steps)?;
    let model = train_dt(&cfg, ds, &a.out, a.resume, device, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(50) || p.step == p.total {
            let phase = if p.finetuning { " fine-tuning" } else { "" };
            bar.set_message(format!("{}{phase} action loss {:.4}", spec.id, p.loss));
        }
    })
    .with_context(|| format!("--out {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "{} {name} ({:?} preset, seed {}): {} steps ({} + {} fine-tuning) in {}",
        spec.id,
        cfg.preset,
        cfg.seed,
        model.step(),
        cfg.train_steps,
        cfg.finetune_steps,
        a.out.display()
    );
    Ok(())
}

fn bc(
    a: &TrainArgs,
    spec: &EnvSpec,
    ds: &Dataset,
    use_contact_forces: Option<bool>,
    device: tch::Device,
) -> Result<()> {
    let cfg: BcConfig = resolve_config(a, spec)?;
    let meta = PolicyMeta {
        env: spec.id.clone(),
        use_contact_forces,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        hidden: cfg.hidden.clone(),
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        step: 0,
        seed: cfg.seed,
        eval_return: None,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let bar = train_bar("BC", cfg.train_steps)?;
    let model = train_bc(&cfg, meta, ds, &a.out, a.resume, device, &mut |p| {
        bar.set_position(p.step as u64);
        if p.step.is_multiple_of(200) || p.step == p.total {
            bar.set_message(format!("{} action loss {:.4}", spec.id, p.loss));
        }
    })
    .with_context(|| format!("--out {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "{} BC ({:?} preset, seed {}): {} steps; policy {}",
        spec.id,
        cfg.preset,
        cfg.seed,
        model.step(),
        a.out.join(d3d_nn::bc::POLICY_FILE).display()
    );
    Ok(())
}
