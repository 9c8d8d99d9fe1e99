//! The policy's configuration: plain serde data with named presets, validated into the model.

use serde::{Deserialize, Serialize};

use crate::PolicyError;
use crate::force::{ForceConfig, ForceMethod};
use crate::normalize::NormConfig;

/// How the action expert learns the flow time, and where the state goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// pi0.5: the state is a prefix token; the time drives adaptive RMSNorm in every expert
    /// block (zero-initialised scale, shift, gate).
    Pi05,
    /// pi0: the state is the first suffix token; a sin-cos time embedding is concatenated with
    /// every action token and mixed by Linear-swish-Linear; the expert's norms are plain.
    Pi0,
    /// The paper's modified pi0 (appendix "Baseline Architecture Comparison"): state in the
    /// suffix as in pi0, time through adaptive RMSNorm as in pi0.5.
    Pi0Adarms,
}

/// The variant's name, as in configs: `pi05`, `pi0`, `pi0_adarms`.
impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Variant::Pi05 => "pi05",
            Variant::Pi0 => "pi0",
            Variant::Pi0Adarms => "pi0_adarms",
        })
    }
}

/// A variant by its name (`pi0-adarms` also accepted); the inverse of `Display`.
impl std::str::FromStr for Variant {
    type Err = PolicyError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "pi05" => Ok(Variant::Pi05),
            "pi0" => Ok(Variant::Pi0),
            "pi0_adarms" | "pi0-adarms" => Ok(Variant::Pi0Adarms),
            _ => Err(PolicyError::UnknownName {
                kind: "variant",
                name: name.to_string(),
                choices: "pi05, pi0 or pi0_adarms",
            }),
        }
    }
}

impl Variant {
    /// Whether the expert's norms are adaptive (time-conditioned).
    pub fn adarms(self) -> bool {
        matches!(self, Variant::Pi05 | Variant::Pi0Adarms)
    }
    /// Whether the state is a prefix token (pi0.5) or a suffix token (pi0).
    pub fn state_in_prefix(self) -> bool {
        matches!(self, Variant::Pi05)
    }
}

/// How a camera image becomes prefix tokens (after the CNN).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoder {
    /// The CNN's map average-pooled to an `image_grid x image_grid` grid, one token per cell
    /// with a learned position embedding. Where in a cell a feature lies is averaged away.
    #[default]
    Grid,
    /// Spatial-softmax keypoints (Levine et al., "End-to-End Training of Deep Visuomotor
    /// Policies", 2016; as in Diffusion Policy's image encoder): a 1 x 1 projection of the
    /// CNN's map to `keypoints` maps, a softmax over positions each, and one token per
    /// keypoint from its expected image position (x, y in [-1, 1]) and the features there.
    Keypoints,
}

/// The encoder's name, as in configs: `grid`, `keypoints`.
impl std::fmt::Display for ImageEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ImageEncoder::Grid => "grid",
            ImageEncoder::Keypoints => "keypoints",
        })
    }
}

/// An encoder by its name; the inverse of `Display`.
impl std::str::FromStr for ImageEncoder {
    type Err = PolicyError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "grid" => Ok(ImageEncoder::Grid),
            "keypoints" => Ok(ImageEncoder::Keypoints),
            _ => Err(PolicyError::UnknownName {
                kind: "image encoder",
                name: name.to_string(),
                choices: "grid or keypoints",
            }),
        }
    }
}

/// The image encoder's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionConfig {
    /// How the CNN's map becomes tokens.
    pub encoder: ImageEncoder,
    /// Keypoints (tokens) per camera of the `keypoints` encoder.
    pub keypoints: usize,
    /// Append the pixel's x and y (in [-1, 1]) to the image as two more input channels
    /// (Liu et al., "An intriguing failing of convolutional neural networks and the CoordConv
    /// solution", 2018), so the CNN's features can say where they are.
    pub coords: bool,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            encoder: ImageEncoder::Grid,
            keypoints: 16,
            coords: false,
        }
    }
}

impl VisionConfig {
    /// Whether this is the default (left out of a stored config, so configs written before
    /// this setting existed read and write back unchanged).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Every size and switch of the policy. Unknown fields in a file are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Backbone / time-conditioning variant.
    pub variant: Variant,
    /// Action chunk length H.
    pub horizon: usize,
    /// Values per action step (dx 3, d-alpha 3, gripper 1).
    pub action_dim: usize,
    /// Proprioceptive state width.
    pub state_dim: usize,
    /// Number of cameras (exterior, wrist).
    pub cameras: usize,
    /// Square image side in pixels the CNN expects.
    pub image_size: usize,
    /// Channels of the CNN's stride-2 convolutions (one entry per layer).
    pub cnn_channels: Vec<usize>,
    /// Image tokens per side per camera of the `grid` encoder (the CNN's map is
    /// average-pooled to this grid).
    pub image_grid: usize,
    /// The image encoder after the CNN (default: the grid).
    #[serde(skip_serializing_if = "VisionConfig::is_default")]
    pub vision: VisionConfig,
    /// Hashing tokenizer vocabulary size (id 0 is padding; words hash into `1..vocab_size`).
    pub vocab_size: usize,
    /// Instruction tokens kept (padded or truncated).
    pub max_text_tokens: usize,
    /// Backbone (VLM stand-in) width.
    pub d_backbone: usize,
    /// Action-expert width.
    pub d_expert: usize,
    /// Transformer layers (backbone and expert have the same depth; attention is joint).
    pub layers: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (grouped-query attention when fewer than `heads`).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// Backbone MLP hidden width.
    pub mlp_backbone: usize,
    /// Expert MLP hidden width.
    pub mlp_expert: usize,
    /// Euler steps of the sampler.
    pub sample_steps: usize,
    /// Per-feature normalisation modes.
    pub normalization: NormConfig,
    /// Force input: method (none, fact, ta_vla, force_vla) and force-to-noise.
    pub force: ForceConfig,
    /// A localisation head on the backbone for co-training (`localise` in a training config):
    /// a linear map from the mean of the image tokens' hidden states, as the backbone's last
    /// layer reads them, to the offset from the tool to the object. Used in training only;
    /// sampling never runs it. Left out of a stored config when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub localise_head: bool,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self::small()
    }
}

impl PolicyConfig {
    /// A few thousand parameters: for tests.
    pub fn tiny() -> Self {
        Self {
            variant: Variant::Pi05,
            horizon: 4,
            action_dim: 7,
            state_dim: 8,
            cameras: 2,
            image_size: 16,
            cnn_channels: vec![4, 8],
            image_grid: 2,
            vision: VisionConfig::default(),
            vocab_size: 64,
            max_text_tokens: 6,
            d_backbone: 16,
            d_expert: 16,
            layers: 2,
            heads: 2,
            kv_heads: 2,
            head_dim: 8,
            mlp_backbone: 32,
            mlp_expert: 32,
            sample_steps: 10,
            normalization: NormConfig::default(),
            force: ForceConfig::default(),
            localise_head: false,
        }
    }

    /// The CPU default: about one million parameters (a size that trains in minutes on 2 cores).
    pub fn small() -> Self {
        Self {
            variant: Variant::Pi05,
            horizon: fact_core::DEFAULT_HORIZON,
            action_dim: fact_core::DEFAULT_ACTION_DIM,
            state_dim: 14,
            cameras: 2,
            image_size: 64,
            cnn_channels: vec![16, 32, 64],
            image_grid: 4,
            vision: VisionConfig::default(),
            vocab_size: 512,
            max_text_tokens: 8,
            d_backbone: 128,
            d_expert: 64,
            layers: 4,
            heads: 2,
            kv_heads: 2,
            head_dim: 32,
            mlp_backbone: 256,
            mlp_expert: 128,
            sample_steps: 10,
            normalization: NormConfig::default(),
            force: ForceConfig::default(),
            localise_head: false,
        }
    }

    /// openpi's widths (gemma 2B backbone, gemma 300M expert: 2048 / 1024, 18 layers,
    /// 8 heads of 256, one KV head, MLP 16384 / 4096, vocabulary 257152, horizon 50, action
    /// dim 32). Only for parameter counts: not trained here.
    pub fn pi05_base() -> Self {
        Self {
            variant: Variant::Pi05,
            horizon: 50,
            action_dim: 32,
            state_dim: 32,
            cameras: 2,
            image_size: 224,
            cnn_channels: vec![64, 128, 256, 512],
            image_grid: 16,
            vision: VisionConfig::default(),
            vocab_size: 257_152,
            max_text_tokens: 48,
            d_backbone: 2048,
            d_expert: 1024,
            layers: 18,
            heads: 8,
            kv_heads: 1,
            head_dim: 256,
            mlp_backbone: 16_384,
            mlp_expert: 4096,
            sample_steps: 10,
            normalization: NormConfig::default(),
            force: ForceConfig::default(),
            localise_head: false,
        }
    }

    /// A preset by name: `tiny`, `small`, `pi05_base` (also `pi05-base`).
    pub fn preset(name: &str) -> Result<Self, PolicyError> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "pi05_base" | "pi05-base" => Ok(Self::pi05_base()),
            _ => Err(PolicyError::Config {
                field: "preset".into(),
                message: format!("unknown preset {name:?}: use tiny, small or pi05_base"),
            }),
        }
    }

    /// The same config with another variant.
    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.variant = variant;
        self
    }

    /// Check every field; the error names the field and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad = |field: &str, message: String| {
            Err(PolicyError::Config {
                field: field.into(),
                message,
            })
        };
        let positive = [
            ("horizon", self.horizon),
            ("action_dim", self.action_dim),
            ("state_dim", self.state_dim),
            ("cameras", self.cameras),
            ("image_size", self.image_size),
            ("image_grid", self.image_grid),
            ("max_text_tokens", self.max_text_tokens),
            ("d_backbone", self.d_backbone),
            ("d_expert", self.d_expert),
            ("layers", self.layers),
            ("heads", self.heads),
            ("kv_heads", self.kv_heads),
            ("head_dim", self.head_dim),
            ("mlp_backbone", self.mlp_backbone),
            ("mlp_expert", self.mlp_expert),
            ("sample_steps", self.sample_steps),
        ];
        for (field, v) in positive {
            if v == 0 {
                return bad(field, "must be at least 1, got 0".into());
            }
        }
        if self.vocab_size < 3 {
            return bad(
                "vocab_size",
                format!("must be at least 3, got {}", self.vocab_size),
            );
        }
        if self.cnn_channels.is_empty() || self.cnn_channels.contains(&0) {
            return bad(
                "cnn_channels",
                format!(
                    "needs at least one non-zero entry, got {:?}",
                    self.cnn_channels
                ),
            );
        }
        let map = self.cnn_map_size();
        if self.vision.encoder == ImageEncoder::Keypoints && self.vision.keypoints == 0 {
            return bad("vision.keypoints", "must be at least 1, got 0".into());
        }
        if self.vision.encoder == ImageEncoder::Grid
            && (map == 0 || !map.is_multiple_of(self.image_grid))
        {
            return bad(
                "image_grid",
                format!(
                    "{} does not divide the CNN's {map} x {map} map (image_size {} halved {} times)",
                    self.image_grid,
                    self.image_size,
                    self.cnn_channels.len()
                ),
            );
        }
        if !self.heads.is_multiple_of(self.kv_heads) {
            return bad(
                "kv_heads",
                format!("{} does not divide heads = {}", self.kv_heads, self.heads),
            );
        }
        if !self.d_expert.is_multiple_of(2) {
            return bad(
                "d_expert",
                format!(
                    "must be even for the sin-cos time embedding, got {}",
                    self.d_expert
                ),
            );
        }
        if let Some(m) = self.force.method.spec()
            && let Err((field, message)) = m.validate(&self.force_dims())
        {
            return bad(field, message);
        }
        Ok(())
    }

    /// The sizes the force modules are built against.
    pub fn force_dims(&self) -> crate::force::ForceDims {
        crate::force::ForceDims {
            d_backbone: self.d_backbone,
            d_expert: self.d_expert,
            layers: self.layers,
            heads: self.heads,
            head_dim: self.head_dim,
            horizon: self.horizon,
            prefix_len: self.prefix_len(),
        }
    }

    /// The same config with another force method.
    pub fn with_force(mut self, method: ForceMethod, noise: bool) -> Self {
        self.force = ForceConfig { method, noise };
        self
    }

    /// Side of the CNN's output map: the image halved once per conv layer (rounding up).
    pub fn cnn_map_size(&self) -> usize {
        let mut s = self.image_size;
        for _ in &self.cnn_channels {
            s = s.div_ceil(2);
        }
        s
    }

    /// Image tokens per camera.
    pub fn image_tokens(&self) -> usize {
        match self.vision.encoder {
            ImageEncoder::Grid => self.image_grid * self.image_grid,
            ImageEncoder::Keypoints => self.vision.keypoints,
        }
    }

    /// Input channels of the first convolution: RGB, and x, y with `vision.coords`.
    pub fn image_channels(&self) -> usize {
        if self.vision.coords { 5 } else { 3 }
    }

    /// Prefix length: image tokens, text tokens, and the state token in pi0.5.
    pub fn prefix_len(&self) -> usize {
        self.cameras * self.image_tokens()
            + self.max_text_tokens
            + usize::from(self.variant.state_in_prefix())
    }

    /// Suffix length for `extra` extra tokens: extras, the state token in pi0, the actions.
    pub fn suffix_len(&self, extra: usize) -> usize {
        extra + usize::from(!self.variant.state_in_prefix()) + self.horizon
    }

    /// Parse a TOML policy config (unknown fields are errors naming the field).
    pub fn from_toml(text: &str) -> Result<Self, PolicyError> {
        let c: Self = toml::from_str(text).map_err(|e| PolicyError::Config {
            field: "policy".into(),
            message: e.to_string(),
        })?;
        c.validate()?;
        Ok(c)
    }
}
