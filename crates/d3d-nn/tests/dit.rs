//! The plan transformer (d3d-nn `dit`): shapes for any horizon, an untrained net predicting 0
//! (adaLN-Zero), the return's effect, config errors, and its forward pass against the PyTorch
//! twin in `bench/dit_ref.py` (CleanDiffuser's DiT1d structure) on random weights: both the
//! conditional and the unconditional pass within 1e-4. The PyTorch test runs `$D3D_TORCH_PY`
//! (default `.deps/pyref/bin/python`) and fails with a clear message where it is missing.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_nn::dit::{DitConfig, PlanTransformer};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn cfg(d_model: i64, heads: i64, depth: i64, returns: bool) -> DitConfig {
    DitConfig {
        d_model,
        heads,
        depth,
        returns_condition: returns,
        condition_dropout: 0.25,
    }
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// Every weight drawn N(0, 0.3²), so no zero-initialized layer hides a mismatch.
fn randomize(vs: &VarStore) {
    tch::no_grad(|| {
        for (_, mut v) in vs.variables() {
            let r = v.randn_like() * 0.3;
            v.copy_(&r);
        }
    });
}

#[test]
fn any_horizon_keeps_its_shape_and_the_untrained_net_predicts_zero() {
    tch::manual_seed(1);
    let vs = VarStore::new(Device::Cpu);
    let net = PlanTransformer::new(&vs.root(), 11, &cfg(32, 4, 2, true)).expect("net");
    for h in [1, 5, 9, 33] {
        let x = Tensor::randn([3, h, 11], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[0i64, 5, 99]);
        let keep = Tensor::ones([3], (Kind::Float, Device::Cpu));
        let r = Tensor::rand([3, 1], (Kind::Float, Device::Cpu));
        let y = net.forward_masked(&x, &t, Some(&r), &keep);
        assert_eq!(y.size(), [3, h, 11]);
        assert_eq!(
            y.abs().max().double_value(&[]),
            0.0,
            "adaLN-Zero: zero output"
        );
    }
    randomize(&vs);
    let x = Tensor::randn([2, 6, 11], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[3i64, 40]);
    let r = Tensor::rand([2, 1], (Kind::Float, Device::Cpu));
    let on = net.forward_masked(
        &x,
        &t,
        Some(&r),
        &Tensor::ones([2], (Kind::Float, Device::Cpu)),
    );
    let off = net.forward_masked(
        &x,
        &t,
        Some(&r),
        &Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    );
    let none = net.forward_masked(&x, &t, None, &Tensor::ones([2], (Kind::Float, Device::Cpu)));
    assert!(max_abs(&on, &off) > 1e-3, "the return must matter");
    assert_eq!(max_abs(&off, &none), 0.0, "a dropped return is no return");
}

#[test]
fn bad_configs_are_errors() {
    for (c, want) in [
        (
            cfg(30, 4, 2, true),
            "heads 4 must be positive and divide d_model 30",
        ),
        (cfg(33, 3, 2, true), "d_model 33 must be even"),
        (cfg(32, 4, 0, true), "depth 0 must be at least 1"),
        (
            DitConfig {
                condition_dropout: 1.5,
                ..DitConfig::default()
            },
            "condition_dropout 1.5",
        ),
    ] {
        let err = c.validate().expect_err("invalid").to_string();
        assert!(err.contains(want), "{err}");
    }
}

fn python() -> PathBuf {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let p = std::env::var_os("D3D_TORCH_PY")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo.join(".deps/pyref/bin/python"));
    assert!(
        p.exists(),
        "PyTorch reference `{}` not found: run `make test-deps` or set D3D_TORCH_PY",
        p.display()
    );
    p
}

fn reference(args: &[String]) -> String {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../bench/dit_ref.py");
    let out = Command::new(python())
        .arg(script)
        .args(args)
        .output()
        .expect("run dit_ref.py");
    assert!(
        out.status.success(),
        "dit_ref.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn forward_matches_pytorch_reference() {
    tch::manual_seed(7);
    let dir = tempfile::tempdir().expect("temp dir");
    let p = |q: &Path| q.display().to_string();
    for (obs, h, c) in [(11, 9, cfg(32, 4, 2, true)), (17, 5, cfg(24, 3, 1, false))] {
        let vs = VarStore::new(Device::Cpu);
        let net = PlanTransformer::new(&vs.root(), obs, &c).expect("net");
        randomize(&vs);
        let n_ours: i64 = vs.variables().values().map(|v| v.numel() as i64).sum();
        let net_args = {
            let mut a = vec![
                "--obs".to_string(),
                obs.to_string(),
                "--d-model".into(),
                c.d_model.to_string(),
                "--heads".into(),
                c.heads.to_string(),
                "--depth".into(),
                c.depth.to_string(),
            ];
            if !c.returns_condition {
                a.push("--no-returns".into());
            }
            a
        };
        let count = reference(&[vec!["count".to_string()], net_args.clone()].concat());
        assert_eq!(count.trim(), format!("params {n_ours}"), "{c:?}");

        let weights: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let wpath = dir.path().join("w.safetensors");
        Tensor::write_safetensors(&weights, &wpath).expect("write weights");
        let b = 3;
        let x = Tensor::randn([b, h, obs], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[0i64, 57, 199]);
        let r = Tensor::rand([b, 1], (Kind::Float, Device::Cpu));
        let ipath = dir.path().join("in.safetensors");
        let mut inputs = vec![("x", x.shallow_clone()), ("t", t.shallow_clone())];
        if c.returns_condition {
            inputs.push(("returns", r.shallow_clone()));
        }
        Tensor::write_safetensors(&inputs, &ipath).expect("write inputs");
        let opath = dir.path().join("out.safetensors");
        let mut args = vec!["forward".to_string(), "--weights".into(), p(&wpath)];
        args.extend(["--inputs".into(), p(&ipath), "--out".into(), p(&opath)]);
        reference(&[args, net_args].concat());
        let got: HashMap<String, Tensor> = Tensor::read_safetensors(&opath)
            .expect("reference output")
            .into_iter()
            .collect();
        let ones = Tensor::ones([b], (Kind::Float, Device::Cpu));
        let zeros = Tensor::zeros([b], (Kind::Float, Device::Cpu));
        let (cond, uncond) = tch::no_grad(|| {
            (
                net.forward_masked(&x, &t, Some(&r), &ones),
                net.forward_masked(&x, &t, Some(&r), &zeros),
            )
        });
        let (dc, du) = (
            max_abs(&cond, &got["cond"]),
            max_abs(&uncond, &got["uncond"]),
        );
        let scale = got["cond"].abs().max().double_value(&[]);
        println!("parity {c:?}: max |Δ| cond {dc:.2e}, uncond {du:.2e}, max |y| {scale:.3}");
        assert!(scale > 0.1, "a trivial output tests nothing: {scale}");
        assert!(dc < 1e-4 && du < 1e-4, "cond {dc}, uncond {du}");
    }
}
