//! `DelayEnv`'s random delays against the reference's own wrapper: a trace of 300 steps under
//! observation delays 0–7 and action delays 1–2 (scripted draws, varying actions) replayed
//! through rmst/rlrd's `RandomDelayWrapper` by `bench/rlrd_wrapper_check.py`, every augmented
//! state (observation, action buffer, α, κ, β) and reward compared. The reference is not part
//! of d3d: point `D3D_RLRD_WRAPPERS` at a checkout's `rlrd/wrappers_rd.py` and run
//! `cargo test --release -p d3d-core --test delay_reference -- --ignored`.

use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_core::delay::{Augmented, DelayConfig, DelayEnv, ObsDelay};
use d3d_core::{Env, EnvError, EnvSpec, Step};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Observation (step count, action applied), reward the step count, never done.
struct Counter {
    spec: EnvSpec,
    t: usize,
}

impl Env for Counter {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, _: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.t = 0;
        Ok(vec![0.0, 0.0])
    }
    fn step(&mut self, a: &[f32]) -> Result<Step, EnvError> {
        self.t += 1;
        Ok(Step {
            obs: vec![self.t as f64, f64::from(a[0])],
            reward: self.t as f64,
            terminated: false,
            truncated: false,
            success: None,
        })
    }
}

fn state_json(s: &Augmented, reward: Option<f64>) -> serde_json::Value {
    let mut v = serde_json::json!({
        "obs": s.obs, "actions": s.actions, "alpha": s.obs_delay, "kappa": s.kappa,
        "beta": s.beta,
    });
    if let (Some(r), Some(m)) = (reward, v.as_object_mut()) {
        m.insert("reward".into(), r.into());
    }
    v
}

#[test]
#[ignore = "needs rmst/rlrd's wrappers_rd.py: set D3D_RLRD_WRAPPERS"]
fn random_delays_match_the_reference_wrapper() {
    let reference = std::env::var_os("D3D_RLRD_WRAPPERS")
        .map(PathBuf::from)
        .expect("D3D_RLRD_WRAPPERS: the path of rmst/rlrd's rlrd/wrappers_rd.py");
    let (sup_obs, sup_act, steps) = (8usize, 2usize, 300usize);
    let cfg = DelayConfig {
        obs: ObsDelay::Uniform { min: 0 },
        sup_obs,
        min_act: 0,
        sup_act,
        seed: 0,
    };
    let spec = EnvSpec {
        id: "Counter".into(),
        obs_dim: 2,
        act_dim: 1,
        max_episode_steps: 10_000,
        action_low: vec![-1.0],
        action_high: vec![1.0],
    };
    let mut env = DelayEnv::new(Counter { spec, t: 0 }, cfg).expect("env");
    // the reference's order: an α per filling observation at reset, then per step κ, α
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut draws: Vec<usize> = (0..sup_obs + sup_act)
        .map(|_| rng.random_range(0..sup_obs))
        .collect();
    for _ in 0..steps {
        draws.push(rng.random_range(0..sup_act));
        draws.push(rng.random_range(0..sup_obs));
    }
    env.replay_draws(draws.clone());
    let first = env.reset(None).expect("reset");
    let mut actions = Vec::new();
    let mut states = Vec::new();
    for t in 0..steps {
        let a = vec![((t as f32) * 0.61).sin() * 0.9];
        let d = env.step(&a).expect("step");
        states.push(state_json(&d.state, Some(d.reward)));
        actions.push(a);
    }
    let dir = tempfile::tempdir().expect("tmp");
    let trace = dir.path().join("trace.json");
    let doc = serde_json::json!({
        "sup_obs": sup_obs, "sup_act": sup_act, "draws": draws,
        "reset": state_json(&first, None), "actions": actions, "states": states,
    });
    std::fs::write(&trace, doc.to_string()).expect("write trace");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".deps/pyref/bin/python"));
    let out = Command::new(&python)
        .arg(root.join("bench/rlrd_wrapper_check.py"))
        .arg("--reference")
        .arg(&reference)
        .arg("--trace")
        .arg(&trace)
        .output()
        .expect("run the check");
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
