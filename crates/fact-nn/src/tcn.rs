use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::module::conv1d;
use burn::tensor::ops::ConvOptions;

use crate::Init;

/// One residual block of a causal temporal convolutional network (Bai et al. 2018):
/// two dilated causal convolutions (left padding only, so output t sees inputs <= t), ReLU,
/// and a 1x1 projection on the skip path when the width changes.
#[derive(Module, Debug)]
pub struct TcnBlock {
    /// `(out, in, kernel)`.
    pub conv1_w: Param<Tensor<3>>,
    /// `(out)`.
    pub conv1_b: Param<Tensor<1>>,
    /// `(out, out, kernel)`.
    pub conv2_w: Param<Tensor<3>>,
    /// `(out)`.
    pub conv2_b: Param<Tensor<1>>,
    /// `(out, in, 1)` when in != out.
    pub skip_w: Option<Param<Tensor<3>>>,
    /// Dilation of both convolutions.
    pub dilation: usize,
    /// Kernel size.
    pub kernel: usize,
}

impl TcnBlock {
    /// A block from `c_in` to `c_out` channels.
    pub fn new(init: &mut Init, c_in: usize, c_out: usize, kernel: usize, dilation: usize) -> Self {
        let b1 = 1.0 / ((c_in * kernel) as f32).sqrt();
        let b2 = 1.0 / ((c_out * kernel) as f32).sqrt();
        Self {
            conv1_w: init.uniform([c_out, c_in, kernel], b1),
            conv1_b: init.uniform([c_out], b1),
            conv2_w: init.uniform([c_out, c_out, kernel], b2),
            conv2_b: init.uniform([c_out], b2),
            skip_w: (c_in != c_out)
                .then(|| init.uniform([c_out, c_in, 1], 1.0 / (c_in as f32).sqrt())),
            dilation,
            kernel,
        }
    }

    /// Parameter count, without building it.
    pub fn count(c_in: usize, c_out: usize, kernel: usize) -> usize {
        c_out * c_in * kernel
            + c_out
            + c_out * c_out * kernel
            + c_out
            + if c_in != c_out { c_out * c_in } else { 0 }
    }

    fn causal(&self, x: Tensor<3>, w: Tensor<3>, b: Tensor<1>) -> Tensor<3> {
        let pad = (self.kernel - 1) * self.dilation;
        conv1d(
            x,
            w,
            Some(b),
            ConvOptions::new_with_padding([1], [(pad, 0)], [self.dilation], 1),
        )
    }

    /// `x`: `(n, c_in, t)` -> `(n, c_out, t)`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = relu(self.causal(x.clone(), self.conv1_w.val(), self.conv1_b.val()));
        let h = relu(self.causal(h, self.conv2_w.val(), self.conv2_b.val()));
        let skip = match &self.skip_w {
            Some(w) => conv1d(x, w.val(), None, ConvOptions::new([1], [0], [1], 1)),
            None => x,
        };
        relu(h + skip)
    }
}

/// A stack of [`TcnBlock`]s with dilations 1, 2, 4, ... (FACT: 4 blocks, kernel 3, hidden 64).
#[derive(Module, Debug)]
pub struct CausalTcn {
    /// The blocks, dilation doubling each.
    pub blocks: Vec<TcnBlock>,
}

impl CausalTcn {
    /// `blocks` blocks from `c_in` channels to `hidden`.
    pub fn new(init: &mut Init, c_in: usize, hidden: usize, blocks: usize, kernel: usize) -> Self {
        let blocks = (0..blocks)
            .map(|i| {
                TcnBlock::new(
                    init,
                    if i == 0 { c_in } else { hidden },
                    hidden,
                    kernel,
                    1 << i,
                )
            })
            .collect();
        Self { blocks }
    }

    /// Parameter count, without building it.
    pub fn count(c_in: usize, hidden: usize, blocks: usize, kernel: usize) -> usize {
        (0..blocks)
            .map(|i| TcnBlock::count(if i == 0 { c_in } else { hidden }, hidden, kernel))
            .sum()
    }

    /// `x`: `(n, c_in, t)` -> `(n, hidden, t)`; output step t depends on inputs 0..=t only.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.blocks.iter().fold(x, |h, b| b.forward(h))
    }
}
