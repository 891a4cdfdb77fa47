//! RLRD through the CLI in seconds: train-online under frame drops writes its run folder
//! (config with the delays, metrics, checkpoints with evaluated returns, policies), refuses to
//! overwrite a run, resumes from the last checkpoint, and `d3d eval --run` runs its last policy
//! under drops; bad settings (a negative delay in the config file, a drop rate of 1) are one
//! line and exit 2.

mod common;
use common::*;

fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .expect("read")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

/// A small DC/AC for tests.
const SMALL: &str = "[rlrd]\nhidden = [32, 32]\nbatch_size = 16\n";

#[test]
fn train_resume_and_eval_under_drops() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, SMALL).expect("write");
    let base = [
        "train-online",
        "rlrd",
        "--env",
        "Hopper-v4",
        "--seed",
        "2",
        "--drop-rate",
        "0.5",
        "--config",
        s(&cfg),
        "--start-steps",
        "200",
        "--eval-interval",
        "300",
        "--eval-episodes",
        "2",
        "--checkpoint-interval",
        "300",
        "--out",
        s(&run),
    ];
    ok(&d3d(&[&base[..], &["--steps", "600"]].concat()));
    for f in [
        "config.toml",
        "metrics.jsonl",
        "checkpoints.jsonl",
        "policy_0000600.safetensors",
        "state/state.json",
        "state/nets.safetensors",
        "state/optim.safetensors",
        "state/replay.safetensors",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let config = std::fs::read_to_string(run.join("config.toml")).expect("config");
    assert!(config.contains("algo = \"rlrd\""), "{config}");
    // the paper's protocol: drops at 0.5, observation delays capped at 7
    assert!(config.contains("drop_rate = 0.5"), "{config}");
    assert!(config.contains("max_obs_delay = 7"), "{config}");
    let m = lines(&run.join("metrics.jsonl"));
    assert_eq!(m.len(), 2);
    // 600 steps, updates from step 201 on
    assert_eq!(m[1]["train/updates"], 400);
    assert!(m[1]["train/critic_loss"]
        .as_f64()
        .is_some_and(f64::is_finite));

    let again = d3d(&[&base[..], &["--steps", "600"]].concat());
    fails(&again, "--resume");

    ok(&d3d(&[&base[..], &["--steps", "900", "--resume"]].concat()));
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(
        ck.iter().map(|c| c["step"].as_u64()).collect::<Vec<_>>(),
        [Some(300), Some(600), Some(900)]
    );
    let m = lines(&run.join("metrics.jsonl"));
    assert_eq!(m[2]["train/updates"], 700);
    // a resumed run keeps its delays: another drop rate is refused
    let other = d3d(&[
        "train-online",
        "rlrd",
        "--env",
        "Hopper-v4",
        "--seed",
        "2",
        "--drop-rate",
        "0.2",
        "--steps",
        "1200",
        "--out",
        s(&run),
        "--resume",
    ]);
    fails(&other, "different run");

    let json = dir.path().join("eval.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&run),
        "--episodes",
        "2",
        "--drop-rates",
        "0,0.6",
        "--json",
        s(&json),
    ]));
    let v = read_json(&json);
    assert_eq!(v["env"], "Hopper-v4");
    assert_eq!(v["algo"], "rlrd");
    let r = v["results"].as_array().expect("results");
    assert_eq!(r.len(), 2);
    assert!(r[1]["return_mean"].as_f64().is_some_and(f64::is_finite));

    // planner options do not apply; a run is not trained by `d3d train`
    fails(
        &d3d(&["eval", "--run", s(&run), "--target-return", "0.9"]),
        "RLRD",
    );
}

#[test]
fn bad_settings_are_one_line() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[delays]\nmax_obs_delay = -1\n").expect("write");
    let base = [
        "train-online",
        "rlrd",
        "--env",
        "Hopper-v4",
        "--steps",
        "10",
    ];
    fails(
        &d3d(&[&base[..], &["--config", s(&bad), "--out", s(&run)]].concat()),
        "bad.toml",
    );
    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, "[rlrd]\nbatch = 3\n").expect("write");
    fails(
        &d3d(&[&base[..], &["--config", s(&typo), "--out", s(&run)]].concat()),
        "batch",
    );
    fails(
        &d3d(&[&base[..], &["--drop-rate", "1", "--out", s(&run)]].concat()),
        "--drop-rate 1",
    );
    fails(
        &d3d(&[&base[..], &["--max-obs-delay=-2", "--out", s(&run)]].concat()),
        "--max-obs-delay",
    );
    fails(
        &d3d(&[&base[..], &["--max-obs-delay", "500", "--out", s(&run)]].concat()),
        "--max-obs-delay 500",
    );
    let far = dir.path().join("far.toml");
    std::fs::write(&far, "[delays]\nmax_act_delay = 100\n").expect("write");
    fails(
        &d3d(&[&base[..], &["--config", s(&far), "--out", s(&run)]].concat()),
        "far.toml: delays.max_act_delay = 100",
    );
    assert!(!run.join("config.toml").exists());
    let with_preset = [&base[..], &["--preset", "tiny", "--config", s(&typo)]].concat();
    fails(
        &d3d(&[&with_preset[..], &["--out", s(&run)]].concat()),
        "--config",
    );
}

#[test]
fn presets_set_a_new_run_and_flags_override_them() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    ok(&d3d(&[
        "train-online",
        "rlrd",
        "--env",
        "Hopper-v4",
        "--preset",
        "tiny",
        "--drop-rate",
        "0.3",
        "--eval-episodes",
        "1",
        "--out",
        s(&run),
    ]));
    let config = std::fs::read_to_string(run.join("config.toml")).expect("config");
    for want in [
        "steps = 600",
        "hidden = [32, 32]",
        "batch_size = 16",
        "eval_interval = 300",
        "eval_episodes = 1",
        "max_obs_delay = 7",
        "drop_rate = 0.3",
    ] {
        assert!(config.contains(want), "{want} in {config}");
    }
    assert_eq!(lines(&run.join("checkpoints.jsonl")).len(), 2);
}
