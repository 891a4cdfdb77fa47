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
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| crate::init::linear(&p / format!("l{i}"), w[0], w[1]))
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
