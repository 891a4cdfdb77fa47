//! `d3d dataset info PATH [--env ID] [--json]`: format, size, episode-return statistics and,
//! with `--env`, the D4RL normalized score of the mean episode return (reference-facts.md).
//! Reads D4RL HDF5 files and Minari dataset folders unchanged.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use d3d_mujoco::EnvOptions;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Summarise a dataset: transitions, episodes, dims, episode returns, normalized score.
    Info(InfoArgs),
}

#[derive(Args)]
pub struct InfoArgs {
    /// A D4RL-layout HDF5 file, or a Minari dataset folder (or its data/main_data.hdf5).
    path: PathBuf,
    /// Gymnasium ID the data was collected on: checks the dims and adds `normalized_score`.
    #[arg(long)]
    env: Option<String>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: &DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Info(a) => info(a),
    }
}

/// Checks the dataset's dims against the env's (Ant: either observation layout).
fn check_dims(env: &str, path: &str, obs_dim: usize, act_dim: usize) -> Result<()> {
    let default = EnvOptions::default();
    let fits = d3d_mujoco::options_for_dims(env, &default, obs_dim, act_dim).context("--env")?;
    if fits.is_none() {
        let (o, a) = d3d_mujoco::dims(env, &default).context("--env")?;
        bail!(
            "dataset {path}: obs/act dims {obs_dim}/{act_dim} do not match --env {env} ({o}/{a})"
        );
    }
    Ok(())
}

fn info(args: &InfoArgs) -> Result<()> {
    let info = d3d_data::info(&args.path, args.env.as_deref())?;
    if let Some(env) = &args.env {
        check_dims(
            env,
            &args.path.display().to_string(),
            info.stats.obs_dim,
            info.stats.act_dim,
        )?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&info)?);
        return Ok(());
    }
    println!("dataset      {}", args.path.display());
    println!("format       {}", info.format);
    println!("transitions  {}", info.stats.transitions);
    println!("episodes     {}", info.stats.episodes);
    println!("obs/act dim  {}/{}", info.stats.obs_dim, info.stats.act_dim);
    println!(
        "return       {:.2} ± {:.2} (min {:.2}, max {:.2})",
        info.stats.return_mean, info.stats.return_std, info.stats.return_min, info.stats.return_max
    );
    if let Some(s) = info.normalized_score {
        println!("normalized   {s:.2} (D4RL score of the mean return)");
    }
    if let Some(r) = info.success_rate {
        println!(
            "success      {:.1}% of episodes (success on > 25 steps, pen 20)",
            100.0 * r
        );
    }
    Ok(())
}
