use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::activation::gelu_approximate;

use crate::{Init, Linear};

/// Gemma's gated MLP: `down(gelu_tanh(gate(x)) * up(x))`, no biases.
#[derive(Module, Debug)]
pub struct GatedMlp {
    /// `(d, hidden)`.
    pub gate: Linear,
    /// `(d, hidden)`.
    pub up: Linear,
    /// `(hidden, d)`.
    pub down: Linear,
}

impl GatedMlp {
    /// A gated MLP of width `d` and hidden width `hidden`.
    pub fn new(init: &mut Init, d: usize, hidden: usize) -> Self {
        Self {
            gate: Linear::new(init, d, hidden, false),
            up: Linear::new(init, d, hidden, false),
            down: Linear::new(init, hidden, d, false),
        }
    }

    /// Parameter count, without building it.
    pub fn count(d: usize, hidden: usize) -> usize {
        3 * d * hidden
    }

    /// `x`: `(..., d)` -> `(..., d)`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let g = gelu_approximate(self.gate.forward(x.clone()));
        self.down.forward(g * self.up.forward(x))
    }
}
