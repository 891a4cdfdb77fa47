//! `d3d`: decision-making under random frame dropping (the D3D paper,
//! ../shared/papers/d3d-paper.txt). This binary is the user's entry point: it replays states
//! against the simulator, rolls agents out under the RDMDP frame-drop protocol (eq. 1-2),
//! inspects offline datasets and benchmarks the environments.
//!
//! Errors: every failure ends in one line on stderr (`d3d: error: ...`) naming the file or flag
//! and the problem, with exit code 2 (clap's usage errors also exit 2).

mod bench;
mod collect;
mod dataset;
mod eval;
mod plot;
mod replay;
mod sweep;
mod train;
mod train_online;

use std::ops::ControlFlow;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use d3d_core::stop::{exit_code, Interrupted, StopSignal};

/// d3d: decision-making under random frame dropping (RDMDP), after the D3D paper.
///
/// Environments are named by their Gymnasium IDs (Hopper-v4, Walker2d-v4, HalfCheetah-v4,
/// Ant-v4, their v5 versions, AdroitHandDoor/Pen/Relocate/Hammer-v1) and behave as Gymnasium's;
/// AdroitHand*-v2 are the -v1 tasks with D4RL's reward (the reach term's sign fixed).
#[derive(Parser)]
#[command(name = "d3d", version, about, long_about = None, propagate_version = true)]
#[command(after_help = "Examples:\n  \
    d3d envs\n  \
    d3d eval --env Hopper-v4 --policy expert --drop-rates 0,0.4,0.8 --episodes 10\n  \
    d3d replay --env Hopper-v4 --input state.json\n  \
    d3d dataset info hopper-medium-v2.hdf5 --env Hopper-v4 --json\n  \
    d3d bench env")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the environments with their observation/action dims and time limits.
    Envs(eval::EnvsArgs),
    /// Set a state as Gymnasium's set_state does, step actions, print JSON lines (parity checks).
    Replay(replay::ReplayArgs),
    /// Evaluate a policy under frame drops: returns, normalized scores, drop statistics.
    Eval(eval::EvalArgs),
    /// Make a D4RL-layout dataset by rolling a policy out (expert, medium, random, a file).
    Collect(collect::CollectArgs),
    /// Figures: normalized score vs drop rate per method, with 95% CI bands (PNG or SVG).
    Plot(plot::PlotArgs),
    /// Inspect offline datasets (D4RL HDF5 files, Minari dataset folders).
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Train an offline agent on a dataset (D3D: diffusion planner + inverse dynamics).
    Train(train::TrainArgs),
    /// Train an online agent (TD3: the paper's TD3 baseline and the data-collection policy;
    /// RLRD: the paper's delay-aware baseline).
    #[command(subcommand)]
    TrainOnline(train_online::TrainOnlineCommand),
    /// Benchmarks: env steps per second (`env`), D3D's training step and decision latency
    /// (`d3d`), the TD3, CQL and RLRD updates (`td3`, `cql`, `rlrd`).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run an experiment grid from a sweep file (tasks × datasets × algos × seeds under drops):
    /// resumable, parallel, with tables and figures.
    Sweep(sweep::SweepArgs),
}

fn main() -> ExitCode {
    // `d3d envs | head`: a reader that goes away ends the process quietly, as it ends other
    // Unix tools, instead of `println!`'s panic on EPIPE (Rust ignores SIGPIPE by default).
    #[cfg(unix)]
    // SAFETY: restoring a signal's default disposition, before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version
        Err(e) if !e.use_stderr() => {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            eprintln!(
                "d3d: {} (see --help)",
                clap_one_line(&e.render().to_string())
            );
            return ExitCode::from(2);
        }
    };
    let result = match cli.command {
        Command::Envs(a) => eval::envs(&a),
        Command::Replay(a) => replay::run(&a),
        Command::Eval(a) => eval::run(&a),
        Command::Collect(a) => collect::run(&a),
        Command::Dataset(c) => dataset::run(&c),
        Command::Plot(a) => plot::run(&a),
        Command::Train(a) => train::run(&a),
        Command::TrainOnline(c) => train_online::run(&c),
        Command::Bench(c) => bench::run(&c),
        Command::Sweep(a) => sweep::run(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => match e.downcast_ref::<Interrupted>() {
            Some(i) => {
                eprintln!("d3d: {}", d3d_sweep::one_line(&e));
                ExitCode::from(exit_code(i.signal))
            }
            None => {
                eprintln!("d3d: error: {}", d3d_sweep::one_line(&e));
                ExitCode::from(2)
            }
        },
    }
}

/// A training callback's answer: stop once a signal asked to.
pub(crate) fn stop_flow(stop: &StopSignal) -> ControlFlow<()> {
    match stop.requested() {
        Some(_) => ControlFlow::Break(()),
        None => ControlFlow::Continue(()),
    }
}

/// A training error as [`Interrupted`] (exit code 128 + the signal) where a signal stopped
/// the run, else as it is.
pub(crate) fn interrupted_or(e: impl Into<anyhow::Error>, stop: &StopSignal) -> anyhow::Error {
    let e: anyhow::Error = e.into();
    let stopped = e.chain().any(|c| {
        c.downcast_ref::<d3d_algos::AlgoError>()
            .is_some_and(|a| a.is_interrupted())
            || matches!(
                c.downcast_ref::<d3d_nn::training::TrainError>(),
                Some(d3d_nn::training::TrainError::Interrupted { .. })
            )
    });
    match stop.requested() {
        Some(signal) if stopped => Interrupted {
            signal,
            message: d3d_sweep::one_line(&e),
        }
        .into(),
        _ => e,
    }
}

/// A clap error's message on one line: its first paragraph (the message and the arguments it
/// names), without the usage and the hint below it.
fn clap_one_line(text: &str) -> String {
    let para: Vec<&str> = text
        .trim()
        .lines()
        .take_while(|l| !l.trim().is_empty())
        .collect();
    para.join(" ")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}
