//! `d3d train --algo d3d`: offline training of D3D (paper §III-B, eq. (8); d3d-nn `d3d_train`)
//! on a D4RL-layout dataset into a run folder (config.toml, metrics.jsonl, model.safetensors +
//! EMA, optimizer state), with a progress bar and `--resume` after a stop. `d3d eval --run DIR`
//! evaluates the folder under frame drops.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_mujoco::EnvOptions;
use d3d_nn::d3d::{read_config, D3dConfig, Preset, CONFIG_FILE};
use d3d_nn::d3d_train::train_d3d;
use indicatif::{ProgressBar, ProgressStyle};

/// Offline algorithms `d3d train` knows.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum Algo {
    /// D3D: diffusion planner over states + inverse dynamics (the paper's method).
    D3d,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Algorithm to train.
    #[arg(long, value_enum)]
    algo: Algo,
    /// Gymnasium ID of the task (the dataset's obs/act dims must match it).
    #[arg(long)]
    env: String,
    /// Offline dataset: a D4RL HDF5 file or a Minari dataset folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Model size: `paper` (Table II), `cpu` (a CPU-sized model), `tiny` (tests). Default cpu;
    /// on --resume the run's own.
    #[arg(long, value_enum, conflicts_with = "config")]
    preset: Option<Preset>,
    /// A full D3D config (TOML, the layout of a run's config.toml: start from one and edit it)
    /// instead of a preset; its env must be --env. --steps and --seed override its values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training steps (the preset's by default; on --resume, raise it to train longer).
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
    match a.algo {
        Algo::D3d => d3d(a),
    }
}

fn d3d(a: &TrainArgs) -> Result<()> {
    let device = crate::train_online::parse_device(&a.device)?;
    d3d_nn::set_threads(a.threads);
    if let Some(s) = a.steps {
        anyhow::ensure!(s > 0, "--steps: must be at least 1");
    }
    let env = d3d_mujoco::make(&a.env, &EnvOptions::default()).context("--env")?;
    let spec = env.spec().clone();
    let (ds, _) = d3d_data::read_any(&a.dataset)
        .with_context(|| format!("--dataset {}", a.dataset.display()))?;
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
    let resuming = a.resume && a.out.join(CONFIG_FILE).is_file();
    anyhow::ensure!(
        !(resuming && a.config.is_some()),
        "--config: a resumed run keeps the config.toml in --out {}",
        a.out.display()
    );
    let cfg = if resuming {
        let mut cfg = read_config(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
        anyhow::ensure!(
            cfg.env == spec.id,
            "--out {}: the run is for {}, not {}",
            a.out.display(),
            cfg.env,
            spec.id
        );
        if let Some(p) = a.preset {
            anyhow::ensure!(
                p == cfg.preset,
                "--preset: the run in {} uses {:?}",
                a.out.display(),
                cfg.preset
            );
        }
        if let Some(s) = a.seed {
            anyhow::ensure!(
                s == cfg.seed,
                "--seed: the run in {} uses seed {}",
                a.out.display(),
                cfg.seed
            );
        }
        if let Some(s) = a.steps {
            cfg.train_steps = s;
        }
        cfg
    } else {
        let mut cfg = match &a.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("--config {}: cannot read", path.display()))?;
                let cfg: D3dConfig = toml::from_str(&text)
                    .with_context(|| format!("--config {}: not a D3D config", path.display()))?;
                anyhow::ensure!(
                    cfg.env == spec.id,
                    "--config {}: the config is for {}, not --env {}",
                    path.display(),
                    cfg.env,
                    spec.id
                );
                cfg.validate()
                    .with_context(|| format!("--config {}", path.display()))?;
                cfg
            }
            None => a.preset.unwrap_or(Preset::Cpu).config(&spec.id),
        };
        if let Some(s) = a.seed {
            cfg.seed = s;
        } else if a.config.is_none() {
            cfg.seed = 0;
        }
        if let Some(s) = a.steps {
            cfg.train_steps = s;
        }
        cfg
    };
    let bar = ProgressBar::new(cfg.train_steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} D3D {msg} [{bar:30}] {human_pos}/{human_len} steps, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let model = train_d3d(&cfg, &ds, &a.out, a.resume, device, &mut |p| {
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
