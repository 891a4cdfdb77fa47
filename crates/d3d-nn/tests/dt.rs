//! Decision Transformer and DeFog (d3d-nn `dt`) on problems with known answers:
//! - DT and DeFog (`tiny()` sizes) overfit 4 short episodes of a toy linear system;
//! - DeFog's masking holds exactly the masked steps at the last received state and
//!   return-to-go, counts the spans, never drops a first step, and is the identity without drops;
//! - fine-tuning leaves every frozen parameter bit-identical and moves the drop-span embedding
//!   and the action head;
//! - save → load predicts identically (and re-freezes a fine-tuning model);
//! - the batched agent under drops: return-to-go falls only by delivered rewards, spans count
//!   dropped frames, actions have the action dims and lie in [−1, 1].

use std::ops::ControlFlow;
use std::time::Instant;

use d3d_core::{Agent, Dataset};
use d3d_nn::d3d::Preset;
use d3d_nn::dt::{apply_drop, drop_mask, DtAgent, DtBatch, DtConfig, DtData, DtMeta, DtModel};
use d3d_nn::dt_train::train_dt;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

mod common;
use common::*;

/// 4 episodes of 12 steps of s' = A s + B a, obs 3 / act 2, actions a = 0.8·tanh(L s + c_e)
/// with a per-episode offset c_e (so the return-to-go tells the episodes apart), reward
/// −‖s‖²/10 + 1; the last episode cut by the time limit.
fn toy_dataset() -> Dataset {
    let a = [[0.9, 0.1, 0.0], [-0.1, 0.9, 0.05], [0.0, 0.0, 0.95]];
    let b = [[0.5, 0.0], [0.0, 0.4], [0.3, -0.3]];
    let l = [[-0.6, 0.2, 0.1], [0.1, -0.5, 0.4]];
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut obs, mut act, mut rew, mut term, mut tout) = (vec![], vec![], vec![], vec![], vec![]);
    for e in 0..4 {
        let c = [0.5 * (e as f64) - 0.75, 0.3 - 0.2 * e as f64];
        let mut s: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-1.0..1.0));
        for t in 0..12 {
            let u: Vec<f64> = (0..2)
                .map(|i| 0.8 * (l[i].iter().zip(&s).map(|(w, x)| w * x).sum::<f64>() + c[i]).tanh())
                .collect();
            obs.extend(s.iter().map(|x| *x as f32));
            act.extend(u.iter().map(|x| *x as f32));
            rew.push((1.0 - s.iter().map(|x| x * x).sum::<f64>() / 10.0) as f32);
            term.push(false);
            tout.push(t == 11);
            let mut n = [0.0; 3];
            for (i, ni) in n.iter_mut().enumerate() {
                *ni = (0..3).map(|j| a[i][j] * s[j]).sum::<f64>()
                    + (0..2).map(|j| b[i][j] * u[j]).sum::<f64>();
            }
            s = n;
        }
    }
    Dataset::new(3, 2, obs, act, rew, term, tout).expect("toy dataset")
}

/// Action MSE of the model (no dropout, no drops) over every window of `data`.
fn full_mse(m: &DtModel, data: &DtData) -> f64 {
    let all: Vec<usize> = (0..data.len()).collect();
    let b = data.windows(&all);
    mse(m, &b, None)
}

fn mse(m: &DtModel, b: &DtBatch, spans: Option<&Tensor>) -> f64 {
    let pred = m.predict(
        &b.rtg,
        &b.states,
        &b.actions,
        &b.timesteps,
        spans,
        Some(&b.mask),
    );
    let w = b.mask.unsqueeze(-1);
    ((pred - &b.actions).square() * &w)
        .sum(Kind::Float)
        .double_value(&[])
        / (w.sum(Kind::Float).double_value(&[]) * 2.0)
}

fn train(cfg: &DtConfig, steps: usize) -> (DtModel, DtData, Vec<f64>) {
    let ds = toy_dataset();
    let data = DtData::new(&ds, cfg, Device::Cpu).expect("data");
    let mut m = DtModel::new(cfg, data.meta(), Device::Cpu).expect("model");
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let losses = (0..steps)
        .map(|_| {
            let b = data.sample(&mut rng, cfg.batch_size);
            m.train_step(&b).expect("step")
        })
        .collect();
    (m, data, losses)
}

/// Observed (seed 0, 400 steps, one core): DT full-data MSE ≈ 3e-4 from 0.2 at the start;
/// DeFog ≈ 1e-3 without drops. Bound 0.01 for both.
#[test]
fn dt_overfits_a_tiny_dataset() {
    let _g = setup();
    let t0 = Instant::now();
    let cfg = DtConfig::tiny();
    let ds = toy_dataset();
    let data = DtData::new(&ds, &cfg, Device::Cpu).expect("data");
    let before = full_mse(
        &DtModel::new(&cfg, data.meta(), Device::Cpu).expect("model"),
        &data,
    );
    let (m, data, losses) = train(&cfg, 400);
    let after = full_mse(&m, &data);
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!(
        "DT: MSE {before:.4} -> {after:.5} (train loss last 10: {last:.5}) in {:.1?}",
        t0.elapsed()
    );
    assert!(before > 0.05, "the untrained model already fits: {before}");
    assert!(after < 0.01, "DT did not overfit: MSE {after}");
}

#[test]
fn defog_overfits_a_tiny_dataset_under_masking() {
    let _g = setup();
    let t0 = Instant::now();
    let cfg = DtConfig::tiny().with_defog();
    let (m, data, losses) = train(&cfg, 400);
    let after = full_mse(&m, &data);
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    // and with the training's own drops applied to all windows
    let all: Vec<usize> = (0..data.len()).collect();
    let b = data.windows(&all);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mask = drop_mask(&mut rng, data.len(), cfg.context, 0.8, Device::Cpu);
    let d = apply_drop(&b.states, &b.rtg, &mask, Some(&b.mask));
    let dropped = DtBatch {
        states: d.states,
        rtg: d.rtg,
        ..b
    };
    let under_drops = mse(&m, &dropped, Some(&d.spans));
    eprintln!(
        "DeFog: MSE {after:.5} observed, {under_drops:.5} under p = 0.8 drops (train loss \
         last 10: {last:.5}) in {:.1?}",
        t0.elapsed()
    );
    assert!(after < 0.01, "DeFog did not overfit: MSE {after}");
    assert!(under_drops < 0.05, "DeFog under drops: MSE {under_drops}");
}

#[test]
fn masking_holds_the_last_received_step() {
    // B = 2, K = 5, obs 2: state (b, k) = [10b + k, −(10b + k)], rtg = 100b + k
    let (b, k) = (2i64, 5i64);
    let s: Vec<f32> = (0..b * k)
        .flat_map(|i| {
            let v = (10 * (i / k) + i % k) as f32;
            [v, -v]
        })
        .collect();
    let states = Tensor::from_slice(&s).reshape([b, k, 2]);
    let r: Vec<f32> = (0..b * k).map(|i| (100 * (i / k) + i % k) as f32).collect();
    let rtg = Tensor::from_slice(&r).reshape([b, k, 1]);
    // row 0 drops 0 (never applied), 1, 2, 4; row 1 drops 3
    let m = [
        true, true, true, false, true, false, false, false, true, false,
    ];
    let mask = Tensor::from_slice(&m).reshape([b, k]);
    let d = apply_drop(&states, &rtg, &mask, None);
    let want_src = [[0, 0, 0, 3, 3], [0, 1, 2, 2, 4]];
    let want_span = [[0i64, 1, 2, 0, 1], [0, 0, 0, 1, 0]];
    for bi in 0..2 {
        for ki in 0..5 {
            let src = (10 * bi + want_src[bi as usize][ki as usize]) as f64;
            let got = d.states.double_value(&[bi, ki, 0]);
            let got1 = d.states.double_value(&[bi, ki, 1]);
            assert_eq!((got, got1), (src, -src), "state ({bi}, {ki})");
            let rsrc = (100 * bi + want_src[bi as usize][ki as usize]) as f64;
            assert_eq!(d.rtg.double_value(&[bi, ki, 0]), rsrc, "rtg ({bi}, {ki})");
            let span = d.spans.int64_value(&[bi, ki]);
            assert_eq!(
                span, want_span[bi as usize][ki as usize],
                "span ({bi}, {ki})"
            );
        }
    }
    // left padding: row 1 has 2 padded steps; its first real step (2) is never dropped
    let valid = Tensor::from_slice(&[1f32, 1., 1., 1., 1., 0., 0., 1., 1., 1.]).reshape([b, k]);
    let all = Tensor::ones([b, k], (Kind::Bool, Device::Cpu));
    let d = apply_drop(&states, &rtg, &all, Some(&valid));
    assert_eq!(
        Vec::<i64>::try_from(d.spans.flatten(0, -1)).expect("spans"),
        vec![0, 1, 2, 3, 4, 0, 0, 0, 1, 2]
    );
    assert_eq!(d.states.double_value(&[1, 4, 0]), 12.0);
    assert_eq!(d.rtg.double_value(&[1, 3, 0]), 102.0);
    assert_eq!(d.states.double_value(&[0, 4, 1]), 0.0);
    // no drops: nothing changes
    let none = Tensor::zeros([b, k], (Kind::Bool, Device::Cpu));
    let d = apply_drop(&states, &rtg, &none, Some(&valid));
    assert!(d.states.equal(&states) && d.rtg.equal(&rtg));
    assert_eq!(d.spans.abs().sum(Kind::Int64).int64_value(&[]), 0);
    // the sampled mask: first column never set, rate near p elsewhere
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let m = drop_mask(&mut rng, 400, 20, 0.8, Device::Cpu);
    assert_eq!(m.size(), [400, 20]);
    let first = m
        .select(1, 0)
        .to_kind(Kind::Int64)
        .sum(Kind::Int64)
        .int64_value(&[]);
    assert_eq!(first, 0);
    let rate = m
        .narrow(1, 1, 19)
        .to_kind(Kind::Float)
        .mean(Kind::Float)
        .double_value(&[]);
    assert!((rate - 0.8).abs() < 0.02, "drop rate {rate}");
}

#[test]
fn finetuning_moves_only_the_span_embedding_and_the_head() {
    let _g = setup();
    let cfg = DtConfig::tiny().with_defog();
    let (mut m, data, _) = train(&cfg, 20);
    let before: Vec<(String, Tensor)> = m
        .net()
        .var_store()
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.copy()))
        .collect();
    m.finetune_freeze().expect("freeze");
    assert_eq!(
        m.trainable_names(),
        vec!["action_head.bias", "action_head.weight", "span_emb.weight"]
    );
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..30 {
        let b = data.sample(&mut rng, cfg.batch_size);
        m.train_step(&b).expect("step");
    }
    let now = m.net().var_store().variables();
    let mut moved = Vec::new();
    for (name, old) in &before {
        let t = &now[name];
        let trainable = name.starts_with("span_emb.") || name.starts_with("action_head.");
        if trainable {
            if !t.equal(old) {
                moved.push(name.clone());
            }
        } else {
            assert!(t.equal(old), "frozen parameter `{name}` changed");
        }
    }
    moved.sort();
    assert_eq!(
        moved,
        vec!["action_head.bias", "action_head.weight", "span_emb.weight"]
    );
    // DT has nothing to fine-tune
    let dt = DtModel::new(&DtConfig::tiny(), data.meta(), Device::Cpu).expect("dt");
    let mut dt = dt;
    let e = dt
        .finetune_freeze()
        .expect_err("DT lacks the span embedding");
    assert!(e.to_string().contains("drop-span embedding"), "{e}");
}

#[test]
fn save_load_round_trip_predicts_identically() {
    let _g = setup();
    let cfg = DtConfig::tiny().with_defog();
    let (mut m, data, _) = train(&cfg, 15);
    m.finetune_freeze().expect("freeze");
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    m.train_step(&data.sample(&mut rng, 8)).expect("step");
    let dir = tempfile::tempdir().expect("tempdir");
    m.save(dir.path()).expect("save");
    let mut back = DtModel::load(dir.path(), Device::Cpu, true).expect("load");
    assert_eq!(back.cfg, m.cfg);
    assert_eq!(back.meta, m.meta);
    assert_eq!(back.trainable_names(), m.trainable_names());
    let b = data.sample(&mut rng, 8);
    let mut sr = ChaCha8Rng::seed_from_u64(1);
    let spans = Tensor::from_slice(
        &(0..8 * cfg.context)
            .map(|_| sr.random_range(0..6i64))
            .collect::<Vec<_>>(),
    )
    .reshape([8, cfg.context as i64]);
    let p = |x: &DtModel| {
        x.predict(
            &b.rtg,
            &b.states,
            &b.actions,
            &b.timesteps,
            Some(&spans),
            Some(&b.mask),
        )
    };
    assert!(p(&m).equal(&p(&back)), "loaded model predicts differently");
    // the optimizer state came back too: one more step each stays identical
    let l1 = m.train_step(&b).expect("step");
    let l2 = back.train_step(&b).expect("step");
    assert_eq!(l1, l2);
    assert!(p(&m).equal(&p(&back)), "resumed step differs");
    // a missing file is named
    std::fs::remove_file(dir.path().join("model.safetensors")).expect("rm");
    let e = DtModel::load(dir.path(), Device::Cpu, false)
        .err()
        .expect("missing weights");
    assert!(e.to_string().contains("model.safetensors"), "{e}");
}

fn agent(defog: bool) -> DtAgent {
    let cfg = if defog {
        DtConfig::tiny().with_defog()
    } else {
        DtConfig::tiny()
    };
    let meta = DtMeta {
        obs_dim: 3,
        act_dim: 2,
        state_mean: vec![0.0; 3],
        state_std: vec![1.0; 3],
        step: 0,
        finetuning: false,
    };
    DtAgent::new(DtModel::new(&cfg, meta, Device::Cpu).expect("model"))
}

#[test]
fn agent_under_drops_counts_only_delivered_rewards() {
    let _g = setup();
    for defog in [false, true] {
        let mut a = agent(defog);
        a.target_return = 50.0;
        let first = vec![vec![0.1, 0.2, 0.3], vec![-0.1, 0.0, 0.5]];
        a.reset(&[1, 2], &first).expect("reset");
        // env 0: observed, dropped, dropped, observed (delivers 3 steps' rewards), dropped...;
        // env 1: always observed, reward 1 per step, inactive from step 6.
        let steps = 9;
        let mut rtg0 = 50.0;
        let mut rtg1 = 50.0;
        for t in 0..steps {
            let drop0 = t % 3 != 0;
            let r0 = if t == 0 || drop0 { 0.0 } else { 3.0 };
            let r1 = if t == 0 { 0.0 } else { 1.0 };
            let active = [true, t < 6];
            let obs = vec![
                (!drop0).then(|| vec![0.1 * t as f64, 0.0, -0.2]),
                active[1].then(|| vec![0.0, 0.05 * t as f64, 0.1]),
            ];
            let acts = a.act(&obs, &[r0, r1], &active).expect("act");
            rtg0 -= r0;
            if active[1] {
                rtg1 -= r1;
            }
            let g = a.returns_to_go();
            assert!(
                (g[0] - rtg0).abs() < 1e-9,
                "defog {defog} t {t}: {g:?} vs {rtg0}"
            );
            assert!(
                (g[1] - rtg1).abs() < 1e-9,
                "defog {defog} t {t}: {g:?} vs {rtg1}"
            );
            assert_eq!(a.spans()[0], t % 3, "span at t {t}");
            let subs = a.substitutes().expect("substitutes");
            assert_eq!(subs[0].is_some(), drop0);
            if drop0 {
                // the held observation is the last received one
                let last = 3 * (t / 3);
                assert_eq!(
                    subs[0].as_deref(),
                    Some(&[0.1 * last as f64, 0.0, -0.2][..])
                );
            }
            assert_eq!(acts.len(), 2);
            for (i, act) in acts.iter().enumerate() {
                assert_eq!(act.len(), 2);
                assert!(act
                    .iter()
                    .all(|x| x.is_finite() && (-1.0..=1.0).contains(x)));
                if !active[i] {
                    assert!(act.iter().all(|x| *x == 0.0));
                }
            }
        }
        // a DeFog agent's action depends on the span; DT's only on the held state
        let mut a2 = agent(defog);
        a2.reset(&[1], &first[..1]).expect("reset");
        let o = vec![Some(vec![0.3, 0.1, 0.0])];
        a2.act(&o, &[0.0], &[true]).expect("act");
        let held = a2.act(&[None], &[0.0], &[true]).expect("act");
        let mut a3 = agent(defog);
        a3.reset(&[1], &first[..1]).expect("reset");
        a3.act(&o, &[0.0], &[true]).expect("act");
        let seen = a3.act(&o, &[0.0], &[true]).expect("act");
        assert_eq!(held == seen, !defog, "defog {defog}: {held:?} vs {seen:?}");
        // bad dims are named
        let e = a2
            .act(&[Some(vec![0.0; 4])], &[0.0], &[true])
            .expect_err("obs of 4");
        assert!(e.to_string().contains("observation"), "{e}");
    }
}

/// `train_dt` killed after 30 steps and resumed gives bit-identical weights to an
/// uninterrupted run (DeFog: masked training 40 steps, then 20 of fine-tuning, checkpoints
/// every 10; the resume lands in the masked phase and crosses into fine-tuning); a finished
/// run resumed with other masked-training steps is refused; metrics hold each step once.
#[test]
fn resumed_training_repeats_the_uninterrupted_run() {
    let _g = setup();
    let ds = toy_dataset();
    let cfg = DtConfig {
        train_steps: 40,
        finetune_steps: 20,
        checkpoint_every: 10,
        log_every: 10,
        dropout: 0.1,
        ..DtConfig::tiny().with_defog()
    };
    let full = tempfile::tempdir().expect("tmp");
    let whole = train_dt(&cfg, &ds, full.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("run");
    assert_eq!(whole.step(), 60);
    assert!(whole.meta.finetuning);

    let cut = tempfile::tempdir().expect("tmp");
    let short = DtConfig {
        train_steps: 30,
        finetune_steps: 0,
        ..cfg.clone()
    };
    // the first leg stops at 30 without fine-tuning (finetune_steps 0) ...
    let first = train_dt(&short, &ds, cut.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("leg");
    assert_eq!(first.step(), 30);
    assert!(!first.meta.finetuning);
    // ... and a fresh start in the same folder is refused
    let again = train_dt(&short, &ds, cut.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    });
    assert!(again.is_err(), "a second fresh run in the same folder");
    let resumed = train_dt(&cfg, &ds, cut.path(), true, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("resume");
    assert_eq!(resumed.step(), 60);
    for (name, a) in whole.net().var_store().variables() {
        let b = &resumed.net().var_store().variables()[&name];
        assert!(a.equal(b), "{name} differs after resume");
    }
    let steps: Vec<u64> = std::fs::read_to_string(cut.path().join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).expect("json")["step"]
                .as_u64()
                .expect("step")
        })
        .collect();
    assert_eq!(steps, [10, 20, 30, 40, 50, 60]);
    let more = DtConfig {
        train_steps: 50,
        ..cfg.clone()
    };
    let e = train_dt(&more, &ds, cut.path(), true, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .err()
    .expect("masked steps changed while fine-tuning");
    assert!(e.to_string().contains("fine-tuning already"), "{e}");
}

/// Times a train step and a 10-env decision of the `Default` (CORL DT) and `defog()` sizes at
/// Hopper's dims (11 / 3) on one thread: `cargo test --release -p d3d-nn --test dt --
/// --ignored --nocapture`.
#[test]
#[ignore]
fn bench_reference_sizes() {
    let _g = setup();
    let (od, ad, n) = (11usize, 3usize, 2000usize);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs: Vec<f32> = (0..n * od).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..n * ad).map(|_| rng.random_range(-1.0..1.0)).collect();
    let rew: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..3.0)).collect();
    let tout: Vec<bool> = (0..n).map(|i| i % 500 == 499).collect();
    let ds = Dataset::new(od, ad, obs, act, rew, vec![false; n], tout).expect("dataset");
    let presets = [
        (
            "dt paper",
            DtConfig::preset(Preset::Paper, "Hopper-v4", false),
        ),
        (
            "defog paper",
            DtConfig::preset(Preset::Paper, "Hopper-v4", true),
        ),
        ("dt cpu", DtConfig::preset(Preset::Cpu, "Hopper-v4", false)),
        (
            "defog cpu",
            DtConfig::preset(Preset::Cpu, "Hopper-v4", true),
        ),
    ];
    for (name, cfg) in presets {
        let data = DtData::new(&ds, &cfg, Device::Cpu).expect("data");
        let mut m = DtModel::new(&cfg, data.meta(), Device::Cpu).expect("model");
        let (params, _) = m.param_counts();
        let b = data.sample(&mut rng, cfg.batch_size);
        m.train_step(&b).expect("warm");
        let t0 = Instant::now();
        let steps = if cfg.hidden >= 512 { 1 } else { 10 };
        for _ in 0..steps {
            m.train_step(&b).expect("step");
        }
        let train = t0.elapsed().as_secs_f64() / steps as f64;
        let mut a = DtAgent::new(m);
        let first = vec![vec![0.0; od]; 10];
        a.reset(&[0; 10], &first).expect("reset");
        let obs: Vec<Option<Vec<f64>>> = vec![Some(vec![0.1; od]); 10];
        for _ in 0..25 {
            a.act(&obs, &[1.0; 10], &[true; 10]).expect("act");
        }
        let t0 = Instant::now();
        for _ in 0..20 {
            a.act(&obs, &[1.0; 10], &[true; 10]).expect("act");
        }
        let decide = t0.elapsed().as_secs_f64() / 20.0;
        eprintln!(
            "{name}: {params} params, train step (batch {}) {:.1} ms, decision (10 envs, full \
             context) {:.2} ms",
            cfg.batch_size,
            train * 1e3,
            decide * 1e3
        );
    }
}

/// A run its progress callback stops between checkpoints (here in the fine-tuning phase)
/// saves one where it stopped, and resuming it repeats the uninterrupted run.
#[test]
fn a_run_stopped_between_checkpoints_resumes_into_the_uninterrupted_one() {
    let _g = setup();
    let ds = toy_dataset();
    let cfg = DtConfig {
        train_steps: 40,
        finetune_steps: 20,
        checkpoint_every: 10,
        log_every: 10,
        dropout: 0.1,
        ..DtConfig::tiny().with_defog()
    };
    let go_on = &mut |_: &d3d_nn::dt_train::DtProgress| ControlFlow::Continue(());
    let full = tempfile::tempdir().expect("tmp");
    let whole = train_dt(&cfg, &ds, full.path(), false, Device::Cpu, go_on).expect("run");
    let cut = tempfile::tempdir().expect("tmp");
    let stopped = train_dt(
        &cfg,
        &ds,
        cut.path(),
        false,
        Device::Cpu,
        &mut stop_after(45, |p: &d3d_nn::dt_train::DtProgress| p.step),
    );
    assert_stopped_at(stopped, cut.path(), 45);
    let resumed = train_dt(&cfg, &ds, cut.path(), true, Device::Cpu, go_on).expect("resume");
    assert_eq!(resumed.step(), 60);
    for (name, a) in whole.net().var_store().variables() {
        let b = &resumed.net().var_store().variables()[&name];
        assert!(a.equal(b), "{name} differs after the stop and resume");
    }
}
