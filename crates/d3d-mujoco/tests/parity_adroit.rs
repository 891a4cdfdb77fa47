//! Parity of d3d's Adroit tasks with gymnasium-robotics 1.4.2 (gymnasium 1.4.0, MuJoCo 3.17.0).
//!
//! The reference numbers come from `tests/ref/adroit_ref.py`, run here with the Python in
//! `$D3D_PYREF` (default `.deps/pyref/bin/python`, made by scripts/deps.sh). Per task it builds
//! `gymnasium.make(id)`, resets with seeds 0–4, sets noisy or near-goal states through the env's
//! `set_env_state` for some, and steps 200 seeded float32 actions (see the script's header).
//! Each case is replayed here: `make(id)`, `reset(Some(0))`, `set_state(the state Python set)`,
//! then the same actions; every observation entry must agree within 1e-9, every reward within
//! 1e-6, and `terminated`/`truncated`/`success` exactly.
//!
//! Run: `cargo test --release -p d3d-mujoco --test parity_adroit -- --nocapture` (prints the
//! largest errors per task).

use std::collections::BTreeMap;
use std::sync::OnceLock;

mod common;

use d3d_mujoco::{make, EnvOptions, EnvState, MujocoTask};

use d3d_mujoco::adroit::IDS;
const OBS_TOL: f64 = 1e-9;
const REWARD_TOL: f64 = 1e-6;
const STATE_TOL: f64 = 1e-12;

#[derive(serde::Deserialize)]
struct Reference {
    versions: BTreeMap<String, String>,
    rotations: Vec<RotationCase>,
    cases: Vec<Case>,
}

#[derive(serde::Deserialize)]
struct RotationCase {
    euler: Vec<f64>,
    euler2quat: Vec<f64>,
    quat: Vec<f64>,
    quat2euler: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct Case {
    id: String,
    seed: u64,
    setup: Option<String>,
    max_episode_steps: usize,
    obs_dim: usize,
    act_dim: usize,
    /// The state given to `set_env_state` (or that `reset` produced), as exact float reprs.
    set_state: BTreeMap<String, Vec<String>>,
    /// `get_env_state()` after the setup.
    env_state: BTreeMap<String, Vec<f64>>,
    initial_obs: Vec<f64>,
    /// Exact float reprs of the float32 actions.
    actions: Vec<Vec<String>>,
    steps: Vec<RefStep>,
}

#[derive(serde::Deserialize)]
struct RefStep {
    obs: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
    success: bool,
}

impl Case {
    fn name(&self) -> String {
        format!(
            "{} seed {} ({})",
            self.id,
            self.seed,
            self.setup.as_deref().unwrap_or("reset")
        )
    }

    fn initial_state(&self) -> EnvState {
        let mut extra: BTreeMap<String, Vec<f64>> = self
            .set_state
            .iter()
            .map(|(k, v)| (k.clone(), exact(v)))
            .collect();
        let qpos = extra.remove("qpos").expect("reference state has qpos");
        let qvel = extra.remove("qvel").expect("reference state has qvel");
        EnvState { qpos, qvel, extra }
    }

    fn actions(&self) -> Vec<Vec<f32>> {
        // f64 → f32 is exact: the values are float32 numbers.
        self.actions
            .iter()
            .map(|a| exact(a).into_iter().map(|v| v as f32).collect())
            .collect()
    }
}

fn exact(values: &[String]) -> Vec<f64> {
    values
        .iter()
        .map(|s| {
            s.parse::<f64>()
                .unwrap_or_else(|e| panic!("bad float `{s}` in reference: {e}"))
        })
        .collect()
}

/// Runs the reference script once per test binary; panics (never skips) without its Python.
fn reference() -> &'static Reference {
    static REF: OnceLock<Reference> = OnceLock::new();
    REF.get_or_init(|| common::run_reference("adroit_ref.py"))
}

fn new_task(id: &str) -> Box<dyn MujocoTask> {
    make(id, &EnvOptions::default()).unwrap_or_else(|e| panic!("make({id}): {e}"))
}

/// Largest |a − b| over two vectors of the same length.
fn max_err(what: &str, got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f64::max)
}

#[derive(Default)]
struct Errors {
    obs: f64,
    reward: f64,
    state: f64,
    steps: usize,
    truncations: usize,
    successes: usize,
}

/// Replays one case; returns its largest errors (asserting the tolerances on the way).
fn replay(case: &Case) -> Errors {
    let name = case.name();
    let mut env = new_task(&case.id);
    env.reset(Some(0))
        .unwrap_or_else(|e| panic!("{name}: reset: {e}"));
    let state = case.initial_state();
    let obs = env
        .set_state(&state)
        .unwrap_or_else(|e| panic!("{name}: set_state: {e}"));
    let mut errors = Errors {
        obs: max_err(&name, &obs, &case.initial_obs),
        ..Errors::default()
    };
    assert!(
        errors.obs <= OBS_TOL,
        "{name}: initial obs differs by {:e}",
        errors.obs
    );

    // get_state carries what gymnasium-robotics' get_env_state does.
    let got = env.get_state();
    let mut got_map = got.extra.clone();
    got_map.insert("qpos".into(), got.qpos.clone());
    got_map.insert("qvel".into(), got.qvel.clone());
    let got_keys: Vec<_> = got_map.keys().collect();
    let want_keys: Vec<_> = case.env_state.keys().collect();
    assert_eq!(got_keys, want_keys, "{name}: get_state keys");
    for (key, want) in &case.env_state {
        let e = max_err(&format!("{name} state {key}"), &got_map[key], want);
        assert!(e <= STATE_TOL, "{name}: get_state `{key}` differs by {e:e}");
        errors.state = errors.state.max(e);
    }

    for (t, (action, want)) in case.actions().iter().zip(&case.steps).enumerate() {
        let step = env
            .step(action)
            .unwrap_or_else(|e| panic!("{name}: step {t}: {e}"));
        let obs_err = max_err(&name, &step.obs, &want.obs);
        if obs_err > OBS_TOL {
            let worst = step
                .obs
                .iter()
                .zip(&want.obs)
                .enumerate()
                .max_by(|a, b| (a.1 .0 - a.1 .1).abs().total_cmp(&(b.1 .0 - b.1 .1).abs()))
                .map(|(i, (g, w))| format!("obs[{i}] = {g} vs {w}"))
                .unwrap_or_default();
            panic!("{name}: step {t}: obs differs by {obs_err:e} ({worst})");
        }
        let reward_err = (step.reward - want.reward).abs();
        assert!(
            reward_err <= REWARD_TOL,
            "{name}: step {t}: reward {} vs {}",
            step.reward,
            want.reward
        );
        assert_eq!(
            step.terminated, want.terminated,
            "{name}: step {t}: terminated"
        );
        assert_eq!(
            step.truncated, want.truncated,
            "{name}: step {t}: truncated"
        );
        assert_eq!(
            step.success,
            Some(want.success),
            "{name}: step {t}: success"
        );
        errors.obs = errors.obs.max(obs_err);
        errors.reward = errors.reward.max(reward_err);
        errors.steps += 1;
        errors.truncations += usize::from(want.truncated);
        errors.successes += usize::from(want.success);
    }
    errors
}

#[test]
fn adroit_matches_gymnasium_robotics() {
    let reference = reference();
    println!("reference: {:?}", reference.versions);
    // gymnasium-robotics 1.4.2 has the -v1 IDs; -v2 is checked against -v1 below
    for &id in IDS.iter().filter(|id| id.ends_with("-v1")) {
        let cases: Vec<&Case> = reference.cases.iter().filter(|c| c.id == id).collect();
        assert!(cases.len() >= 3, "{id}: too few reference cases");
        let mut total = Errors::default();
        for case in &cases {
            assert!(case.steps.len() >= 200, "{}: short reference", case.name());
            let e = replay(case);
            total.obs = total.obs.max(e.obs);
            total.reward = total.reward.max(e.reward);
            total.state = total.state.max(e.state);
            total.steps += e.steps;
            total.truncations += e.truncations;
            total.successes += e.successes;
        }
        assert!(total.truncations > 0, "{id}: the reference never truncates");
        assert!(total.successes > 0, "{id}: the reference never succeeds");
        println!(
            "{id}: {} cases, {} steps ({} truncated, {} success): max |Δobs| {:.3e}, \
             max |Δreward| {:.3e}, max |Δstate| {:.3e}",
            cases.len(),
            total.steps,
            total.truncations,
            total.successes,
            total.obs,
            total.reward,
            total.state
        );
    }
}

#[test]
fn dims_and_limits_match_paper_and_reference() {
    // D3D paper Table I (pen, door, relocate) and gymnasium-robotics (hammer).
    let expected = [
        ("AdroitHandDoor-v1", 39, 28, 200),
        ("AdroitHandPen-v1", 45, 24, 100),
        ("AdroitHandRelocate-v1", 39, 30, 200),
        ("AdroitHandHammer-v1", 46, 26, 200),
    ];
    let reference = reference();
    for (id, obs_dim, act_dim, limit) in expected {
        let env = new_task(id);
        let spec = env.spec();
        assert_eq!(spec.id, id);
        assert_eq!(
            (spec.obs_dim, spec.act_dim),
            (obs_dim, act_dim),
            "{id} dims"
        );
        assert_eq!(spec.max_episode_steps, limit, "{id} time limit");
        assert_eq!(spec.action_low, vec![-1.0; act_dim], "{id} low");
        assert_eq!(spec.action_high, vec![1.0; act_dim], "{id} high");
        let case = reference
            .cases
            .iter()
            .find(|c| c.id == id)
            .expect("reference case");
        assert_eq!(
            (case.obs_dim, case.act_dim, case.max_episode_steps),
            (obs_dim, act_dim, limit)
        );
    }
}

#[test]
fn rotations_match_reference() {
    for r in &reference().rotations {
        let e = [r.euler[0], r.euler[1], r.euler[2]];
        let q = d3d_mujoco::adroit::euler2quat(e);
        assert!(
            max_err("euler2quat", &q, &r.euler2quat) < 1e-14,
            "euler2quat {e:?}"
        );
        let q = [r.quat[0], r.quat[1], r.quat[2], r.quat[3]];
        let e = d3d_mujoco::adroit::quat2euler(q);
        assert!(
            max_err("quat2euler", &e, &r.quat2euler) < 1e-14,
            "quat2euler {q:?}"
        );
    }
}

#[test]
fn seeded_resets_are_reproducible() {
    for &id in IDS {
        let (mut a, mut b) = (new_task(id), new_task(id));
        let first = a.reset(Some(5)).expect("reset");
        assert_eq!(
            first,
            b.reset(Some(5)).expect("reset"),
            "{id}: same seed, same obs"
        );
        assert_eq!(a.get_state(), b.get_state(), "{id}: same seed, same state");
        // reset(None) continues the stream: the same on both, another placement than before.
        let next = a.reset(None).expect("reset");
        assert_eq!(
            next,
            b.reset(None).expect("reset"),
            "{id}: continued stream"
        );
        assert_ne!(next, first, "{id}: reset(None) repeated the placement");
        assert_ne!(
            a.reset(Some(6)).expect("reset"),
            first,
            "{id}: seeds 5 and 6 agree"
        );
        // Stepping does not draw from the placement RNG.
        a.reset(Some(5)).expect("reset");
        let zero = vec![0.0; a.spec().act_dim];
        a.step(&zero).expect("step");
        assert_eq!(
            a.reset(None).expect("reset"),
            next,
            "{id}: stepping moved the RNG"
        );
    }
}

#[test]
fn state_round_trip_time_limit_and_errors() {
    for &id in IDS {
        let mut env = new_task(id);
        let act_dim = env.spec().act_dim;
        let limit = env.spec().max_episode_steps;
        assert!(
            env.step(&vec![0.0; act_dim]).is_err(),
            "{id}: step before reset"
        );
        let obs = env.reset(Some(3)).expect("reset");
        let state = env.get_state();

        // Another episode, then back: set_state(get_state()) restores the episode (up to
        // rounding for pen, whose pen/target lengths stay those measured at the last reset, as
        // in gymnasium-robotics).
        env.reset(Some(4)).expect("reset");
        let back = env.set_state(&state).expect("set_state");
        assert!(max_err(id, &back, &obs) <= STATE_TOL, "{id}: round trip");
        assert_eq!(
            env.get_state().extra,
            state.extra,
            "{id}: round trip extras"
        );

        let mut missing = state.clone();
        let key = missing.extra.keys().next().cloned().expect("extras");
        missing.extra.clear();
        assert!(
            env.set_state(&missing).is_err(),
            "{id}: missing `{key}` accepted"
        );
        let mut unknown = state.clone();
        unknown.extra.insert("not_a_key".into(), vec![0.0]);
        assert!(
            env.set_state(&unknown).is_err(),
            "{id}: unknown key accepted"
        );
        let mut short = state.clone();
        short.qpos.pop();
        assert!(env.set_state(&short).is_err(), "{id}: short qpos accepted");
        assert!(
            env.step(&vec![0.0; act_dim + 1]).is_err(),
            "{id}: long action accepted"
        );
        assert!(
            env.step(&vec![f32::NAN; act_dim]).is_err(),
            "{id}: NaN action accepted"
        );

        env.reset(Some(3)).expect("reset");
        for t in 1..=limit + 2 {
            let step = env.step(&vec![0.0; act_dim]).expect("step");
            assert!(!step.terminated, "{id}: terminated");
            assert_eq!(step.truncated, t >= limit, "{id}: truncated at step {t}");
        }
        env.reset(None).expect("reset");
        let step = env.step(&vec![0.0; act_dim]).expect("step");
        assert!(
            !step.truncated,
            "{id}: reset did not restart the time limit"
        );
    }
    assert!(
        d3d_mujoco::adroit::make("Hopper-v4", &EnvOptions::default())
            .expect("not an error")
            .is_none()
    );
    let ant_opts = EnvOptions {
        use_contact_forces: Some(true),
    };
    assert!(make("AdroitHandDoor-v1", &ant_opts).is_err());
}

/// `-v2` is `-v1` with D4RL's sign on the "get to the object" term: the same trajectory from the
/// same seed and actions, and a reward lower by 0.2·distance(palm, object), read from the
/// observation (door: palm − handle; relocate: palm − ball; hammer: palm and hammer); pen's the
/// same.
#[test]
fn v2_flips_the_reach_term_only() {
    let dist = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let reach = |task: &str, o: &[f64]| -> f64 {
        let n = o.len();
        let zero = [0.0; 3];
        match task {
            "Door" => dist(&o[n - 4..n - 1], &zero),
            "Relocate" => dist(&o[n - 9..n - 6], &zero),
            "Hammer" => dist(&o[n - 13..n - 10], &o[n - 10..n - 7]),
            _ => 0.0,
        }
    };
    for task in ["Door", "Pen", "Relocate", "Hammer"] {
        let (v1, v2) = (
            format!("AdroitHand{task}-v1"),
            format!("AdroitHand{task}-v2"),
        );
        let (mut a, mut b) = (new_task(&v1), new_task(&v2));
        assert_eq!(b.spec().id, v2);
        assert_eq!(a.spec().obs_dim, b.spec().obs_dim);
        assert_eq!(
            a.reset(Some(3)).expect("reset"),
            b.reset(Some(3)).expect("reset")
        );
        let act_dim = a.spec().act_dim;
        let mut moved = 0.0f64;
        for t in 0..40 {
            let act: Vec<f32> = (0..act_dim)
                .map(|j| (0.37 * (t * act_dim + j) as f32).sin())
                .collect();
            let (sa, sb) = (a.step(&act).expect("step"), b.step(&act).expect("step"));
            assert_eq!(sa.obs, sb.obs, "{task} step {t}");
            assert_eq!(sa.success, sb.success);
            let want = sa.reward - 0.2 * reach(task, &sa.obs);
            assert!(
                (sb.reward - want).abs() < 1e-9,
                "{task} step {t}: v2 {} v1 {} reach {}",
                sb.reward,
                sa.reward,
                reach(task, &sa.obs)
            );
            moved = moved.max((sa.reward - sb.reward).abs());
        }
        assert_eq!(
            moved > 0.0,
            task != "Pen",
            "{task}: the rewards differ by {moved}"
        );
    }
}
