//! Helpers shared by the CLI tests: run the `d3d` binary, check its outcome.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::Path;
use std::process::{Command, Output};

/// Runs the `d3d` binary of this build with `args`.
pub fn d3d(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(args)
        .output()
        .expect("run d3d")
}

/// Asserts success (showing both streams otherwise); returns stdout.
pub fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts the bad-input contract: exit 2 and one stderr line containing `needle`.
pub fn fails(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(err.contains(needle), "`{needle}` not in: {err}");
}

pub fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A random-policy Hopper-v4 dataset of `n` transitions (seed 0) in `dir`.
pub fn random_hopper(dir: &Path, n: usize) -> std::path::PathBuf {
    let data = dir.join("hopper-random.hdf5");
    let n = n.to_string();
    ok(&d3d(&[
        "collect",
        "--env",
        "Hopper-v4",
        "--policy",
        "random",
        "--transitions",
        &n,
        "--seed",
        "0",
        "--out",
        s(&data),
    ]));
    data
}

/// `d3d train --algo ALGO --env Hopper-v4 --dataset DATA --out OUT` followed by `extra`.
pub fn train_hopper(algo: &str, data: &str, out: &str, extra: &[&str]) -> Output {
    let args = [
        "train",
        "--algo",
        algo,
        "--env",
        "Hopper-v4",
        "--dataset",
        data,
        "--out",
        out,
    ];
    d3d(&[&args[..], extra].concat())
}
