//! The D3D model (d3d-nn `d3d`, `d3d_train`) on problems with known answers:
//! - a tiny model overfits one fixed smooth 3-D trajectory, and the sampler (DDPM and DDIM)
//!   conditioned on its first state reproduces it, as an ε model and as an x_0 model, planning
//!   states or their differences;
//! - the inverse dynamics recovers the actions of a linear system s' = A s + B a;
//! - config errors, save/load, the planner's contract (history kept exactly), and a resumed
//!   training run equal to the uninterrupted one;
//! - `bench_cpu_preset` (ignored; `cargo test --release -p d3d-nn --test d3d_model -- --ignored
//!   --nocapture`) times one decision and one train step of the `cpu` preset at Hopper's dims.

use std::ops::ControlFlow;
use std::time::Instant;

use d3d_core::planning::Planner;
use d3d_core::sequence::Normalizer;
use d3d_core::Dataset;
use d3d_nn::d3d::{
    noised_history, CoarseConfig, D3dConfig, D3dModel, DiffusionPlanner, ModelMeta, PlanSpace,
    Preset, SequenceBatch, StepStats, TrainData,
};
use d3d_nn::d3d_train::train_d3d;
use d3d_nn::denoiser::Backbone;
use d3d_nn::diffusion::{Prediction, Sampler, WarmStartConfig};
use d3d_nn::dit::DitConfig;
use d3d_nn::unet::UnetConfig;
use rand::{Rng, SeedableRng};
use tch::{Device, Kind, Tensor};

mod common;
use common::*;

fn identity_meta(obs: usize, act: usize) -> ModelMeta {
    ModelMeta {
        env: "Toy-v0".into(),
        obs_dim: obs,
        act_dim: act,
        normalizer: Normalizer::Gaussian {
            mean: vec![0.0; obs],
            std: vec![1.0; obs],
        },
        return_scale: 1.0,
        step: 0,
        differences: None,
    }
}

fn tiny(env: &str) -> D3dConfig {
    D3dConfig {
        env: env.into(),
        ..Preset::Tiny.config(env)
    }
}

/// A linear system s' = A s + B a with uniform actions in [−1, 1]: episodes of 50 steps.
fn linear_dataset(episodes: usize, seed: u64) -> (Dataset, [[f32; 3]; 3], [[f32; 2]; 3]) {
    let a = [[0.9, 0.1, 0.0], [-0.1, 0.9, 0.05], [0.0, 0.0, 0.95]];
    let b = [[0.5, 0.0], [0.0, 0.4], [0.3, -0.3]];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut act, mut rew, mut term, mut tout) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..episodes {
        let mut s = [
            rng.random_range(-1.0..1.0f32),
            rng.random_range(-1.0..1.0),
            0.0,
        ];
        for t in 0..50 {
            let u = [
                rng.random_range(-1.0..1.0f32),
                rng.random_range(-1.0..1.0f32),
            ];
            obs.extend_from_slice(&s);
            act.extend_from_slice(&u);
            rew.push(1.0 - s[0].abs());
            term.push(false);
            tout.push(t == 49);
            let mut n = [0.0f32; 3];
            for i in 0..3 {
                n[i] = (0..3).map(|j| a[i][j] * s[j]).sum::<f32>()
                    + (0..2).map(|j| b[i][j] * u[j]).sum::<f32>();
            }
            s = n;
        }
    }
    let ds = Dataset::new(3, 2, obs, act, rew, term, tout).expect("dataset");
    (ds, a, b)
}

#[test]
fn tiny_model_overfits_one_trajectory_and_the_sampler_reproduces_it() {
    let _g = setup();
    for prediction in [Prediction::Epsilon, Prediction::X0] {
        overfit_one_trajectory(prediction, Backbone::Unet, PlanSpace::States);
    }
    overfit_one_trajectory(Prediction::X0, Backbone::Transformer, PlanSpace::States);
    // planning steps s_{k+1} − s_k: the summed plan is the trajectory
    for prediction in [Prediction::Epsilon, Prediction::X0] {
        overfit_one_trajectory(prediction, Backbone::Unet, PlanSpace::Differences);
    }
}

/// The transformer of the overfitting tests: small, no condition dropout.
fn small_transformer() -> DitConfig {
    DitConfig {
        d_model: 32,
        heads: 4,
        depth: 2,
        condition_dropout: 0.0,
        ..DitConfig::default()
    }
}

/// s_t = (0.8 sin(0.4t), 0.8 cos(0.4t), 0.5 sin(0.2t)), t = 0..h, flattened [h, 3].
fn toy_trajectory(h: i64) -> Vec<f32> {
    (0..h)
        .flat_map(|t| {
            let t = t as f32;
            [
                0.8 * (0.4 * t).sin(),
                0.8 * (0.4 * t).cos(),
                0.5 * (0.2 * t).sin(),
            ]
        })
        .collect()
}

/// The tiny config the overfitting tests train: a U-Net of dim 16 without condition dropout,
/// K = 20, lr 2e-3, the EMA copy following the weights.
fn overfit_config(prediction: Prediction) -> D3dConfig {
    let mut cfg = tiny("Toy-v0");
    cfg.prediction = prediction;
    cfg.unet = UnetConfig {
        dim: 16,
        dim_mults: vec![1, 2],
        condition_dropout: 0.0,
        ..UnetConfig::default()
    };
    cfg.diffusion_steps = 20;
    cfg.lr = 2e-3;
    cfg.ema_every = 1;
    cfg.ema_start = usize::MAX;
    cfg
}

fn overfit_one_trajectory(prediction: Prediction, backbone: Backbone, space: PlanSpace) {
    let h = 8i64;
    let mut cfg = overfit_config(prediction);
    cfg.plan_space = space;
    cfg.backbone = backbone;
    cfg.transformer = Some(small_transformer());
    let mut meta = identity_meta(3, 1);
    if space == PlanSpace::Differences {
        // about the trajectory's own steps
        meta.differences = Some(StepStats {
            mean: vec![0.0; 3],
            std: vec![0.3, 0.3, 0.1],
            max: vec![2.0; 3],
        });
    }
    let mut model = D3dModel::new(&cfg, meta, Device::Cpu).expect("model");
    let traj = toy_trajectory(h);
    let x = Tensor::from_slice(&traj).reshape([1, h, 3]);
    let b = 16;
    let batch = SequenceBatch {
        actions: None,
        states: x.repeat([b, 1, 1]),
        returns: Tensor::full([b, 1], 0.5, (Kind::Float, Device::Cpu)),
        history: Tensor::ones([b], (Kind::Int64, Device::Cpu)),
        s: x.narrow(1, 0, 1).squeeze_dim(1).repeat([b, 1]),
        s_next: x.narrow(1, 1, 1).squeeze_dim(1).repeat([b, 1]),
        a: Tensor::zeros([b, 1], (Kind::Float, Device::Cpu)),
        coarse: None,
    };
    tch::manual_seed(0);
    let mut last = 0.0;
    for _ in 0..1500 {
        last = model.train_step(&batch).expect("step").diffusion;
    }
    assert!(
        last < 0.05,
        "{prediction:?} {backbone:?} {space:?}: diffusion loss {last}"
    );
    let hist = x.narrow(1, 0, cfg.history as i64);
    let ones = Tensor::ones([4], (Kind::Int64, Device::Cpu));
    let returns = Tensor::full([4, 1], 0.5, (Kind::Float, Device::Cpu));
    for sampler in [
        Sampler::Ddpm,
        Sampler::Ddim {
            steps: 10,
            eta: 0.0,
        },
    ] {
        model.cfg.sampler.sampler = sampler.clone();
        let got = model
            .sample_normalized(&hist.repeat([4, 1, 1]), &ones, &returns, None, Some(1))
            .expect("sample");
        let err = (got - x.repeat([4, 1, 1])).abs().max().double_value(&[]);
        eprintln!("{prediction:?} {backbone:?} {space:?} {sampler:?}: max error {err:.4}");
        // tolerance: 0.1 on a trajectory of amplitude 0.8 (DDPM keeps α-scaled noise)
        assert!(
            err < 0.1,
            "{prediction:?} {backbone:?} {space:?} {sampler:?}: max error {err}"
        );
    }
}

/// `start_share`: that share of the windows begins in an episode's first H steps (its first
/// state is one of those observations), the rest are uniform (where such windows are H in 50).
#[test]
fn start_share_draws_episode_starts() {
    let (ds, _, _) = linear_dataset(40, 5);
    let h = tiny("Toy-v0").horizon;
    let early: Vec<&[f32]> = (0..40)
        .flat_map(|e| (0..h).map(move |o| e * 50 + o))
        .map(|i| ds.observation(i))
        .collect();
    let share_of_starts = |share: f64| {
        let mut cfg = tiny("Toy-v0");
        cfg.normalizer = d3d_core::sequence::NormalizerKind::Gaussian;
        cfg.start_share = share;
        let meta = D3dModel::fit_meta(&ds, &cfg);
        let data = TrainData::new(&ds, &cfg, &meta.normalizer, Device::Cpu).expect("data");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let b = data.sample(&mut rng, 2000, cfg.history);
        assert_eq!(b.states.size(), [2000, h as i64, 3]);
        let normalized: Vec<f32> = early
            .iter()
            .flat_map(|o| {
                o.iter()
                    .enumerate()
                    .map(|(j, x)| meta.normalizer.normalize_one(j, f64::from(*x)) as f32)
            })
            .collect();
        let early = Tensor::from_slice(&normalized).reshape([-1, 3]);
        // distance of each window's first state to the nearest early observation (compute
        // mode 2: exact differences, not the matrix-product shortcut)
        let nearest = Tensor::cdist(&b.states.select(1, 0), &early, 2.0, 2).amin(1, false);
        let n = nearest.lt(1e-5).sum(Kind::Int64).int64_value(&[]);
        n as f64 / 2000.0
    };
    let uniform = h as f64 / 50.0;
    assert_eq!(share_of_starts(1.0), 1.0);
    let half = share_of_starts(0.5);
    assert!((half - (0.5 + 0.5 * uniform)).abs() < 0.04, "share {half}");
    let none = share_of_starts(0.0);
    assert!((none - uniform).abs() < 0.04, "share {none}");
    let mut cfg = tiny("Toy-v0");
    cfg.start_share = 1.5;
    assert!(cfg.validate().is_err());
}

#[test]
fn inverse_dynamics_recovers_the_actions_of_a_linear_system() {
    let _g = setup();
    let (ds, _, _) = linear_dataset(40, 1);
    let mut cfg = tiny("Toy-v0");
    cfg.normalizer = d3d_core::sequence::NormalizerKind::Gaussian;
    cfg.invdyn.hidden = 64;
    cfg.batch_size = 64;
    cfg.lr = 2e-3;
    cfg.ema_every = 1;
    cfg.ema_start = usize::MAX;
    let meta = D3dModel::fit_meta(&ds, &cfg);
    let mut model = D3dModel::new(&cfg, meta, Device::Cpu).expect("model");
    let data = TrainData::new(&ds, &cfg, &model.meta.normalizer, Device::Cpu).expect("data");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    tch::manual_seed(0);
    for _ in 0..1500 {
        let b = data.sample(&mut rng, cfg.batch_size, cfg.history);
        model.train_step(&b).expect("step");
    }
    // held-out transitions of the same system, through the planner (raw states in, actions out)
    let (test, _, _) = linear_dataset(4, 99);
    let mut planner = DiffusionPlanner::new(model);
    let pairs: Vec<(Vec<f64>, Vec<f64>)> = (0..test.len())
        .filter(|i| i % 50 != 49)
        .map(|i| {
            let f = |r: &[f32]| r.iter().map(|x| f64::from(*x)).collect::<Vec<f64>>();
            (f(test.observation(i)), f(test.observation(i + 1)))
        })
        .collect();
    let acts = planner.inverse(&pairs).expect("inverse");
    let mut se = 0.0;
    let mut n = 0;
    for (k, i) in (0..test.len()).filter(|i| i % 50 != 49).enumerate() {
        for (p, t) in acts[k].iter().zip(test.action(i)) {
            se += f64::from(p - t).powi(2);
            n += 1;
        }
    }
    let mse = se / f64::from(n);
    eprintln!("inverse dynamics MSE {mse:.5}");
    // the actions have variance 1/3; the bound is 3% of it
    assert!(mse < 0.01, "inverse dynamics MSE {mse}");
}

/// `prediction` is optional in a config.toml (runs saved before it existed are ε models) and
/// `x0` selects the x_0 form.
#[test]
fn prediction_defaults_to_epsilon_in_a_config_without_it() {
    let cfg = tiny("Toy-v0");
    let text = toml::to_string(&cfg).expect("serialize");
    assert!(text.contains("prediction = \"epsilon\""), "{text}");
    let old: String = text
        .lines()
        .filter(|l| !l.starts_with("prediction"))
        .map(|l| format!("{l}\n"))
        .collect();
    let back: D3dConfig = toml::from_str(&old).expect("parse");
    assert_eq!(back.prediction, Prediction::Epsilon);
    assert_eq!(back, cfg);
    let x0: D3dConfig = toml::from_str(&old.replacen("env = ", "prediction = \"x0\"\nenv = ", 1))
        .expect("parse x0");
    assert_eq!(x0.prediction, Prediction::X0);
    assert!(
        toml::from_str::<D3dConfig>(&old.replacen("env = ", "prediction = \"v\"\nenv = ", 1))
            .is_err()
    );
}

#[test]
fn config_errors_name_the_problem() {
    let mut c = tiny("Hopper-v4");
    c.target_return = 2.0;
    let e = c.validate().expect_err("target 2.0");
    assert!(e.to_string().contains("target return"), "{e}");
    let mut c = tiny("Hopper-v4");
    c.history = c.horizon;
    let e = c.validate().expect_err("H ≤ C");
    assert!(
        e.to_string().contains("horizon shorter than the history"),
        "{e}"
    );
    let mut c = tiny("Hopper-v4");
    c.horizon = 10;
    c.history = 2;
    c.unet.dim_mults = vec![1, 2, 4];
    assert!(c.validate().is_err(), "10 is not a multiple of 4");
    let model = D3dModel::new(&tiny("Toy-v0"), identity_meta(3, 1), Device::Cpu).expect("model");
    assert!(DiffusionPlanner::new(model)
        .with_target_return(-0.1)
        .is_err());
}

#[test]
fn planner_keeps_the_history_and_save_load_round_trips() {
    let _g = setup();
    let (ds, _, _) = linear_dataset(4, 3);
    let dir = tempfile::tempdir().expect("tmp");
    let mut cfg = tiny("Toy-v0");
    cfg.train_steps = 10;
    let model = train_d3d(&cfg, &ds, dir.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("train");
    for f in [
        "config.toml",
        "metrics.jsonl",
        "model.safetensors",
        "model.json",
        "state.json",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    let loaded = D3dModel::load(dir.path(), Device::Cpu, false).expect("load");
    assert_eq!(loaded.step(), 10);
    assert_eq!(loaded.meta, model.meta);
    let mut p = DiffusionPlanner::new(loaded);
    let hist = vec![
        vec![vec![0.1, 0.2, 0.3]],
        vec![vec![0.0, -0.5, 0.2], vec![0.3, 0.1, -0.2]],
    ];
    let plans = p.plan(&hist).expect("plan");
    assert_eq!(plans.len(), 2);
    for (pl, hs) in plans.iter().zip(&hist) {
        assert_eq!(pl.len(), cfg.horizon);
        assert_eq!(&pl[..hs.len()], &hs[..]);
        assert!(pl.iter().flatten().all(|x| x.is_finite()));
    }
    assert!(p.plan(&[vec![vec![0.0; 3]; 3]]).is_err(), "longer than C");
    let acts = p.inverse(&[(vec![0.0; 3], vec![0.1; 3])]).expect("inverse");
    assert_eq!(acts[0].len(), 2);

    // a history cap: the same plan for a history within it, longer ones refused, the cap
    // bounded by the run's C
    let capped = |c: usize| {
        let m = D3dModel::load(dir.path(), Device::Cpu, false).expect("load");
        DiffusionPlanner::new(m).with_history(c)
    };
    let mut one = capped(1).expect("cap 1");
    assert_eq!((one.history(), p.history()), (1, cfg.history));
    let single = vec![vec![vec![0.1, 0.2, 0.3]]];
    tch::manual_seed(5);
    let a = p.plan(&single).expect("plan");
    tch::manual_seed(5);
    let b = one.plan(&single).expect("plan capped");
    assert_eq!(a, b);
    assert!(
        one.plan(&hist[1..]).is_err(),
        "two states past a cap of one"
    );
    for bad in [0, cfg.history + 1] {
        let e = capped(bad).err().expect("out of range").to_string();
        assert!(e.contains("history"), "{e}");
    }

    // a corrupt checkpoint is an error naming the file
    std::fs::write(dir.path().join("model.safetensors"), b"not a checkpoint").expect("write");
    let e = D3dModel::load(dir.path(), Device::Cpu, false)
        .err()
        .expect("corrupt");
    assert!(e.to_string().contains("model.safetensors"), "{e}");
}

/// `plan_space = "differences"`: the step statistics are those of the data's consecutive
/// normalized states, encode and decode are inverses, the planner's plans keep the history
/// and come back from a saved run, and the bad combinations are refused.
#[test]
fn differences_plan_space_fits_round_trips_and_validates() {
    let _g = setup();
    let (ds, _, _) = linear_dataset(6, 4);
    let mut cfg = tiny("Toy-v0");
    cfg.normalizer = d3d_core::sequence::NormalizerKind::Gaussian;
    cfg.plan_space = PlanSpace::Differences;
    cfg.train_steps = 10;
    let meta = D3dModel::fit_meta(&ds, &cfg);
    let st = meta.differences.clone().expect("step statistics");
    // by hand: the steps within the 6 episodes of 50, none across an episode's end
    let norm = |i: usize, j: usize| {
        meta.normalizer
            .normalize_one(j, f64::from(ds.observation(i)[j]))
    };
    for j in 0..3 {
        let steps: Vec<f64> = (0..ds.len())
            .filter(|i| i % 50 != 49)
            .map(|i| norm(i + 1, j) - norm(i, j))
            .collect();
        let n = steps.len() as f64;
        let mean = steps.iter().sum::<f64>() / n;
        let var = steps.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        assert!((st.mean[j] - mean).abs() < 1e-9, "dim {j} mean");
        assert!((st.std[j] - var.sqrt()).abs() < 1e-9, "dim {j} std");
        let max = steps
            .iter()
            .map(|x| ((x - mean) / var.sqrt()).abs())
            .fold(0.0, f64::max);
        assert!((st.max[j] - max).abs() < 1e-6, "dim {j} bound");
    }
    let model = D3dModel::new(&cfg, meta.clone(), Device::Cpu).expect("model");
    let x = Tensor::randn([2, 8, 3], (Kind::Float, Device::Cpu)) * 0.5;
    let back = model.decode(&model.encode(&x));
    assert!((back - &x).abs().max().double_value(&[]) < 1e-5);
    let z = model.encode(&x);
    let std = Tensor::from_slice(&st.std.iter().map(|v| *v as f32).collect::<Vec<_>>());
    let mean = Tensor::from_slice(&st.mean.iter().map(|v| *v as f32).collect::<Vec<_>>());
    let want = (x.select(1, 3) - x.select(1, 2) - mean) / std;
    assert!((z.select(1, 3) - want).abs().max().double_value(&[]) < 1e-5);
    assert!(
        (z.select(1, 0) - x.select(1, 0))
            .abs()
            .max()
            .double_value(&[])
            < 1e-7
    );

    // a model without its statistics, and a two-level one, are refused with the key named
    let mut bare = meta.clone();
    bare.differences = None;
    let e = D3dModel::new(&cfg, bare, Device::Cpu)
        .err()
        .expect("no statistics");
    assert!(e.to_string().contains("differences"), "{e}");
    let mut two = cfg.clone();
    two.horizon = 8;
    two.history = 2;
    two.coarse = Some(CoarseConfig {
        stride: 4,
        tokens: 4,
        backbone: Backbone::Unet,
        unet: cfg.unet.clone(),
        transformer: None,
    });
    let e = two.validate().expect_err("differences with a coarse level");
    assert!(e.to_string().contains("plan_space"), "{e}");

    // trained, saved, loaded: the statistics come back and plans keep the history exactly
    let dir = tempfile::tempdir().expect("tmp");
    train_d3d(&cfg, &ds, dir.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("train");
    let text = std::fs::read_to_string(dir.path().join("config.toml")).expect("config");
    assert!(text.contains("plan_space = \"differences\""), "{text}");
    let loaded = D3dModel::load(dir.path(), Device::Cpu, false).expect("load");
    assert_eq!(loaded.meta.differences, Some(st));
    let mut p = DiffusionPlanner::new(loaded);
    let hist = vec![
        vec![vec![0.1, 0.2, 0.3]],
        vec![vec![0.0, -0.5, 0.2], vec![0.3, 0.1, -0.2]],
    ];
    let plans = p.plan(&hist).expect("plan");
    for (pl, hs) in plans.iter().zip(&hist) {
        assert_eq!(pl.len(), cfg.horizon);
        assert_eq!(&pl[..hs.len()], &hs[..]);
        assert!(pl.iter().flatten().all(|x| x.is_finite()));
    }
}

#[test]
fn warm_started_plans_start_from_the_hint() {
    // An untrained model: a cold plan is noise, a plan warm-started at k0 = 0 (ᾱ₀ ≈ 1, one
    // step) must stay next to the hint; the inpainted history stays exact either way.
    let _g = setup();
    let mut cfg = tiny("Toy-v0");
    // K = 200: √(1 − ᾱ₀) ≈ 0.016 (K = 10 would noise the hint by 0.17)
    cfg.diffusion_steps = 200;
    cfg.sampler.warm_start = Some(WarmStartConfig { k0: 0, steps: 1 });
    let model = D3dModel::new(&cfg, identity_meta(3, 2), Device::Cpu).expect("model");
    let mut p = DiffusionPlanner::new(model);
    let h = cfg.horizon;
    let hint: Vec<Vec<f64>> = (0..h)
        .map(|k| {
            let x = k as f64 / h as f64;
            vec![0.8 * x - 0.4, 0.5 - x, 0.3 * (3.0 * x).sin()]
        })
        .collect();
    let hist = vec![hint[..2].to_vec()];
    let gap = |plan: &[Vec<f64>]| {
        plan.iter()
            .zip(&hint)
            .skip(2)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max)
    };
    let warm = p.plan_warm(&hist, &[Some(hint.clone())]).expect("warm");
    let cold = p.plan_warm(&hist, &[None]).expect("cold");
    assert_eq!(&warm[0][..2], &hint[..2]);
    assert!(
        gap(&warm[0]) < 0.05,
        "warm plan {} from its hint",
        gap(&warm[0])
    );
    assert!(
        gap(&cold[0]) > 0.3,
        "cold plan only {} from the hint",
        gap(&cold[0])
    );
    // k0 must lie below K
    cfg.sampler.warm_start = Some(WarmStartConfig {
        k0: cfg.diffusion_steps,
        steps: 1,
    });
    let e = cfg.validate().expect_err("k0 = K");
    assert!(e.to_string().contains("warm start"), "{e}");
}

#[test]
fn resumed_training_equals_the_uninterrupted_run() {
    let _g = setup();
    let (ds, _, _) = linear_dataset(4, 5);
    let mut cfg = tiny("Toy-v0");
    cfg.train_steps = 30;
    let full = tempfile::tempdir().expect("tmp");
    train_d3d(&cfg, &ds, full.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("full");
    let part = tempfile::tempdir().expect("tmp");
    let mut first = cfg.clone();
    first.train_steps = 20;
    train_d3d(&first, &ds, part.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("first");
    // a second start without resume is refused
    assert!(
        train_d3d(&first, &ds, part.path(), false, Device::Cpu, &mut |_| {
            ControlFlow::Continue(())
        })
        .is_err()
    );
    let mut steps = Vec::new();
    train_d3d(&cfg, &ds, part.path(), true, Device::Cpu, &mut |p| {
        steps.push(p.step);
        ControlFlow::Continue(())
    })
    .expect("resume");
    assert_eq!(steps, (21..=30).collect::<Vec<_>>());
    let read = |d: &std::path::Path| {
        let mut v = Tensor::read_safetensors(d.join("model.safetensors")).expect("read");
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let (a, b) = (read(full.path()), read(part.path()));
    assert_eq!(a.len(), b.len());
    for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs after resume");
    }
    // a run of another seed is refused on resume
    let mut other = cfg.clone();
    other.seed = 7;
    assert!(
        train_d3d(&other, &ds, part.path(), true, Device::Cpu, &mut |_| {
            ControlFlow::Continue(())
        })
        .is_err()
    );
}

#[test]
#[ignore = "benchmark: run in release with --ignored --nocapture"]
fn bench_cpu_preset() {
    let threads: i32 = std::env::var("D3D_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    tch::set_num_threads(threads);
    let mut cfg = Preset::Cpu.config("Hopper-v4");
    // D3D_BENCH_DDIM=steps and D3D_BENCH_MULTS=1,2 try other sizes
    if let Some(k) = std::env::var("D3D_BENCH_DDIM")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        cfg.sampler.sampler = Sampler::Ddim { steps: k, eta: 0.0 };
    }
    if let Ok(m) = std::env::var("D3D_BENCH_MULTS") {
        cfg.unet.dim_mults = m.split(',').filter_map(|x| x.parse().ok()).collect();
    }
    let mut model = D3dModel::new(&cfg, identity_meta(11, 3), Device::Cpu).expect("model");
    let (h, c, b) = (
        cfg.horizon as i64,
        cfg.history as i64,
        cfg.batch_size as i64,
    );
    let batch = SequenceBatch {
        actions: None,
        states: Tensor::randn([b, h, 11], (Kind::Float, Device::Cpu)).clamp(-1.0, 1.0),
        returns: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
        history: Tensor::randint_low(1, c + 1, [b], (Kind::Int64, Device::Cpu)),
        s: Tensor::randn([b, 11], (Kind::Float, Device::Cpu)),
        s_next: Tensor::randn([b, 11], (Kind::Float, Device::Cpu)),
        a: Tensor::randn([b, 3], (Kind::Float, Device::Cpu)),
        coarse: None,
    };
    for _ in 0..5 {
        model.train_step(&batch).expect("step");
    }
    let n = 50;
    let t0 = Instant::now();
    for _ in 0..n {
        model.train_step(&batch).expect("step");
    }
    let train_ms = t0.elapsed().as_secs_f64() * 1e3 / f64::from(n);
    let mut p = DiffusionPlanner::new(model);
    let hist = vec![vec![vec![0.1; 11]; cfg.history]];
    for _ in 0..5 {
        p.plan(&hist).expect("plan");
    }
    let t0 = Instant::now();
    for _ in 0..n {
        p.plan(&hist).expect("plan");
        p.inverse(&[(vec![0.1; 11], vec![0.2; 11])]).expect("inv");
    }
    let decide_ms = t0.elapsed().as_secs_f64() * 1e3 / f64::from(n);
    let hist10 = vec![vec![vec![0.1; 11]; cfg.history]; 10];
    let t0 = Instant::now();
    for _ in 0..10 {
        p.plan(&hist10).expect("plan");
    }
    let decide10_ms = t0.elapsed().as_secs_f64() * 1e3 / 10.0;
    println!(
        "cpu preset (mults {:?}), {threads} threads: train step {train_ms:.2} ms (batch {b}), one decision \
         {decide_ms:.2} ms (CFG pair, {:?}), 10 envs batched {decide10_ms:.2} ms",
        cfg.unet.dim_mults,
        cfg.sampler.sampler
    );
}

/// The tiny preset with a coarse level: C = 2, fine H = 8, coarse 6 states 4 steps apart.
fn two_level(env: &str) -> D3dConfig {
    let mut cfg = tiny(env);
    cfg.coarse = Some(CoarseConfig {
        stride: 4,
        tokens: 6,
        unet: cfg.unet.clone(),
        backbone: Default::default(),
        transformer: None,
    });
    cfg
}

/// The two-level model overfits one trajectory of 22 states: the fine plan runs from the given
/// state to the coarse plan's next state, and past it the plan is the coarse plan interpolated
/// (both levels reproduce the trajectory, so the plan's end points match it).
#[test]
fn two_level_model_overfits_one_trajectory_and_the_plan_follows_it() {
    let _g = setup();
    two_level_overfit(Backbone::Unet);
    two_level_overfit(Backbone::Transformer);
}

/// The two-level test with `backbone` on both levels.
fn two_level_overfit(backbone: Backbone) {
    let mut cfg = two_level("Toy-v0");
    for u in [
        &mut cfg.unet,
        &mut cfg.coarse.as_mut().expect("coarse").unet,
    ] {
        *u = UnetConfig {
            dim: 16,
            dim_mults: vec![1, 2],
            condition_dropout: 0.0,
            ..UnetConfig::default()
        };
    }
    cfg.backbone = backbone;
    cfg.transformer = Some(small_transformer());
    if let Some(k) = cfg.coarse.as_mut() {
        k.backbone = backbone;
        k.transformer = Some(small_transformer());
    }
    cfg.prediction = Prediction::X0;
    cfg.diffusion_steps = 20;
    cfg.lr = 2e-3;
    cfg.ema_every = 1;
    cfg.ema_start = usize::MAX;
    cfg.sampler.sampler = Sampler::Ddim {
        steps: 10,
        eta: 0.0,
    };
    let len = cfg.plan_length();
    assert_eq!(len, 2 + 5 * 4);
    let mut model = D3dModel::new(&cfg, identity_meta(3, 1), Device::Cpu).expect("model");
    // s_t = (0.8 sin(0.15t), 0.8 cos(0.15t), 0.02t − 0.2), t = 0..22
    let traj: Vec<f32> = (0..len)
        .flat_map(|t| {
            let t = t as f32;
            [
                0.8 * (0.15 * t).sin(),
                0.8 * (0.15 * t).cos(),
                0.02 * t - 0.2,
            ]
        })
        .collect();
    let x = Tensor::from_slice(&traj).reshape([1, len as i64, 3]);
    let b = 16;
    let coarse_rows = Tensor::from_slice(&[0i64, 4, 8, 12, 16, 20]);
    let batch = SequenceBatch {
        actions: None,
        states: x.narrow(1, 0, 8).repeat([b, 1, 1]),
        returns: Tensor::full([b, 1], 0.5, (Kind::Float, Device::Cpu)),
        history: Tensor::ones([b], (Kind::Int64, Device::Cpu)),
        s: x.narrow(1, 0, 1).squeeze_dim(1).repeat([b, 1]),
        s_next: x.narrow(1, 1, 1).squeeze_dim(1).repeat([b, 1]),
        a: Tensor::zeros([b, 1], (Kind::Float, Device::Cpu)),
        coarse: Some((
            x.index_select(1, &coarse_rows).repeat([b, 1, 1]),
            Tensor::full([b, 1], 0.5, (Kind::Float, Device::Cpu)),
        )),
    };
    tch::manual_seed(0);
    let mut last = Default::default();
    for _ in 0..1500 {
        last = model.train_step(&batch).expect("step");
    }
    let d3d_nn::d3d::Losses {
        diffusion, coarse, ..
    } = last;
    assert!(
        diffusion < 0.05 && coarse > 0.0 && coarse < 0.05,
        "{last:?}"
    );
    // a one-level batch for a two-level model is refused
    let one = SequenceBatch {
        actions: None,
        coarse: None,
        ..batch
    };
    assert!(model.train_step(&one).is_err());

    let hist = x.narrow(1, 0, 2).repeat([4, 1, 1]);
    let ones = Tensor::ones([4], (Kind::Int64, Device::Cpu));
    let returns = Tensor::full([4, 1], 0.5, (Kind::Float, Device::Cpu));
    let got = model
        .sample_normalized(&hist, &ones, &returns, None, Some(1))
        .expect("sample");
    assert_eq!(got.size(), [4, len as i64, 3]);
    // the given state, then the fine plan to position 4 and the coarse plan interpolated
    // between its states at 4, 8, ..., 20; past 20 its last state
    let want = |k: usize| -> Vec<f32> {
        let k = k.min(20);
        let (lo, frac) = if k <= 4 {
            (k, 0.0)
        } else {
            (k - k % 4, (k % 4) as f32 / 4.0)
        };
        let hi = if frac > 0.0 { lo + 4 } else { lo };
        (0..3)
            .map(|j| traj[lo * 3 + j] * (1.0 - frac) + traj[hi * 3 + j] * frac)
            .collect()
    };
    let want: Vec<f32> = (0..len).flat_map(want).collect();
    let want = Tensor::from_slice(&want).reshape([1, len as i64, 3]);
    let err = (&got - want.repeat([4, 1, 1]))
        .abs()
        .max()
        .double_value(&[]);
    assert!(err < 0.1, "max error {err}");
    assert!(got.narrow(1, 0, 1).equal(&hist.narrow(1, 0, 1)));
    // the fine plan's end point is the coarse plan's state: the interpolation starts there
    let at4 = got.select(1, 4);
    let mid = (got.select(1, 4) + got.select(1, 8)) * 0.5;
    assert!((got.select(1, 6) - mid).abs().max().double_value(&[]) < 1e-5);
    assert!((at4 - x.select(1, 4)).abs().max().double_value(&[]) < 0.1);
}

/// A two-level run: the planner's plans span the coarse horizon, warm hints of that length are
/// taken, resume equals the uninterrupted run, and config errors name the coarse keys.
#[test]
fn two_level_planner_resumes_and_validates() {
    let _g = setup();
    let (ds, _, _) = linear_dataset(4, 5);
    let mut cfg = two_level("Toy-v0");
    cfg.train_steps = 20;
    cfg.sampler.warm_start = Some(WarmStartConfig { k0: 3, steps: 2 });
    let full = tempfile::tempdir().expect("tmp");
    train_d3d(&cfg, &ds, full.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("full");
    let metrics = std::fs::read_to_string(full.path().join("metrics.jsonl")).expect("metrics");
    assert!(metrics.contains("loss/coarse"), "{metrics}");
    let part = tempfile::tempdir().expect("tmp");
    let mut first = cfg.clone();
    first.train_steps = 10;
    train_d3d(&first, &ds, part.path(), false, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("first");
    train_d3d(&cfg, &ds, part.path(), true, Device::Cpu, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("resume");
    let read = |d: &std::path::Path| {
        let mut v = Tensor::read_safetensors(d.join("model.safetensors")).expect("read");
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let (a, b) = (read(full.path()), read(part.path()));
    assert!(a.iter().any(|(n, _)| n.starts_with("model.coarse.")));
    assert!(a.iter().any(|(n, _)| n.starts_with("ema.coarse.")));
    for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "{na} differs after resume");
    }

    let model = D3dModel::load(full.path(), Device::Cpu, false).expect("load");
    assert_eq!(model.cfg.coarse, cfg.coarse);
    let mut p = DiffusionPlanner::new(model);
    let len = cfg.plan_length();
    assert_eq!(p.horizon(), len);
    let hist = vec![
        vec![vec![0.1, 0.2, 0.3]],
        vec![vec![0.0, -0.5, 0.2], vec![0.3, 0.1, -0.2]],
    ];
    let cold = p.plan(&hist).expect("plan");
    let hints: Vec<Option<Vec<Vec<f64>>>> = cold.iter().cloned().map(Some).collect();
    let warm = p.plan_warm(&hist, &hints).expect("warm plan");
    for plans in [&cold, &warm] {
        for (pl, hs) in plans.iter().zip(&hist) {
            assert_eq!(pl.len(), len);
            assert_eq!(&pl[..hs.len()], &hs[..]);
            assert!(pl.iter().flatten().all(|x| x.is_finite()));
        }
    }

    let text = toml::to_string(&cfg).expect("toml");
    assert!(text.contains("[coarse]"), "{text}");
    assert_eq!(toml::from_str::<D3dConfig>(&text).expect("parse"), cfg);
    assert!(!toml::to_string(&tiny("Toy-v0"))
        .expect("toml")
        .contains("coarse"));
    let bad = |f: &dyn Fn(&mut D3dConfig), what: &str| {
        let mut c = two_level("Toy-v0");
        f(&mut c);
        let e = c.validate().expect_err(what).to_string();
        assert!(e.contains(what), "{e}");
    };
    bad(&|c| c.horizon = 4, "C + coarse.stride");
    bad(
        &|c| c.coarse.as_mut().expect("coarse").tokens = 5,
        "coarse.unet",
    );
    bad(
        &|c| c.coarse.as_mut().expect("coarse").stride = 1,
        "coarse.stride",
    );
}

/// One training step of a tiny Gaussian-normalized model on a linear toy dataset, its config
/// edited by `edit`; the same batch and diffusion noise for every edit.
fn one_toy_step(edit: impl FnOnce(&mut D3dConfig)) -> d3d_nn::d3d::Losses {
    let (ds, _, _) = linear_dataset(4, 5);
    let mut cfg = tiny("Toy-v0");
    cfg.normalizer = d3d_core::sequence::NormalizerKind::Gaussian;
    cfg.sampler.clip_denoised = false;
    edit(&mut cfg);
    let meta = D3dModel::fit_meta(&ds, &cfg);
    let data = TrainData::new(&ds, &cfg, &meta.normalizer, Device::Cpu).expect("data");
    let mut model = D3dModel::new(&cfg, meta, Device::Cpu).expect("model");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let batch = data.sample(&mut rng, cfg.batch_size, cfg.history);
    tch::manual_seed(3);
    model.train_step(&batch).expect("step")
}

/// `history_noise`: noise lands on the inpainted states before each window's current one and
/// nowhere else, at the std asked for; a training step with it differs from one without; a
/// negative value, or one with a plan of differences, is refused; the key is left out at 0.
#[test]
fn history_noise_noises_only_the_states_before_the_current_one() {
    let _g = setup();
    tch::manual_seed(1);
    let (b, c, obs) = (4000i64, 4i64, 3i64);
    let hist = Tensor::randn([b, c, obs], (Kind::Float, Device::Cpu));
    let lengths = Tensor::from_slice(&[1i64, 2, 3, 4]).repeat([b / 4]);
    let noised = noised_history(&hist, &lengths, 0.3);
    let diff = noised - &hist;
    let mut moved = Vec::new();
    for row in 0..4 {
        let len = row + 1;
        for j in 0..c {
            // rows row, row + 4, ...: one history length
            let d = diff
                .narrow(0, row, b - row)
                .slice(0, 0, None, 4)
                .select(1, j);
            let max = d.abs().max().double_value(&[]);
            if j < len - 1 {
                let std = d.std(true).double_value(&[]);
                assert!(
                    (std - 0.3).abs() < 0.02,
                    "length {len}, position {j}: std {std}"
                );
                moved.push((len, j));
            } else {
                assert_eq!(max, 0.0, "length {len}, position {j} must stay");
            }
        }
    }
    assert_eq!(
        moved.len(),
        6,
        "1 + 2 + 3 noised positions over the four lengths"
    );

    let step = |noise: f64| {
        one_toy_step(|cfg| {
            cfg.history = 3;
            cfg.history_noise = noise;
        })
    };
    assert_ne!(step(0.0).diffusion, step(0.5).diffusion);
    let mut c = tiny("Toy-v0");
    c.history_noise = -0.1;
    let e = c.validate().expect_err("negative").to_string();
    assert!(e.contains("history_noise"), "{e}");
    let mut c = tiny("Toy-v0");
    c.history_noise = 0.1;
    c.plan_space = PlanSpace::Differences;
    let e = c.validate().expect_err("differences").to_string();
    assert!(e.contains("history_noise"), "{e}");
    assert!(!toml::to_string(&tiny("Toy-v0"))
        .expect("toml")
        .contains("history_noise"));
}

/// `inverse_noise`: f_φ trains on noised next states; the diffusion terms draw the same noise
/// as without it, the inverse loss differs, and a negative value is refused.
#[test]
fn inverse_noise_noises_only_the_inverse_dynamics_pairs() {
    let _g = setup();
    let step = |noise: f64| one_toy_step(|cfg| cfg.inverse_noise = noise);
    let (plain, noised) = (step(0.0), step(0.5));
    assert_eq!(plain.diffusion, noised.diffusion);
    assert_ne!(plain.inverse, noised.inverse);
    let mut c = tiny("Toy-v0");
    c.inverse_noise = -0.1;
    let e = c.validate().expect_err("negative").to_string();
    assert!(e.contains("inverse_noise"), "{e}");
    assert!(!toml::to_string(&tiny("Toy-v0"))
        .expect("toml")
        .contains("inverse_noise"));
}

/// `plan_actions`: the rows are [s, a], the history fixes the states only, and the current
/// row's action carries `action_weight`; a tiny model overfits one trajectory with its actions,
/// its plans return them, and Algorithm 1's agent acts with the plan's a_t; bad combinations
/// are refused and the keys are absent from a config without them.
#[test]
fn plan_actions_plans_and_acts_with_the_trajectory_actions() {
    let _g = setup();
    use d3d_core::eval::Agent;
    use d3d_core::planning::{D3dAgent, Estimation};
    use d3d_nn::diffusion::Inpaint;

    // loss weights: rows 0..len fix 3 state columns; a_t (row len − 1) weighs 10
    let hist = Tensor::zeros([1, 2, 5], (Kind::Float, Device::Cpu));
    let len = Tensor::from_slice(&[2i64]);
    let w = Inpaint::prefix(&hist, &len, 4)
        .expect("prefix")
        .states_only(3, 10.0)
        .expect("columns")
        .loss_weight();
    let w: Vec<f32> = Vec::try_from(w.flatten(0, -1)).expect("weights");
    let row = |r: usize| w[r * 5..(r + 1) * 5].to_vec();
    assert_eq!(row(0), vec![0.0, 0.0, 0.0, 1.0, 1.0]);
    assert_eq!(row(1), vec![0.0, 0.0, 0.0, 10.0, 10.0]);
    assert_eq!(row(2), vec![1.0; 5]);
    assert!(Inpaint::prefix(&hist, &len, 4)
        .expect("prefix")
        .states_only(6, 1.0)
        .is_err());

    let h = 8i64;
    let mut cfg = overfit_config(Prediction::X0);
    cfg.plan_actions = true;
    cfg.action_weight = 10.0;
    cfg.sampler.sampler = Sampler::Ddim {
        steps: 10,
        eta: 0.0,
    };
    let mut model = D3dModel::new(&cfg, identity_meta(3, 1), Device::Cpu).expect("model");
    let traj = toy_trajectory(h);
    let acts: Vec<f32> = (0..h).map(|t| 0.6 * (0.5 * t as f32).cos()).collect();
    let x = Tensor::from_slice(&traj).reshape([1, h, 3]);
    let a = Tensor::from_slice(&acts).reshape([1, h, 1]);
    let b = 16;
    let batch = SequenceBatch {
        states: x.repeat([b, 1, 1]),
        returns: Tensor::full([b, 1], 0.5, (Kind::Float, Device::Cpu)),
        history: Tensor::ones([b], (Kind::Int64, Device::Cpu)),
        s: x.narrow(1, 0, 1).squeeze_dim(1).repeat([b, 1]),
        s_next: x.narrow(1, 1, 1).squeeze_dim(1).repeat([b, 1]),
        a: a.narrow(1, 0, 1).squeeze_dim(1).repeat([b, 1]),
        coarse: None,
        actions: Some(a.repeat([b, 1, 1])),
    };
    let states_only = SequenceBatch {
        states: batch.states.shallow_clone(),
        returns: batch.returns.shallow_clone(),
        history: batch.history.shallow_clone(),
        s: batch.s.shallow_clone(),
        s_next: batch.s_next.shallow_clone(),
        a: batch.a.shallow_clone(),
        coarse: None,
        actions: None,
    };
    assert!(
        model.train_step(&states_only).is_err(),
        "a batch without actions"
    );
    tch::manual_seed(0);
    let mut last = 0.0;
    for _ in 0..1500 {
        last = model.train_step(&batch).expect("step").diffusion;
    }
    assert!(last < 0.05, "diffusion loss {last}");
    let ones = Tensor::ones([4], (Kind::Int64, Device::Cpu));
    let returns = Tensor::full([4, 1], 0.5, (Kind::Float, Device::Cpu));
    let hist = x.narrow(1, 0, cfg.history as i64).repeat([4, 1, 1]);
    let got = model
        .sample_normalized(&hist, &ones, &returns, None, Some(1))
        .expect("sample");
    assert_eq!(got.size(), [4, h, 4]);
    let want = Tensor::cat(&[&x, &a], 2).repeat([4, 1, 1]);
    let err = (&got - &want).abs().max().double_value(&[]);
    assert!(err < 0.1, "max error of the [s, a] plan {err}");
    // the history's state is exact, its action is the model's
    let s0 = (got.select(1, 0).narrow(1, 0, 3) - x.select(1, 0).repeat([4, 1]))
        .abs()
        .max()
        .double_value(&[]);
    assert_eq!(s0, 0.0);

    // through the planner and Algorithm 1: plans are states, the agent acts with the plan's a_t
    let mut p = DiffusionPlanner::new(model);
    p.action_bounds = Some((vec![-1.0], vec![0.5]));
    let s0: Vec<f64> = traj[..3].iter().map(|v| f64::from(*v)).collect();
    let plans = p.plan(&[vec![s0.clone()]]).expect("plan");
    assert!(plans[0].iter().all(|s| s.len() == 3));
    let planned = p.take_actions().expect("actions");
    assert_eq!((planned.len(), planned[0].len()), (1, h as usize));
    // a_0 = 0.6 is above the bound 0.5
    assert_eq!(planned[0][0], vec![0.5]);
    assert!(p.take_actions().is_none(), "taken once");
    p.action_bounds = None;
    // the replans after the first start from the previous plan's [s, a] rows
    p.model.cfg.sampler.warm_start = Some(WarmStartConfig { k0: 9, steps: 5 });
    let mut agent = D3dAgent::new(p, Estimation::Iterative).expect("agent");
    agent.reset(&[0], std::slice::from_ref(&s0)).expect("reset");
    let a0 = agent.act(&[Some(s0)], &[0.0], &[true]).expect("act");
    assert!(
        (a0[0][0] - acts[0]).abs() < 0.1,
        "a_0 {a0:?} against {}",
        acts[0]
    );
    // a dropped step: estimated, replanned warm from the [s, a] hint, acted on
    let a1 = agent.act(&[None], &[0.0], &[true]).expect("act");
    assert!(
        (a1[0][0] - acts[1]).abs() < 0.1,
        "a_1 {a1:?} against {}",
        acts[1]
    );

    // refused: with a coarse level, with differences, a weight ≤ 0; absent keys by default
    let mut bad = tiny("Toy-v0");
    bad.plan_actions = true;
    bad.plan_space = PlanSpace::Differences;
    assert!(bad.validate().is_err());
    let mut bad = two_level("Toy-v0");
    bad.plan_actions = true;
    assert!(bad.validate().is_err());
    let mut bad = tiny("Toy-v0");
    bad.action_weight = 0.0;
    let e = bad.validate().expect_err("weight 0").to_string();
    assert!(e.contains("action_weight"), "{e}");
    let text = toml::to_string(&tiny("Toy-v0")).expect("toml");
    assert!(!text.contains("plan_actions") && !text.contains("action_weight"));
    let text = toml::to_string(&cfg).expect("toml");
    let back: D3dConfig = toml::from_str(&text).expect("parse");
    assert_eq!(back, cfg);
}
