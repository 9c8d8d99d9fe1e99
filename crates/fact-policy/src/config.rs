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

/// How the CNN's map becomes tokens: the part of [`VisionConfig`] that an image-encoder file
/// records and a protocol's `[vision]` table sets for every policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageHead {
    /// How the CNN's map becomes tokens.
    pub encoder: ImageEncoder,
    /// Keypoints (tokens) per camera of the `keypoints` encoder.
    pub keypoints: usize,
    /// The CoordConv channels ([`VisionConfig::coords`]).
    pub coords: bool,
}

impl Default for ImageHead {
    fn default() -> Self {
        let v = VisionConfig::default();
        v.head()
    }
}

impl ImageHead {
    /// Whether this is the default (left out of a stored protocol, so protocols written before
    /// this setting existed read and write back unchanged).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// The prefix's images: cameras, the CNN and how its map becomes tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionConfig {
    /// Number of cameras (exterior, wrist).
    pub cameras: usize,
    /// Square image side in pixels the CNN expects.
    pub image_size: usize,
    /// Channels of the CNN's stride-2 convolutions (one entry per layer).
    pub cnn_channels: Vec<usize>,
    /// How the CNN's map becomes tokens.
    pub encoder: ImageEncoder,
    /// Image tokens per side per camera of the `grid` encoder (the CNN's map is
    /// average-pooled to this grid).
    pub grid: usize,
    /// Keypoints (tokens) per camera of the `keypoints` encoder.
    pub keypoints: usize,
    /// Append the pixel's x and y (in [-1, 1]) to the image as two more input channels
    /// (Liu et al., "An intriguing failing of convolutional neural networks and the CoordConv
    /// solution", 2018), so the CNN's features can say where they are.
    pub coords: bool,
}

impl Default for VisionConfig {
    /// The `small` preset's.
    fn default() -> Self {
        Self {
            cameras: 2,
            image_size: 64,
            cnn_channels: vec![16, 32, 64],
            encoder: ImageEncoder::Grid,
            grid: 4,
            keypoints: 16,
            coords: false,
        }
    }
}

impl VisionConfig {
    /// Check every field; the error names it (`vision.<field>`) and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        positive(
            "vision",
            &[("cameras", self.cameras), ("image_size", self.image_size)],
        )?;
        if self.cnn_channels.is_empty() || self.cnn_channels.contains(&0) {
            return config_error(
                "vision.cnn_channels",
                format!(
                    "needs at least one non-zero entry, got {:?}",
                    self.cnn_channels
                ),
            );
        }
        let map = self.map_size();
        match self.encoder {
            ImageEncoder::Keypoints if self.keypoints == 0 => {
                config_error("vision.keypoints", "must be at least 1, got 0")
            }
            ImageEncoder::Grid if self.grid == 0 => {
                config_error("vision.grid", "must be at least 1, got 0")
            }
            ImageEncoder::Grid if map == 0 || !map.is_multiple_of(self.grid) => config_error(
                "vision.grid",
                format!(
                    "{} does not divide the CNN's {map} x {map} map (image_size {} halved {} times)",
                    self.grid,
                    self.image_size,
                    self.cnn_channels.len()
                ),
            ),
            _ => Ok(()),
        }
    }

    /// Side of the CNN's output map: the image halved once per conv layer (rounding up).
    pub fn map_size(&self) -> usize {
        let mut s = self.image_size;
        for _ in &self.cnn_channels {
            s = s.div_ceil(2);
        }
        s
    }

    /// Image tokens per camera.
    pub fn tokens(&self) -> usize {
        match self.encoder {
            ImageEncoder::Grid => self.grid * self.grid,
            ImageEncoder::Keypoints => self.keypoints,
        }
    }

    /// Input channels of the first convolution: RGB, and x, y with `coords`.
    pub fn channels(&self) -> usize {
        if self.coords { 5 } else { 3 }
    }

    /// How its map becomes tokens.
    pub fn head(&self) -> ImageHead {
        ImageHead {
            encoder: self.encoder,
            keypoints: self.keypoints,
            coords: self.coords,
        }
    }

    /// Take `head`'s way to tokens.
    pub fn set_head(&mut self, head: &ImageHead) {
        self.encoder = head.encoder;
        self.keypoints = head.keypoints;
        self.coords = head.coords;
    }
}

/// The prefix's instruction: the hashing tokenizer's sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LanguageConfig {
    /// Vocabulary size (id 0 is padding; words hash into `1..vocab_size`).
    pub vocab_size: usize,
    /// Instruction tokens kept (padded or truncated).
    pub max_tokens: usize,
}

impl Default for LanguageConfig {
    /// The `small` preset's.
    fn default() -> Self {
        Self {
            vocab_size: 512,
            max_tokens: 8,
        }
    }
}

impl LanguageConfig {
    /// Check every field; the error names it (`language.<field>`) and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        if self.vocab_size < 3 {
            return config_error(
                "language.vocab_size",
                format!("must be at least 3, got {}", self.vocab_size),
            );
        }
        positive("language", &[("max_tokens", self.max_tokens)])
    }
}

/// The attention both streams share layer by layer (their attention is joint): depth and heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AttentionConfig {
    /// Transformer layers (backbone and expert have the same depth).
    pub layers: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (grouped-query attention when fewer than `heads`).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
}

impl Default for AttentionConfig {
    /// The `small` preset's.
    fn default() -> Self {
        Self {
            layers: 4,
            heads: 2,
            kv_heads: 2,
            head_dim: 32,
        }
    }
}

impl AttentionConfig {
    /// Check every field; the error names it (`attention.<field>`) and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        positive(
            "attention",
            &[
                ("layers", self.layers),
                ("heads", self.heads),
                ("kv_heads", self.kv_heads),
                ("head_dim", self.head_dim),
            ],
        )?;
        if !self.heads.is_multiple_of(self.kv_heads) {
            return config_error(
                "attention.kv_heads",
                format!("{} does not divide heads = {}", self.kv_heads, self.heads),
            );
        }
        Ok(())
    }
}

/// Which backbone makes the prefix (an implementation of [`crate::backbone::Prefix`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneKind {
    /// [`crate::backbone::Backbone`]: a small CNN per camera, the hashed instruction and, in
    /// pi0.5, the state, then the transformer layers; a stand-in for PaliGemma a CPU trains.
    #[default]
    Cnn,
}

/// The backbone: which one, and its widths.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackboneConfig {
    /// Which backbone (`cnn`, the only one so far).
    pub kind: BackboneKind,
    /// Hidden width.
    pub width: usize,
    /// MLP hidden width.
    pub mlp: usize,
}

impl Default for BackboneConfig {
    /// The `small` preset's.
    fn default() -> Self {
        Self {
            kind: BackboneKind::Cnn,
            width: 128,
            mlp: 256,
        }
    }
}

impl BackboneConfig {
    /// Check every field; the error names it (`backbone.<field>`) and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        positive("backbone", &[("width", self.width), ("mlp", self.mlp)])
    }
}

/// The action expert's widths.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// Hidden width.
    pub width: usize,
    /// MLP hidden width.
    pub mlp: usize,
}

impl Default for ExpertConfig {
    /// The `small` preset's.
    fn default() -> Self {
        Self {
            width: 64,
            mlp: 128,
        }
    }
}

impl ExpertConfig {
    /// Check every field; the error names it (`expert.<field>`) and its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        positive("expert", &[("width", self.width), ("mlp", self.mlp)])
    }
}

/// Every size and switch of the policy, by part: the action interface and the sampler at the
/// top, then the images, the instruction, the shared attention, the two streams' widths,
/// normalisation and the force method. Unknown fields in a file are errors; fields left out
/// take the `small` preset's values. Configs written before the parts existed (every size at
/// the top: `d_backbone`, `image_size`, ...; checkpoints before format 3) still read, into the
/// same config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PolicyRepr")]
pub struct PolicyConfig {
    /// Backbone / time-conditioning variant.
    pub variant: Variant,
    /// Action chunk length H.
    pub horizon: usize,
    /// Values per action step (dx 3, d-alpha 3, gripper 1).
    pub action_dim: usize,
    /// Proprioceptive state width.
    pub state_dim: usize,
    /// Euler steps of the sampler.
    pub sample_steps: usize,
    /// Cameras, CNN and image tokens.
    pub vision: VisionConfig,
    /// The instruction's tokenizer.
    pub language: LanguageConfig,
    /// Depth and heads, shared by both streams.
    pub attention: AttentionConfig,
    /// The backbone (the VLM's stand-in): which one and its widths.
    pub backbone: BackboneConfig,
    /// The action expert's widths.
    pub expert: ExpertConfig,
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

/// Each of `fields` of part `part` (`""`: the top level) at least 1, else an error naming it.
fn positive(part: &str, fields: &[(&str, usize)]) -> Result<(), PolicyError> {
    match fields.iter().find(|(_, v)| *v == 0) {
        Some((field, _)) if part.is_empty() => config_error(*field, "must be at least 1, got 0"),
        Some((field, _)) => config_error(format!("{part}.{field}"), "must be at least 1, got 0"),
        None => Ok(()),
    }
}

fn config_error(field: impl Into<String>, message: impl Into<String>) -> Result<(), PolicyError> {
    Err(PolicyError::Config {
        field: field.into(),
        message: message.into(),
    })
}

/// A policy config as a file holds it: the parts, and the flat fields of configs written
/// before the parts existed (each, when given, sets its part's field).
/// Every field is optional: what a file leaves out takes the small preset's value.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct PolicyRepr {
    variant: Option<Variant>,
    horizon: Option<usize>,
    action_dim: Option<usize>,
    state_dim: Option<usize>,
    sample_steps: Option<usize>,
    vision: VisionRepr,
    language: Option<LanguageConfig>,
    attention: Option<AttentionConfig>,
    backbone: Option<BackboneConfig>,
    expert: Option<ExpertConfig>,
    normalization: Option<NormConfig>,
    force: Option<ForceConfig>,
    localise_head: Option<bool>,
    // The flat fields of old configs.
    cameras: Option<usize>,
    image_size: Option<usize>,
    cnn_channels: Option<Vec<usize>>,
    image_grid: Option<usize>,
    vocab_size: Option<usize>,
    max_text_tokens: Option<usize>,
    d_backbone: Option<usize>,
    d_expert: Option<usize>,
    layers: Option<usize>,
    heads: Option<usize>,
    kv_heads: Option<usize>,
    head_dim: Option<usize>,
    mlp_backbone: Option<usize>,
    mlp_expert: Option<usize>,
}

/// [`VisionConfig`] as read: every field optional, so that the part and the fields an old
/// config gave at the top level can be told apart.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct VisionRepr {
    cameras: Option<usize>,
    image_size: Option<usize>,
    cnn_channels: Option<Vec<usize>>,
    encoder: Option<ImageEncoder>,
    grid: Option<usize>,
    keypoints: Option<usize>,
    coords: Option<bool>,
}

/// `new` from the part or `old` from the flat layout (the small preset's `default` when
/// neither); both given is ambiguous and refused, naming both.
fn either<T>(new: Option<T>, old: Option<T>, names: (&str, &str), default: T) -> Result<T, String> {
    match (new, old) {
        (Some(_), Some(_)) => Err(format!(
            "{} and {} (its name in the old flat layout) both given: keep {}",
            names.0, names.1, names.0
        )),
        (Some(v), None) | (None, Some(v)) => Ok(v),
        (None, None) => Ok(default),
    }
}

impl TryFrom<PolicyRepr> for PolicyConfig {
    type Error = String;
    fn try_from(r: PolicyRepr) -> Result<Self, String> {
        let small = PolicyConfig::small();
        let v = r.vision;
        let vision = VisionConfig {
            cameras: either(
                v.cameras,
                r.cameras,
                ("vision.cameras", "cameras"),
                small.vision.cameras,
            )?,
            image_size: either(
                v.image_size,
                r.image_size,
                ("vision.image_size", "image_size"),
                small.vision.image_size,
            )?,
            cnn_channels: either(
                v.cnn_channels,
                r.cnn_channels,
                ("vision.cnn_channels", "cnn_channels"),
                small.vision.cnn_channels,
            )?,
            encoder: v.encoder.unwrap_or(small.vision.encoder),
            grid: either(
                v.grid,
                r.image_grid,
                ("vision.grid", "image_grid"),
                small.vision.grid,
            )?,
            keypoints: v.keypoints.unwrap_or(small.vision.keypoints),
            coords: v.coords.unwrap_or(small.vision.coords),
        };
        let flat_language =
            (r.vocab_size.is_some() || r.max_text_tokens.is_some()).then(|| LanguageConfig {
                vocab_size: r.vocab_size.unwrap_or(small.language.vocab_size),
                max_tokens: r.max_text_tokens.unwrap_or(small.language.max_tokens),
            });
        let flat_attention = [r.layers, r.heads, r.kv_heads, r.head_dim]
            .iter()
            .any(Option::is_some)
            .then(|| AttentionConfig {
                layers: r.layers.unwrap_or(small.attention.layers),
                heads: r.heads.unwrap_or(small.attention.heads),
                kv_heads: r.kv_heads.unwrap_or(small.attention.kv_heads),
                head_dim: r.head_dim.unwrap_or(small.attention.head_dim),
            });
        Ok(Self {
            variant: r.variant.unwrap_or(small.variant),
            horizon: r.horizon.unwrap_or(small.horizon),
            action_dim: r.action_dim.unwrap_or(small.action_dim),
            state_dim: r.state_dim.unwrap_or(small.state_dim),
            sample_steps: r.sample_steps.unwrap_or(small.sample_steps),
            vision,
            language: either(
                r.language,
                flat_language,
                ("[language]", "vocab_size / max_text_tokens"),
                small.language,
            )?,
            attention: either(
                r.attention,
                flat_attention,
                ("[attention]", "layers / heads / kv_heads / head_dim"),
                small.attention,
            )?,
            backbone: either(
                r.backbone,
                (r.d_backbone.is_some() || r.mlp_backbone.is_some()).then(|| BackboneConfig {
                    kind: BackboneKind::Cnn,
                    width: r.d_backbone.unwrap_or(small.backbone.width),
                    mlp: r.mlp_backbone.unwrap_or(small.backbone.mlp),
                }),
                ("[backbone]", "d_backbone / mlp_backbone"),
                small.backbone.clone(),
            )?,
            expert: either(
                r.expert,
                (r.d_expert.is_some() || r.mlp_expert.is_some()).then(|| ExpertConfig {
                    width: r.d_expert.unwrap_or(small.expert.width),
                    mlp: r.mlp_expert.unwrap_or(small.expert.mlp),
                }),
                ("[expert]", "d_expert / mlp_expert"),
                small.expert.clone(),
            )?,
            normalization: r.normalization.unwrap_or(small.normalization),
            force: r.force.unwrap_or(small.force),
            localise_head: r.localise_head.unwrap_or(small.localise_head),
        })
    }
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
            sample_steps: 10,
            vision: VisionConfig {
                cameras: 2,
                image_size: 16,
                cnn_channels: vec![4, 8],
                grid: 2,
                ..VisionConfig::default()
            },
            language: LanguageConfig {
                vocab_size: 64,
                max_tokens: 6,
            },
            attention: AttentionConfig {
                layers: 2,
                heads: 2,
                kv_heads: 2,
                head_dim: 8,
            },
            backbone: BackboneConfig {
                kind: BackboneKind::Cnn,
                width: 16,
                mlp: 32,
            },
            expert: ExpertConfig { width: 16, mlp: 32 },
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
            sample_steps: 10,
            // Each part's default is the small preset's.
            vision: VisionConfig::default(),
            language: LanguageConfig::default(),
            attention: AttentionConfig::default(),
            backbone: BackboneConfig::default(),
            expert: ExpertConfig::default(),
            normalization: NormConfig::default(),
            force: ForceConfig::default(),
            localise_head: false,
        }
    }

    /// openpi's widths (gemma 2B backbone, gemma 300M expert: 2048 / 1024, 18 layers,
    /// 8 heads of 256, one KV head, MLP 16384 / 4096, vocabulary 257152, horizon 50, action
    /// dim 32) and PaliGemma's 256 tokens per image (a 16 x 16 grid). Only for counts and
    /// timings: not trained here. The CNN stand-in halves its input four times, so its images
    /// are 256 px for that grid (224 px, SigLIP's, would give a 14 x 14 map).
    pub fn pi05_base() -> Self {
        Self {
            variant: Variant::Pi05,
            horizon: 50,
            action_dim: 32,
            state_dim: 32,
            sample_steps: 10,
            vision: VisionConfig {
                cameras: 2,
                image_size: 256,
                cnn_channels: vec![64, 128, 256, 512],
                grid: 16,
                ..VisionConfig::default()
            },
            language: LanguageConfig {
                vocab_size: 257_152,
                max_tokens: 48,
            },
            attention: AttentionConfig {
                layers: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
            },
            backbone: BackboneConfig {
                kind: BackboneKind::Cnn,
                width: 2048,
                mlp: 16_384,
            },
            expert: ExpertConfig {
                width: 1024,
                mlp: 4096,
            },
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

    /// Check every part and field; the error names the field (`vision.grid`, `horizon`) and
    /// its value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        positive(
            "",
            &[
                ("horizon", self.horizon),
                ("action_dim", self.action_dim),
                ("state_dim", self.state_dim),
                ("sample_steps", self.sample_steps),
            ],
        )?;
        self.vision.validate()?;
        self.language.validate()?;
        self.attention.validate()?;
        self.backbone.validate()?;
        self.expert.validate()?;
        if !self.expert.width.is_multiple_of(2) {
            return config_error(
                "expert.width",
                format!(
                    "must be even for the sin-cos time embedding, got {}",
                    self.expert.width
                ),
            );
        }
        if let Some(m) = self.force.method.spec()
            && let Err((field, message)) = m.validate(&self.force_dims())
        {
            return config_error(field, message);
        }
        Ok(())
    }

    /// The sizes the force modules are built against.
    pub fn force_dims(&self) -> crate::force::ForceDims {
        crate::force::ForceDims {
            d_backbone: self.backbone.width,
            d_expert: self.expert.width,
            layers: self.attention.layers,
            heads: self.attention.heads,
            head_dim: self.attention.head_dim,
            horizon: self.horizon,
            action_dim: self.action_dim,
            prefix_len: self.prefix_len(),
        }
    }

    /// The same config with another force method.
    pub fn with_force(mut self, method: ForceMethod, noise: bool) -> Self {
        self.force = ForceConfig { method, noise };
        self
    }

    /// Prefix length: image tokens, text tokens, and the state token in pi0.5.
    pub fn prefix_len(&self) -> usize {
        self.vision.cameras * self.vision.tokens()
            + self.language.max_tokens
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
