//! Checkpoints: one safetensors file holding the weights (`model.*`), optionally their EMA
//! (`ema.*`) and any training state the trainer adds, with the policy config and the
//! normalisation statistics as JSON metadata. Written atomically.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;
use fact_nn::params::{self, TensorIn, TensorOut};

use crate::PolicyError;
use crate::config::PolicyConfig;
use crate::lora::LoraConfig;
use crate::model::PolicyModel;
use crate::normalize::NormStats;
use crate::policy::Policy;

/// Metadata key of the policy config (JSON).
pub const META_POLICY: &str = "fact.policy";
/// Metadata key of the normalisation statistics (JSON).
pub const META_NORM: &str = "fact.norm";
/// Metadata key of the LoRA settings (JSON), present when the weights carry adapters.
pub const META_LORA: &str = "fact.lora";
/// Metadata key of the format version.
pub const META_FORMAT: &str = "fact.format";
/// Current format version. 2: FACT's `current_token` is written; format 1 files (which lack
/// it) were trained without the current window's token and read with it off. 3: the expert
/// norms' parameters are named after the norm's kind (`pre_norm.Ada.*`, `pre_norm.Plain.*`;
/// earlier files named them `ada` and `plain` and are renamed as they are read), and the
/// policy config is stored by part (`vision`, `language`, `attention`, `backbone`,
/// `expert`; earlier files' flat configs read into the same [`PolicyConfig`]).
pub const FORMAT: &str = "3";

/// The name a tensor of a format 1 or 2 file has in format 3: an expert norm's `ada` or
/// `plain` segment becomes `Ada` or `Plain` (under any prefix: `model.`, `ema.`, `adam.m.`).
fn format_3_name(name: &str) -> String {
    let mut out = Vec::new();
    let mut after_norm = false;
    for seg in name.split('.') {
        out.push(match seg {
            "ada" if after_norm => "Ada",
            "plain" if after_norm => "Plain",
            s => s,
        });
        after_norm = seg.ends_with("_norm");
    }
    out.join(".")
}

/// A checkpoint file read into memory.
#[derive(Debug)]
pub struct Checkpoint {
    /// The policy config it was trained with.
    pub policy: PolicyConfig,
    /// Normalisation statistics.
    pub norm: NormStats,
    /// Every tensor by name.
    pub tensors: BTreeMap<String, TensorIn>,
    /// Every metadata entry.
    pub meta: BTreeMap<String, String>,
}

fn meta_json<T: serde::de::DeserializeOwned>(
    meta: &BTreeMap<String, String>,
    key: &str,
    path: &Path,
) -> Result<T, PolicyError> {
    let err = |message: String| PolicyError::Checkpoint {
        path: path.display().to_string(),
        field: key.to_string(),
        message,
    };
    let text = meta
        .get(key)
        .ok_or_else(|| err("missing: not a fact checkpoint".into()))?;
    serde_json::from_str(text).map_err(|e| err(e.to_string()))
}

impl Checkpoint {
    /// Read a checkpoint; errors name the file and the entry.
    pub fn read(path: &Path) -> Result<Self, PolicyError> {
        let (tensors, meta) = params::read_safetensors(path)?;
        Self::from_parts(tensors, meta, path)
    }

    /// A checkpoint from its bytes (`label` names them in errors): what [`Checkpoint::read`]
    /// does after reading the file, and what the fuzz target drives.
    pub fn from_bytes(bytes: &[u8], label: &str) -> Result<Self, PolicyError> {
        let (tensors, meta) = params::parse_safetensors(bytes, label)?;
        Self::from_parts(tensors, meta, Path::new(label))
    }

    fn from_parts(
        mut tensors: BTreeMap<String, TensorIn>,
        meta: BTreeMap<String, String>,
        path: &Path,
    ) -> Result<Self, PolicyError> {
        let format = meta.get(META_FORMAT).map_or("1", String::as_str);
        if !["1", "2", FORMAT].contains(&format) {
            return Err(PolicyError::Checkpoint {
                path: path.display().to_string(),
                field: META_FORMAT.into(),
                message: format!(
                    "format {format:?} is not one this fact reads (1 to {FORMAT}): written by a newer fact?"
                ),
            });
        }
        if format == "1" || format == "2" {
            tensors = tensors
                .into_iter()
                .map(|(k, v)| (format_3_name(&k), v))
                .collect();
        }
        let mut policy: PolicyConfig = meta_json(&meta, META_POLICY, path)?;
        if format == "1"
            && let crate::force::ForceMethod::Fact(f) = &mut policy.force.method
        {
            f.current_token = false;
        }
        policy.validate().map_err(|e| PolicyError::Checkpoint {
            path: path.display().to_string(),
            field: META_POLICY.into(),
            message: e.to_string(),
        })?;
        let norm: NormStats = meta_json(&meta, META_NORM, path)?;
        norm.validate(policy.state_dim, policy.action_dim)
            .map_err(|e| PolicyError::Checkpoint {
                path: path.display().to_string(),
                field: META_NORM.into(),
                message: e.to_string(),
            })?;
        // A non-finite weight would be sampled and served as NaN actions.
        for (name, t) in &tensors {
            if let Some((i, v)) = t.values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(PolicyError::Checkpoint {
                    path: path.display().to_string(),
                    field: name.clone(),
                    message: format!(
                        "value {i} of {} is {v}: not a usable checkpoint",
                        t.values.len()
                    ),
                });
            }
        }
        Ok(Self {
            policy,
            norm,
            tensors,
            meta,
        })
    }

    /// Build the model and load `prefix` weights (`"model."` or `"ema."`) into it; every
    /// parameter must be present with its shape and no stray tensor may remain under `prefix`.
    pub fn model(
        &mut self,
        prefix: &str,
        device: &Device,
        path: &Path,
    ) -> Result<PolicyModel, PolicyError> {
        // Sizes come from the file: a config claiming more parameters than the file holds
        // (a vocabulary of 2e9) would abort the process allocating them. The base model's
        // parameters are all stored (LoRA adapters add to them).
        let counts = PolicyModel::param_counts(&self.policy);
        let needed = counts.iter().fold(0usize, |a, (_, n)| a.saturating_add(*n));
        let stored = self
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .fold(0usize, |a, (_, t)| a.saturating_add(t.values.len()));
        if needed > stored {
            let (part, n) = counts
                .iter()
                .max_by_key(|(_, n)| *n)
                .copied()
                .unwrap_or(("?", 0));
            return Err(PolicyError::Checkpoint {
                path: path.display().to_string(),
                field: META_POLICY.into(),
                message: format!(
                    "the config needs {needed} parameters ({part} alone {n}), the file holds {stored} under {prefix:?}: a config that does not fit its weights"
                ),
            });
        }
        let mut model = PolicyModel::new(&self.policy, 0, device);
        if let Some(text) = self.meta.get(META_LORA) {
            let lora: LoraConfig =
                serde_json::from_str(text).map_err(|e| PolicyError::Checkpoint {
                    path: path.display().to_string(),
                    field: META_LORA.into(),
                    message: e.to_string(),
                })?;
            model = model.with_lora(&lora, 0);
        }
        let model = params::load_into(model, &mut self.tensors, prefix, path)?;
        if let Some(name) = self.tensors.keys().find(|k| k.starts_with(prefix)) {
            return Err(fact_nn::NnError::Unexpected {
                path: path.display().to_string(),
                name: name.clone(),
            }
            .into());
        }
        Ok(model)
    }

    /// Whether EMA weights are stored.
    pub fn has_ema(&self) -> bool {
        self.tensors.keys().any(|k| k.starts_with("ema."))
    }
}

/// Write `model` (and extra tensors and metadata from the trainer) to `path` atomically.
pub fn write_checkpoint(
    path: &Path,
    model: &PolicyModel,
    norm: &NormStats,
    extra_tensors: Vec<TensorOut<'_>>,
    extra_meta: BTreeMap<String, String>,
) -> Result<(), PolicyError> {
    let info = params::param_info(model);
    let values = params::param_values(model);
    let mut tensors: Vec<TensorOut<'_>> = info
        .iter()
        .zip(&values)
        .map(|(i, v)| TensorOut {
            name: format!("model.{}", i.name),
            shape: i.shape.clone(),
            values: v,
        })
        .collect();
    tensors.extend(extra_tensors);
    let mut meta = extra_meta;
    meta.insert(META_FORMAT.into(), FORMAT.into());
    meta.insert(
        META_POLICY.into(),
        serde_json::to_string(&model.config).expect("config serialises"),
    );
    meta.insert(
        META_NORM.into(),
        serde_json::to_string(norm).expect("stats serialise"),
    );
    params::write_safetensors(path, &tensors, &meta)?;
    Ok(())
}

/// Load a policy for inference: EMA weights when the checkpoint has them, else the weights.
pub fn load_policy(path: &Path, device: &Device) -> Result<Policy, PolicyError> {
    let mut ck = Checkpoint::read(path)?;
    let prefix = if ck.has_ema() { "ema." } else { "model." };
    let model = ck.model(prefix, device, path)?;
    Ok(Policy::new(model, ck.norm, device.clone()))
}

/// Metadata key of an image-encoder file's [`EncoderSpec`] (JSON).
pub const META_ENCODER: &str = "fact.encoder";

/// The policy settings an image-encoder file was trained with: a policy takes the file's
/// weights only when its own are the same, so that a CNN is never read at another image size
/// or with another token head than it learned.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncoderSpec {
    /// Image side (pixels).
    pub image_size: usize,
    /// Cameras.
    pub cameras: usize,
    /// CNN channels per stage.
    pub cnn_channels: Vec<usize>,
    /// Token width.
    pub d_backbone: usize,
    /// The token head.
    pub vision: crate::config::ImageHead,
}

impl EncoderSpec {
    /// The image-encoder settings of `c`.
    pub fn of(c: &PolicyConfig) -> Self {
        Self {
            image_size: c.vision.image_size,
            cameras: c.vision.cameras,
            cnn_channels: c.vision.cnn_channels.clone(),
            d_backbone: c.backbone.width,
            vision: c.vision.head(),
        }
    }
}

/// Whether the policy parameter `name` belongs to the image encoder: the CNN, its token head
/// and the camera and position embeddings of the image tokens.
pub fn is_image_encoder_param(name: &str) -> bool {
    [
        "backbone.cnn.",
        "backbone.image_proj.",
        "backbone.keypoint_logits.",
        "backbone.camera_emb",
        "backbone.image_pos",
    ]
    .iter()
    .any(|p| name.starts_with(p))
}

/// Write the image encoder of `backbone` (built from `c`) to `path` atomically, with `c`'s
/// [`EncoderSpec`] and `extra_meta`: weights a policy's training can start from
/// ([`load_image_encoder`]).
pub fn write_image_encoder(
    path: &Path,
    backbone: &crate::backbone::Backbone,
    c: &PolicyConfig,
    extra_meta: BTreeMap<String, String>,
) -> Result<(), PolicyError> {
    let info = params::param_info(backbone);
    let values = params::param_values(backbone);
    let named: Vec<(String, &fact_nn::params::ParamInfo, &Vec<f32>)> = info
        .iter()
        .zip(&values)
        .map(|(i, v)| (format!("backbone.{}", i.name), i, v))
        .filter(|(name, _, _)| is_image_encoder_param(name))
        .collect();
    let tensors: Vec<TensorOut<'_>> = named
        .iter()
        .map(|(name, i, v)| TensorOut {
            name: name.clone(),
            shape: i.shape.clone(),
            values: v,
        })
        .collect();
    let mut meta = extra_meta;
    meta.insert(META_FORMAT.into(), FORMAT.into());
    meta.insert(
        META_ENCODER.into(),
        serde_json::to_string(&EncoderSpec::of(c)).expect("spec serialises"),
    );
    params::write_safetensors(path, &tensors, &meta)?;
    Ok(())
}

/// Replace the image encoder of `model` with the one in the file at `path` (written by
/// [`write_image_encoder`]); every image-encoder parameter must be there with its shape, the
/// file must hold nothing else, and it must have been trained with this policy's
/// [`EncoderSpec`]. Returns the model and the number of values loaded.
pub fn load_image_encoder(
    model: PolicyModel,
    path: &Path,
) -> Result<(PolicyModel, usize), PolicyError> {
    let p = path.display().to_string();
    let (mut tensors, meta) = params::read_safetensors(path)?;
    let spec: EncoderSpec = meta_json(&meta, META_ENCODER, path)?;
    let own = EncoderSpec::of(&model.config);
    if spec != own {
        return Err(PolicyError::Checkpoint {
            path: p,
            field: META_ENCODER.into(),
            message: format!(
                "the encoder was trained for {}, this policy is {}",
                serde_json::to_string(&spec).expect("spec serialises"),
                serde_json::to_string(&own).expect("spec serialises")
            ),
        });
    }
    let mut loaded = 0;
    let values = params::param_info(&model)
        .into_iter()
        .zip(params::param_values(&model))
        .map(|(info, v)| {
            if !is_image_encoder_param(&info.name) {
                return Ok(v);
            }
            let t = tensors
                .remove(&info.name)
                .ok_or_else(|| fact_nn::NnError::Missing {
                    path: p.clone(),
                    name: info.name.clone(),
                })?;
            if t.shape != info.shape {
                return Err(fact_nn::NnError::Shape {
                    path: p.clone(),
                    name: info.name,
                    expected: info.shape,
                    got: t.shape,
                });
            }
            loaded += t.values.len();
            Ok(t.values)
        })
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(name) = tensors.keys().next() {
        return Err(fact_nn::NnError::Unexpected {
            path: p,
            name: name.clone(),
        }
        .into());
    }
    Ok((params::set_param_values(model, &values), loaded))
}

#[cfg(test)]
mod tests {
    use super::format_3_name;

    #[test]
    fn format_3_renames_only_the_expert_norms_kind() {
        for (old, new) in [
            (
                "model.expert.layers.0.pre_norm.ada.modulation.weight",
                "model.expert.layers.0.pre_norm.Ada.modulation.weight",
            ),
            (
                "adam.m.model.expert.final_norm.plain.weight",
                "adam.m.model.expert.final_norm.Plain.weight",
            ),
            // Not after a norm: left alone.
            ("model.force.ada.weight", "model.force.ada.weight"),
            (
                "ema.backbone.layers.1.pre_norm.weight",
                "ema.backbone.layers.1.pre_norm.weight",
            ),
        ] {
            assert_eq!(format_3_name(old), new);
        }
    }
}
