//! SigLIP's vision tower as PaliGemma uses it (Zhai et al. 2023; Hugging Face's
//! `SiglipVisionModel` without its pooling head): a strided patch convolution, a learned
//! position embedding per patch, pre-norm encoder layers (layer norm, multi-head attention
//! with biases, layer norm, a GELU-tanh MLP), a final layer norm. One token per patch.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use fact_nn::{LayerNorm, Linear, fused_sdpa, gelu_tanh, merge_heads, sdpa, split_heads};

/// SigLIP's sizes (So400m/14 at 224 px: width 1152, MLP 4304, 27 layers, 16 heads of 72,
/// patches of 14 px, 256 tokens).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SiglipConfig {
    /// Hidden width.
    pub width: usize,
    /// MLP hidden width.
    pub mlp: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Patch side in pixels.
    pub patch: usize,
    /// Image side in pixels (square images).
    pub image: usize,
}

impl SiglipConfig {
    /// Tokens per image.
    pub fn tokens(&self) -> usize {
        (self.image / self.patch).pow(2)
    }
}

/// One encoder layer.
#[derive(Module, Debug)]
pub struct SiglipLayer {
    /// Before the attention.
    pub norm1: LayerNorm,
    /// `(d, d)` each, with biases.
    pub q: Linear,
    /// Keys.
    pub k: Linear,
    /// Values.
    pub v: Linear,
    /// Output projection.
    pub o: Linear,
    /// Before the MLP.
    pub norm2: LayerNorm,
    /// `(d, mlp)`.
    pub fc1: Linear,
    /// `(mlp, d)`.
    pub fc2: Linear,
}

/// The vision tower.
#[derive(Module, Debug)]
pub struct Siglip {
    /// `(width, 3, patch, patch)`.
    pub patch_weight: Param<Tensor<4>>,
    /// `(width)`.
    pub patch_bias: Param<Tensor<1>>,
    /// `(tokens, width)`.
    pub position: Param<Tensor<2>>,
    /// Encoder layers.
    pub layers: Vec<SiglipLayer>,
    /// Final layer norm.
    pub post_norm: LayerNorm,
}

impl Siglip {
    /// `images` `(batch, 3, s, s)` in [-1, 1] -> `(batch, tokens, width)`. `fused` picks
    /// [`fused_sdpa`] (inference) over the differentiable [`sdpa`] (training).
    pub fn forward(&self, c: &SiglipConfig, images: Tensor<4>, fused: bool) -> Tensor<3> {
        let [b, _, _, _] = images.dims();
        let p = c.patch;
        let map = conv2d(
            images,
            self.patch_weight.val(),
            Some(self.patch_bias.val()),
            ConvOptions::new([p, p], [0, 0], [1, 1], 1),
        );
        let [_, d, gh, gw] = map.dims();
        let mut x: Tensor<3> = map.reshape([b, d, gh * gw]).swap_dims(1, 2)
            + self.position.val().reshape([1, gh * gw, d]);
        let dh = d / c.heads;
        for l in &self.layers {
            let h = l.norm1.forward(x.clone());
            let q = split_heads(l.q.forward(h.clone()), c.heads, dh);
            let k = split_heads(l.k.forward(h.clone()), c.heads, dh);
            let v = split_heads(l.v.forward(h), c.heads, dh);
            let att = if fused {
                fused_sdpa(q, k, v, None)
            } else {
                sdpa(q, k, v, None)
            };
            x = x + l.o.forward(merge_heads(att));
            let h = l.norm2.forward(x.clone());
            x = x + l.fc2.forward(gelu_tanh(l.fc1.forward(h)));
        }
        self.post_norm.forward(x)
    }
}
