//! `d3d collect`: D4RL-layout datasets made by rolling a policy out; the flags to a
//! [`d3d_algos::collect::CollectSpec`], its dataset written atomically to `--out`.
//!
//! Same arrays on every x86-64 CPU, not only on one machine: `run` pins MKL's code path
//! ([`d3d_algos::runtime::pin_mkl_path`]) and records it as metadata/mkl_cbwr. Without it a
//! batched policy forward that differs in its last bit changes the rollouts from there on
//! (docs/notes/mkl-reproducibility.md); the pin costs no measurable time here.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use d3d_algos::collect::{CollectProgress, CollectSpec, MAX_ENVS};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args)]
pub struct CollectArgs {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// `expert`, `medium` (shipped TD3 policies of the env), `random`, `dapg` / `dapg-sample`
    /// (an Adroit task's DAPG expert, mean or sampled action; D4RL's expert data: sampled), or
    /// a policy file.
    #[arg(long, default_value = "expert")]
    policy: String,
    /// Comma-separated policies whose datasets are concatenated (e.g. `medium,expert` makes
    /// medium-expert); each contributes --transitions. A part `dataset:PATH` contributes an
    /// existing dataset's transitions instead, repeated (and cut) to --transitions (D4RL's
    /// Adroit `cloned`: a BC policy's rollouts and the demonstrations repeated). Overrides
    /// --policy.
    #[arg(long, value_delimiter = ',')]
    mix: Vec<String>,
    /// Transitions per policy.
    #[arg(long, default_value_t = 1_000_000)]
    transitions: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Gaussian action noise σ, as a fraction of the action half-range (clipped to the bounds).
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Ant: the contact-force observation (Ant-v4: 111 dims, as D4RL's ant).
    #[arg(long)]
    use_contact_forces: Option<bool>,
    /// Threads stepping the envs, also libtorch's intra-op threads (0: one per core). Use 1
    /// beside other busy jobs: the envs and the policy synchronise every step, and a thread
    /// that waits for a descheduled one idles. The arrays do not depend on it.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output HDF5 file (written atomically).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &CollectArgs) -> Result<()> {
    d3d_algos::runtime::pin_mkl_path();
    anyhow::ensure!(
        (1..=MAX_ENVS).contains(&args.envs),
        "--envs: must be 1 to {MAX_ENVS}"
    );
    let threads = match args.threads {
        0 => d3d_algos::runtime::cores(),
        n => n,
    };
    d3d_nn::set_threads(threads).context("--threads")?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("--threads")?
        .install(|| collect(args))
}

/// `--out` is checked before minutes of rollouts, not when they are written: a folder in the
/// way or one that cannot be made (or written to) is an error now; a missing folder is made.
fn check_out(out: &Path) -> Result<()> {
    let flag = || format!("--out {}", out.display());
    anyhow::ensure!(!out.is_dir(), "{}: is a folder, not a file path", flag());
    let dir = d3d_core::fsx::folder_of(out);
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the folder {}", flag(), dir.display()))?;
    d3d_core::fsx::temp_in(dir, ".d3d-collect.", ".probe")
        .with_context(|| format!("{}: cannot write in {}", flag(), dir.display()))?;
    Ok(())
}

/// A progress bar over the transitions kept, its message the part that runs.
struct Bar(ProgressBar);

impl CollectProgress for Bar {
    fn part(&mut self, what: &str) {
        self.0.set_message(what.to_string());
    }
    fn transitions(&mut self, n: usize) {
        self.0.inc(n as u64);
    }
}

fn collect(args: &CollectArgs) -> Result<()> {
    check_out(&args.out)?;
    let spec = CollectSpec {
        env: args.env.clone(),
        parts: if args.mix.is_empty() {
            vec![args.policy.clone()]
        } else {
            args.mix.clone()
        },
        transitions: args.transitions,
        seed: args.seed,
        noise: args.noise,
        envs: args.envs,
        use_contact_forces: args.use_contact_forces,
    };
    let bar = ProgressBar::new((spec.parts.len() * args.transitions) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} collect {msg} [{bar:30}] {human_pos}/{human_len} transitions, {per_sec}, ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let mut bar = Bar(bar);
    let ds = d3d_algos::collect::collect(&spec, &mut bar)?;
    bar.0.finish_and_clear();
    d3d_data::write_d4rl(&args.out, &ds)
        .with_context(|| format!("--out {}", args.out.display()))?;
    let s = ds.stats();
    println!(
        "{}: {} transitions, {} episodes, return {:.1} ± {:.1} -> {}",
        args.env,
        s.transitions,
        s.episodes,
        s.return_mean,
        s.return_std,
        args.out.display()
    );
    Ok(())
}
