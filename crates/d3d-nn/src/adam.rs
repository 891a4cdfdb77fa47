//! Adam (Kingma & Ba 2015) and AdamW (Loshchilov & Hutter 2019) with torch's update and
//! defaults (β = (0.9, 0.999), ε = 1e-8; AdamW's decoupled decay p ← p·(1 − lr·wd) before the
//! Adam step), whose moments can be saved and restored: `tch::nn::Optimizer` does not expose
//! them, and a resumed run must continue with the same moments. Used by D3D, BC and TD3 (no decay)
//! and by DT / DeFog (decay on Linear weights).

use std::path::Path;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::NnError;

const B1: f64 = 0.9;
const B2: f64 = 0.999;
const EPS: f64 = 1e-8;

struct Param {
    name: String,
    p: Tensor,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

/// The optimizer over the trainable variables of one VarStore, sorted by name.
pub struct Adam {
    params: Vec<Param>,
    t: usize,
}

impl Adam {
    /// Over the variables of `vs` that require gradients; `decay(name, p)` says which get the
    /// decoupled weight decay (`|_, _| false` for plain Adam).
    pub fn new(vs: &VarStore, decay: impl Fn(&str, &Tensor) -> bool) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, p)| p.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars
            .into_iter()
            .map(|(name, p)| Param {
                decay: decay(&name, &p),
                m: p.zeros_like(),
                v: p.zeros_like(),
                name,
                p,
            })
            .collect();
        Self { params, t: 0 }
    }

    /// Names of the parameters this optimizer trains, sorted.
    pub fn names(&self) -> Vec<String> {
        self.params.iter().map(|a| a.name.clone()).collect()
    }

    /// Scalars this optimizer trains.
    pub fn numel(&self) -> usize {
        self.params.iter().map(|a| a.p.numel()).sum()
    }

    pub fn zero_grad(&mut self) {
        for a in &mut self.params {
            a.p.zero_grad();
        }
    }

    /// One update from the gradients in place, after clipping their global norm to `clip`
    /// (as `clip_grad_norm_`); `wd` is AdamW's decoupled decay on the flagged parameters.
    pub fn step(&mut self, lr: f64, wd: f64, clip: Option<f64>) {
        self.t += 1;
        let t = self.t as i32;
        tch::no_grad(|| {
            let grads: Vec<Option<Tensor>> = self
                .params
                .iter()
                .map(|a| {
                    let g = a.p.grad();
                    g.defined().then_some(g)
                })
                .collect();
            let scale = clip.map_or(1.0, |c| {
                // one host sync for the global norm
                let sq: Vec<Tensor> = grads
                    .iter()
                    .flatten()
                    .map(|g| g.square().sum(Kind::Float))
                    .collect();
                if sq.is_empty() {
                    return 1.0;
                }
                let norm = Tensor::stack(&sq, 0)
                    .sum(Kind::Float)
                    .sqrt()
                    .double_value(&[]);
                if norm > c {
                    c / (norm + 1e-6)
                } else {
                    1.0
                }
            });
            let bc1 = 1.0 - B1.powi(t);
            let bc2 = 1.0 - B2.powi(t);
            // torch's Adam, p −= (lr/bc1) · m / (√v/√bc2 + ε), in as few passes over memory as
            // tch's in-place ops allow (it runs over every parameter each step: 60M for D3D's
            // paper preset): m ← lerp(m, g, 1−β1), v ← lerp(v, g², 1−β2), and
            // p ← p + m / d with d = (√v + ε√bc2) · (−1 / ((lr/bc1) √bc2)).
            let step_size = lr / bc1;
            let sbc2 = bc2.sqrt();
            for (a, g) in self.params.iter_mut().zip(grads) {
                let Some(g) = g else { continue };
                let g = if scale == 1.0 { g } else { g * scale };
                if a.decay && wd > 0.0 {
                    let _ = a.p.g_mul_scalar_(1.0 - lr * wd);
                }
                let _ = a.m.lerp_(&g, 1.0 - B1);
                let _ = a.v.lerp_(&g.square(), 1.0 - B2);
                let mut denom = a.v.sqrt();
                let _ = denom
                    .g_add_scalar_(EPS * sbc2)
                    .g_mul_scalar_(-1.0 / (step_size * sbc2));
                let _ = a.p.addcdiv_(&a.m, &denom);
            }
        });
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`) on the CPU.
    pub fn named(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .flat_map(|a| {
                [
                    (format!("m.{}", a.name), a.m.to_device(Device::Cpu)),
                    (format!("v.{}", a.name), a.v.to_device(Device::Cpu)),
                ]
            })
            .collect()
    }

    /// Restores the moments saved by [`Adam::named`] from `path`, at step `t`.
    pub fn load(&mut self, path: &Path, t: usize) -> Result<(), NnError> {
        let tensors = Tensor::read_safetensors(path)
            .map_err(|e| NnError::file(path, format!("not a readable safetensors file ({e})")))?;
        self.set_moments(&tensors, t)
            .map_err(|e| NnError::file(path, e))
    }

    /// Restores the moments from named tensors as [`Adam::named`] gives them, at step `t`;
    /// the error names the missing or mis-shaped tensor.
    pub fn set_moments(&mut self, tensors: &[(String, Tensor)], t: usize) -> Result<(), String> {
        let map: std::collections::HashMap<&str, &Tensor> =
            tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
        for a in &mut self.params {
            for (key, dst) in [
                (format!("m.{}", a.name), &mut a.m),
                (format!("v.{}", a.name), &mut a.v),
            ] {
                let src = map
                    .get(key.as_str())
                    .ok_or_else(|| format!("missing tensor `{key}`"))?;
                if src.size() != dst.size() {
                    return Err(format!("tensor `{key}` mis-shaped"));
                }
                tch::no_grad(|| dst.copy_(&src.to_device(dst.device())));
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::OptimizerConfig;

    fn problem() -> (VarStore, Tensor, Tensor, VarStore, Tensor, Tensor, Tensor) {
        tch::manual_seed(3);
        let ours_vs = VarStore::new(Device::Cpu);
        let a = ours_vs.root().randn("a", &[7, 5], 0.0, 1.0);
        let b = ours_vs.root().randn("b", &[5], 0.0, 1.0);
        let mut ref_vs = VarStore::new(Device::Cpu);
        let ra = ref_vs.root().zeros("a", &[7, 5]);
        let rb = ref_vs.root().zeros("b", &[5]);
        ref_vs.copy(&ours_vs).expect("copy");
        let x = Tensor::randn([11, 7], (Kind::Float, Device::Cpu));
        (ours_vs, a, b, ref_vs, ra, rb, x)
    }

    fn loss(x: &Tensor, a: &Tensor, b: &Tensor) -> Tensor {
        (x.matmul(a) + b).tanh().square().sum(Kind::Float)
    }

    /// Our Adam takes the same steps as libtorch's own (`tch::nn::Adam`, the C++
    /// torch::optim::Adam with torch's defaults), with and without gradient clipping.
    #[test]
    fn adam_matches_libtorchs() {
        for clip in [None, Some(0.05)] {
            let (ours_vs, a, b, ref_vs, ra, rb, x) = problem();
            let a0 = a.copy();
            let mut ours = Adam::new(&ours_vs, |_, _| false);
            let mut theirs = tch::nn::Adam::default().build(&ref_vs, 1e-2).expect("adam");
            for _ in 0..20 {
                ours.zero_grad();
                loss(&x, &a, &b).backward();
                ours.step(1e-2, 0.0, clip);
                theirs.zero_grad();
                loss(&x, &ra, &rb).backward();
                if let Some(c) = clip {
                    theirs.clip_grad_norm(c);
                }
                theirs.step();
            }
            let gap = f64::max(
                (&a - &ra).abs().max().double_value(&[]),
                (&b - &rb).abs().max().double_value(&[]),
            );
            assert!(gap < 1e-5, "clip {clip:?}: parameters {gap} apart");
            let moved = (&a - &a0).abs().max().double_value(&[]);
            assert!(
                moved > 0.05,
                "20 steps of lr 1e-2 moved the parameters by only {moved}"
            );
        }
    }

    /// Our AdamW (saved moments, decay on all parameters) takes the same steps as libtorch's
    /// own `torch::optim::AdamW` (tch::nn::AdamW), with warmup-changing lr and clipping.
    #[test]
    fn adamw_matches_libtorchs() {
        for clip in [None, Some(0.05)] {
            let (ours_vs, a, b, ref_vs, ra, rb, x) = problem();
            let a0 = a.copy();
            let wd = 0.3;
            let mut ours = Adam::new(&ours_vs, |_, _| true);
            let mut theirs = tch::nn::AdamW {
                wd,
                ..Default::default()
            }
            .build(&ref_vs, 1e-2)
            .expect("adamw");
            let loss = |a: &Tensor, b: &Tensor| loss(&x, a, b);
            for i in 0..20 {
                let lr = 1e-2 * ((i + 1) as f64 / 5.0).min(1.0);
                ours.zero_grad();
                loss(&a, &b).backward();
                ours.step(lr, wd, clip);
                theirs.set_lr(lr);
                theirs.zero_grad();
                loss(&ra, &rb).backward();
                if let Some(c) = clip {
                    theirs.clip_grad_norm(c);
                }
                theirs.step();
            }
            let gap = f64::max(
                (&a - &ra).abs().max().double_value(&[]),
                (&b - &rb).abs().max().double_value(&[]),
            );
            assert!(gap < 1e-5, "clip {clip:?}: parameters {gap} apart");
            let moved = (&a - &a0).abs().max().double_value(&[]);
            assert!(
                moved > 0.05,
                "20 steps moved the parameters by only {moved}"
            );
        }
    }

    /// Decay only on the flagged parameters: an unflagged one with zero gradient stays put,
    /// a flagged one shrinks by exactly (1 − lr·wd).
    #[test]
    fn decay_applies_to_flagged_parameters_only() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().ones("w", &[3]);
        let e = vs.root().ones("e", &[3]);
        let mut opt = Adam::new(&vs, |name, _| name == "w");
        opt.zero_grad();
        ((&w + &e).sum(Kind::Float) * 0.0).backward();
        opt.step(0.1, 0.5, None);
        let (wv, ev) = (w.double_value(&[0]), e.double_value(&[0]));
        assert!((wv - 0.95).abs() < 1e-6, "decayed {wv}");
        assert!((ev - 1.0).abs() < 1e-9, "not decayed {ev}");
    }
}
