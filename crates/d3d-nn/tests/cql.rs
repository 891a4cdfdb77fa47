//! CQL (d3d-nn `cql`) against a PyTorch rebuild of CORL's update (bench/torch_cql.py, run
//! under the test-only Python `$D3D_PYREF`): on the same weights, batch and random draws, one
//! update gives the same losses, the same gradients on every variable and the same variables
//! after its Adam and Polyak steps. Then the training loop: a resumed run repeats the
//! uninterrupted one, the policy file acts as the model's tanh(mean), and on a one-step
//! problem with a known best action CQL's policy finds it.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_core::Dataset;
use d3d_nn::cql::{train_cql, CqlBatch, CqlConfig, CqlModel, CqlNoise, POLICY_FILE};
use d3d_nn::policy::{ActorPolicy, PolicyMeta};
use d3d_nn::Preset;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

mod common;
use common::*;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> PathBuf {
    let py = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".deps/pyref/bin/python"));
    assert!(
        py.exists(),
        "reference Python `{}` not found: run `make test-deps`, or set D3D_PYREF",
        py.display()
    );
    py
}

fn randn(shape: &[i64]) -> Tensor {
    Tensor::randn(shape, (Kind::Float, Device::Cpu))
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b.view_as(a)).abs().max().double_value(&[])
}

/// One update of ours and of the reference from the same state; returns the largest
/// differences (losses, gradients, variables after the update).
fn compare_one_update(cfg: &CqlConfig, extra_args: &[&str]) -> (f64, f64, f64) {
    let (obs_dim, act_dim, b, n) = (5usize, 2usize, 8i64, cfg.cql_n_actions as i64);
    let mean: Vec<f32> = vec![0.0; obs_dim];
    let std: Vec<f32> = vec![1.0; obs_dim];
    let mut model = CqlModel::new(cfg, obs_dim, act_dim, &mean, &std);
    // weights away from their small initial scales, targets apart from the critics
    tch::no_grad(|| {
        for (store, vs) in model.stores() {
            for (name, mut v) in vs.variables() {
                let r = match name.as_str() {
                    "log_alpha" => Tensor::from(0.3f32),
                    "pi.log_std_mult" => Tensor::from(0.8f32),
                    "pi.log_std_offset" => Tensor::from(-0.6f32),
                    _ => v.randn_like() * if store == "target" { 0.35 } else { 0.4 },
                };
                v.copy_(&r);
            }
        }
    });
    let dir = tempfile::tempdir().expect("tmp");
    let w = dir.path().join("w.safetensors");
    d3d_nn::checkpoint::save(&w, &model.stores()).expect("weights");
    let dones = Tensor::from_slice(&[0f32, 1., 0., 0., 0., 1., 0., 0.]);
    let batch = CqlBatch {
        obs: randn(&[b, obs_dim as i64]),
        actions: Tensor::rand([b, act_dim as i64], (Kind::Float, Device::Cpu)) * 1.8 - 0.9,
        rewards: randn(&[b]),
        next_obs: randn(&[b, obs_dim as i64]),
        dones,
    };
    let noise = CqlNoise::draw(b, n, act_dim as i64, Device::Cpu);
    let inputs: Vec<(&str, &Tensor)> = vec![
        ("obs", &batch.obs),
        ("actions", &batch.actions),
        ("rewards", &batch.rewards),
        ("next_obs", &batch.next_obs),
        ("dones", &batch.dones),
        ("pi", &noise.pi),
        ("next", &noise.next),
        ("random", &noise.random),
        ("current", &noise.current),
        ("next_n", &noise.next_n),
    ];
    let inp = dir.path().join("in.safetensors");
    Tensor::write_safetensors(&inputs, &inp).expect("inputs");
    let out = dir.path().join("out.safetensors");
    let mut cmd = Command::new(python());
    cmd.arg(repo().join("bench/torch_cql.py")).arg("update");
    for (flag, v) in [("--weights", &w), ("--inputs", &inp), ("--out", &out)] {
        cmd.arg(flag).arg(v);
    }
    for (flag, v) in [
        ("--gamma", cfg.gamma),
        ("--tau", cfg.tau),
        ("--cql-alpha", cfg.cql_alpha),
        ("--temp", cfg.cql_temp),
        ("--policy-lr", cfg.policy_lr),
        ("--critic-lr", cfg.critic_lr),
    ] {
        cmd.arg(flag).arg(v.to_string());
    }
    cmd.args(extra_args);
    let res = cmd.output().expect("run the reference");
    assert!(
        res.status.success(),
        "torch_cql.py failed: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let want: HashMap<String, Tensor> = Tensor::read_safetensors(&out)
        .expect("reference output")
        .into_iter()
        .collect();

    let losses = model.update_with(&batch, &noise);
    let mut d_loss = 0f64;
    for (key, ours) in [
        ("loss.policy", losses.policy),
        ("loss.alpha", losses.alpha_loss),
        ("loss.q1", losses.q1),
        ("loss.q2", losses.q2),
        ("loss.cql1", losses.cql1),
        ("loss.cql2", losses.cql2),
    ] {
        let theirs = want[key].double_value(&[0]);
        let d = (ours - theirs).abs() / theirs.abs().max(1.0);
        println!("{key}: ours {ours:.6}, torch {theirs:.6}");
        d_loss = d_loss.max(d);
    }
    let (mut d_grad, mut d_after, mut n_grads) = (0f64, 0f64, 0);
    for (store, vs) in model.stores() {
        for (name, v) in vs.variables() {
            let key = format!("{store}.{name}");
            if store != "target" {
                let g = v.grad();
                assert!(g.defined(), "{key} has no gradient");
                let theirs = &want[&format!("grad.{key}")];
                let scale = theirs.abs().max().double_value(&[]).max(1e-3);
                let d = max_abs(&g, theirs) / scale;
                if d > 1e-4 {
                    println!("gradient of {key}: relative Δ {d:.2e}");
                }
                d_grad = d_grad.max(d);
                n_grads += 1;
            }
            d_after = d_after.max(max_abs(&v, &want[&format!("after.{key}")]));
        }
    }
    assert!(n_grads >= 10, "{n_grads} gradients compared");
    (d_loss, d_grad, d_after)
}

#[test]
fn one_update_matches_pytorch() {
    let _g = setup();
    tch::manual_seed(5);
    let cfg = CqlConfig {
        actor_hidden: vec![16, 16, 16],
        critic_hidden: vec![16, 16, 16],
        cql_n_actions: 4,
        ..CqlConfig::preset(Preset::Paper, "Toy-v0")
    };
    let (l, g, a) = compare_one_update(&cfg, &[]);
    println!("importance sampling: Δloss {l:.2e}, Δgrad {g:.2e}, Δafter {a:.2e}");
    assert!(l < 1e-5 && g < 1e-4 && a < 1e-6, "{l} {g} {a}");

    // the other branch and other constants reach the loss
    let cfg = CqlConfig {
        importance_sample: false,
        cql_temp: 2.0,
        gamma: 0.9,
        tau: 0.1,
        cql_alpha: 3.0,
        policy_lr: 1e-3,
        ..cfg
    };
    let (l, g, a) = compare_one_update(&cfg, &["--no-importance-sample"]);
    println!("plain logsumexp: Δloss {l:.2e}, Δgrad {g:.2e}, Δafter {a:.2e}");
    assert!(l < 1e-5 && g < 1e-4 && a < 1e-5, "{l} {g} {a}");
}

fn meta(obs_dim: usize, act_dim: usize) -> PolicyMeta {
    PolicyMeta {
        env: "Toy-v0".into(),
        use_contact_forces: None,
        obs_dim,
        act_dim,
        hidden: vec![],
        action_low: vec![-2.0; act_dim],
        action_high: vec![2.0; act_dim],
        step: 0,
        seed: 0,
        eval_return: None,
        command: "test".into(),
    }
}

/// One-step episodes: states s ∈ [−1, 1]² (offset by 5 so the normalizer matters), uniform
/// random actions in the box [−2, 2]², reward −|a − a*(s)|² with a*(s) = (s₀, −s₁).
fn bandit(n: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut obs, mut act, mut rew) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let s: [f32; 2] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let a: [f32; 2] = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        let best = [s[0], -s[1]];
        rew.push(-((a[0] - best[0]).powi(2) + (a[1] - best[1]).powi(2)));
        obs.extend([s[0] + 5.0, s[1] - 5.0]);
        act.extend(a);
    }
    Dataset::new(2, 2, obs, act, rew, vec![true; n], vec![false; n]).expect("dataset")
}

fn tiny(steps: usize) -> CqlConfig {
    CqlConfig {
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        policy_lr: 1e-3,
        critic_lr: 1e-3,
        cql_alpha: 1.0,
        train_steps: steps,
        log_every: 50,
        checkpoint_every: 100,
        ..CqlConfig::preset(Preset::Tiny, "Toy-v0")
    }
}

fn policy_weights(dir: &Path) -> Vec<(String, Vec<f32>)> {
    let mut t = Tensor::read_safetensors(dir.join(POLICY_FILE)).expect("policy");
    t.sort_by(|a, b| a.0.cmp(&b.0));
    t.into_iter()
        .map(|(k, v)| (k, Vec::<f32>::try_from(v.flatten(0, -1)).expect("f32")))
        .collect()
}

#[test]
fn a_resumed_run_repeats_the_uninterrupted_one() {
    let _g = setup();
    let ds = bandit(500);
    let (a, b) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let none = &mut |_: &d3d_nn::cql::CqlProgress| ControlFlow::Continue(());
    train_cql(
        &tiny(300),
        meta(2, 2),
        &ds,
        a.path(),
        false,
        Device::Cpu,
        none,
    )
    .expect("train");
    train_cql(
        &tiny(100),
        meta(2, 2),
        &ds,
        b.path(),
        false,
        Device::Cpu,
        none,
    )
    .expect("train");
    let m = train_cql(
        &tiny(300),
        meta(2, 2),
        &ds,
        b.path(),
        true,
        Device::Cpu,
        none,
    )
    .expect("resume");
    assert_eq!(m.step(), 300);
    assert_eq!(policy_weights(a.path()), policy_weights(b.path()));
    let metrics = |d: &Path| std::fs::read_to_string(d.join("metrics.jsonl")).expect("metrics");
    let strip = |s: String| -> Vec<String> {
        // the speed differs; every other value must not
        s.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).expect("json");
                v["time/it_per_sec"] = 0.into();
                v.to_string()
            })
            .collect()
    };
    assert_eq!(strip(metrics(a.path())), strip(metrics(b.path())));
    // another config on resume is refused by name
    let other = CqlConfig {
        cql_alpha: 2.0,
        ..tiny(400)
    };
    let e = train_cql(&other, meta(2, 2), &ds, b.path(), true, Device::Cpu, none)
        .err()
        .expect("a different run");
    assert!(e.to_string().contains("different run"), "{e}");
}

#[test]
fn cql_finds_the_best_action_of_a_one_step_problem() {
    let _g = setup();
    let ds = bandit(4000);
    let dir = tempfile::tempdir().expect("tmp");
    let mut last = None;
    let model = train_cql(
        &tiny(2500),
        meta(2, 2),
        &ds,
        dir.path(),
        false,
        Device::Cpu,
        &mut |p| {
            last = Some(p.losses);
            ControlFlow::Continue(())
        },
    )
    .expect("train");
    println!("last losses {last:?}");
    // the policy file is the model's deterministic policy, in env units
    let policy = ActorPolicy::load(&dir.path().join(POLICY_FILE), Device::Cpu).expect("policy");
    let states: Vec<[f64; 2]> = vec![[0.5, 0.5], [-0.6, 0.2], [0.0, -0.7], [0.8, -0.8]];
    let obs: Vec<Vec<f64>> = states
        .iter()
        .map(|s| vec![s[0] + 5.0, s[1] - 5.0])
        .collect();
    let acts = policy.act_batch(&obs).expect("act");
    let x = Tensor::from_slice(&obs.iter().flatten().map(|v| *v as f32).collect::<Vec<_>>())
        .view([4, 2]);
    let direct = tch::no_grad(|| model.actor.deterministic(&model.normalize(&x))) * 2.0;
    let direct: Vec<f32> = Vec::try_from(direct.flatten(0, -1)).expect("f32");
    let mut err = 0f64;
    for (i, (s, a)) in states.iter().zip(&acts).enumerate() {
        for j in 0..2 {
            assert!(
                (a[j] - direct[2 * i + j]).abs() < 1e-5,
                "policy file {a:?} vs model {direct:?}"
            );
        }
        let best = [s[0], -s[1]];
        err = err.max(
            (a[0] as f64 - best[0])
                .abs()
                .max((a[1] as f64 - best[1]).abs()),
        );
    }
    println!("actions {acts:?} for {states:?}: max error {err:.3}");
    assert!(err < 0.25, "max |a − a*| = {err}");
}

/// A run its progress callback stops between checkpoints (a signal, in the CLI) saves one
/// where it stopped, and resuming it repeats the uninterrupted run.
#[test]
fn a_run_stopped_between_checkpoints_resumes_into_the_uninterrupted_one() {
    let _g = setup();
    let ds = bandit(500);
    let (a, b) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let none = &mut |_: &d3d_nn::cql::CqlProgress| ControlFlow::Continue(());
    train_cql(
        &tiny(300),
        meta(2, 2),
        &ds,
        a.path(),
        false,
        Device::Cpu,
        none,
    )
    .expect("train");
    let stopped = train_cql(
        &tiny(300),
        meta(2, 2),
        &ds,
        b.path(),
        false,
        Device::Cpu,
        &mut stop_after(137, |p: &d3d_nn::cql::CqlProgress| p.step),
    );
    assert_stopped_at(stopped, b.path(), 137);
    let m = train_cql(
        &tiny(300),
        meta(2, 2),
        &ds,
        b.path(),
        true,
        Device::Cpu,
        none,
    )
    .expect("resume");
    assert_eq!(m.step(), 300);
    assert_eq!(policy_weights(a.path()), policy_weights(b.path()));
}
