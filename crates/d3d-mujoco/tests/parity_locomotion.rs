//! Golden test of the locomotion tasks against Gymnasium 1.4.0 itself.
//!
//! How the reference numbers are made: `tests/ref/locomotion_ref.py` runs under the reference
//! interpreter (`$D3D_PYREF`, default `.deps/pyref/bin/python` of the workspace, which holds
//! gymnasium 1.4.0 + mujoco 3.17.0 + numpy 2) and writes, per case, the state after
//! `reset(seed)` (and for some cases `env.unwrapped.set_state`), the seeded float32 actions, and
//! every observation, reward, `terminated` and `truncated` of the wrapped env. Here each case is
//! replayed from the same (qpos, qvel): observations must agree within 1e-9, rewards within
//! 1e-6, flags exactly.
#![allow(clippy::unwrap_used)]

use d3d_core::Env;
mod common;

use d3d_mujoco::{make, EnvOptions, EnvState};

const OBS_TOL: f64 = 1e-9;
const REWARD_TOL: f64 = 1e-6;

#[derive(serde::Deserialize)]
struct Reference {
    meta: serde_json::Value,
    cases: Vec<Case>,
}

/// One rollout; floats are IEEE bit patterns (f64 as u64, f32 as u32).
#[derive(serde::Deserialize)]
struct Case {
    name: String,
    id: String,
    options: EnvOptions,
    qpos: Vec<u64>,
    qvel: Vec<u64>,
    obs0: Vec<u64>,
    actions: Vec<Vec<u32>>,
    obs: Vec<Vec<u64>>,
    reward: Vec<u64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

fn f64s(bits: &[u64]) -> Vec<f64> {
    bits.iter().map(|b| f64::from_bits(*b)).collect()
}

/// Runs the reference script and parses its output.
fn reference() -> Reference {
    common::run_reference("locomotion_ref.py")
}

/// Largest |a - b| (infinite where exactly one is NaN or the lengths differ).
fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| match (x.is_nan(), y.is_nan()) {
            (true, true) => 0.0,
            (false, false) if x == y => 0.0,
            (false, false) => (x - y).abs(),
            _ => f64::INFINITY,
        })
        .fold(0.0, f64::max)
}

/// Per-env summary of the replayed cases.
#[derive(Default)]
struct Worst {
    obs: f64,
    reward: f64,
    steps: usize,
    terminated: usize,
    truncated: usize,
}

/// Replays one case, asserting every step, and folds its largest errors and flag counts into
/// `worst`.
fn replay(case: &Case, worst: &mut Worst) {
    let mut env = make(&case.id, &case.options).unwrap();
    env.reset(Some(0)).unwrap();
    let state = EnvState {
        qpos: f64s(&case.qpos),
        qvel: f64s(&case.qvel),
        ..Default::default()
    };
    let obs0 = env.set_state(&state).unwrap();
    let err = max_abs_diff(&obs0, &f64s(&case.obs0));
    assert!(
        err <= OBS_TOL,
        "{}: initial obs differs by {err}",
        case.name
    );
    worst.obs = worst.obs.max(err);
    assert_eq!(env.get_state(), state, "{}: get_state", case.name);

    for (t, bits) in case.actions.iter().enumerate() {
        let action: Vec<f32> = bits.iter().map(|b| f32::from_bits(*b)).collect();
        let step = env.step(&action).unwrap();
        let err = max_abs_diff(&step.obs, &f64s(&case.obs[t]));
        assert!(
            err <= OBS_TOL,
            "{} step {t}: obs differs by {err}",
            case.name
        );
        let want = f64::from_bits(case.reward[t]);
        let rerr = max_abs_diff(&[step.reward], &[want]);
        assert!(
            rerr <= REWARD_TOL,
            "{} step {t}: reward {} vs gymnasium {want}",
            case.name,
            step.reward
        );
        assert_eq!(
            step.terminated, case.terminated[t],
            "{} step {t}: terminated",
            case.name
        );
        assert_eq!(
            step.truncated, case.truncated[t],
            "{} step {t}: truncated",
            case.name
        );
        worst.obs = worst.obs.max(err);
        worst.reward = worst.reward.max(rerr);
        worst.steps += 1;
        worst.terminated += usize::from(step.terminated);
        worst.truncated += usize::from(step.truncated);
    }
}

#[test]
fn locomotion_matches_gymnasium() {
    let reference = reference();
    eprintln!("reference: {}", reference.meta);
    let mut per_env: std::collections::BTreeMap<String, Worst> = Default::default();
    for case in &reference.cases {
        let key = format!("{} {:?}", case.id, case.options.use_contact_forces);
        replay(case, per_env.entry(key).or_default());
    }
    for (key, w) in &per_env {
        eprintln!(
            "{key:28} steps {:5}  max |obs err| {:.3e}  max |reward err| {:.3e}  terminated {:4}  truncated {}",
            w.steps, w.obs, w.reward, w.terminated, w.truncated
        );
    }

    // The reference must exercise what the test claims to cover.
    let cases = &reference.cases;
    for id in d3d_mujoco::locomotion::IDS {
        assert!(
            cases.iter().any(|c| c.id == *id),
            "no reference case for {id}"
        );
    }
    for id in ["Hopper-v4", "Walker2d-v4", "Hopper-v5", "Walker2d-v5"] {
        assert!(
            cases.iter().any(|c| {
                c.id == id
                    && c.terminated
                        .iter()
                        .position(|t| *t)
                        .is_some_and(|first| first + 1 < c.terminated.len())
            }),
            "{id}: no case steps on after termination"
        );
    }
    let long: Vec<&Case> = cases.iter().filter(|c| c.actions.len() > 1000).collect();
    assert!(!long.is_empty(), "no case runs past the time limit");
    for c in long {
        let first = c.truncated.iter().position(|t| *t);
        assert_eq!(
            first,
            Some(999),
            "{}: truncated must first fire on step 1000",
            c.name
        );
    }
}

#[test]
fn obs_dims_match_gymnasium() {
    let cfc = EnvOptions {
        use_contact_forces: Some(true),
    };
    let no_cfc = EnvOptions {
        use_contact_forces: Some(false),
    };
    let default = EnvOptions::default();
    let expected: [(&str, &EnvOptions, usize, usize); 11] = [
        ("Hopper-v4", &default, 11, 3),
        ("Walker2d-v4", &default, 17, 6),
        ("HalfCheetah-v4", &default, 17, 6),
        ("Ant-v4", &default, 27, 8),
        ("Ant-v4", &cfc, 111, 8),
        ("Hopper-v5", &default, 11, 3),
        ("Walker2d-v5", &default, 17, 6),
        ("HalfCheetah-v5", &default, 17, 6),
        ("Ant-v5", &default, 105, 8),
        ("Ant-v5", &cfc, 105, 8),
        ("Ant-v5", &no_cfc, 27, 8),
    ];
    for (id, opts, obs_dim, act_dim) in expected {
        let mut env = make(id, opts).unwrap();
        let spec = env.spec().clone();
        assert_eq!(
            (spec.obs_dim, spec.act_dim),
            (obs_dim, act_dim),
            "{id} {opts:?}"
        );
        assert_eq!(spec.max_episode_steps, 1000, "{id}");
        assert_eq!(spec.action_low.len(), act_dim, "{id}");
        assert_eq!(env.reset(Some(0)).unwrap().len(), obs_dim, "{id} {opts:?}");
        let step = env.step(&vec![0.0; act_dim]).unwrap();
        assert_eq!(step.obs.len(), obs_dim, "{id} {opts:?}");
    }
    assert!(
        make("Hopper-v4", &cfc).is_err(),
        "use_contact_forces is Ant-only"
    );
    assert!(d3d_mujoco::locomotion::make("Swimmer-v4", &default)
        .unwrap()
        .is_none());
}

#[test]
fn reset_is_seeded() {
    for id in d3d_mujoco::locomotion::IDS {
        let mut env = make(id, &EnvOptions::default()).unwrap();
        let a = env.reset(Some(7)).unwrap();
        let a_next = env.reset(None).unwrap();
        let b = env.reset(Some(7)).unwrap();
        let b_next = env.reset(None).unwrap();
        let c = env.reset(Some(8)).unwrap();
        assert_eq!(a, b, "{id}: same seed, same first obs");
        assert_eq!(
            a_next, b_next,
            "{id}: reset(None) continues the seeded stream"
        );
        assert_ne!(a, a_next, "{id}: reset(None) draws new noise");
        assert_ne!(a, c, "{id}: different seeds differ");
        // The time limit restarts on reset.
        for _ in 0..999 {
            env.step(&vec![0.0; env.spec().act_dim]).unwrap();
        }
        env.reset(Some(1)).unwrap();
        let step = env.step(&vec![0.0; env.spec().act_dim]).unwrap();
        assert!(!step.truncated, "{id}: reset restarts the time limit");
    }
}

#[test]
fn bad_input_is_an_error() {
    let mut env = make("Hopper-v4", &EnvOptions::default()).unwrap();
    env.reset(Some(0)).unwrap();
    assert!(env.step(&[0.0, 0.0]).is_err());
    assert!(env.step(&[0.0, f32::NAN, 0.0]).is_err());
    let bad = EnvState {
        qpos: vec![0.0; 3],
        qvel: vec![0.0; 6],
        ..Default::default()
    };
    assert!(env.set_state(&bad).is_err());
}
