//! The real pi0.5 and pi0 architectures of openpi and LeRobot (`lerobot.policies.pi05`,
//! `lerobot.policies.pi0`), loaded from their checkpoints: SigLIP image tokens projected into PaliGemma's Gemma width, Gemma token
//! embeddings scaled by sqrt(width), then per layer one joint attention of the prefix (Gemma
//! 2B weights) and the suffix (the Gemma 300M action expert's weights: in pi0.5 the action
//! tokens, with adaptive RMSNorm on the flow time; in pi0 a state token and the action tokens
//! mixed with the time embedding) with rotary positions, through the same [`crate::layer::joint_layer`] as fact's
//! own models; flow matching with openpi's sign convention and a cached prefix.
//!
//! Sizes are read from the checkpoint's tensors ([`load`]), so the tiny models of the parity
//! tests and `lerobot/pi05_base` load through one path.

pub mod load;
pub mod model;
pub mod policy;
pub mod processor;
pub mod save;
pub mod siglip;

pub use load::{PiCheckpoint, PiLayout, is_pi_checkpoint, load_pi};
pub use model::{PiInput, PiModel};
pub use policy::{FACT_JSON, FORCE_FILE, PiMeta, PiPolicy};
pub use processor::{FeatureNorm, NormKind, PiProcessor, prepare_image};
pub use save::save_pi_weights;
pub use siglip::{Siglip, SiglipConfig};

use crate::config::AttentionConfig;

/// A Gemma tower's widths (PaliGemma's 2B: 2048 wide, MLP 16,384; the 300M expert: 1024,
/// 4096; both 18 layers of 8 query heads and one key/value head of 256).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmaWidths {
    /// Hidden width.
    pub width: usize,
    /// MLP hidden width.
    pub mlp: usize,
}

/// Which of Physical Intelligence's models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PiVariant {
    /// pi0.5: the flow time conditions the expert's adaptive RMSNorms (scale, shift, gate)
    /// through a time MLP; the state is written into the prompt by the pre-processor.
    Pi05,
    /// pi0: the state is a suffix token, and the time embedding is concatenated with each
    /// action token and mixed by an MLP; the expert's norms are plain.
    Pi0,
}

impl PiVariant {
    /// LeRobot's name (`config.json`'s `type`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Pi05 => "pi05",
            Self::Pi0 => "pi0",
        }
    }
}

/// A pi0 / pi0.5 model's sizes and flow settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PiConfig {
    /// pi0.5 or pi0.
    pub variant: PiVariant,
    /// The image encoder.
    pub vision: SiglipConfig,
    /// PaliGemma's language model.
    pub backbone: GemmaWidths,
    /// The action expert.
    pub expert: GemmaWidths,
    /// Depth and heads, shared by both towers (their attention is joint).
    pub attention: AttentionConfig,
    /// Token vocabulary.
    pub vocab: usize,
    /// Padded action width (32).
    pub action_dim: usize,
    /// Padded state width (32; pi0's state token, none in pi0.5).
    pub state_dim: Option<usize>,
    /// Actions per chunk (50).
    pub chunk: usize,
    /// Euler steps (10).
    pub steps: usize,
    /// The time embedding's shortest and longest periods (4e-3 and 4).
    pub periods: (f64, f64),
    /// RoPE base (Gemma's 10,000).
    pub rope_theta: f32,
}

impl PiConfig {
    /// The sizes of `lerobot/pi05_base` (`Pi05`) or `lerobot/pi0_base` (`Pi0`): SigLIP
    /// So400m/14 at 224 px, Gemma 2B, the Gemma 300M expert, chunks of 50 actions of 32.
    pub fn base(variant: PiVariant) -> Self {
        Self {
            variant,
            vision: SiglipConfig {
                width: 1152,
                mlp: 4304,
                layers: 27,
                heads: 16,
                patch: 14,
                image: 224,
            },
            backbone: GemmaWidths {
                width: 2048,
                mlp: 16_384,
            },
            expert: GemmaWidths {
                width: 1024,
                mlp: 4096,
            },
            attention: AttentionConfig {
                layers: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
            },
            vocab: 257_152,
            action_dim: 32,
            state_dim: match variant {
                PiVariant::Pi05 => None,
                PiVariant::Pi0 => Some(32),
            },
            chunk: 50,
            steps: 10,
            periods: (4e-3, 4.0),
            rope_theta: 10_000.0,
        }
    }
}

impl PiConfig {
    /// Multiply-adds of sampling one action chunk for a batch of one: SigLIP on `cameras`
    /// images, the prefix pass of PaliGemma's Gemma over `prefix` positions (images and the
    /// whole padded prompt, as the model runs them; the last layer only to its keys and
    /// values), and `steps` Euler steps of the expert
    /// over the chunk (pi0's state token included) attending the prefix. Matrix products and
    /// attention only (norms, activations and the embedding lookup are not counted).
    pub fn sampling_macs(&self, cameras: usize, prompt: usize) -> u64 {
        let u = |x: usize| x as u64;
        let v = &self.vision;
        let t = u(v.tokens());
        let vw = u(v.width);
        let patch = t * vw * u(3 * v.patch * v.patch);
        let vision_layer = t * (4 * vw * vw + 2 * vw * u(v.mlp)) + 2 * t * t * vw;
        let vision =
            u(cameras) * (patch + u(v.layers) * vision_layer + t * vw * u(self.backbone.width));
        let a = &self.attention;
        let (hq, hk) = (u(a.heads * a.head_dim), u(a.kv_heads * a.head_dim));
        let p = u(cameras) * t + u(prompt);
        let w = u(self.backbone.width);
        let proj = |d: u64, mlp: u64| d * (hq + 2 * hk) + hq * d + 3 * d * mlp;
        // The last layer's prefix gives only its keys and values (nothing reads its output).
        let qkv = p * w * (hq + 2 * hk);
        let prefix = u(a.layers) * (p * proj(w, u(self.backbone.mlp)) + 2 * p * p * hq)
            - (p * proj(w, u(self.backbone.mlp)) - qkv);
        let ew = u(self.expert.width);
        let s = u(self.chunk) + u(usize::from(self.state_dim.is_some()));
        let ada = match self.variant {
            PiVariant::Pi05 => (2 * u(a.layers) + 1) * ew * 3 * ew + 2 * ew * ew,
            PiVariant::Pi0 => u(self.chunk) * (2 * ew * ew + ew * ew),
        };
        let step = u(a.layers) * (s * proj(ew, u(self.expert.mlp)) + 2 * s * (p + s) * hq)
            + ada
            + u(self.chunk) * 2 * ew * u(self.action_dim);
        vision + prefix + u(self.steps) * step
    }
}
