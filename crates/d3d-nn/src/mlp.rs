//! A multi-layer perceptron: Linear → ReLU → ... → Linear, parameters `l0`, `l1`, ... under
//! the given path, so checkpoints read like the code; PyTorch's initialisation ([`crate::init`]).

use tch::nn::{self, Module};
use tch::Tensor;

/// `dims = [in, hidden..., out]`; ReLU between layers, none after the last.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    pub fn new(p: nn::Path, dims: &[i64]) -> Self {
        Self::with_init(p, dims, |_, _, _| None)
    }

    /// As [`Mlp::new`], with `init(layer, fan_in, fan_out)` giving the (weight, bias) inits of
    /// a layer, or `None` for PyTorch's default.
    pub fn with_init(
        p: nn::Path,
        dims: &[i64],
        init: impl Fn(usize, i64, i64) -> Option<(nn::Init, nn::Init)>,
    ) -> Self {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let lp = &p / format!("l{i}");
                match init(i, w[0], w[1]) {
                    None => crate::init::linear(lp, w[0], w[1]),
                    Some((ws_init, bs_init)) => nn::linear(
                        lp,
                        w[0],
                        w[1],
                        nn::LinearConfig {
                            ws_init,
                            bs_init: Some(bs_init),
                            bias: true,
                        },
                    ),
                }
            })
            .collect();
        Self { layers }
    }
}

impl Module for Mlp {
    /// x: [batch, in] -> [batch, out]
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len().saturating_sub(1);
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i < last {
                h = h.relu();
            }
        }
        h
    }
}
