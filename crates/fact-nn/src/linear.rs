use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::Init;

/// `y = x W + b`, weight `(d_in, d_out)`, with an optional LoRA adapter:
/// `y = x W + b + (alpha / r) (x A) B`.
#[derive(Module, Debug)]
pub struct Linear {
    /// `(d_in, d_out)`.
    pub weight: Param<Tensor<2>>,
    /// `(d_out)`.
    pub bias: Option<Param<Tensor<1>>>,
    /// Low-rank adapter (Hu et al. 2021), absent unless added.
    pub lora: Option<Lora>,
}

/// A LoRA adapter: `A` `(d_in, r)` drawn like a layer's weight, `B` `(r, d_out)` zero, so an
/// adapted layer starts as the original.
#[derive(Module, Debug)]
pub struct Lora {
    /// `(d_in, r)`.
    pub a: Param<Tensor<2>>,
    /// `(r, d_out)`, zero-initialised.
    pub b: Param<Tensor<2>>,
    /// `alpha / r`.
    pub scale: f32,
}

impl Linear {
    /// PyTorch's default: weight and bias U(-1/sqrt(d_in), 1/sqrt(d_in)).
    pub fn new(init: &mut Init, d_in: usize, d_out: usize, bias: bool) -> Self {
        let bound = 1.0 / (d_in as f32).sqrt();
        let weight = init.uniform([d_in, d_out], bound);
        let bias = bias.then(|| init.uniform([d_out], bound));
        Self {
            weight,
            bias,
            lora: None,
        }
    }

    /// Weight and bias zero (the zero-initialised projections of AdaRMS and FACT).
    pub fn zeros(init: &mut Init, d_in: usize, d_out: usize, bias: bool) -> Self {
        Self {
            weight: init.zeros([d_in, d_out]),
            bias: bias.then(|| init.zeros([d_out])),
            lora: None,
        }
    }

    /// Add a LoRA adapter of rank `rank` and scale `alpha / rank` (replacing any adapter).
    pub fn with_lora(mut self, init: &mut Init, rank: usize, alpha: f32) -> Self {
        let (d_in, d_out) = (self.d_in(), self.d_out());
        self.lora = Some(Lora {
            a: init.uniform([d_in, rank], 1.0 / (d_in as f32).sqrt()),
            b: init.zeros([rank, d_out]),
            scale: alpha / rank as f32,
        });
        self
    }

    /// Fold the adapter into the weight, `W + (alpha / r) A B`, and drop it.
    pub fn merge_lora(mut self) -> Self {
        if self.lora.is_some() {
            let merged = self.effective_weight();
            self.lora = None;
            self.weight = self.weight.map(|_| merged);
        }
        self
    }

    /// The weight this layer applies, `(d_in, d_out)`: `W`, plus `(alpha / r) A B` while an
    /// adapter is unmerged (what [`Linear::forward`] computes, as one matrix, for callers that
    /// fuse several layers' weights).
    pub fn effective_weight(&self) -> Tensor<2> {
        match &self.lora {
            Some(l) => self.weight.val() + l.a.val().matmul(l.b.val()).mul_scalar(l.scale),
            None => self.weight.val(),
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
        let y = burn::tensor::module::linear(
            x.clone(),
            self.weight.val(),
            self.bias.as_ref().map(|b| b.val()),
        );
        match &self.lora {
            Some(l) => {
                let low = burn::tensor::module::linear(x, l.a.val(), None);
                y + burn::tensor::module::linear(low, l.b.val(), None).mul_scalar(l.scale)
            }
            None => y,
        }
    }
}
