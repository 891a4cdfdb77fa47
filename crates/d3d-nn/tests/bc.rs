//! Behaviour cloning (d3d-nn `bc`) on a problem with a known answer: the actions of a fixed
//! nonlinear policy a = 0.8·tanh(L s + c) over random states are cloned to a small action
//! error, the run folder holds a policy file that loads as a frozen actor and reproduces the
//! trained model's actions, and a checkpoint at the end of training is what `dataset_loss`
//! measures. (Resuming bit-exactly is tested through the CLI, bc_cli.rs, one process per run.)

use std::ops::ControlFlow;

use d3d_core::Dataset;
use d3d_nn::bc::{dataset_loss, train_bc, BcConfig, POLICY_FILE};
use d3d_nn::d3d::Preset;
use d3d_nn::policy::{ActorPolicy, PolicyMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

mod common;
use common::*;

const L: [[f32; 3]; 2] = [[-1.2, 0.4, 0.3], [0.5, -0.9, 0.8]];
const C: [f32; 2] = [0.2, -0.1];

fn teacher(s: &[f32]) -> Vec<f32> {
    L.iter()
        .zip(C)
        .map(|(row, c)| 0.8 * (row.iter().zip(s).map(|(l, x)| l * x).sum::<f32>() + c).tanh())
        .collect()
}

/// 2000 transitions of random states in [−1, 1]³ with the teacher's actions.
fn dataset() -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 2000;
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        act.extend(teacher(&s));
        obs.extend(s);
    }
    let mut timeouts = vec![false; n];
    timeouts[n - 1] = true;
    Dataset::new(3, 2, obs, act, vec![0.0; n], vec![false; n], timeouts).expect("dataset")
}

fn meta() -> PolicyMeta {
    PolicyMeta {
        env: "Toy-v0".into(),
        use_contact_forces: None,
        obs_dim: 3,
        act_dim: 2,
        hidden: vec![],
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        step: 0,
        seed: 0,
        eval_return: None,
        command: "test".into(),
    }
}

#[test]
fn bc_clones_a_known_policy() {
    let _g = setup();
    let ds = dataset();
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = BcConfig {
        hidden: vec![64, 64],
        lr: 1e-3,
        train_steps: 1500,
        log_every: 100,
        checkpoint_every: 500,
        ..BcConfig::preset(Preset::Tiny, "Toy-v0")
    };
    let mut losses = Vec::new();
    let model = train_bc(
        &cfg,
        meta(),
        &ds,
        dir.path(),
        false,
        Device::Cpu,
        &mut |p| {
            losses.push(p.loss);
            ControlFlow::Continue(())
        },
    )
    .expect("train");
    assert_eq!(model.step(), 1500);
    assert_eq!(losses.len(), 1500);
    // the teacher's actions have variance ≈ 0.2 per dim; an untrained actor is near that
    let full = dataset_loss(dir.path(), &ds, Device::Cpu).expect("loss");
    assert!(losses[0] > 0.05, "first batch loss {}", losses[0]);
    assert!(
        full < 2e-3,
        "action MSE over the dataset after training: {full}"
    );

    // the policy file is a frozen actor with the run's metadata and the trained actions
    let policy = ActorPolicy::load(&dir.path().join(POLICY_FILE), Device::Cpu).expect("load");
    assert_eq!(policy.meta.step, 1500);
    assert_eq!(policy.meta.hidden, vec![64, 64]);
    let states = [vec![0.3, -0.5, 0.9], vec![-0.7, 0.1, 0.0]];
    let acts = policy.act_batch(&states).expect("act");
    for (s, a) in states.iter().zip(&acts) {
        let s32: Vec<f32> = s.iter().map(|x| *x as f32).collect();
        for (x, y) in a.iter().zip(teacher(&s32)) {
            assert!(
                (x - y).abs() < 0.1,
                "π(s) = {a:?}, teacher {:?}",
                teacher(&s32)
            );
        }
    }
    let lines = std::fs::read_to_string(dir.path().join("metrics.jsonl")).expect("metrics");
    assert_eq!(lines.lines().count(), 15);
}

/// A run its progress callback stops between checkpoints (a signal, in the CLI) saves one
/// where it stopped, and resuming it repeats the uninterrupted run.
#[test]
fn a_run_stopped_between_checkpoints_resumes_into_the_uninterrupted_one() {
    let _g = setup();
    let ds = dataset();
    let cfg = BcConfig {
        train_steps: 60,
        log_every: 10,
        checkpoint_every: 20,
        ..BcConfig::preset(Preset::Tiny, "Toy-v0")
    };
    let (full, cut) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let go_on = &mut |_: &d3d_nn::bc::BcProgress| ControlFlow::Continue(());
    train_bc(&cfg, meta(), &ds, full.path(), false, Device::Cpu, go_on).expect("train");
    let stopped = train_bc(
        &cfg,
        meta(),
        &ds,
        cut.path(),
        false,
        Device::Cpu,
        &mut stop_after(33, |p: &d3d_nn::bc::BcProgress| p.step),
    );
    assert_stopped_at(stopped, cut.path(), 33);
    let m = train_bc(&cfg, meta(), &ds, cut.path(), true, Device::Cpu, go_on).expect("resume");
    assert_eq!(m.step(), 60);
    let read = |d: &std::path::Path| {
        let mut v = tch::Tensor::read_safetensors(d.join(POLICY_FILE)).expect("read");
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    for ((na, ta), (nb, tb)) in read(full.path()).iter().zip(&read(cut.path())) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs after the stop and resume");
    }
}
