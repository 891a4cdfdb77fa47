//! TD3 through the CLI in seconds: train-online writes its run folder (config, metrics,
//! checkpoints with evaluated returns, policies), refuses to overwrite a run, resumes from the
//! last checkpoint after a stop, and `d3d eval` runs a saved policy under drops.

use std::process::{Command, Output};

fn d3d(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(args)
        .output()
        .expect("run d3d")
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .expect("read")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

#[test]
fn train_resume_and_eval() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("path");
    let base = [
        "train-online",
        "td3",
        "--env",
        "Hopper-v4",
        "--seed",
        "3",
        "--start-steps",
        "600",
        "--eval-interval",
        "400",
        "--eval-episodes",
        "2",
        "--checkpoint-interval",
        "400",
        "--out",
        run_s,
    ];
    ok(&d3d(&[&base[..], &["--steps", "800"]].concat()));
    for f in [
        "config.toml",
        "metrics.jsonl",
        "checkpoints.jsonl",
        "state/state.json",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(
        ck.iter().map(|c| c["step"].as_u64()).collect::<Vec<_>>(),
        [Some(400), Some(800)]
    );
    assert!(ck[1]["eval_return_mean"].is_f64());
    assert!(run.join("policy_0000800.safetensors").is_file());
    assert!(run.join("policy_0000800.json").is_file());

    // a second start without --resume must not touch the run
    let again = d3d(&[&base[..], &["--steps", "800"]].concat());
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));

    // resume to 1200 steps: one more checkpoint, metrics continue from 800
    ok(&d3d(&[&base[..], &["--steps", "1200", "--resume"]].concat()));
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(ck.len(), 3);
    assert_eq!(ck[2]["step"], 1200);
    let m = lines(&run.join("metrics.jsonl"));
    let steps: Vec<u64> = m.iter().filter_map(|l| l["step"].as_u64()).collect();
    assert_eq!(steps, [400, 800, 1200]);

    // a run of another env or seed in the same folder is refused
    let other = d3d(&[
        "train-online",
        "td3",
        "--env",
        "Hopper-v4",
        "--seed",
        "4",
        "--steps",
        "1600",
        "--out",
        run_s,
        "--resume",
    ]);
    assert_eq!(other.status.code(), Some(2));

    let policy = run.join("policy_0001200.safetensors");
    let json = dir.path().join("eval.json");
    ok(&d3d(&[
        "eval",
        "--policy",
        policy.to_str().expect("path"),
        "--episodes",
        "2",
        "--drop-rates",
        "0,0.6",
        "--json",
        json.to_str().expect("path"),
    ]));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("read")).expect("json");
    assert_eq!(v["env"], "Hopper-v4");
    assert_eq!(v["algo"], "td3");
    let r = v["results"].as_array().expect("results");
    assert_eq!(r.len(), 2);
    assert_eq!(r[1]["estimation"], "hold");
    assert!(r[1]["substitution_mae"].as_f64().is_some_and(|m| m > 0.0));
    assert!(r[0]["substitution_mae"].is_null());

    // a policy for another env is refused
    let bad = d3d(&[
        "eval",
        "--policy",
        policy.to_str().expect("path"),
        "--env",
        "Walker2d-v4",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    let missing = d3d(&["eval", "--policy", "nope.safetensors"]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nope"));
}

#[test]
fn resume_without_replay_buffer_refills_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("path");
    let base = [
        "train-online",
        "td3",
        "--env",
        "Hopper-v4",
        "--seed",
        "1",
        "--start-steps",
        "300",
        "--eval-interval",
        "300",
        "--eval-episodes",
        "1",
        "--checkpoint-interval",
        "300",
        "--out",
        run_s,
    ];
    ok(&d3d(&[&base[..], &["--steps", "600"]].concat()));
    std::fs::remove_file(run.join("state/replay.safetensors")).expect("rm replay");
    ok(&d3d(&[&base[..], &["--steps", "900", "--resume"]].concat()));
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(
        ck.last().map(|c| c["step"].clone()),
        Some(serde_json::json!(900))
    );
}
