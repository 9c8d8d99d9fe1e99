use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::Init;

/// `y = x W + b`, weight `(d_in, d_out)`.
#[derive(Module, Debug)]
pub struct Linear {
    /// `(d_in, d_out)`.
    pub weight: Param<Tensor<2>>,
    /// `(d_out)`.
    pub bias: Option<Param<Tensor<1>>>,
}

impl Linear {
    /// PyTorch's default: weight and bias U(-1/sqrt(d_in), 1/sqrt(d_in)).
    pub fn new(init: &mut Init, d_in: usize, d_out: usize, bias: bool) -> Self {
        let bound = 1.0 / (d_in as f32).sqrt();
        let weight = init.uniform([d_in, d_out], bound);
        let bias = bias.then(|| init.uniform([d_out], bound));
        Self { weight, bias }
    }

    /// Weight and bias zero (the zero-initialised projections of AdaRMS and FACT).
    pub fn zeros(init: &mut Init, d_in: usize, d_out: usize, bias: bool) -> Self {
        Self {
            weight: init.zeros([d_in, d_out]),
            bias: bias.then(|| init.zeros([d_out])),
        }
    }

    /// Parameter count of a `Linear(d_in, d_out)`, without building it.
    pub fn count(d_in: usize, d_out: usize, bias: bool) -> usize {
        d_in * d_out + if bias { d_out } else { 0 }
    }

    /// Input width.
    pub fn d_in(&self) -> usize {
        self.weight.shape().dims::<2>()[0]
    }

    /// Output width.
    pub fn d_out(&self) -> usize {
        self.weight.shape().dims::<2>()[1]
    }

    /// `x`: `(..., d_in)` -> `(..., d_out)`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        burn::tensor::module::linear(x, self.weight.val(), self.bias.as_ref().map(|b| b.val()))
    }
}
