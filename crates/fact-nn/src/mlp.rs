use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::activation::sigmoid;

use crate::{Init, Linear};

/// `2 sqrt(2 / pi)`, and the cubic term's `2 sqrt(2 / pi) 0.044715`: `gelu_tanh(x) = x
/// sigmoid(GELU_C1 x + GELU_C2 x^3)`.
pub(crate) const GELU_C1: f64 = 2.0 * 0.797_884_560_802_865_4;
pub(crate) const GELU_C2: f64 = GELU_C1 * 0.044_715;

/// The tanh approximation of GELU, `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`,
/// computed as the identical `x sigmoid(2 sqrt(2/pi) (x + 0.044715 x^3))`: one exponential per
/// element instead of burn's `powf` and `tanh` (which took 40 % of sampling time on flex).
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let inner = (x.clone() * x.clone())
        .mul_scalar(GELU_C2)
        .add_scalar(GELU_C1)
        * x.clone();
    x * sigmoid(inner)
}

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

    /// `x`: `(..., d)` -> `(..., d)`: gate and up as one projection (their effective weights,
    /// LoRA included, side by side), the activation one fused kernel ([`crate::gated_gelu`]).
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let gate_up = Tensor::cat(
            vec![self.gate.effective_weight(), self.up.effective_weight()],
            1,
        );
        let gu = burn::tensor::module::linear(x, gate_up, None);
        self.down.forward(crate::gated_gelu(gu))
    }
}
