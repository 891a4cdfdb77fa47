//! `d3d sweep --config sweeps/NAME.toml`: the paper's experiment grid (tasks × datasets ×
//! algorithms × training seeds, each evaluated under frame drops at a list of drop rates), run
//! by d3d-sweep: resumable, parallel cells, a table, a JSON aggregate and figures per task and
//! dataset. The sweep file's format is d3d-sweep's module doc and docs/guide.md.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use d3d_sweep::SweepOptions;

#[derive(Args)]
pub struct SweepArgs {
    /// The sweep file (TOML: tasks, datasets, algos, seeds, drop rates; see sweeps/*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Print every cell with its status (done / partial / to do) and the estimated time; run
    /// nothing.
    #[arg(long)]
    dry_run: bool,
    /// Write results.md, results.json and the figures from the cells done so far; run
    /// nothing (a grid that takes several sessions, or a sweep that was killed).
    #[arg(long, conflicts_with = "dry_run")]
    report: bool,
    /// Cells at once (default: the sweep file's `jobs`, else the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
}

pub fn run(args: &SweepArgs) -> Result<()> {
    d3d_sweep::run(&SweepOptions {
        config: args.config.clone(),
        dry_run: args.dry_run,
        report: args.report,
        jobs: args.jobs,
    })
}
