//! RLRD's DC/AC (d3d-nn `rlrd`) against a PyTorch rebuild of `rlrd/dcac.py`'s update
//! (bench/torch_dcac.py, run under the test-only Python `$D3D_PYREF`): on the same weights,
//! sub-trajectories and policy draws, one update gives the same losses, the same gradients on
//! every variable and the same variables after its Adam and Polyak steps, with cuts of every
//! length and terminal samples in the batch.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_nn::rlrd::{nstep_len, Backup, Dcac, Dims, RlrdConfig, TrajBatch};
use tch::{Device, Kind, Tensor};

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

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b.view_as(a)).abs().max().double_value(&[])
}

fn one_hot(v: &[i64], k: i64) -> Tensor {
    Tensor::from_slice(v).one_hot(k).to_kind(Kind::Float)
}

#[test]
fn one_update_matches_pytorch() {
    tch::set_num_threads(1);
    tch::manual_seed(11);
    let dims = Dims {
        obs: 4,
        act: 2,
        buffer: 3,
    };
    let (k, b) = (dims.buffer as i64, 6i64);
    let cfg = RlrdConfig {
        hidden: vec![16, 16],
        gamma: 0.9,
        tau: 0.05,
        lr: 1e-3,
        backup: Backup::Reference,
        ..RlrdConfig::default()
    };
    let mut dcac = Dcac::new(cfg.clone(), dims, 3, Device::Cpu).expect("net");
    // weights away from their initial scales (the log-std head's are tiny), targets apart
    tch::no_grad(|| {
        for (store, vs) in dcac.stores() {
            for (_, mut v) in vs.variables() {
                let scale = if store == "target" { 0.3 } else { 0.35 };
                v.copy_(&(v.randn_like() * scale));
            }
        }
    });
    let dir = tempfile::tempdir().expect("tmp");
    let w = dir.path().join("w.safetensors");
    d3d_nn::checkpoint::save(&w, &dcac.stores()).expect("weights");

    // per sample, α of x₀ … x_K (β = 1, κ = 0): cuts 0, 1, 2, 2, 0, 1
    let alphas: [[i64; 4]; 6] = [
        [0, 0, 0, 0],
        [0, 1, 2, 0],
        [0, 1, 2, 2],
        [1, 2, 2, 2],
        [2, 0, 0, 1],
        [0, 1, 1, 0],
    ];
    let (beta, kappa) = (1i64, 0i64);
    let totals: Vec<Vec<usize>> = alphas
        .iter()
        .map(|r| r.iter().map(|a| (a + beta) as usize).collect())
        .collect();
    let nstep: Vec<i64> = totals.iter().map(|t| nstep_len(t)).collect();
    assert_eq!(nstep, vec![0, 1, 2, 2, 0, 1]);
    let alpha_rows: Vec<i64> = (0..=k as usize)
        .flat_map(|i| alphas.iter().map(move |r| r[i]))
        .collect();
    let obs = Tensor::randn([k + 1, b, dims.obs as i64], (Kind::Float, Device::Cpu));
    let actions =
        Tensor::rand([k + 1, b, k, dims.act as i64], (Kind::Float, Device::Cpu)) * 1.8 - 0.9;
    let rewards = Tensor::randn([k, b], (Kind::Float, Device::Cpu));
    let terminal = Tensor::from_slice(&[0f32, 1., 0., 1., 0., 0.]);
    let eps = Tensor::randn([k, b, dims.act as i64], (Kind::Float, Device::Cpu));
    let batch = TrajBatch {
        obs: obs.shallow_clone(),
        actions: actions.shallow_clone(),
        alpha: one_hot(&alpha_rows, k).view([k + 1, b, k]),
        kappa: one_hot(&vec![kappa; ((k + 1) * b) as usize], k).view([k + 1, b, k]),
        rewards: rewards.shallow_clone(),
        terminal: terminal.shallow_clone(),
        nstep,
    };
    let as_f = |v: i64| Tensor::full([k + 1, b], v, (Kind::Float, Device::Cpu));
    let alpha_f = Tensor::from_slice(&alpha_rows)
        .view([k + 1, b])
        .to_kind(Kind::Float);
    let inputs: Vec<(&str, Tensor)> = vec![
        ("obs", obs),
        ("actions", actions),
        ("alpha", alpha_f),
        ("kappa", as_f(kappa)),
        ("beta", as_f(beta)),
        ("rewards", rewards),
        ("terminals", terminal),
        ("eps", eps.shallow_clone()),
    ];
    let inp = dir.path().join("in.safetensors");
    Tensor::write_safetensors(&inputs, &inp).expect("inputs");
    let out = dir.path().join("out.safetensors");
    let mut cmd = Command::new(python());
    cmd.arg(repo().join("bench/torch_dcac.py")).arg("update");
    for (flag, v) in [("--weights", &w), ("--inputs", &inp), ("--out", &out)] {
        cmd.arg(flag).arg(v);
    }
    for (flag, v) in [
        ("--lr", cfg.lr),
        ("--gamma", cfg.gamma),
        ("--tau", cfg.tau),
        ("--reward-scale", cfg.reward_scale),
        ("--entropy-scale", cfg.entropy_scale),
        ("--loss-alpha", cfg.loss_alpha),
    ] {
        cmd.arg(flag).arg(v.to_string());
    }
    let res = cmd.output().expect("run the reference");
    assert!(
        res.status.success(),
        "torch_dcac.py failed: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let want: HashMap<String, Tensor> = Tensor::read_safetensors(&out)
        .expect("reference output")
        .into_iter()
        .collect();

    let losses = dcac.update(&batch, &eps).expect("update");
    for (key, ours) in [("loss.critic", losses.critic), ("loss.actor", losses.actor)] {
        let theirs = want[key].double_value(&[0]);
        println!("{key}: ours {ours:.6}, torch {theirs:.6}");
        assert!(
            (ours - theirs).abs() <= 1e-5 * theirs.abs().max(1.0),
            "{key}: {ours} vs {theirs}"
        );
    }
    let (mut d_grad, mut d_after, mut n_grads) = (0f64, 0f64, 0);
    for (store, vs) in dcac.stores() {
        for (name, v) in vs.variables() {
            let key = format!("{store}.{name}");
            if store == "model" {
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
    println!("Δgrad {d_grad:.2e}, Δafter {d_after:.2e} over {n_grads} gradients");
    // actor l0, l1, mean, log_std and two critics of three layers, weights and biases
    assert_eq!(n_grads, 20);
    assert!(d_grad < 1e-4 && d_after < 1e-6, "{d_grad} {d_after}");
}
