//! PyTorch's default initialisation for the layers d3d builds, so networks start where the
//! reference implementations (sfujim/TD3, Decision Diffuser, DeFog — all PyTorch) start:
//! `nn.Linear`/`nn.Conv1d`/`nn.ConvTranspose1d` draw weights and biases from U(−b, b) with
//! b = 1/√fan_in (kaiming_uniform with a = √5). tch's own default (Kaiming-uniform with the ReLU
//! gain, b = √(6/fan_in)) is √6 ≈ 2.45× wider, which e.g. saturates a tanh actor at the start.

use tch::nn::{self, Init};

fn uniform(fan_in: i64) -> Init {
    let b = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// `nn.Linear(in, out)` with PyTorch's initialisation.
pub fn linear<'a, T: std::borrow::Borrow<nn::Path<'a>>>(
    p: T,
    in_dim: i64,
    out_dim: i64,
) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: uniform(in_dim),
        bs_init: Some(uniform(in_dim)),
        bias: true,
    };
    nn::linear(p, in_dim, out_dim, cfg)
}

/// `nn.Conv1d(c_in, c_out, k, ...)` with PyTorch's initialisation (fan_in = c_in/groups · k);
/// `cfg` gives stride, padding, groups.
pub fn conv1d<'a, T: std::borrow::Borrow<nn::Path<'a>>>(
    p: T,
    c_in: i64,
    c_out: i64,
    k: i64,
    cfg: nn::ConvConfig,
) -> nn::Conv1D {
    let fan_in = c_in / cfg.groups.max(1) * k;
    nn::conv1d(
        p,
        c_in,
        c_out,
        k,
        nn::ConvConfig {
            ws_init: uniform(fan_in),
            bs_init: uniform(fan_in),
            ..cfg
        },
    )
}

/// `nn.ConvTranspose1d(c_in, c_out, k, ...)` with PyTorch's initialisation (its weight is
/// [c_in, c_out/groups, k], so fan_in = c_out/groups · k).
pub fn conv_transpose1d<'a, T: std::borrow::Borrow<nn::Path<'a>>>(
    p: T,
    c_in: i64,
    c_out: i64,
    k: i64,
    cfg: nn::ConvTransposeConfig,
) -> nn::ConvTranspose1D {
    let fan_in = c_out / cfg.groups.max(1) * k;
    nn::conv_transpose1d(
        p,
        c_in,
        c_out,
        k,
        nn::ConvTransposeConfig {
            ws_init: uniform(fan_in),
            bs_init: uniform(fan_in),
            ..cfg
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn max_abs(t: &tch::Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

    #[test]
    fn bounds_are_pytorchs() {
        let vs = nn::VarStore::new(Device::Cpu);
        let l = linear(vs.root() / "l", 256, 64);
        assert!(max_abs(&l.ws) <= 1.0 / 16.0 + 1e-7 && max_abs(&l.ws) > 0.9 / 16.0);
        let c = conv1d(vs.root() / "c", 8, 4, 5, Default::default());
        let b = 1.0 / 40f64.sqrt();
        assert!(max_abs(&c.ws) <= b + 1e-7 && max_abs(&c.ws) > 0.8 * b);
        let t = conv_transpose1d(vs.root() / "t", 8, 16, 4, Default::default());
        let b = 1.0 / 64f64.sqrt();
        assert!(max_abs(&t.ws) <= b + 1e-7 && max_abs(&t.ws) > 0.8 * b);
    }
}
