//! `d3d train --algo d3d|dt|defog|cql|bc`: flags to offline training through d3d-algos' registry
//! (each algorithm's config from a preset, a `--config` file or, on `--resume`, the run
//! itself), into a run folder (config.toml tagged with `algo`, metrics.jsonl, model and
//! optimizer state), with a progress bar. `d3d eval --run DIR` evaluates the folder.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use d3d_algos::registry::{ConfigChoice, TrainDrop, TrainJob};
use d3d_algos::Algo;
use d3d_core::stop::StopSignal;
use d3d_nn::Preset;
use indicatif::{ProgressBar, ProgressStyle};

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
    /// Train on the dataset masked as an agent under i.i.d. drops at this rate would have
    /// recorded it (dropped states replaced by the last received one, rewards held back and
    /// handed over summed, as in evaluation): the paper's protocol for the offline baselines.
    /// DT, CQL and BC; in [0, 1).
    #[arg(long)]
    train_drop_rate: Option<f64>,
    /// Seed of the --train-drop-rate pattern (episode k's drops come from (seed, k)).
    #[arg(long, default_value_t = 0, requires = "train_drop_rate")]
    train_drop_seed: u64,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
}

pub fn run(a: &TrainArgs) -> Result<()> {
    let device = d3d_algos::runtime::parse_device(&a.device)?;
    d3d_nn::set_threads(a.threads).context("--threads")?;
    let job = TrainJob {
        algo: a.algo,
        env: &a.env,
        dataset: &a.dataset,
        out: &a.out,
        resume: a.resume,
        config: ConfigChoice {
            preset: a.preset,
            file: a.config.as_deref(),
            steps: a.steps,
            seed: a.seed,
        },
        device,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        train_drop: a.train_drop_rate.map(|rate| TrainDrop {
            rate,
            seed: a.train_drop_seed,
        }),
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {} {{msg}} [{{bar:30}}] {{human_pos}}/{{human_len}} steps, \
             {{per_sec}}, ETA {{eta}}",
            a.algo.name()
        ))?
        .progress_chars("=> "),
    );
    let stop = StopSignal::install().context("cannot install the signal handlers")?;
    let result = d3d_algos::registry::train_job(
        &job,
        &mut |p| {
            bar.set_length(p.total as u64);
            bar.set_position(p.step as u64);
            if let Some(m) = &p.message {
                bar.set_message(m.clone());
            }
            crate::stop_flow(&stop)
        },
        &mut |w| bar.suspend(|| eprintln!("warning: {w}")),
    );
    bar.finish_and_clear();
    let summary = result.map_err(|e| crate::interrupted_or(e, &stop))?;
    println!("{}", summary.line);
    Ok(())
}
