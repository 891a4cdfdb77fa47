//! The DAPG policies (d3d-nn `dapg`): the mean action against NumPy's forward pass of the same
//! JSON exports (`tests/ref/dapg_ref.py`, run under the test-only Python `$D3D_PYREF`), the
//! sampled action's statistics, and bad files named with their problem.

use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_core::Agent;
use d3d_nn::dapg::{DapgAction, DapgAgent, DapgPolicy};
use rand::SeedableRng;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn policy(task: &str) -> DapgPolicy {
    DapgPolicy::load(&repo().join(format!("policies/adroit-dapg/{task}.json"))).expect("load")
}

#[derive(serde::Deserialize)]
struct Case {
    task: String,
    obs: Vec<f64>,
    mean: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct Reference {
    cases: Vec<Case>,
}

fn reference() -> Reference {
    let python = std::env::var_os("D3D_PYREF")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".deps/pyref/bin/python"));
    assert!(
        python.exists(),
        "reference Python `{}` not found: run `make test-deps`, or set D3D_PYREF",
        python.display()
    );
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("dapg.json");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/ref/dapg_ref.py");
    let run = Command::new(&python)
        .arg(&script)
        .arg(&out)
        .output()
        .expect("run the reference");
    assert!(
        run.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&out).expect("read")).expect("parse")
}

#[test]
fn the_mean_action_is_numpys_forward_pass() {
    let r = reference();
    assert_eq!(r.cases.len(), 20);
    for c in &r.cases {
        let got = policy(&c.task).mean(&c.obs).expect("mean");
        assert_eq!(got.len(), c.mean.len());
        let err = got
            .iter()
            .zip(&c.mean)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "{}: max |Δ| {err}", c.task);
    }
}

#[test]
fn sampled_actions_have_the_policys_mean_and_std() {
    let p = policy("door");
    let obs = vec![0.1; p.obs_dim];
    let mean = p.mean(&obs).expect("mean");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let n = 4000;
    let draws: Vec<Vec<f64>> = (0..n)
        .map(|_| p.sample(&obs, &mut rng).expect("s"))
        .collect();
    for j in 0..p.act_dim {
        let m = draws.iter().map(|d| d[j]).sum::<f64>() / n as f64;
        let v = draws.iter().map(|d| (d[j] - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        let sd = p.log_std()[j].exp();
        assert!(
            (m - mean[j]).abs() < 5.0 * sd / (n as f64).sqrt(),
            "dim {j}: mean {m}"
        );
        assert!(
            (v.sqrt() / sd - 1.0).abs() < 0.1,
            "dim {j}: std {} vs {sd}",
            v.sqrt()
        );
    }
    // the agent clips to the bounds and seeds each env's noise from its episode seed
    let bounds = Some((vec![-1.0; 28], vec![1.0; 28]));
    let mut agent = DapgAgent::new(p.clone(), DapgAction::Sample);
    agent.action_bounds = bounds.clone();
    agent
        .reset(&[7, 8], &[obs.clone(), obs.clone()])
        .expect("reset");
    let a = agent
        .act(&[Some(obs.clone()), None], &[0.0; 2], &[true; 2])
        .expect("act");
    agent
        .reset(&[7], std::slice::from_ref(&obs))
        .expect("reset");
    let b = agent
        .act(&[Some(obs.clone())], &[0.0], &[true])
        .expect("act");
    assert_eq!(a[0], b[0], "env 0's noise depends on its seed only");
    assert_ne!(a[0], a[1]);
    assert!(a.iter().flatten().all(|x| (-1.0..=1.0).contains(x)));
    let mut mean_agent = DapgAgent::new(p.clone(), DapgAction::Mean);
    mean_agent.action_bounds = bounds;
    mean_agent
        .reset(&[0], std::slice::from_ref(&obs))
        .expect("reset");
    let m = mean_agent
        .act(&[Some(obs.clone())], &[0.0], &[true])
        .expect("act");
    for (x, want) in m[0].iter().zip(&mean) {
        assert_eq!(*x, (*want as f32).clamp(-1.0, 1.0));
    }
    assert!(p.mean(&obs[1..]).is_err(), "a short observation");
}

#[test]
fn bad_files_name_the_problem() {
    let dir = tempfile::tempdir().expect("tmp");
    let text =
        std::fs::read_to_string(repo().join("policies/adroit-dapg/door.json")).expect("read");
    let mut json: serde_json::Value = serde_json::from_str(&text).expect("json");
    let write = |v: &serde_json::Value| -> PathBuf {
        let p = dir.path().join("p.json");
        std::fs::write(&p, v.to_string()).expect("write");
        p
    };
    let err = |p: &Path| DapgPolicy::load(p).expect_err("an error").to_string();
    let mut wrong_dim = json.clone();
    wrong_dim["obs_dim"] = 40.into();
    assert!(
        err(&write(&wrong_dim)).contains("layers[0].weight"),
        "{}",
        err(&write(&wrong_dim))
    );
    let mut short = json.clone();
    short["log_std"]["data"] = serde_json::json!([0.0]);
    assert!(err(&write(&short)).contains("log_std"));
    let mut relu = json.clone();
    relu["hidden_activation"] = "relu".into();
    assert!(err(&write(&relu)).contains("hidden_activation"));
    json["extra_key"] = 1.into();
    assert!(err(&write(&json)).contains("extra_key"));
    assert!(err(&dir.path().join("missing.json")).contains("cannot read"));
}
