//! `d3d sweep --config sweeps/NAME.toml`: the paper's experiment grid (tasks × datasets ×
//! algorithms × training seeds, each evaluated under frame drops at a list of drop rates), run
//! by d3d-sweep: resumable, parallel cells, a table, a JSON aggregate and figures per task and
//! dataset; locally, or as a Slurm job array (`--runner slurm`). The sweep file's format is
//! d3d-sweep's module doc and docs/guide.md.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use d3d_core::stop::StopSignal;
use d3d_sweep::slurm::SlurmOptions;
use d3d_sweep::{RunnerKind, SweepOptions};

#[derive(Clone, Copy, ValueEnum)]
enum Runner {
    /// Child processes of this command, `--jobs` at once.
    Local,
    /// One Slurm job array of the cells not done yet (`sbatch`), then return.
    Slurm,
}

#[derive(Args)]
pub struct SweepArgs {
    /// The sweep file (TOML: tasks, datasets, algos, seeds, drop rates; see sweeps/*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Print every cell with its status (done / partial / to do) and the estimated time; run
    /// nothing. With --runner slurm: print the job-array script; submit nothing.
    #[arg(long)]
    dry_run: bool,
    /// Write results.md, results.json and the figures from the cells done so far; run
    /// nothing (a grid that takes several sessions, or a sweep that was killed).
    #[arg(long, conflicts_with_all = ["dry_run", "status", "cell"])]
    report: bool,
    /// Cells at once (default: the sweep file's `jobs`, else the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Who runs the cells.
    #[arg(long, value_enum, default_value = "local")]
    runner: Runner,
    /// Each cell as done, running, pending, failed, partial or to do (from the results on
    /// disk, and from squeue/sacct for cells submitted to Slurm); run nothing.
    #[arg(long, conflicts_with_all = ["dry_run", "cell"])]
    status: bool,
    /// Run this one cell (a name `--dry-run` lists) in the foreground: what each Slurm array
    /// task runs.
    #[arg(long, conflicts_with = "dry_run")]
    cell: Option<String>,
    /// Slurm: partition (over the sweep file's `[slurm]` keys, as the flags below).
    #[arg(long)]
    partition: Option<String>,
    /// Slurm: time limit per array task (`HH:MM:SS`, `D-HH`, ...).
    #[arg(long)]
    time: Option<String>,
    /// Slurm: CPUs per array task (default 1).
    #[arg(long)]
    cpus_per_task: Option<u32>,
    /// Slurm: memory per array task (`4G`).
    #[arg(long)]
    mem: Option<String>,
    /// Slurm: GPUs per array task.
    #[arg(long)]
    gpus: Option<String>,
    /// Slurm: account to charge.
    #[arg(long)]
    account: Option<String>,
    /// Slurm: more sbatch flags, as one string (`--extra '--qos=low --exclude=n1'`).
    #[arg(long, allow_hyphen_values = true)]
    extra: Option<String>,
}

pub fn run(args: &SweepArgs) -> Result<()> {
    let slurm = SlurmOptions {
        partition: args.partition.clone(),
        time: args.time.clone(),
        cpus_per_task: args.cpus_per_task,
        mem: args.mem.clone(),
        gpus: args.gpus.clone(),
        account: args.account.clone(),
        extra: args.extra.clone(),
    };
    let runner = match args.runner {
        Runner::Local => RunnerKind::Local,
        Runner::Slurm => RunnerKind::Slurm,
    };
    anyhow::ensure!(
        runner == RunnerKind::Slurm || slurm == SlurmOptions::default(),
        "--partition, --time, --cpus-per-task, --mem, --gpus, --account and --extra go with \
         --runner slurm"
    );
    // only a sweep that runs cells here stops them on a signal; the others end at once on one
    let runs_here = !(args.dry_run || args.report || args.status)
        && (runner == RunnerKind::Local || args.cell.is_some());
    let stop = if runs_here {
        StopSignal::install().context("cannot install the signal handlers")?
    } else {
        StopSignal::new()
    };
    d3d_sweep::run(&SweepOptions {
        config: args.config.clone(),
        dry_run: args.dry_run,
        report: args.report,
        jobs: args.jobs,
        runner,
        slurm,
        cell: args.cell.clone(),
        status: args.status,
        stop,
    })
}
