//! The temporal U-Net against Decision Diffuser's (a PyTorch twin in bench/dd_unet_ref.py: shapes,
//! parameter count, forward parity) and the diffusion math against closed forms and an analytic
//! ε-model: for data x_0 ~ N(m, σ²) elementwise, x_k ~ N(√ᾱ m, ᾱσ² + 1 − ᾱ) and the optimal
//! noise prediction is E[ε | x_k] = √(1−ᾱ) (x_k − √ᾱ m) / (ᾱσ² + 1 − ᾱ).
//!
//! The PyTorch tests run `$D3D_TORCH_PY` (default `.deps/pyref/bin/python`, which has the full torch) and fail with a
//! message when it is missing or cannot import torch.

use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::process::Command;

use d3d_nn::diffusion::{
    BetaSchedule, EpsFn, Guidance, Inpaint, Prediction, SampleOpts, Sampler, SamplerConfig,
    Temperature, WarmStart,
};
use d3d_nn::inverse::{InvDynConfig, InverseDynamics};
use d3d_nn::unet::{TemporalUnet, UnetConfig};
use d3d_nn::NnError;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

mod common;
use common::*;

/// `bench/dd_unet_ref.py count` (DD's TemporalUnet with transition_dim 11 (Hopper), dim 128,
/// dim_mults (1, 4, 8), kernel 5, returns_condition=True) printed `params 59732491`.
const PAPER_HOPPER_PARAMS: i64 = 59_732_491;

fn small(dim: i64, mults: &[i64]) -> UnetConfig {
    UnetConfig {
        dim,
        dim_mults: mults.to_vec(),
        ..Default::default()
    }
}

fn n_params(vs: &VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum()
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Runs bench/dd_unet_ref.py with the torch venv's Python and returns its stdout.
fn run_reference(args: &[String]) -> String {
    let py = std::env::var_os("D3D_TORCH_PY")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".deps/pyref/bin/python"));
    assert!(
        py.exists(),
        "PyTorch reference: no Python at {} (set D3D_TORCH_PY to a Python that can import torch; \
         `make test-deps` makes .deps/pyref)",
        py.display()
    );
    let script = repo_root().join("bench/dd_unet_ref.py");
    let out = Command::new(&py)
        .arg(&script)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("PyTorch reference: cannot run {}: {e}", py.display()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "PyTorch reference `{} {} {}` failed ({}); stderr tail:\n{}",
        py.display(),
        script.display(),
        args.join(" "),
        out.status,
        &stderr[stderr.len().saturating_sub(2000)..]
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn net_args(obs: i64, cfg: &UnetConfig) -> Vec<String> {
    let mults: Vec<String> = cfg.dim_mults.iter().map(|m| m.to_string()).collect();
    let mut a = vec![
        "--transition-dim".into(),
        obs.to_string(),
        "--dim".into(),
        cfg.dim.to_string(),
        "--dim-mults".into(),
        mults.join(","),
        "--kernel".into(),
        cfg.kernel.to_string(),
    ];
    if !cfg.returns_condition {
        a.push("--no-returns".into());
    }
    a
}

// ------------------------------------------------------------------------------------- U-Net

#[test]
fn unet_output_shape_is_input_shape() {
    let _rng = setup();
    let cases: [(i64, i64, &[i64]); 5] = [
        (100, 11, &[1, 2, 4]),
        (32, 17, &[1, 2, 4]),
        (40, 39, &[1, 4, 8]),
        (20, 45, &[1, 2, 4]),
        (40, 39, &[1, 2, 4, 8]),
    ];
    for (h, obs, mults) in cases {
        let vs = VarStore::new(Device::Cpu);
        let cfg = small(32, mults);
        let net = TemporalUnet::new(&vs.root(), obs, &cfg).expect("valid config");
        let x = Tensor::randn([2, h, obs], (Kind::Float, Device::Cpu));
        net.check_input(&x).expect("valid input");
        let t = Tensor::from_slice(&[3i64, 150]);
        let r = Tensor::rand([2, 1], (Kind::Float, Device::Cpu));
        for (returns, force, train) in [
            (Some(&r), false, false),
            (Some(&r), true, false),
            (Some(&r), false, true),
            (None, false, false),
        ] {
            let y = tch::no_grad(|| net.forward(&x, &t, returns, force, train));
            assert_eq!(y.size(), vec![2, h, obs], "H {h} obs {obs} mults {mults:?}");
            assert!(y.isfinite().all().int64_value(&[]) == 1);
        }
    }
}

#[test]
fn bad_horizon_and_config_are_errors() {
    let _rng = setup();
    let vs = VarStore::new(Device::Cpu);
    let net = TemporalUnet::new(&vs.root(), 11, &small(16, &[1, 2, 4])).expect("valid config");
    assert!(net.check_horizon(32).is_ok());
    for h in [0, 30, 34, 102] {
        let e = net
            .check_horizon(h)
            .expect_err("horizon not a multiple of 4");
        assert!(
            matches!(e, NnError::Invalid(ref m) if m.contains("multiple of 4")),
            "{e}"
        );
    }
    let x = Tensor::zeros([1, 30, 11], (Kind::Float, Device::Cpu));
    assert!(net.check_input(&x).is_err());
    let x = Tensor::zeros([1, 32, 12], (Kind::Float, Device::Cpu));
    assert!(net.check_input(&x).is_err(), "wrong obs dim");
    assert!(
        small(32, &[1, 2, 4, 8]).check_horizon(100).is_err(),
        "100 is no multiple of 8"
    );
    assert!(UnetConfig::default().check_horizon(100).is_ok());
    for bad in [
        small(30, &[1, 2]),
        small(32, &[]),
        small(32, &[2, 4]),
        UnetConfig {
            kernel: 4,
            ..Default::default()
        },
        UnetConfig {
            condition_dropout: 1.5,
            ..Default::default()
        },
    ] {
        let vs = VarStore::new(Device::Cpu);
        assert!(TemporalUnet::new(&vs.root(), 11, &bad).is_err(), "{bad:?}");
    }
}

#[test]
fn unet_parameters_are_named_by_path() {
    let _rng = setup();
    let vs = VarStore::new(Device::Cpu);
    let _net = TemporalUnet::new(&vs.root(), 11, &small(16, &[1, 2, 4])).expect("valid config");
    let vars = vs.variables();
    for name in [
        "time_mlp.fc1.weight",
        "returns_mlp.fc3.bias",
        "downs.0.0.blocks.0.conv.weight",
        "downs.0.0.blocks.1.norm.weight",
        "downs.0.0.time_mlp.fc.weight",
        "downs.0.0.residual_conv.weight",
        "downs.1.2.conv.weight",
        "mid_block2.blocks.1.conv.bias",
        "ups.0.0.residual_conv.weight",
        "ups.1.2.conv.weight",
        "final_conv.block.norm.bias",
        "final_conv.out.weight",
    ] {
        assert!(vars.contains_key(name), "missing {name}");
    }
    // identity at the last down level; no residual conv where in == out
    assert!(!vars.contains_key("downs.2.2.conv.weight"));
    assert!(!vars.contains_key("downs.0.1.residual_conv.weight"));
    assert!(
        !vars.contains_key("ups.2.0.blocks.0.conv.weight"),
        "one up level fewer"
    );
    assert_eq!(
        vars["ups.0.0.blocks.0.conv.weight"].size(),
        vec![32, 128, 5]
    );
    assert_eq!(vars["ups.1.2.conv.weight"].size(), vec![16, 16, 4]);
}

#[test]
fn paper_preset_parameter_count_is_dds() {
    let _rng = setup();
    let vs = VarStore::new(Device::Cpu);
    let _net = TemporalUnet::new(&vs.root(), 11, &UnetConfig::default()).expect("valid config");
    assert_eq!(n_params(&vs), PAPER_HOPPER_PARAMS);
}

#[test]
fn parameter_count_matches_pytorch_reference() {
    let _rng = setup();
    for (obs, cfg) in [(11, UnetConfig::default()), (17, small(32, &[1, 2, 4]))] {
        let out = run_reference(&[vec!["count".to_string()], net_args(obs, &cfg)].concat());
        let py: i64 = out
            .lines()
            .find_map(|l| l.strip_prefix("params "))
            .and_then(|n| n.trim().parse().ok())
            .unwrap_or_else(|| panic!("no `params N` line in {out:?}"));
        let vs = VarStore::new(Device::Cpu);
        let _net = TemporalUnet::new(&vs.root(), obs, &cfg).expect("valid config");
        assert_eq!(n_params(&vs), py, "{cfg:?}");
        if obs == 11 {
            assert_eq!(py, PAPER_HOPPER_PARAMS);
        }
    }
}

#[test]
fn sampling_and_training_convolutions_agree() {
    // sampling (no autograd) runs the batch as the rows of one 2-d image; at every batch size,
    // below and above libtorch's switch to oneDNN, it must equal the training path's conv1d
    let _rng = setup();
    tch::manual_seed(3);
    for (h, obs, mults) in [(32i64, 17i64, &[1i64, 2][..]), (40, 45, &[1, 2, 4][..])] {
        let vs = VarStore::new(Device::Cpu);
        let net = TemporalUnet::new(&vs.root(), obs, &small(32, mults)).expect("valid config");
        for b in [1i64, 2, 7, 20, 64] {
            let x = Tensor::randn([b, h, obs], (Kind::Float, Device::Cpu));
            let t = Tensor::randint(100, [b], (Kind::Int64, Device::Cpu));
            let r = Tensor::rand([b, 1], (Kind::Float, Device::Cpu));
            let train = net.forward(&x, &t, Some(&r), false, false);
            assert!(train.requires_grad());
            let sample = tch::no_grad(|| net.forward(&x, &t, Some(&r), false, false));
            let d = max_abs(&train.detach(), &sample);
            let scale = sample.abs().max().double_value(&[]);
            assert!(
                d < 1e-5 * scale.max(1.0),
                "H {h} obs {obs} batch {b}: {d} (max |y| {scale})"
            );
        }
    }
}

#[test]
fn forward_matches_pytorch_reference() {
    let _rng = setup();
    tch::manual_seed(7);
    let dir = tempfile::tempdir().expect("temp dir");
    let cases = [
        (11, 16, small(32, &[1, 2, 4])),
        (
            17,
            24,
            UnetConfig {
                dim: 16,
                dim_mults: vec![1, 2, 2, 4],
                kernel: 3,
                returns_condition: false,
                condition_dropout: 0.0,
            },
        ),
    ];
    for (obs, h, cfg) in cases {
        let vs = VarStore::new(Device::Cpu);
        let net = TemporalUnet::new(&vs.root(), obs, &cfg).expect("valid config");
        // make the GroupNorm affine parameters non-trivial
        tch::no_grad(|| {
            for (name, mut v) in vs.variables() {
                if name.contains(".norm.") {
                    let r = v.randn_like() * 0.3 + if name.ends_with("weight") { 1.0 } else { 0.0 };
                    v.copy_(&r);
                }
            }
        });
        let weights: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let wpath = dir.path().join("w.safetensors");
        Tensor::write_safetensors(&weights, &wpath).expect("write weights");
        let b = 3;
        let x = Tensor::randn([b, h, obs], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[0i64, 57, 199]);
        let r = Tensor::rand([b, 1], (Kind::Float, Device::Cpu));
        let ipath = dir.path().join("in.safetensors");
        let mut inputs = vec![("x", x.shallow_clone()), ("t", t.shallow_clone())];
        if cfg.returns_condition {
            inputs.push(("returns", r.shallow_clone()));
        }
        Tensor::write_safetensors(&inputs, &ipath).expect("write inputs");
        let opath = dir.path().join("out.safetensors");
        let p = |q: &Path| q.display().to_string();
        let mut args = vec!["forward".to_string(), "--weights".into(), p(&wpath)];
        args.extend(["--inputs".into(), p(&ipath), "--out".into(), p(&opath)]);
        run_reference(&[args, net_args(obs, &cfg)].concat());
        let got: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&opath)
            .expect("reference output")
            .into_iter()
            .collect();
        let (cond, uncond) = tch::no_grad(|| {
            (
                net.forward(&x, &t, Some(&r), false, false),
                net.forward(&x, &t, Some(&r), true, false),
            )
        });
        // with autograd the U-Net runs libtorch's conv1d, without it its batch-as-rows path:
        // both must be DD's
        let cond_grad = net.forward(&x, &t, Some(&r), false, false);
        assert!(cond_grad.requires_grad(), "the autograd path");
        let d_grad = max_abs(&cond_grad.detach(), &got["cond"]);
        assert!(d_grad < 1e-4, "with autograd: {d_grad}");
        let d_cond = max_abs(&cond, &got["cond"]);
        let d_uncond = max_abs(&uncond, &got["uncond"]);
        let scale = got["cond"].abs().max().double_value(&[]);
        println!(
            "parity {cfg:?}: max |Δ| cond {d_cond:.2e}, uncond {d_uncond:.2e}, max |y| {scale:.3}"
        );
        assert!(
            d_cond < 1e-4 && d_uncond < 1e-4,
            "cond {d_cond}, uncond {d_uncond}"
        );
        if cfg.returns_condition {
            assert!(max_abs(&cond, &uncond) > 1e-3, "the return must matter");
        }
    }
}

#[test]
fn guided_batch_holds_both_passes_and_dropout_extremes() {
    let _rng = setup();
    tch::manual_seed(3);
    let vs = VarStore::new(Device::Cpu);
    let cfg = small(16, &[1, 2]);
    let net = TemporalUnet::new(&vs.root(), 5, &cfg).expect("valid config");
    let (b, h) = (3, 8);
    let x = Tensor::randn([b, h, 5], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[1i64, 2, 3]);
    let r = Tensor::rand([b, 1], (Kind::Float, Device::Cpu));
    tch::no_grad(|| {
        let cond = net.forward(&x, &t, Some(&r), false, false);
        let uncond = net.forward(&x, &t, Some(&r), true, false);
        assert!(uncond.allclose(&net.forward(&x, &t, None, false, false), 0.0, 0.0, false));
        let eps = net.guided_eps(&r)(&Tensor::cat(&[&x, &x], 0), &Tensor::cat(&[&t, &t], 0));
        let halves = eps.chunk(2, 0);
        assert!(max_abs(&halves[0], &cond) < 1e-5);
        assert!(max_abs(&halves[1], &uncond) < 1e-5);
        // training dropout p = 1 drops every return, p = 0 none
        for (p, want) in [(1.0, &uncond), (0.0, &cond)] {
            let mut vs2 = VarStore::new(Device::Cpu);
            let cfg2 = UnetConfig {
                condition_dropout: p,
                ..cfg.clone()
            };
            let net2 = TemporalUnet::new(&vs2.root(), 5, &cfg2).expect("valid config");
            vs2.copy(&vs).expect("same layout");
            let y = net2.forward(&x, &t, Some(&r), false, true);
            assert!(max_abs(&y, want) < 1e-6, "p = {p}");
        }
    });
}

// ----------------------------------------------------------------------- schedule and posterior

/// The cosine ᾱ(k)/ᾱ(0) of Nichol & Dhariwal, written out here independently.
fn cosine_abar(k: usize, big_k: usize) -> f64 {
    let f = |i: usize| {
        ((i as f64 / big_k as f64 + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
            .cos()
            .powi(2)
    };
    f(k) / f(0)
}

#[test]
fn cosine_schedule_and_posterior_match_closed_forms() {
    let _rng = setup();
    let k = 200;
    let s = BetaSchedule::cosine(k).expect("schedule");
    let hst = &s.host;
    assert_eq!(s.steps(), k);
    for i in 0..k - 1 {
        let a = cosine_abar(i + 1, k);
        assert!(
            (hst.alphas_cumprod[i] - a).abs() < 1e-12 * a.max(1e-3),
            "ᾱ[{i}]"
        );
        assert!(hst.betas[i] > 0.0 && hst.betas[i] < 0.999);
    }
    // the last β is clipped to 0.999 (cos(π/2)² ≈ 0)
    assert_eq!(hst.betas[k - 1], 0.999);
    assert!((hst.alphas_cumprod[k - 1] - hst.alphas_cumprod[k - 2] * 1e-3).abs() < 1e-18);
    assert_eq!(hst.alphas_cumprod_prev[0], 1.0);
    assert_eq!(hst.posterior_variance[0], 0.0);
    assert!((hst.posterior_log_variance_clipped[0] - (1e-20f64).ln()).abs() < 1e-9);
    for i in 1..k {
        let (a, ap, b) = (
            hst.alphas_cumprod[i],
            hst.alphas_cumprod[i - 1],
            hst.betas[i],
        );
        assert_eq!(hst.alphas_cumprod_prev[i], ap);
        // q(x_{k-1} | x_k, x_0) by completing the square:
        // precision 1/(1-ᾱ_{k-1}) + α_k/β_k, mean var·(√ᾱ_{k-1}/(1-ᾱ_{k-1}) x0 + √α_k/β_k x_k)
        let var = 1.0 / (1.0 / (1.0 - ap) + (1.0 - b) / b);
        let rel = |x: f64, y: f64| (x - y).abs() <= 1e-9 * y.abs().max(1e-12);
        assert!(rel(hst.posterior_variance[i], var), "Σ[{i}]");
        assert!(rel(hst.posterior_variance[i], b * (1.0 - ap) / (1.0 - a)));
        assert!(
            rel(hst.posterior_mean_coef1[i], var * ap.sqrt() / (1.0 - ap)),
            "c1[{i}]"
        );
        assert!(
            rel(hst.posterior_mean_coef2[i], var * (1.0 - b).sqrt() / b),
            "c2[{i}]"
        );
        assert!(rel(
            hst.sqrt_recipm1_alphas_cumprod[i],
            ((1.0 - a) / a).sqrt()
        ));
        assert!(rel(hst.log_one_minus_alphas_cumprod[i], (1.0 - a).ln()));
    }
    // the f32 tensors hold the same numbers
    let t = Tensor::from_slice(&[0i64, 1, 100, 199]);
    let ones = Tensor::ones([4, 1, 1], (Kind::Float, Device::Cpu));
    let post = s.q_posterior(&ones, &ones.zeros_like(), &t);
    for (j, &i) in [0usize, 1, 100, 199].iter().enumerate() {
        let c1 = post.mean.double_value(&[j as i64, 0, 0]);
        assert!((c1 - hst.posterior_mean_coef1[i]).abs() < 1e-6 * hst.posterior_mean_coef1[i]);
        let v = post.variance.double_value(&[j as i64, 0, 0]);
        assert!((v - hst.posterior_variance[i]).abs() <= 1e-6 * hst.posterior_variance[i]);
    }
    assert!(BetaSchedule::cosine(0).is_err());
}

#[test]
fn q_sample_statistics_and_inverse() {
    let _rng = setup();
    tch::manual_seed(11);
    let s = BetaSchedule::cosine(200).expect("schedule");
    for k in [0i64, 50, 150] {
        let x0 = Tensor::full([8192, 2, 2], 0.7, (Kind::Float, Device::Cpu));
        let t = Tensor::full([8192], k, (Kind::Int64, Device::Cpu));
        let noise = x0.randn_like();
        let xt = s.q_sample(&x0, &t, &noise);
        let a = s.host.alphas_cumprod[k as usize];
        let (mean, std) = (
            xt.mean(Kind::Double).double_value(&[]),
            xt.std(true).double_value(&[]),
        );
        // 32768 draws: standard errors ≈ std/181 and std/256
        assert!(
            (mean - 0.7 * a.sqrt()).abs() < 0.02 * (1.0 - a).sqrt() + 1e-6,
            "k {k}: {mean}"
        );
        assert!(
            (std - (1.0 - a).sqrt()).abs() < 0.02 * (1.0 - a).sqrt(),
            "k {k}: {std}"
        );
        let back = s.predict_start_from_noise(&xt, &t, &noise);
        assert!(max_abs(&back, &x0) < 1e-4 * (1.0 / a).sqrt(), "k {k}");
    }
}

// --------------------------------------------------------------------------------- sampling

const M: f64 = 0.1;
const SIGMA: f64 = 0.2;

/// E[ε | x_k] for data N(M, SIGMA²) elementwise.
fn gauss_eps(s: &BetaSchedule) -> impl Fn(&Tensor, &Tensor) -> Tensor {
    let abar = Tensor::from_slice(&s.host.alphas_cumprod);
    move |x: &Tensor, t: &Tensor| {
        let a = abar.index_select(0, t).reshape([-1, 1, 1]);
        let one_m = a.ones_like() - &a;
        let var = &a * (SIGMA * SIGMA) + &one_m;
        (one_m.sqrt() * (x.to_kind(Kind::Double) - a.sqrt() * M) / var).to_kind(Kind::Float)
    }
}

fn stats(x: &Tensor) -> (f64, f64) {
    (
        x.mean(Kind::Double).double_value(&[]),
        x.std(true).double_value(&[]),
    )
}

fn cfg(sampler: Sampler, temperature: Temperature) -> SamplerConfig {
    SamplerConfig {
        guidance: Guidance::Plain,
        temperature,
        clip_denoised: true,
        sampler,
        warm_start: None,
    }
}

const SHAPE: [i64; 3] = [512, 8, 4];

fn draw(s: &BetaSchedule, c: &SamplerConfig, seed: i64) -> Tensor {
    let model = gauss_eps(s);
    let mut o = SampleOpts::new(SHAPE);
    o.seed = Some(seed);
    s.sample(&model, c, &o).expect("sample")
}

/// The spread the sampler must produce with the analytic model (clipping aside): with
/// d_k = x_k − √ᾱ_k m, x̂_0 = m + g_k d_k, g_k = σ²√ᾱ_k / v_k, v_k = ᾱ_kσ² + 1 − ᾱ_k, and
/// d_top ~ N(0, s²):
/// - DDPM: d_{k−1} = (c1_k g_k + c2_k) d_k + s √Σ_k z (c1 + c2√ᾱ_k = √ᾱ_{k−1} cancels m);
/// - DDIM η = 0: d_prev = d_k (√(ᾱ_prev ᾱ_k) σ² + √((1−ᾱ_prev)(1−ᾱ_k))) / v_k, ᾱ_prev = 1 at the end.
fn predicted_std(s: &BetaSchedule, sampler: &Sampler, noise: f64) -> f64 {
    let h = &s.host;
    let seq = sampler.timesteps(s.steps() - 1);
    let mut var = noise * noise;
    for (i, &k) in seq.iter().enumerate() {
        let a = h.alphas_cumprod[k];
        let v = a * SIGMA * SIGMA + 1.0 - a;
        match sampler {
            Sampler::Ddpm => {
                let g = SIGMA * SIGMA * a.sqrt() / v;
                let f = h.posterior_mean_coef1[k] * g + h.posterior_mean_coef2[k];
                var = f * f * var
                    + if k > 0 {
                        noise * noise * h.posterior_variance[k]
                    } else {
                        0.0
                    };
            }
            Sampler::Ddim { .. } => {
                let ap = seq.get(i + 1).map_or(1.0, |&kp| h.alphas_cumprod[kp]);
                let f = ((ap * a).sqrt() * SIGMA * SIGMA + ((1.0 - ap) * (1.0 - a)).sqrt()) / v;
                var *= f * f;
            }
        }
    }
    var.sqrt()
}

#[test]
fn ddpm_with_the_analytic_model_samples_the_data_distribution() {
    let _rng = setup();
    let s = BetaSchedule::cosine(200).expect("schedule");
    // 16384 draws: standard errors 0.0016 (mean), 0.0011 (std)
    let full = draw(
        &s,
        &cfg(Sampler::Ddpm, Temperature::PaperVariance { alpha: 1.0 }),
        1,
    );
    let (m, sd) = stats(&full);
    let want = predicted_std(&s, &Sampler::Ddpm, 1.0);
    println!("DDPM α=1: mean {m:.4} std {sd:.4} (data {M}, {SIGMA}; recursion {want:.4})");
    assert!((m - M).abs() < 0.01, "mean {m}");
    assert!((sd - SIGMA).abs() < 0.01, "std {sd}");
    assert!((sd - want).abs() < 0.005, "std {sd}, recursion {want}");
    // the reverse chain is affine in its noise: scaling every draw by √α scales the spread by √α
    let cold = draw(
        &s,
        &cfg(Sampler::Ddpm, Temperature::PaperVariance { alpha: 0.25 }),
        1,
    );
    let (m, sd_cold) = stats(&cold);
    println!(
        "DDPM α=0.25: mean {m:.4} std {sd_cold:.4} (recursion {:.4})",
        0.5 * want
    );
    assert!((m - M).abs() < 0.01, "mean {m}");
    assert!(
        (sd_cold - 0.5 * sd).abs() < 0.003,
        "std {sd_cold} vs {sd} at α = 1"
    );
    // DD's noise × 0.5 is the paper's α = 0.25
    let dd = draw(
        &s,
        &cfg(Sampler::Ddpm, Temperature::NoiseScale { scale: 0.5 }),
        1,
    );
    assert!(max_abs(&dd, &cold) < 1e-6);
    // no noise at all: the mode
    let mode = draw(
        &s,
        &cfg(Sampler::Ddpm, Temperature::NoiseScale { scale: 0.0 }),
        1,
    );
    let d = (mode - M).abs().max().double_value(&[]);
    assert!(d < 0.01, "noise-free DDPM ends {d} from the mode");
}

#[test]
fn ddim_eta0_with_the_analytic_model() {
    let _rng = setup();
    let s = BetaSchedule::cosine(200).expect("schedule");
    // deterministic DDIM contracts the spread on coarse strides (Cauchy–Schwarz on the update
    // above); the recursion predicts by how much, and all 200 steps come close to σ
    for steps in [25, 200] {
        let ddim = Sampler::Ddim { steps, eta: 0.0 };
        let x = draw(
            &s,
            &cfg(ddim.clone(), Temperature::NoiseScale { scale: 1.0 }),
            2,
        );
        let (m, sd) = stats(&x);
        let want = predicted_std(&s, &ddim, 1.0);
        println!("DDIM {steps} steps η=0: mean {m:.4} std {sd:.4} (data {M}, {SIGMA}; recursion {want:.4})");
        assert!((m - M).abs() < 0.01, "mean {m}");
        assert!((sd - want).abs() < 0.005, "std {sd}, recursion {want}");
        if steps == 200 {
            assert!((sd - SIGMA).abs() < 0.01, "std {sd}");
        }
        let mode = draw(&s, &cfg(ddim, Temperature::NoiseScale { scale: 0.0 }), 2);
        let d = (mode - M).abs().max().double_value(&[]);
        assert!(d < 0.01, "noise-free DDIM ends {d} from the mode");
    }
    // the strided subsequence
    assert_eq!(
        Sampler::Ddim { steps: 5, eta: 0.0 }.timesteps(199),
        vec![199, 149, 100, 50, 0]
    );
    assert_eq!(
        Sampler::Ddim {
            steps: 50,
            eta: 0.0
        }
        .timesteps(3),
        vec![3, 2, 1, 0]
    );
    assert_eq!(Sampler::Ddpm.timesteps(2), vec![2, 1, 0]);
}

#[test]
fn sampler_uses_cfg_from_one_batched_call_per_step() {
    let _rng = setup();
    let s = BetaSchedule::cosine(50).expect("schedule");
    let (b, w) = (4i64, 1.7);
    let calls = Cell::new(0usize);
    // ε_R = 0.1 x + 0.05, ε_∅ = −0.2 x
    let guided = |x: &Tensor, _t: &Tensor| {
        calls.set(calls.get() + 1);
        assert_eq!(x.size()[0], 2 * b, "one call on [2B] rows");
        let h = x.chunk(2, 0);
        assert!(h[0].equal(&h[1]), "both halves see the same x_k");
        Tensor::cat(&[&h[0] * 0.1 + 0.05, &h[1] * -0.2], 0)
    };
    let combined = |x: &Tensor, _t: &Tensor| {
        assert_eq!(x.size()[0], b);
        x * -0.2 + (x * 0.3 + 0.05) * w
    };
    for sampler in [
        Sampler::Ddpm,
        Sampler::Ddim {
            steps: 10,
            eta: 0.5,
        },
    ] {
        let c = cfg(sampler.clone(), Temperature::NoiseScale { scale: 0.5 });
        let mut o = SampleOpts::new([b, 8, 3]);
        o.seed = Some(5);
        calls.set(0);
        let g = s
            .sample(
                &guided,
                &SamplerConfig {
                    guidance: Guidance::Cfg { w },
                    ..c.clone()
                },
                &o,
            )
            .expect("guided");
        assert_eq!(calls.get(), sampler.timesteps(49).len(), "{sampler:?}");
        let p = s.sample(&combined, &c, &o).expect("plain");
        assert!(max_abs(&g, &p) < 1e-5, "{sampler:?}: {}", max_abs(&g, &p));
    }
    // a model returning the wrong batch is an error, not a silent broadcast
    let wrong = |x: &Tensor, _t: &Tensor| x.narrow(0, 0, 1);
    let c = SamplerConfig {
        guidance: Guidance::Cfg { w },
        ..Default::default()
    };
    assert!(s.sample(&wrong, &c, &SampleOpts::new([b, 8, 3])).is_err());
}

#[test]
fn inpainted_states_are_exact() {
    let _rng = setup();
    tch::manual_seed(9);
    let s = BetaSchedule::cosine(100).expect("schedule");
    let model = gauss_eps(&s);
    let (b, c, h, obs) = (4, 5, 8, 3);
    let history = Tensor::rand([b, c, obs], (Kind::Float, Device::Cpu)) - 0.5;
    let lengths = Tensor::from_slice(&[0i64, 1, 3, 5]);
    let inp = Inpaint::prefix(&history, &lengths, h).expect("inpaint");
    let plan = Tensor::zeros([b, h, obs], (Kind::Float, Device::Cpu));
    for (sampler, warm) in [
        (Sampler::Ddpm, None),
        (
            Sampler::Ddim {
                steps: 10,
                eta: 0.0,
            },
            None,
        ),
        (Sampler::Ddpm, Some(30)),
    ] {
        let mut o = SampleOpts::new([b, h, obs]);
        o.inpaint = Some(&inp);
        o.warm_start = warm.map(|k0| WarmStart { plan: &plan, k0 });
        let x = s
            .sample(
                &model,
                &cfg(sampler, Temperature::PaperVariance { alpha: 0.5 }),
                &o,
            )
            .expect("sample");
        for (i, len) in [0i64, 1, 3, 5].into_iter().enumerate() {
            let i = i as i64;
            if len > 0 {
                let got = x.get(i).narrow(0, 0, len);
                assert!(got.equal(&history.get(i).narrow(0, 0, len)), "row {i}");
            }
            // the free states were sampled, not copied
            let free = x.get(i).narrow(0, len, h - len);
            assert!(free.abs().max().double_value(&[]) > 1e-3);
        }
    }
    // DD's {0: s_0}
    let s0 = Tensor::rand([b, obs], (Kind::Float, Device::Cpu));
    let first = Inpaint::first_state(&s0, h).expect("inpaint");
    let mut o = SampleOpts::new([b, h, obs]);
    o.inpaint = Some(&first);
    let x = s.sample(&model, &plain_default(), &o).expect("sample");
    assert!(x.select(1, 0).equal(&s0));
    // shape mismatches are errors
    assert!(Inpaint::prefix(&history, &Tensor::from_slice(&[6i64, 0, 0, 0]), h).is_err());
    assert!(Inpaint::prefix(&history, &lengths, 4).is_err());
    let o = SampleOpts {
        inpaint: Some(&inp),
        ..SampleOpts::new([b, h + 4, obs])
    };
    assert!(s.sample(&model, &plain_default(), &o).is_err());
}

/// Table II's sampler without guidance (for models that take no return).
fn plain_default() -> SamplerConfig {
    SamplerConfig {
        guidance: Guidance::Plain,
        ..Default::default()
    }
}

#[test]
fn warm_start_noises_the_previous_plan() {
    let _rng = setup();
    let s = BetaSchedule::cosine(200).expect("schedule");
    let gauss = gauss_eps(&s);
    let calls = Cell::new(0usize);
    let model = |x: &Tensor, t: &Tensor| {
        calls.set(calls.get() + 1);
        gauss(x, t)
    };
    let plan = Tensor::full(SHAPE, 0.5, (Kind::Float, Device::Cpu));
    let temp = Temperature::PaperVariance { alpha: 1.0 };
    let run = |sampler: Sampler, k0: Option<usize>| {
        let mut o = SampleOpts::new(SHAPE);
        o.seed = Some(4);
        o.warm_start = k0.map(|k0| WarmStart { plan: &plan, k0 });
        calls.set(0);
        let x = s
            .sample(&model, &cfg(sampler, temp.clone()), &o)
            .expect("sample");
        (x, calls.get())
    };
    assert_eq!(run(Sampler::Ddpm, Some(20)).1, 21);
    assert_eq!(
        run(
            Sampler::Ddim {
                steps: 10,
                eta: 0.0
            },
            Some(20)
        )
        .1,
        10
    );
    assert_eq!(
        run(
            Sampler::Ddim {
                steps: 50,
                eta: 0.0
            },
            Some(20)
        )
        .1,
        21
    );
    // k0 = 0: one step from (almost) the plan; the posterior mean keeps 99.4% of it
    let (x, n) = run(Sampler::Ddpm, Some(0));
    assert_eq!(n, 1);
    let (m, _) = stats(&x);
    assert!((m - 0.5).abs() < 0.01, "mean {m}");
    // k0 = K−1: ᾱ ≈ 6e−8, so the plan is forgotten and this is a cold start
    let (warm, n) = run(Sampler::Ddpm, Some(199));
    assert_eq!(n, 200);
    let (cold, _) = run(Sampler::Ddpm, None);
    assert!(max_abs(&warm, &cold) < 1e-3, "{}", max_abs(&warm, &cold));
    // k0 must be below K and the plan the sample's shape
    let mut o = SampleOpts::new(SHAPE);
    o.warm_start = Some(WarmStart {
        plan: &plan,
        k0: 200,
    });
    assert!(s
        .sample(&model, &cfg(Sampler::Ddpm, temp.clone()), &o)
        .is_err());
    let small_plan = plan.narrow(0, 0, 2);
    o.warm_start = Some(WarmStart {
        plan: &small_plan,
        k0: 5,
    });
    assert!(s.sample(&model, &cfg(Sampler::Ddpm, temp), &o).is_err());
}

/// The ε that q_sample pairs x_k with when the clean sequence is `x0`:
/// (x_k − √ᾱ_k x_0) / √(1 − ᾱ_k). x0 broadcasts against x_k.
fn eps_knowing(s: &BetaSchedule, xt: &Tensor, t: &Tensor, x0: &Tensor) -> Tensor {
    let a = s
        .tensors
        .alphas_cumprod
        .index_select(0, t)
        .reshape([-1, 1, 1]);
    (xt - a.sqrt() * x0) / (a.ones_like() - &a).sqrt()
}

#[test]
fn p_losses_ignores_the_conditioned_states() {
    let _rng = setup();
    tch::manual_seed(13);
    let s = BetaSchedule::cosine(200).expect("schedule");
    let (b, h, obs) = (1024, 8, 4);
    let x0 = Tensor::rand([b, h, obs], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let t = s.sample_t(b);
    let first = Inpaint::first_state(&x0.select(1, 0), h).expect("inpaint");
    // a model that knows x_0 recovers ε exactly wherever x_k was not overwritten
    let oracle = |xt: &Tensor, t: &Tensor| eps_knowing(&s, xt, t, &x0);
    let l = s
        .p_losses(&oracle, Prediction::Epsilon, &x0, &t, Some(&first))
        .double_value(&[]);
    assert!(l < 1e-6, "loss {l} (conditioned rows must weigh 0)");
    let l_plain = s
        .p_losses(&oracle, Prediction::Epsilon, &x0, &t, None)
        .double_value(&[]);
    assert!(l_plain < 1e-6, "loss {l_plain}");
    // a zero model pays E[ε²] = 1 on the H−1 free rows, averaged over all H rows as DD does
    let zero = |xt: &Tensor, _t: &Tensor| xt.zeros_like();
    let l = s
        .p_losses(&zero, Prediction::Epsilon, &x0, &t, Some(&first))
        .double_value(&[]);
    let want = (h - 1) as f64 / h as f64;
    assert!((l - want).abs() < 0.03, "loss {l}, want {want}");
    // the oracle's error on the overwritten row is not zero, so the weight did the work
    let l_row0 = {
        let noise_free = s.q_sample(&x0, &t, &x0.zeros_like());
        let xt = first.apply(&noise_free);
        let e = oracle(&xt, &t).select(1, 0);
        e.square().mean(Kind::Float).double_value(&[])
    };
    assert!(l_row0 > 1e-3);
}

/// Under `Prediction::X0` the loss targets x_0 (an oracle returning it pays nothing, one
/// returning ε pays) and the sampler takes the output as x̂_0: for a denoiser that knows a fixed
/// target m, the x_0 form (returns m) and the ε form of the same knowledge (returns the ε
/// that q_sample would pair with m) draw the same plans, step for step, with guidance too.
#[test]
fn x0_prediction_trains_on_x0_and_samples_like_the_equivalent_eps_model() {
    let _rng = setup();
    tch::manual_seed(21);
    let s = BetaSchedule::cosine(100).expect("schedule");
    let (b, h, obs) = (64, 8, 4);
    let x0 = Tensor::rand([b, h, obs], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let t = s.sample_t(b);
    let first = Inpaint::first_state(&x0.select(1, 0), h).expect("inpaint");
    let knows_x0 = |_xt: &Tensor, _t: &Tensor| x0.shallow_clone();
    let l = s
        .p_losses(&knows_x0, Prediction::X0, &x0, &t, Some(&first))
        .double_value(&[]);
    assert!(l < 1e-12, "x0 loss of the x0 oracle: {l}");
    let l_eps = s
        .p_losses(&knows_x0, Prediction::Epsilon, &x0, &t, Some(&first))
        .double_value(&[]);
    assert!(l_eps > 0.5, "the same model judged as an ε model: {l_eps}");

    // a target inside [−1, 1] (no clipping), the same for every window but the history row
    let m = Tensor::rand([1, h, obs], (Kind::Float, Device::Cpu)) * 1.6 - 0.8;
    let x0_model = |xt: &Tensor, _t: &Tensor| m.expand_as(xt).contiguous();
    let eps_model = |xt: &Tensor, t: &Tensor| eps_knowing(&s, xt, t, &m);
    for sampler in [Sampler::Ddpm, Sampler::Ddim { steps: 5, eta: 0.0 }] {
        for guidance in [Guidance::Plain, Guidance::Cfg { w: 1.5 }] {
            let c = SamplerConfig {
                guidance: guidance.clone(),
                ..cfg(sampler.clone(), Temperature::PaperVariance { alpha: 0.5 })
            };
            let run = |model: &EpsFn, prediction: Prediction| {
                let o = SampleOpts {
                    inpaint: Some(&first),
                    seed: Some(3),
                    prediction,
                    ..SampleOpts::new([b, h, obs])
                };
                s.sample(model, &c, &o).expect("sample")
            };
            let a = run(&x0_model, Prediction::X0);
            let e = run(&eps_model, Prediction::Epsilon);
            let gap = max_abs(&a, &e);
            assert!(
                gap < 1e-3,
                "{sampler} {guidance:?}: x0 vs ε form differ by {gap}"
            );
            // the free rows are the target, the history row the given state
            let free = a.narrow(1, 1, h - 1) - m.narrow(1, 1, h - 1);
            let off = free.abs().max().double_value(&[]);
            assert!(
                off < 1e-3,
                "{sampler} {guidance:?}: plan off the target by {off}"
            );
            assert!(a.select(1, 0).equal(&x0.select(1, 0)));
        }
    }
}

#[test]
fn configs_round_trip_through_toml() {
    let c = SamplerConfig::default();
    let text = toml::to_string(&c).expect("serialize");
    assert_eq!(toml::from_str::<SamplerConfig>(&text).expect("parse"), c);
    let c: SamplerConfig = toml::from_str(
        "sampler = { kind = \"ddim\", steps = 20 }\n\
         temperature = { kind = \"noise_scale\", scale = 0.5 }",
    )
    .expect("parse");
    assert_eq!(
        c.sampler,
        Sampler::Ddim {
            steps: 20,
            eta: 0.0
        }
    );
    assert_eq!(c.guidance, Guidance::Cfg { w: 1.2 });
    let u: UnetConfig = toml::from_str("dim = 64").expect("parse");
    assert_eq!(u.dim_mults, vec![1, 4, 8]);
    let i: InvDynConfig = toml::from_str("").expect("parse");
    assert_eq!(i, InvDynConfig::default());
}

// ------------------------------------------------------------------------- inverse dynamics

#[test]
fn inverse_dynamics_layout_and_loss() {
    let _rng = setup();
    tch::manual_seed(17);
    let vs = VarStore::new(Device::Cpu);
    let inv = InverseDynamics::new(vs.root() / "inv", 11, 3, &InvDynConfig::default())
        .expect("valid config");
    let vars = vs.variables();
    assert_eq!(vars["inv.l0.weight"].size(), vec![1024, 22]);
    assert_eq!(vars["inv.l1.weight"].size(), vec![1024, 1024]);
    assert_eq!(vars["inv.l2.weight"].size(), vec![3, 1024]);
    assert_eq!(vars.len(), 6);
    let s = Tensor::randn([5, 11], (Kind::Float, Device::Cpu));
    let s2 = Tensor::randn([5, 11], (Kind::Float, Device::Cpu));
    let a = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
    let pred = inv.act(&s, &s2);
    assert_eq!(pred.size(), vec![5, 3]);
    assert!(pred.allclose(&inv.forward(&Tensor::cat(&[&s, &s2], 1)), 0.0, 0.0, false));
    let want = (&pred - &a).square().mean(Kind::Float).double_value(&[]);
    assert!((inv.loss(&s, &s2, &a).double_value(&[]) - want).abs() < 1e-6);
    let vs = VarStore::new(Device::Cpu);
    let bad = InvDynConfig {
        layers: 0,
        ..Default::default()
    };
    assert!(InverseDynamics::new(vs.root(), 11, 3, &bad).is_err());
}

/// `next_state_weight`: the first free position after each row's history (s_{t+1}) weighs w,
/// the other free positions 1, the conditioned ones 0.
#[test]
fn the_next_state_weight_falls_on_the_first_free_position() {
    let hist = Tensor::zeros([2, 3, 1], (Kind::Float, Device::Cpu));
    let lengths = Tensor::from_slice(&[1i64, 3]);
    let plain = Inpaint::prefix(&hist, &lengths, 5).expect("inpaint");
    let w: Vec<f32> = Vec::try_from(plain.loss_weight().flatten(0, -1)).expect("vec");
    assert_eq!(w, [0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
    let weighted = Inpaint::prefix(&hist, &lengths, 5)
        .expect("inpaint")
        .with_next_weight(10.0);
    let w: Vec<f32> = Vec::try_from(weighted.loss_weight().flatten(0, -1)).expect("vec");
    assert_eq!(w, [0.0, 10.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 10.0, 1.0]);
}

/// `with_goal`: a state fixed at a given position per row, beside the history; it takes no
/// loss weight, leaves s_{t+1}'s weight where it was, and `apply` writes it.
#[test]
fn a_goal_is_inpainted_at_its_position() {
    let hist = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).reshape([2, 3, 1]);
    let lengths = Tensor::from_slice(&[1i64, 3]);
    let goal = Tensor::from_slice(&[7.0f32, 8.0]).reshape([2, 1]);
    let pos = Tensor::from_slice(&[3i64, 4]);
    let inpaint = Inpaint::prefix(&hist, &lengths, 5)
        .expect("inpaint")
        .with_next_weight(10.0)
        .with_goal(&goal, &pos)
        .expect("goal");
    let w: Vec<f32> = Vec::try_from(inpaint.loss_weight().flatten(0, -1)).expect("vec");
    assert_eq!(w, [0.0, 10.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 10.0, 0.0]);
    let x = Tensor::full([2, 5, 1], -1.0, (Kind::Float, Device::Cpu));
    let y: Vec<f32> = Vec::try_from(inpaint.apply(&x).flatten(0, -1)).expect("vec");
    assert_eq!(y, [1.0, -1.0, -1.0, 7.0, -1.0, 4.0, 5.0, 6.0, -1.0, 8.0]);
    let prefix = || Inpaint::prefix(&hist, &lengths, 5).expect("inpaint");
    assert!(prefix()
        .with_goal(&goal, &Tensor::from_slice(&[5i64, 0]))
        .is_err());
    assert!(prefix().with_goal(&goal.repeat([1, 2]), &pos).is_err());
}
