//! Stopping on a signal, through the CLI: `d3d train` on SIGINT (Ctrl-C) saves a checkpoint at
//! the step it stopped, exits 130 with one line saying so, and `--resume` goes on from there;
//! `d3d train-online` on SIGTERM does the same with exit 143; a sweep on SIGTERM stops its
//! running cell at a checkpoint, starts no other, logs it as stopped (not failed) and exits
//! 143. (A SIGINT the process inherited as ignored, a background job of a
//! non-interactive shell, stays ignored: the children here get the default one back.)

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::*;

/// `d3d args` in the background with SIGINT's default disposition, output captured.
fn spawn(args: &[&str]) -> Child {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_d3d"));
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // SAFETY: signal(2) is async-signal-safe; the closure runs in the child before exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    cmd.spawn().expect("start d3d")
}

/// Waits up to a minute for `ready`, failing if `child` ends first.
fn wait_for(child: &mut Child, what: &str, ready: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !ready() {
        assert!(
            child.try_wait().expect("wait").is_none(),
            "ended before {what}"
        );
        assert!(t0.elapsed() < Duration::from_secs(60), "no {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: i32) {
    let pid = libc::pid_t::try_from(child.id()).expect("pid");
    // SAFETY: kill(2) on our own unreaped child
    assert_eq!(unsafe { libc::kill(pid, sig) }, 0, "kill");
}

/// Waits (a minute at most) for `child` to end; its exit code and stderr.
fn finish(mut child: Child) -> (Option<i32>, String) {
    let t0 = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("still running a minute after the signal");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().expect("wait");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The step number after `at step ` in `text`.
fn step_in(text: &str) -> u64 {
    let rest = text.split("at step ").nth(1).expect("a step");
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    digits.parse().expect("a number")
}

fn state_step(run: &Path) -> u64 {
    read_json(&run.join("state.json"))["step"]
        .as_u64()
        .expect("step")
}

#[test]
fn train_stops_at_a_checkpoint_on_sigint_and_resumes() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 1500);
    let run = dir.path().join("run");
    let args = [
        "train",
        "--algo",
        "bc",
        "--env",
        "Hopper-v4",
        "--dataset",
        s(&data),
        "--out",
        s(&run),
        "--preset",
        "tiny",
        "--steps",
        "100000000",
    ];
    let mut child = spawn(&args);
    wait_for(&mut child, "a first checkpoint", || {
        run.join("state.json").is_file()
    });
    signal(&child, libc::SIGINT);
    let (code, err) = finish(child);
    assert_eq!(code, Some(130), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(
        err.contains("stopped by SIGINT")
            && err.contains(s(&run))
            && err.contains("checkpoint saved there"),
        "{err}"
    );
    let at = step_in(&err);
    assert_eq!(state_step(&run), at, "the checkpoint is not the stop's");
    assert_eq!(read_json(&run.join("policy.json"))["step"], at);
    // --resume goes on from it
    let more = (at + 20).to_string();
    let mut resume = args.to_vec();
    *resume.last_mut().expect("steps") = &more;
    resume.push("--resume");
    ok(&d3d(&resume));
    assert_eq!(state_step(&run), at + 20);
}

/// `d3d train-online ALGO` with `settings` (evaluations and policy files every 200 steps) on
/// SIGTERM: exit 143 with one line, the resume state saved at the stop's own step, the policy
/// files those of the evaluations; `--resume` goes on from the stop.
fn online_run_stops_with_a_checkpoint_of_its_step(algo: &str, settings: &[&str]) {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let args = |steps: &str| -> Vec<String> {
        let mut v: Vec<String> = ["train-online", algo, "--env", "Hopper-v4", "--steps", steps]
            .into_iter()
            .chain(settings.iter().copied())
            .chain(["--eval-interval", "200", "--checkpoint-interval", "200"])
            .chain(["--eval-episodes", "1", "--out", s(&run)])
            .map(String::from)
            .collect();
        if steps != "100000000" {
            v.push("--resume".into());
        }
        v
    };
    let first = args("100000000");
    let mut child = spawn(&first.iter().map(String::as_str).collect::<Vec<_>>());
    wait_for(&mut child, "a first checkpoint", || {
        run.join("checkpoints.jsonl").is_file()
    });
    signal(&child, libc::SIGTERM);
    let (code, err) = finish(child);
    assert_eq!(code, Some(143), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(
        err.contains("stopped by SIGTERM") && err.contains("checkpoint saved there"),
        "{err}"
    );
    let at = step_in(&err);
    assert_eq!(state_step(&run.join("state")), at, "{err}");
    let policies = std::fs::read_to_string(run.join("checkpoints.jsonl")).expect("records");
    let last = policies.lines().last().expect("a record");
    let last = serde_json::from_str::<serde_json::Value>(last).expect("json")["step"]
        .as_u64()
        .expect("a step");
    assert!(last.is_multiple_of(200) && last > 0 && at >= last, "{err}");
    let more = (at + 50).to_string();
    let resume = args(&more);
    ok(&d3d(&resume.iter().map(String::as_str).collect::<Vec<_>>()));
    assert_eq!(state_step(&run.join("state")), at + 50);
}

#[test]
fn td3_stops_on_sigterm_with_a_checkpoint_of_its_step() {
    online_run_stops_with_a_checkpoint_of_its_step("td3", &["--start-steps", "300"]);
}

#[test]
fn rlrd_stops_on_sigterm_with_a_checkpoint_of_its_step() {
    online_run_stops_with_a_checkpoint_of_its_step(
        "rlrd",
        &["--preset", "tiny", "--drop-rate", "0.4"],
    );
}

#[test]
fn a_sweep_stops_its_cell_at_a_checkpoint_on_sigterm() {
    let dir = tempfile::tempdir().expect("tmp");
    let data = random_hopper(dir.path(), 2000);
    let out = dir.path().join("out");
    let config = dir.path().join("sweep.toml");
    std::fs::write(
        &config,
        format!(
            "out = \"{}\"\ndrop_rates = [0]\nseeds = [0, 1]\nepisodes = 1\neval_seed = 0\n\
             jobs = 1\n[[tasks]]\nenv = \"Hopper-v4\"\ndatasets = {{ random = \"{}\" }}\n\
             [[algos]]\nlabel = \"BC\"\nalgo = \"bc\"\npreset = \"tiny\"\nsteps = 100000000\n",
            s(&out),
            s(&data)
        ),
    )
    .expect("write the sweep file");
    let seed0 = out.join("Hopper-v4/random/BC/seed0");
    let mut sweep = spawn(&["sweep", "--config", s(&config)]);
    wait_for(&mut sweep, "a first checkpoint", || {
        seed0.join("run/state.json").is_file()
    });
    signal(&sweep, libc::SIGTERM);
    let (code, err) = finish(sweep);
    assert_eq!(code, Some(143), "{err}");
    assert!(
        err.contains("stopped by SIGTERM")
            && err.contains("stopped at their checkpoints")
            && err.trim().lines().count() == 1,
        "{err}"
    );
    let text = std::fs::read_to_string(out.join("sweep.jsonl")).expect("sweep.jsonl");
    let events: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    let named = |event: &str| -> Vec<&serde_json::Value> {
        events.iter().filter(|e| e["event"] == event).collect()
    };
    assert!(named("failed").is_empty(), "{text}");
    let stopped = named("stopped");
    assert_eq!(stopped.len(), 1, "{text}");
    assert_eq!(stopped[0]["cell"], "Hopper-v4/random/BC/seed0");
    assert_eq!(stopped[0]["phase"], "train");
    assert_eq!(named("start").len(), 1, "seed 1 started: {text}");
    assert_eq!(named("end")[0]["stopped"], true, "{text}");
    // the trainer saved the step it stopped at, and said so in its log
    let log = std::fs::read_to_string(seed0.join("train.log")).expect("train.log");
    let last = log.trim().lines().last().expect("a line");
    assert!(last.contains("checkpoint saved there"), "{log}");
    assert_eq!(state_step(&seed0.join("run")), step_in(last));
    let dry = ok(&d3d(&["sweep", "--config", s(&config), "--dry-run"]));
    assert!(dry.contains("1 partial, 1 to do"), "{dry}");
}
