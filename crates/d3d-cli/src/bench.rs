//! `d3d bench env`: environment steps per second, single env on 1 thread and N envs stepped
//! together on a rayon pool of N threads (the vectorized form batched evaluation uses), with
//! uniform random actions and a reset at every episode end. `bench/gym_env_bench.py` measures
//! Gymnasium the same way for the ratio in the notes.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use d3d_core::{Env, VecEnv};
use d3d_mujoco::EnvOptions;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env steps/s of a task on each thread count (one env per thread).
    Env(EnvBenchArgs),
}

#[derive(Args)]
pub struct EnvBenchArgs {
    /// Gymnasium ID of the task.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Comma-separated thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Env steps per thread count (per env).
    #[arg(long, default_value_t = 50_000)]
    steps: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: &BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(a) => env_bench(a),
    }
}

#[derive(serde::Serialize)]
struct EnvBenchRow {
    threads: usize,
    envs: usize,
    steps: usize,
    seconds: f64,
    steps_per_sec: f64,
}

fn env_bench(args: &EnvBenchArgs) -> Result<()> {
    anyhow::ensure!(args.steps > 0, "--steps: must be at least 1");
    let mut rows = Vec::new();
    for &threads in &args.threads {
        anyhow::ensure!(threads > 0, "--threads: must be at least 1");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .context("--threads")?;
        let mut venv =
            d3d_mujoco::make_vec(&args.env, threads, &EnvOptions::default()).context("--env")?;
        let seeds: Vec<Option<u64>> = (0..threads as u64).map(Some).collect();
        let row = pool.install(|| -> Result<EnvBenchRow> {
            venv.reset(&seeds)?;
            let spec = venv.spec().clone();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let mut actions = vec![vec![0f32; spec.act_dim]; threads];
            let start = Instant::now();
            for _ in 0..args.steps {
                for a in actions.iter_mut() {
                    for (i, x) in a.iter_mut().enumerate() {
                        *x = rng.random_range(spec.action_low[i]..spec.action_high[i]);
                    }
                }
                let steps = venv.step(&actions, None)?;
                reset_finished(&mut venv, &steps)?;
            }
            let seconds = start.elapsed().as_secs_f64();
            let total = args.steps * threads;
            Ok(EnvBenchRow {
                threads,
                envs: threads,
                steps: total,
                seconds,
                steps_per_sec: total as f64 / seconds,
            })
        })?;
        rows.push(row);
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "env": args.env, "mujoco": "3.17.0", "results": rows })
        );
    } else {
        println!(
            "{} (MuJoCo 3.17.0, random actions, one env per thread)",
            args.env
        );
        println!(
            "{:>8} {:>12} {:>10} {:>14}",
            "threads", "env steps", "seconds", "steps/s"
        );
        for r in &rows {
            println!(
                "{:>8} {:>12} {:>10.2} {:>14.0}",
                r.threads, r.steps, r.seconds, r.steps_per_sec
            );
        }
    }
    Ok(())
}

fn reset_finished<E: Env>(venv: &mut VecEnv<E>, steps: &[Option<d3d_core::Step>]) -> Result<()> {
    for (env, st) in venv.envs_mut().iter_mut().zip(steps) {
        if st.as_ref().is_some_and(|s| s.terminated || s.truncated) {
            env.reset(None)?;
        }
    }
    Ok(())
}
