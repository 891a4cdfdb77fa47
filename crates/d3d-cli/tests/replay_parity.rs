//! `d3d replay` against `scripts/gym_replay.py` (Python Gymnasium 1.4.0 / gymnasium-robotics
//! 1.4.2, MuJoCo 3.17.0, run with `$D3D_PYREF`, default `.deps/pyref/bin/python`) on the same
//! input file: observations within 1e-9, rewards within 1e-6, identical flags, every line.
//! The states come from d3d's own seeded resets; actions are seeded uniform float32, scaled up
//! for Hopper so it terminates and physics goes on past termination.

use std::path::PathBuf;
use std::process::Command;

use d3d_mujoco::{make, EnvOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> PathBuf {
    let p = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".deps/pyref/bin/python"));
    assert!(
        p.exists(),
        "reference Python `{}` not found: run `make test-deps` or set D3D_PYREF",
        p.display()
    );
    p
}

fn lines(out: std::process::Output, who: &str) -> Vec<Value> {
    assert!(
        out.status.success(),
        "{who}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn check(id: &str, contact: Option<bool>, seed: u64, steps: usize, scale: f32) {
    let opts = EnvOptions {
        use_contact_forces: contact,
    };
    let mut env = make(id, &opts).expect("make");
    env.reset(Some(seed)).expect("reset");
    let state = env.get_state();
    let spec = env.spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions: Vec<Vec<f32>> = (0..steps)
        .map(|_| {
            (0..spec.act_dim)
                .map(|i| scale * rng.random_range(spec.action_low[i]..spec.action_high[i]))
                .collect()
        })
        .collect();
    let mut body = serde_json::to_value(&state).expect("state");
    body["actions"] = serde_json::to_value(&actions).expect("actions");
    let dir = tempfile::tempdir().expect("tmp");
    let input = dir.path().join("in.json");
    std::fs::write(&input, body.to_string()).expect("write");
    let input = input.to_str().expect("path");
    let mut extra: Vec<String> = Vec::new();
    if let Some(c) = contact {
        extra = vec!["--use-contact-forces".into(), c.to_string()];
    }
    let ours = Command::new(env!("CARGO_BIN_EXE_d3d"))
        .args(["replay", "--env", id, "--input", input])
        .args(&extra)
        .output()
        .expect("run d3d");
    let theirs = Command::new(python())
        .arg(repo().join("scripts/gym_replay.py"))
        .args(["--env", id, "--input", input])
        .args(&extra)
        .output()
        .expect("run python");
    let (ours, theirs) = (lines(ours, "d3d replay"), lines(theirs, "gym_replay.py"));
    assert_eq!(ours.len(), steps + 1);
    assert_eq!(ours.len(), theirs.len());
    let (mut obs_err, mut rew_err) = (0f64, 0f64);
    for (t, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let (oa, ob) = (floats(&a["obs"]), floats(&b["obs"]));
        assert_eq!(oa.len(), ob.len(), "{id} line {t}");
        for (x, y) in oa.iter().zip(&ob) {
            obs_err = obs_err.max((x - y).abs());
        }
        assert!(obs_err <= 1e-9, "{id} line {t}: obs differ by {obs_err}");
        if t > 0 {
            let r = (a["reward"].as_f64().expect("r") - b["reward"].as_f64().expect("r")).abs();
            rew_err = rew_err.max(r);
            assert!(r <= 1e-6, "{id} line {t}: reward differs by {r}");
            for k in ["terminated", "truncated", "success"] {
                assert_eq!(a.get(k), b.get(k), "{id} line {t}: {k}");
            }
        }
    }
    eprintln!("{id}: {steps} steps, max obs err {obs_err:e}, max reward err {rew_err:e}");
}

#[test]
fn replay_matches_gymnasium() {
    check("Hopper-v4", None, 1, 300, 3.0);
    check("Walker2d-v5", None, 2, 200, 1.0);
    check("Ant-v4", Some(true), 3, 200, 1.0);
    check("AdroitHandDoor-v1", None, 4, 210, 1.0);
    check("AdroitHandPen-v1", None, 5, 120, 1.0);
}
