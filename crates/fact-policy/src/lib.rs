//! The flow-matching policy of fact, in the style of pi0 / pi0.5.
//!
//! - [`config`]: `PolicyConfig` with presets `tiny`, `small`, `pi05_base`;
//! - [`backbone`] and [`expert`]: prefix (images, text, state) and action-expert weights;
//! - [`model`]: the joint transformer, its prefix KV cache and FACT's force extension point;
//! - [`flow`]: the loss of the paper's eq. 1 and the Euler sampler (conventions stated there);
//! - [`schedule`]: Beta, Logit-Normal and uniform noise schedules;
//! - [`normalize`], [`checkpoint`], [`policy`]: statistics, files, and the user-facing policy.

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod cost;
mod error;
pub mod expert;
pub mod flow;
pub mod force;
pub mod inference;
pub mod input;
pub mod layer;
pub mod lora;
pub mod model;
pub mod normalize;
pub mod pi;
pub mod policy;
pub mod schedule;
pub mod tokenizer;

pub use checkpoint::{
    Checkpoint, EncoderSpec, load_image_encoder, load_policy, write_checkpoint, write_image_encoder,
};
pub use config::{
    AttentionConfig, BackboneConfig, BackboneKind, ExpertConfig, ImageEncoder, ImageHead,
    LanguageConfig, PolicyConfig, Variant, VisionConfig,
};
pub use cost::SamplingCost;
pub use error::PolicyError;
pub use force::{ForceConditioning, ForceConfig, ForceMethod};
pub use inference::{InferenceWeights, SampleCache};
pub use input::PolicyInput;
pub use lora::LoraConfig;
pub use model::{Heads, PolicyModel};
pub use normalize::{NormConfig, NormMode, NormStats};
pub use policy::{Policy, prepare_input, push_image};
pub use schedule::NoiseSchedule;
