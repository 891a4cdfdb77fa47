//! Checkpoints commit as one step (d3d-nn `checkpoint::commit`): a run killed at any point of a
//! checkpoint's writing resumes into the uninterrupted run, from the new checkpoint when it had
//! committed and from the previous one when it had not; temp files a kill left are removed.

use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::Dataset;
use d3d_nn::checkpoint::{self, COMMITTED_DIR, STAGING_DIR};
use d3d_nn::d3d::{D3dConfig, Preset};
use d3d_nn::d3d_train::train_d3d;
use rand::{Rng, SeedableRng};
use tch::{Device, Tensor};

mod common;
use common::*;

/// Files of one D3D checkpoint.
const FILES: [&str; 4] = [
    "model.safetensors",
    "optim.safetensors",
    "model.json",
    "state.json",
];

fn dataset() -> Dataset {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let n = 200;
    let obs: Vec<f32> = (0..n * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
    let rew: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
    let tout: Vec<bool> = (0..n).map(|i| i % 50 == 49).collect();
    Dataset::new(3, 2, obs, act, rew, vec![false; n], tout).expect("dataset")
}

fn config(steps: usize) -> D3dConfig {
    D3dConfig {
        train_steps: steps,
        checkpoint_every: 10,
        ..Preset::Tiny.config("Toy-v0")
    }
}

fn train(dir: &Path, steps: usize, resume: bool) {
    tch::set_num_threads(1);
    train_d3d(
        &config(steps),
        &dataset(),
        dir,
        resume,
        Device::Cpu,
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("train");
}

fn weights(dir: &Path) -> Vec<(String, Tensor)> {
    let mut v = Tensor::read_safetensors(dir.join("model.safetensors")).expect("read");
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn assert_same_weights(a: &Path, b: &Path) {
    let (a, b) = (weights(a), weights(b));
    assert_eq!(a.len(), b.len());
    for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs from the uninterrupted run");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir") {
        let e = e.expect("entry");
        if e.file_type().expect("type").is_file() && e.file_name() != ".lock" {
            std::fs::copy(e.path(), to.join(e.file_name())).expect("copy");
        }
    }
}

#[test]
fn a_run_killed_during_a_checkpoint_resumes_into_the_uninterrupted_run() {
    let _g = setup();
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let full = root.join("full");
    train(&full, 30, false);
    // the checkpoints at steps 10 and 20, as a run leaves them
    let (at10, at20) = (root.join("at10"), root.join("at20"));
    train(&at10, 10, false);
    copy_dir(&at10, &at20);
    train(&at20, 20, true);
    for f in [STAGING_DIR, COMMITTED_DIR] {
        assert!(!at20.join(f).exists(), "{f} left after a commit");
    }

    // killed while moving the step-20 checkpoint in: two files moved, two still committed
    let moving = root.join("moving");
    copy_dir(&at10, &moving);
    std::fs::create_dir(moving.join(COMMITTED_DIR)).expect("mkdir");
    for (i, f) in FILES.iter().enumerate() {
        let to = if i < 2 {
            moving.join(f)
        } else {
            moving.join(COMMITTED_DIR).join(f)
        };
        std::fs::copy(at20.join(f), to).expect("copy");
    }
    // a reader sees the committed checkpoint whole
    assert_eq!(
        checkpoint::file(&moving, "state.json"),
        moving.join(COMMITTED_DIR).join("state.json")
    );
    assert_eq!(
        checkpoint::file(&moving, "model.safetensors"),
        moving.join("model.safetensors")
    );
    let loaded = d3d_nn::d3d::D3dModel::load(&moving, Device::Cpu, true).expect("load");
    assert_eq!(loaded.step(), 20);

    // killed before the commit: the step-20 files half written into the staging folder, and a
    // temp file of the kill
    let staged = root.join("staged");
    copy_dir(&at10, &staged);
    std::fs::create_dir(staged.join(STAGING_DIR)).expect("mkdir");
    std::fs::copy(
        at20.join("model.safetensors"),
        staged.join(STAGING_DIR).join("model.safetensors"),
    )
    .expect("copy");
    let stale = staged.join(format!("{}abc.tmp", d3d_core::fsx::TEMP_PREFIX));
    std::fs::write(&stale, b"half").expect("write");

    for dir in [&moving, &staged] {
        // the metrics of steps 11..=20 were logged before the checkpoint's writing began
        std::fs::copy(at20.join("metrics.jsonl"), dir.join("metrics.jsonl")).expect("copy");
        train(dir, 30, true);
        assert_same_weights(&full, dir);
        for f in [STAGING_DIR, COMMITTED_DIR] {
            assert!(!dir.join(f).exists(), "{f} left in {}", dir.display());
        }
        let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).expect("metrics");
        let full_metrics = std::fs::read_to_string(full.join("metrics.jsonl")).expect("metrics");
        let steps = |t: &str| -> Vec<String> {
            t.lines()
                .map(|l| {
                    let v: serde_json::Value = serde_json::from_str(l).expect("json");
                    v["step"].to_string()
                })
                .collect()
        };
        assert_eq!(steps(&metrics), steps(&full_metrics), "{}", dir.display());
    }
    assert!(!stale.exists(), "the stale temp file is still there");
}

#[test]
fn recover_keeps_what_is_not_its_own() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path();
    std::fs::write(dir.join("notes.tmp"), b"a user's file").expect("write");
    std::fs::create_dir(dir.join(format!("{}dir", d3d_core::fsx::TEMP_PREFIX))).expect("mkdir");
    std::fs::write(
        dir.join(format!("{}x.tmp", d3d_core::fsx::TEMP_PREFIX)),
        b"",
    )
    .expect("w");
    checkpoint::recover(dir).expect("recover");
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .expect("read_dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            format!("{}dir", d3d_core::fsx::TEMP_PREFIX),
            "notes.tmp".into()
        ]
    );
}

/// A run its progress callback stops between checkpoints (a signal, in the CLI) saves one
/// where it stopped, and resuming it repeats the uninterrupted run.
#[test]
fn a_run_stopped_between_checkpoints_resumes_into_the_uninterrupted_run() {
    let _g = setup();
    let tmp = tempfile::tempdir().expect("tmp");
    let (full, cut) = (tmp.path().join("full"), tmp.path().join("cut"));
    train(&full, 30, false);
    let stopped = train_d3d(
        &config(30),
        &dataset(),
        &cut,
        false,
        Device::Cpu,
        &mut stop_after(15, |p: &d3d_nn::d3d_train::TrainProgress| p.step),
    );
    assert_stopped_at(stopped, &cut, 15);
    let loaded = d3d_nn::d3d::D3dModel::load(&cut, Device::Cpu, true).expect("load");
    assert_eq!(loaded.step(), 15);
    train(&cut, 30, true);
    assert_same_weights(&full, &cut);
}
