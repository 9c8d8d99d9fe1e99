//! The prefix side. [`Prefix`] is what any backbone gives the joint model (pi0's "prefix"): its
//! tokens for a batch, which of them are real, and per layer the weights and norms with which
//! the joint layer runs them beside the action expert's tokens. [`Backbone`] is the first
//! implementation: a small CNN per camera image (shared weights plus a camera embedding), the
//! hashed instruction tokens, the state token in pi0.5, and its transformer weights; a stand-in
//! for pi0.5's PaliGemma at a size a CPU can train. The model and the sampler reach the
//! backbone only through the trait.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::{adaptive_avg_pool2d, conv2d, embedding};
use burn::tensor::ops::ConvOptions;
use fact_nn::{GatedMlp, Init, Linear, Modulation, RmsNorm};

use crate::config::{ImageEncoder, PolicyConfig};
use crate::input::PolicyInput;
use crate::layer::{AttnWeights, LayerWeights};

/// What a backbone gives the joint model. The prefix's length and width are the config's
/// ([`PolicyConfig::prefix_len`], `d_backbone`); its layers are as many as the expert's, and
/// layer `l` of both runs as one joint attention ([`crate::layer::joint_layer`]).
pub trait Prefix {
    /// The prefix tokens of a batch, `(batch, prefix_len, d_backbone)`.
    fn embed(&self, c: &PolicyConfig, input: &PolicyInput) -> Tensor<3>;
    /// `batch * prefix_len` flags, sample-major: whether each prefix position holds a real
    /// token (padding is masked out of every attention).
    fn mask(&self, c: &PolicyConfig, input: &PolicyInput) -> Vec<bool>;
    /// The prefix positions of the image tokens (what the localisation head averages).
    fn image_positions(&self, c: &PolicyConfig) -> std::ops::Range<usize>;
    /// Layer `l`'s attention and MLP weights: a view of its parameters, LoRA adapters folded
    /// in (autodiff reaches the parameters through it).
    fn layer_weights(&self, l: usize) -> LayerWeights;
    /// Layer `l`'s pre-attention and pre-MLP norms.
    fn layer_norms(&self, l: usize) -> (Modulation, Modulation);
}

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
    /// CNN channels to backbone width (grid); a keypoint's x, y and features to backbone
    /// width (keypoints).
    pub image_proj: Linear,
    /// The keypoint encoder's 1 x 1 projection of the CNN's map to one logit map per keypoint.
    pub keypoint_logits: Option<Linear>,
    /// `(cameras, d_backbone)`: which camera a token came from.
    pub camera_emb: Param<Tensor<2>>,
    /// `(image_tokens, d_backbone)`: where in the image (grid cell, or which keypoint).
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
        let mut c_in = c.vision.channels();
        for &ch in &c.vision.cnn_channels {
            cnn.push(Conv::new(init, c_in, ch));
            c_in = ch;
        }
        let d = c.backbone.width;
        let (image_proj, keypoint_logits) = match c.vision.encoder {
            ImageEncoder::Grid => (Linear::new(init, c_in, d, true), None),
            ImageEncoder::Keypoints => {
                let logits = Linear::new(init, c_in, c.vision.keypoints, true);
                (Linear::new(init, 2 + c_in, d, true), Some(logits))
            }
        };
        let camera_emb = init.normal([c.vision.cameras, d], 0.02);
        let image_pos = init.normal([c.vision.tokens(), d], 0.02);
        let text_emb = init.normal([c.language.vocab_size, d], 0.02);
        let text_pos = init.normal([c.language.max_tokens, d], 0.02);
        let state_proj = c
            .variant
            .state_in_prefix()
            .then(|| Linear::new(init, c.state_dim, d, true));
        let layers = (0..c.attention.layers)
            .map(|_| BackboneLayer {
                pre_norm: RmsNorm::new(init, d),
                attn: AttnWeights::new(init, d, &c.attention),
                post_norm: RmsNorm::new(init, d),
                mlp: GatedMlp::new(init, d, c.backbone.mlp),
            })
            .collect();
        Self {
            cnn,
            image_proj,
            keypoint_logits,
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
        let d = c.backbone.width;
        let mut cnn = 0;
        let mut c_in = c.vision.channels();
        for &ch in &c.vision.cnn_channels {
            cnn += Conv::count(c_in, ch);
            c_in = ch;
        }
        let head = match c.vision.encoder {
            ImageEncoder::Grid => Linear::count(c_in, d, true),
            ImageEncoder::Keypoints => {
                Linear::count(c_in, c.vision.keypoints, true) + Linear::count(2 + c_in, d, true)
            }
        };
        let layer =
            2 * d + AttnWeights::count(d, &c.attention) + GatedMlp::count(d, c.backbone.mlp);
        vec![
            (
                "backbone.vision",
                cnn + head + (c.vision.cameras + c.vision.tokens()) * d,
            ),
            (
                "backbone.text",
                (c.language.vocab_size + c.language.max_tokens) * d,
            ),
            (
                "backbone.state",
                if c.variant.state_in_prefix() {
                    Linear::count(c.state_dim, d, true)
                } else {
                    0
                },
            ),
            ("backbone.layers", c.attention.layers * layer),
        ]
    }

    /// Image tokens: `images` `(batch * cameras, 3, s, s)` in [-1, 1], sample-major, to
    /// `(batch, cameras * image_tokens, d_backbone)`, camera by camera, each token with its
    /// camera's and its position's (or keypoint's) embedding added.
    pub fn image_tokens(&self, c: &PolicyConfig, images: Tensor<4>) -> Tensor<3> {
        let d = c.backbone.width;
        let [n, _, s, _] = images.dims();
        let b = n / c.vision.cameras;
        let mut x = if c.vision.coords {
            let coords = coordinate_channels(n, s, &images.device());
            Tensor::cat(vec![images, coords], 1)
        } else {
            images
        };
        for conv in &self.cnn {
            x = conv.forward(x);
        }
        let t = c.vision.tokens();
        let tokens = match &self.keypoint_logits {
            None => {
                let g = c.vision.grid;
                let x = adaptive_avg_pool2d(x, [g, g]);
                let [n, ch, _, _] = x.dims();
                self.image_proj
                    .forward(x.reshape([n, ch, g * g]).swap_dims(1, 2))
            }
            Some(logits) => self.image_proj.forward(spatial_keypoints(x, logits)),
        };
        let tokens: Tensor<4> = tokens.reshape([b, c.vision.cameras, t, d])
            + self.camera_emb.val().reshape([1, c.vision.cameras, 1, d])
            + self.image_pos.val().reshape([1, 1, t, d]);
        tokens.reshape([b, c.vision.cameras * t, d])
    }
}

impl Prefix for Backbone {
    /// Images (camera by camera), text, and in pi0.5 the state.
    fn embed(&self, c: &PolicyConfig, input: &PolicyInput) -> Tensor<3> {
        let [b, _] = input.state.dims();
        let d = c.backbone.width;
        let image_tokens = self.image_tokens(c, input.images.clone());
        let t = c.language.max_tokens;
        let text_tokens = embedding(self.text_emb.val(), input.text.clone())
            + self.text_pos.val().reshape([1, t, d]);
        let mut parts = vec![image_tokens, text_tokens];
        if let Some(sp) = &self.state_proj {
            parts.push(sp.forward(input.state.clone()).reshape([b, 1, d]));
        }
        Tensor::cat(parts, 1)
    }

    /// Images and the state are always real; text tokens as the tokenizer padded them.
    fn mask(&self, c: &PolicyConfig, input: &PolicyInput) -> Vec<bool> {
        let lp = c.prefix_len();
        let t = c.language.max_tokens;
        let img = self.image_positions(c).end;
        let mut valid = Vec::with_capacity(input.batch * lp);
        for s in 0..input.batch {
            valid.extend((0..lp).map(|i| {
                if (img..img + t).contains(&i) {
                    input.text_valid[s * t + (i - img)]
                } else {
                    true
                }
            }));
        }
        valid
    }

    fn image_positions(&self, c: &PolicyConfig) -> std::ops::Range<usize> {
        0..c.vision.cameras * c.vision.tokens()
    }

    fn layer_weights(&self, l: usize) -> LayerWeights {
        let layer = &self.layers[l];
        LayerWeights::new(&layer.attn, &layer.mlp)
    }

    fn layer_norms(&self, l: usize) -> (Modulation, Modulation) {
        let layer = &self.layers[l];
        (
            layer.pre_norm.modulation(None),
            layer.post_norm.modulation(None),
        )
    }
}

/// Spatial-softmax keypoints of a feature map `(n, ch, h, w)`: `logits` (`ch -> keypoints`)
/// gives each keypoint a logit per position, a softmax over positions its distribution, and
/// each keypoint is `(n, keypoints, 2 + ch)`: its expected x and y (in [-1, 1], x along the
/// width) and the expected features under its distribution.
pub fn spatial_keypoints(map: Tensor<4>, logits: &Linear) -> Tensor<3> {
    let [n, ch, h, w] = map.dims();
    // (n, h * w, ch): one row per position.
    let f = map.reshape([n, ch, h * w]).swap_dims(1, 2);
    // (n, keypoints, h * w): each keypoint's distribution over positions.
    let p = softmax(logits.forward(f.clone()), 1).swap_dims(1, 2);
    let k = p.dims()[1];
    let grid = position_grid(h, w, &f.device())
        .unsqueeze::<3>()
        .expand([n, h * w, 2]);
    let xy = p.clone().matmul(grid);
    let at = p.matmul(f);
    debug_assert_eq!(xy.dims(), [n, k, 2]);
    Tensor::cat(vec![xy, at], 2)
}

/// Position `k` of `len` in [-1, 1]: -1 at the first pixel's centre, 1 at the last's (0 when
/// there is one).
fn unit_coord(k: usize, len: usize) -> f32 {
    if len > 1 {
        2.0 * k as f32 / (len - 1) as f32 - 1.0
    } else {
        0.0
    }
}

/// `(n, 2, s, s)`: each pixel's x (channel 0) and y (channel 1) in [-1, 1].
fn coordinate_channels(n: usize, s: usize, device: &burn::tensor::Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(2 * s * s);
    v.extend((0..s * s).map(|i| unit_coord(i % s, s)));
    v.extend((0..s * s).map(|i| unit_coord(i / s, s)));
    Tensor::<1>::from_data(burn::tensor::TensorData::new(v, [2 * s * s]), device)
        .reshape([1, 2, s, s])
        .expand([n, 2, s, s])
}

/// `(h * w, 2)`: each map position's x and y in [-1, 1], row-major as the flattened map.
fn position_grid(h: usize, w: usize, device: &burn::tensor::Device) -> Tensor<2> {
    let v: Vec<f32> = (0..h * w)
        .flat_map(|i| [unit_coord(i % w, w), unit_coord(i / w, h)])
        .collect();
    Tensor::<1>::from_data(burn::tensor::TensorData::new(v, [h * w * 2]), device)
        .reshape([h * w, 2])
}
