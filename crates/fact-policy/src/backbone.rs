//! The prefix side: a small CNN per camera image (shared weights plus a camera embedding), the
//! hashed instruction tokens, the state token in pi0.5, and the backbone's transformer weights.
//! Stand-in for pi0.5's PaliGemma, at a size a CPU can train.

use burn::module::{Module, Param};
use burn::tensor::activation::relu;
use burn::tensor::module::{adaptive_avg_pool2d, conv2d, embedding};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Int, Tensor};
use fact_nn::{GatedMlp, Init, Linear, RmsNorm};

use crate::config::PolicyConfig;

/// A 3 x 3, stride-2 convolution with bias.
#[derive(Module, Debug)]
pub struct Conv {
    /// `(out, in, 3, 3)`.
    pub weight: Param<Tensor<4>>,
    /// `(out)`.
    pub bias: Param<Tensor<1>>,
}

impl Conv {
    fn new(init: &mut Init, c_in: usize, c_out: usize) -> Self {
        let bound = 1.0 / ((c_in * 9) as f32).sqrt();
        Self {
            weight: init.uniform([c_out, c_in, 3, 3], bound),
            bias: init.uniform([c_out], bound),
        }
    }

    fn count(c_in: usize, c_out: usize) -> usize {
        c_out * c_in * 9 + c_out
    }

    /// `(n, in, s, s)` -> `(n, out, ceil(s/2), ceil(s/2))`.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(conv2d(
            x,
            self.weight.val(),
            Some(self.bias.val()),
            ConvOptions::new([2, 2], [1, 1], [1, 1], 1),
        ))
    }
}

/// Query, key and value projections plus the output projection of one stream.
#[derive(Module, Debug)]
pub struct AttnWeights {
    /// `(d, heads * head_dim)`.
    pub q: Linear,
    /// `(d, kv_heads * head_dim)`.
    pub k: Linear,
    /// `(d, kv_heads * head_dim)`.
    pub v: Linear,
    /// `(heads * head_dim, d)`.
    pub o: Linear,
}

impl AttnWeights {
    /// Projections for a stream of width `d`.
    pub fn new(init: &mut Init, d: usize, c: &PolicyConfig) -> Self {
        Self {
            q: Linear::new(init, d, c.heads * c.head_dim, false),
            k: Linear::new(init, d, c.kv_heads * c.head_dim, false),
            v: Linear::new(init, d, c.kv_heads * c.head_dim, false),
            o: Linear::new(init, c.heads * c.head_dim, d, false),
        }
    }

    /// Parameter count, without building it.
    pub fn count(d: usize, c: &PolicyConfig) -> usize {
        2 * d * c.heads * c.head_dim + 2 * d * c.kv_heads * c.head_dim
    }
}

/// One backbone transformer layer (pre-norm attention and gated MLP).
#[derive(Module, Debug)]
pub struct BackboneLayer {
    /// Pre-attention norm.
    pub pre_norm: RmsNorm,
    /// Attention projections.
    pub attn: AttnWeights,
    /// Pre-MLP norm (Gemma's `post_attention_layernorm`, after which it is named).
    pub post_norm: RmsNorm,
    /// MLP.
    pub mlp: GatedMlp,
}

/// Image encoder, text and state embeddings and the backbone layers.
#[derive(Module, Debug)]
pub struct Backbone {
    /// Stride-2 convolutions shared by all cameras.
    pub cnn: Vec<Conv>,
    /// CNN channels to backbone width.
    pub image_proj: Linear,
    /// `(cameras, d_backbone)`: which camera a token came from.
    pub camera_emb: Param<Tensor<2>>,
    /// `(image_grid^2, d_backbone)`: where in the image.
    pub image_pos: Param<Tensor<2>>,
    /// `(vocab_size, d_backbone)`.
    pub text_emb: Param<Tensor<2>>,
    /// `(max_text_tokens, d_backbone)`: word order.
    pub text_pos: Param<Tensor<2>>,
    /// State to a prefix token (pi0.5 only).
    pub state_proj: Option<Linear>,
    /// Transformer layers.
    pub layers: Vec<BackboneLayer>,
}

impl Backbone {
    /// Build from a validated config.
    pub fn new(init: &mut Init, c: &PolicyConfig) -> Self {
        let mut cnn = Vec::new();
        let mut c_in = 3;
        for &ch in &c.cnn_channels {
            cnn.push(Conv::new(init, c_in, ch));
            c_in = ch;
        }
        let d = c.d_backbone;
        let image_proj = Linear::new(init, c_in, d, true);
        let camera_emb = init.normal([c.cameras, d], 0.02);
        let image_pos = init.normal([c.image_tokens(), d], 0.02);
        let text_emb = init.normal([c.vocab_size, d], 0.02);
        let text_pos = init.normal([c.max_text_tokens, d], 0.02);
        let state_proj = c
            .variant
            .state_in_prefix()
            .then(|| Linear::new(init, c.state_dim, d, true));
        let layers = (0..c.layers)
            .map(|_| BackboneLayer {
                pre_norm: RmsNorm::new(init, d),
                attn: AttnWeights::new(init, d, c),
                post_norm: RmsNorm::new(init, d),
                mlp: GatedMlp::new(init, d, c.mlp_backbone),
            })
            .collect();
        Self {
            cnn,
            image_proj,
            camera_emb,
            image_pos,
            text_emb,
            text_pos,
            state_proj,
            layers,
        }
    }

    /// Parameter counts per part, without building anything.
    pub fn counts(c: &PolicyConfig) -> Vec<(&'static str, usize)> {
        let d = c.d_backbone;
        let mut cnn = 0;
        let mut c_in = 3;
        for &ch in &c.cnn_channels {
            cnn += Conv::count(c_in, ch);
            c_in = ch;
        }
        let layer = 2 * d + AttnWeights::count(d, c) + GatedMlp::count(d, c.mlp_backbone);
        vec![
            (
                "backbone.vision",
                cnn + Linear::count(c_in, d, true) + (c.cameras + c.image_tokens()) * d,
            ),
            ("backbone.text", (c.vocab_size + c.max_text_tokens) * d),
            (
                "backbone.state",
                if c.variant.state_in_prefix() {
                    Linear::count(c.state_dim, d, true)
                } else {
                    0
                },
            ),
            ("backbone.layers", c.layers * layer),
        ]
    }

    /// Prefix embeddings.
    /// `images`: `(batch * cameras, 3, s, s)` in [-1, 1], sample-major; `text`: `(batch, T)`;
    /// `state`: `(batch, state_dim)` normalised. Returns `(batch, prefix_len, d_backbone)` in the
    /// order images (camera by camera), text, state.
    pub fn embed(
        &self,
        c: &PolicyConfig,
        images: Tensor<4>,
        text: Tensor<2, Int>,
        state: &Tensor<2>,
    ) -> Tensor<3> {
        let [b, _] = state.dims();
        let d = c.d_backbone;
        let g = c.image_grid;
        let mut x = images;
        for conv in &self.cnn {
            x = conv.forward(x);
        }
        let x = adaptive_avg_pool2d(x, [g, g]);
        let [n, ch, _, _] = x.dims();
        let tokens = self
            .image_proj
            .forward(x.reshape([n, ch, g * g]).swap_dims(1, 2));
        let tokens: Tensor<4> = tokens.reshape([b, c.cameras, g * g, d])
            + self.camera_emb.val().reshape([1, c.cameras, 1, d])
            + self.image_pos.val().reshape([1, 1, g * g, d]);
        let image_tokens = tokens.reshape([b, c.cameras * g * g, d]);
        let t = c.max_text_tokens;
        let text_tokens =
            embedding(self.text_emb.val(), text) + self.text_pos.val().reshape([1, t, d]);
        let mut parts = vec![image_tokens, text_tokens];
        if let Some(sp) = &self.state_proj {
            parts.push(sp.forward(state.clone()).reshape([b, 1, d]));
        }
        Tensor::cat(parts, 1)
    }
}
