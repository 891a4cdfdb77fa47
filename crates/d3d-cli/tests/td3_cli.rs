//! TD3 through the CLI in seconds: train-online writes its run folder (config, metrics,
//! checkpoints with evaluated returns, policies), refuses to overwrite a run, resumes from the
//! last checkpoint after a stop, and `d3d eval` runs a saved policy under drops; `--save-replay`
//! writes every transition of a run as a D4RL dataset and refuses runs whose buffer lost some.

use std::process::Output;

mod common;
use common::*;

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
        "state/nets.safetensors",
        "state/optim.safetensors",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(
        ck.iter().map(|c| c["step"].as_u64()).collect::<Vec<_>>(),
        [Some(400), Some(800)]
    );
    assert!(ck[1]["eval_return_mean"].is_f64());
    // Hopper defines no success
    assert!(ck[1].get("eval_success_rate").is_none());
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
fn adroit_runs_log_their_success_rate() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    ok(&d3d(&[
        "train-online",
        "td3",
        "--env",
        "AdroitHandPen-v1",
        "--steps",
        "300",
        "--start-steps",
        "200",
        "--eval-interval",
        "150",
        "--eval-episodes",
        "3",
        "--checkpoint-interval",
        "300",
        "--out",
        run.to_str().expect("path"),
    ]));
    let rates: Vec<f64> = lines(&run.join("metrics.jsonl"))
        .iter()
        .map(|m| m["eval/success_rate"].as_f64().expect("eval/success_rate"))
        .collect();
    assert_eq!(rates.len(), 2);
    // three episodes: 0, 1/3, 2/3 or 1
    for r in &rates {
        assert!((r * 3.0 - (r * 3.0).round()).abs() < 1e-9 && (0.0..=1.0).contains(r));
    }
    let ck = lines(&run.join("checkpoints.jsonl"));
    assert_eq!(ck.len(), 1);
    assert_eq!(ck[0]["eval_success_rate"].as_f64(), Some(rates[1]));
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

/// The one stderr line of a failed run (exit 2).
fn failed(out: &Output) -> String {
    assert_eq!(out.status.code(), Some(2), "{:?}", out);
    let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn save_replay_writes_every_transition_in_order() {
    use d3d_core::MetaValue;
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("path");
    let file = |name: &str| dir.path().join(name);
    let base = [
        "train-online",
        "td3",
        "--env",
        "Hopper-v4",
        "--seed",
        "2",
        "--start-steps",
        "300",
        "--eval-interval",
        "600",
        "--eval-episodes",
        "1",
        "--checkpoint-interval",
        "600",
        "--out",
        run_s,
    ];
    let replay = file("replay.hdf5");
    let replay_s = replay.to_str().expect("path");
    // stopped at 600 and resumed with its buffer: the file still holds the whole run
    ok(&d3d(&[&base[..], &["--steps", "600"]].concat()));
    ok(&d3d(&[
        &base[..],
        &["--steps", "1200", "--resume", "--save-replay", replay_s],
    ]
    .concat()));
    let ds = d3d_data::read_d4rl(&replay).expect("read replay");
    assert_eq!(ds.len(), 1200);
    assert_eq!((ds.obs_dim, ds.act_dim), (11, 3));
    assert_eq!(ds.metadata["policy"], MetaValue::Str("td3-replay".into()));
    assert_eq!(ds.metadata["env"], MetaValue::Str("Hopper-v4".into()));
    assert_eq!(ds.metadata["seed"], MetaValue::Int(2));
    assert_eq!(ds.metadata["steps"], MetaValue::Int(1200));
    // early Hopper episodes fall over; each episode is one chain of observations
    assert!(ds.terminals.iter().any(|t| *t));
    let episodes = ds.episodes();
    assert!(episodes.len() > 2);
    let next = ds.next_observations.as_ref().expect("next_observations");
    let o = ds.obs_dim;
    for e in &episodes {
        assert!(e.len() <= 1000);
        for i in e.start..e.end - 1 {
            assert_eq!(
                next[i * o..(i + 1) * o],
                ds.observations[(i + 1) * o..(i + 2) * o]
            );
        }
    }
    // episodes start at a reset: near Hopper's initial state (noise ±0.005 around
    // qpos [0, 1.25, 0...], so obs[0] = height 1.25)
    for e in &episodes {
        let h = ds.observations[e.start * o];
        assert!(
            (h - 1.25).abs() < 0.01,
            "episode at {} starts at height {h}",
            e.start
        );
    }

    // a resume that finds the run already at --steps trains nothing and writes the same file
    let again = file("again.hdf5");
    ok(&d3d(&[
        &base[..],
        &["--steps", "1200", "--resume", "--save-replay"],
        &[again.to_str().expect("path")],
    ]
    .concat()));
    assert_eq!(d3d_data::read_d4rl(&again).expect("read again"), ds);

    // more steps than the buffer holds: refused before training
    let big = d3d(&[
        "train-online",
        "td3",
        "--env",
        "Hopper-v4",
        "--steps",
        "2000000",
        "--out",
        file("big").to_str().expect("path"),
        "--save-replay",
        file("big.hdf5").to_str().expect("path"),
    ]);
    assert!(failed(&big).contains("--save-replay"));
    assert!(!file("big").exists());

    // the buffer gone: refused before training, naming the flag and the run folder
    std::fs::remove_file(run.join("state/replay.safetensors")).expect("rm replay");
    let lost = file("lost.hdf5");
    let lost_s = lost.to_str().expect("path");
    let resumed = [&base[..], &["--steps", "1300", "--resume"]].concat();
    let err = failed(&d3d(&[&resumed[..], &["--save-replay", lost_s]].concat()));
    assert!(
        err.contains("--save-replay") && err.contains(run_s),
        "{err}"
    );
    assert!(!lost.exists());
    // resumed without it (the buffer refilled from step 1200): refused from then on
    ok(&d3d(&resumed));
    let err = failed(&d3d(&[&resumed[..], &["--save-replay", lost_s]].concat()));
    assert!(
        err.contains("resumed at step 1200") && err.contains(run_s),
        "{err}"
    );
    assert!(!lost.exists());
}

/// `d3d eval` pins MKL's code path (`MKL_CBWR=COMPATIBLE`) unless the caller chose one: a run
/// with it unset gives the returns of a run that sets it, and the JSON says which path ran. (On
/// the 2-core AMD EPYC VM the CPU's own path, `AUTO`, gives other returns for the shipped
/// Hopper expert: 3060.8 against 3054.0 over these 10 episodes, batched in one forward; with
/// 2 episodes both paths give the same. Not asserted, as on some CPU the two may agree.)
#[test]
fn eval_pins_the_mkl_path() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = |name: &str, cbwr: Option<&str>| {
        let out = dir.path().join(name);
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_d3d"));
        match cbwr {
            Some(v) => cmd.env("MKL_CBWR", v),
            None => cmd.env_remove("MKL_CBWR"),
        };
        let o = cmd
            .args(["eval", "--env", "Hopper-v4", "--policy", "expert"])
            .args(["--drop-rates", "0", "--episodes", "10", "--seed", "0"])
            .args(["--threads", "1", "--json", s(&out)])
            .output()
            .expect("run d3d");
        ok(&o);
        read_json(&out)
    };
    let (a, b, c) = (
        run("a.json", None),
        run("b.json", Some("COMPATIBLE")),
        run("c.json", Some("AUTO")),
    );
    assert_eq!(
        a["results"], b["results"],
        "MKL_CBWR unset runs as COMPATIBLE"
    );
    assert_eq!(a["mkl_cbwr"], "COMPATIBLE");
    assert_eq!(c["mkl_cbwr"], "AUTO");
}

/// A run folder of another algorithm is not overwritten: `train-online td3` and `train` refuse
/// it before writing anything, and `eval --run` of a TD3 folder evaluates its last policy.
#[test]
fn a_folder_of_another_algorithm_is_left_alone() {
    let dir = tempfile::tempdir().expect("tmp");
    let other = dir.path().join("d3d-run");
    std::fs::create_dir_all(&other).expect("mkdir");
    let config = "algo = \"d3d\"\nenv = \"Hopper-v4\"\n";
    std::fs::write(other.join("config.toml"), config).expect("write");
    let args = ["train-online", "td3", "--env", "Hopper-v4", "--steps", "20"];
    for resume in [false, true] {
        let mut a = args.to_vec();
        a.extend(["--out", s(&other)]);
        if resume {
            a.push("--resume");
        }
        fails(&d3d(&a), "holds a D3D run, not a TD3 run");
    }
    let data = random_hopper(dir.path(), 300);
    let train = [
        "train",
        "--algo",
        "bc",
        "--env",
        "Hopper-v4",
        "--preset",
        "tiny",
        "--dataset",
    ];
    let mut a = train.to_vec();
    a.extend([s(&data), "--out", s(&other), "--resume"]);
    fails(&d3d(&a), "holds a D3D run, not --algo BC");
    let left: Vec<_> = std::fs::read_dir(&other).expect("ls").flatten().collect();
    assert_eq!(left.len(), 1, "{left:?}");
    assert_eq!(
        std::fs::read_to_string(other.join("config.toml")).expect("read"),
        config
    );

    // a TD3 run folder: tagged `algo = "td3"`, evaluated through the registry
    let td3 = dir.path().join("td3");
    let mut a = args.to_vec();
    a.extend([
        "--out",
        s(&td3),
        "--start-steps",
        "10",
        "--eval-interval",
        "20",
        "--eval-episodes",
        "1",
        "--checkpoint-interval",
        "20",
    ]);
    ok(&d3d(&a));
    let cfg = std::fs::read_to_string(td3.join("config.toml")).expect("read");
    assert!(cfg.starts_with("algo = \"td3\"\n"), "{cfg}");
    let json = dir.path().join("td3.json");
    ok(&d3d(&[
        "eval",
        "--run",
        s(&td3),
        "--episodes",
        "1",
        "--drop-rates",
        "0",
        "--json",
        s(&json),
    ]));
    let r = read_json(&json);
    assert_eq!(r["algo"], "td3");
    assert!(r["policy"]
        .as_str()
        .is_some_and(|p| p.ends_with("policy_0000020.safetensors")));
}
