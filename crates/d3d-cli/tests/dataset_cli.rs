//! `d3d dataset info` end to end: the JSON keys and values on a D4RL-layout file, the
//! normalized score with `--env`, and bad input (missing, truncated, garbage, missing key,
//! different lengths, NaN, dims that do not fit the env) as one stderr line with exit code 2.

use std::path::Path;
use std::process::{Command, Output};

use d3d_core::Dataset;

fn d3d(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(args)
        .output()
        .expect("run d3d")
}

fn assert_bad_input(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "exit code; stderr: {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line on stderr: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "stderr should contain `{n}`: {err}");
    }
}

/// Two Hopper-shaped episodes (obs 11, act 3): 3 steps ending in a terminal, then 2 steps
/// cut off by the end of the file (kept, marked truncated). Returns 6 and 9.
fn hopper_like() -> Dataset {
    let n = 5;
    let obs: Vec<f32> = (0..n * 11).map(|i| i as f32 * 0.01).collect();
    let act = vec![0.1f32; n * 3];
    let rewards = vec![1.0, 2.0, 3.0, 4.0, 5.0];
    let terminals = vec![false, false, true, false, false];
    let timeouts = vec![false; n];
    Dataset::new(11, 3, obs, act, rewards, terminals, timeouts).expect("dataset")
}

#[test]
fn info_json_has_the_documented_keys() {
    let dir = tempfile::tempdir().expect("tmp");
    let f = dir.path().join("hopper.hdf5");
    d3d_data::write_d4rl(&f, &hopper_like()).expect("write");
    let f = f.to_str().expect("path");
    let out = d3d(&["dataset", "info", f, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let keys: Vec<&str> = v
        .as_object()
        .expect("object")
        .keys()
        .map(String::as_str)
        .collect();
    let mut want = vec![
        "format",
        "transitions",
        "episodes",
        "obs_dim",
        "act_dim",
        "return_mean",
        "return_std",
        "return_min",
        "return_max",
    ];
    want.sort_unstable();
    let mut keys_sorted = keys.clone();
    keys_sorted.sort_unstable();
    assert_eq!(keys_sorted, want);
    assert_eq!(v["format"], "d4rl");
    assert_eq!(v["transitions"], 5);
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["return_mean"], 7.5);
    assert_eq!(v["return_std"], 1.5);
    assert_eq!(v["return_min"], 6.0);
    assert_eq!(v["return_max"], 9.0);

    let out = d3d(&["dataset", "info", f, "--env", "Hopper-v4", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let want = 100.0 * (7.5 + 20.272305) / (3234.3 + 20.272305);
    let got = v["normalized_score"].as_f64().expect("normalized_score");
    assert!((got - want).abs() < 1e-9, "{got} vs {want}");

    // the text form works too
    assert!(d3d(&["dataset", "info", f]).status.success());
    // a dataset that does not fit the env
    assert_bad_input(
        &d3d(&["dataset", "info", f, "--env", "Walker2d-v4"]),
        &["hopper.hdf5", "Walker2d-v4", "11/3"],
    );
    assert_bad_input(
        &d3d(&["dataset", "info", f, "--env", "Nope-v1"]),
        &["Nope-v1"],
    );
}

fn put_f32(g: &hdf5::File, name: &str, shape: &[usize], data: &[f32]) {
    g.new_dataset::<f32>()
        .shape(shape)
        .create(name)
        .expect("create")
        .write_raw(data)
        .expect("write");
}

/// A D4RL file by hand: `n_obs` observation rows, `n` of everything else, rewards as given,
/// optionally without timeouts.
fn hand_made(path: &Path, n_obs: usize, rewards: &[f32], with_timeouts: bool) {
    let n = rewards.len();
    let f = hdf5::File::create(path).expect("create");
    put_f32(&f, "observations", &[n_obs, 2], &vec![0.0; n_obs * 2]);
    put_f32(&f, "actions", &[n, 1], &vec![0.0; n]);
    put_f32(&f, "rewards", &[n], rewards);
    put_f32(&f, "terminals", &[n], &vec![0.0; n]);
    if with_timeouts {
        put_f32(&f, "timeouts", &[n], &vec![0.0; n]);
    }
}

#[test]
fn info_bad_input() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = |name: &str| dir.path().join(name);
    let s = |path: &Path| path.to_str().expect("path").to_string();

    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("missing.hdf5"))]),
        &["missing.hdf5"],
    );

    std::fs::write(p("garbage.hdf5"), b"this is not an HDF5 file at all").expect("write");
    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("garbage.hdf5"))]),
        &["garbage.hdf5"],
    );

    d3d_data::write_d4rl(p("good.hdf5"), &hopper_like()).expect("write");
    let bytes = std::fs::read(p("good.hdf5")).expect("read");
    std::fs::write(p("truncated.hdf5"), &bytes[..bytes.len() / 2]).expect("write");
    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("truncated.hdf5"))]),
        &["truncated.hdf5"],
    );

    hand_made(&p("nokey.hdf5"), 3, &[1.0, 2.0, 3.0], false);
    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("nokey.hdf5"))]),
        &["nokey.hdf5", "timeouts"],
    );

    hand_made(&p("lengths.hdf5"), 4, &[1.0, 2.0, 3.0], true);
    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("lengths.hdf5"))]),
        &["lengths.hdf5", "observations"],
    );

    hand_made(&p("nan.hdf5"), 3, &[1.0, f32::NAN, 3.0], true);
    assert_bad_input(
        &d3d(&["dataset", "info", &s(&p("nan.hdf5"))]),
        &["nan.hdf5", "rewards"],
    );
}
