//! Loading a pi0.5 or pi0 checkpoint folder as LeRobot saves one (`model.safetensors` with
//! LeRobot's parameter names, `config.json`), or with openpi's PyTorch names (the same names
//! without LeRobot's leading `model.`). F32, BF16 and F16 weights.
//!
//! The sizes come from the tensors' shapes, so any width loads: SigLIP's width from the patch
//! convolution and its heads from 72-wide heads (So400m/14's); Gemma's widths from the
//! embedding and the MLPs, its head width from the key projection (one key/value head, as
//! both of pi0.5's Gemma variants have) and its query heads from the query projection. The
//! chunk length, the Euler steps and the time embedding's periods come from `config.json`.

use std::path::Path;

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use fact_nn::params::LazySafetensors;
use fact_nn::{AdaRmsNorm, GatedMlp, LayerNorm, Linear, NnError, RmsNorm};

use super::siglip::{SiglipConfig, SiglipLayer};
use super::{GemmaWidths, PiConfig, PiModel, PiVariant, Siglip};
use crate::PolicyError;
use crate::backbone::BackboneLayer;
use crate::config::AttentionConfig;
use crate::expert::{ExpertLayer, ExpertNorm};
use crate::layer::AttnWeights;

/// SigLIP So400m/14's head width: the head count is the width over it.
pub const SIGLIP_HEAD_DIM: usize = 72;

pub(super) const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.";
pub(super) const PROJECTOR: &str =
    "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
pub(super) const LM: &str = "paligemma_with_expert.paligemma.model.language_model.";
pub(super) const EXPERT: &str = "paligemma_with_expert.gemma_expert.model.";
/// Tensors a checkpoint may hold that pi0.5's action sampling never reads: the language
/// models' output heads and PaliGemma's final norm (the prefix's last hidden states feed
/// nothing).
pub(super) const UNUSED: [&str; 3] = [
    "paligemma_with_expert.paligemma.lm_head.weight",
    "paligemma_with_expert.gemma_expert.lm_head.weight",
    "paligemma_with_expert.paligemma.model.language_model.norm.weight",
];

/// Which names the file used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PiLayout {
    /// LeRobot's (`model.paligemma_with_expert...`).
    LeRobot,
    /// openpi's PyTorch conversion (`paligemma_with_expert...`).
    Openpi,
}

/// A loaded checkpoint.
#[derive(Debug)]
pub struct PiCheckpoint {
    /// Sizes and flow settings.
    pub config: PiConfig,
    /// The weights.
    pub model: PiModel,
    /// The weights' dtype in the file (`F32`, `BF16`, `F16`).
    pub dtype: String,
    /// The naming the file used.
    pub layout: PiLayout,
}

/// The tensors of one file, taken out by name as the model is built.
struct Store<'a> {
    path: String,
    /// What the file's names have before the model's (`model.` in LeRobot's layout), for
    /// errors that name the tensor as the file does.
    prefix: &'static str,
    /// The file, each tensor read only when the model takes it.
    tensors: LazySafetensors,
    device: &'a Device,
}

impl Store<'_> {
    fn missing(&self, name: &str) -> PolicyError {
        PolicyError::Weights(NnError::Missing {
            path: self.path.clone(),
            name: format!("{}{name}", self.prefix),
        })
    }

    fn shape(&self, name: &str) -> Result<Vec<usize>, PolicyError> {
        self.tensors
            .shape(name)
            .map(<[usize]>::to_vec)
            .ok_or_else(|| self.missing(name))
    }

    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, PolicyError> {
        let got = self.shape(name)?;
        if got != shape {
            return Err(PolicyError::Weights(NnError::Shape {
                path: self.path.clone(),
                name: format!("{}{name}", self.prefix),
                expected: shape.to_vec(),
                got,
            }));
        }
        let t = self.tensors.take(name)?.ok_or_else(|| self.missing(name))?;
        Ok(t.values)
    }

    fn param<const D: usize>(
        &mut self,
        name: &str,
        shape: [usize; D],
    ) -> Result<Param<Tensor<D>>, PolicyError> {
        let v = self.take(name, &shape)?;
        Ok(Param::from_data(TensorData::new(v, shape), self.device))
    }

    /// A PyTorch `nn.Linear` (`weight` `(out, in)`) as fact's `(in, out)` [`Linear`].
    fn linear(
        &mut self,
        name: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
    ) -> Result<Linear, PolicyError> {
        let w = self.take(&format!("{name}.weight"), &[d_out, d_in])?;
        let mut t = vec![0.0; w.len()];
        for o in 0..d_out {
            for i in 0..d_in {
                t[i * d_out + o] = w[o * d_in + i];
            }
        }
        let bias = if bias {
            Some(self.param(&format!("{name}.bias"), [d_out])?)
        } else {
            None
        };
        Ok(Linear {
            weight: Param::from_data(TensorData::new(t, [d_in, d_out]), self.device),
            bias,
            lora: None,
        })
    }

    fn layer_norm(&mut self, name: &str, d: usize) -> Result<LayerNorm, PolicyError> {
        Ok(LayerNorm {
            weight: self.param(&format!("{name}.weight"), [d])?,
            bias: self.param(&format!("{name}.bias"), [d])?,
        })
    }

    /// How many `{prefix}{i}{suffix}` tensors there are, i = 0, 1, ...
    fn count(&self, prefix: &str, suffix: &str) -> usize {
        (0..)
            .take_while(|i| self.tensors.contains(&format!("{prefix}{i}{suffix}")))
            .count()
    }

    fn dim(&self, name: &str, axis: usize) -> Result<usize, PolicyError> {
        let s = self.shape(name)?;
        s.get(axis).copied().ok_or_else(|| {
            PolicyError::Weights(NnError::Shape {
                path: self.path.clone(),
                name: format!("{}{name}", self.prefix),
                expected: vec![0; axis + 1],
                got: s,
            })
        })
    }

    fn attention(
        &mut self,
        name: &str,
        d: usize,
        a: &AttentionConfig,
    ) -> Result<AttnWeights, PolicyError> {
        let (hq, hk) = (a.heads * a.head_dim, a.kv_heads * a.head_dim);
        Ok(AttnWeights {
            q: self.linear(&format!("{name}.q_proj"), d, hq, false)?,
            k: self.linear(&format!("{name}.k_proj"), d, hk, false)?,
            v: self.linear(&format!("{name}.v_proj"), d, hk, false)?,
            o: self.linear(&format!("{name}.o_proj"), hq, d, false)?,
        })
    }

    fn mlp(&mut self, name: &str, d: usize, hidden: usize) -> Result<GatedMlp, PolicyError> {
        Ok(GatedMlp {
            gate: self.linear(&format!("{name}.gate_proj"), d, hidden, false)?,
            up: self.linear(&format!("{name}.up_proj"), d, hidden, false)?,
            down: self.linear(&format!("{name}.down_proj"), hidden, d, false)?,
        })
    }

    /// pi0.5's adaptive norm (`{name}.dense`, cond -> scale, shift, gate) or pi0's plain one
    /// (`{name}.weight`, Gemma's `1 + w`).
    fn expert_norm(
        &mut self,
        variant: PiVariant,
        name: &str,
        d: usize,
    ) -> Result<ExpertNorm, PolicyError> {
        Ok(match variant {
            PiVariant::Pi05 => ExpertNorm::Ada(AdaRmsNorm {
                modulation: self.linear(&format!("{name}.dense"), d, 3 * d, true)?,
            }),
            PiVariant::Pi0 => ExpertNorm::Plain(RmsNorm {
                weight: self.param(&format!("{name}.weight"), [d])?,
            }),
        })
    }
}

fn config_error(path: &Path, field: &str, message: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.display().to_string(),
        field: field.to_string(),
        message: message.into(),
    }
}

/// What `config.json` says: the variant (none if it has no `type`) and the flow settings
/// (openpi's defaults where a field is absent).
struct Settings {
    variant: Option<PiVariant>,
    chunk: usize,
    steps: usize,
    periods: (f64, f64),
}

fn flow_settings(path: &Path) -> Result<Settings, PolicyError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| config_error(path, "(file)", e.to_string()))?;
    let json: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| config_error(path, "(file)", format!("not JSON: {e}")))?;
    let variant = match json.get("type") {
        None => None,
        Some(t) => Some(match t.as_str().unwrap_or_default() {
            "pi05" => PiVariant::Pi05,
            "pi0" => PiVariant::Pi0,
            other => {
                return Err(config_error(
                    path,
                    "type",
                    format!("{other:?}: fact loads pi0.5 and pi0 checkpoints (\"pi05\", \"pi0\")"),
                ));
            }
        }),
    };
    let uint = |field: &str, default: usize| -> Result<usize, PolicyError> {
        match json.get(field) {
            None => Ok(default),
            Some(v) => v
                .as_u64()
                .filter(|&n| n > 0)
                .map(|n| n as usize)
                .ok_or_else(|| config_error(path, field, format!("{v} is not a positive integer"))),
        }
    };
    let float = |field: &str, default: f64| -> Result<f64, PolicyError> {
        match json.get(field) {
            None => Ok(default),
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| config_error(path, field, format!("{v} is not a positive number"))),
        }
    };
    Ok(Settings {
        variant,
        chunk: uint("chunk_size", 50)?,
        steps: uint("num_inference_steps", 10)?,
        periods: (float("min_period", 4e-3)?, float("max_period", 4.0)?),
    })
}

/// Whether `dir` is a pi0.5 / pi0 checkpoint folder as [`load_pi`] reads one
/// (`config.json` and `model.safetensors`), not fact's own checkpoint file: what `fact train
/// --init`, `fact serve`, `fact eval` and `fact run` tell the two apart by.
pub fn is_pi_checkpoint(dir: &Path) -> bool {
    dir.is_dir() && dir.join("config.json").is_file() && dir.join("model.safetensors").is_file()
}

/// Load the pi0.5 or pi0 checkpoint in folder `dir` onto `device`. Errors name the file and the
/// first missing, unexpected or mis-shaped tensor.
pub fn load_pi(dir: &Path, device: &Device) -> Result<PiCheckpoint, PolicyError> {
    let settings = flow_settings(&dir.join("config.json"))?;
    let file = dir.join("model.safetensors");
    let mut tensors = LazySafetensors::open(&file)?;
    // The dtypes in the file, e.g. "BF16" or "BF16 + F32" (LeRobot keeps SigLIP and the norms
    // in f32 when it trains in bf16).
    let dtype = tensors.dtypes().into_iter().collect::<Vec<_>>().join(" + ");
    let names: Vec<String> = tensors.names().cloned().collect();
    let layout = if names.iter().any(|k| k.starts_with("model.")) {
        PiLayout::LeRobot
    } else {
        PiLayout::Openpi
    };
    for k in &names {
        if let Some(short) = k.strip_prefix("model.") {
            tensors.rename(k, short.to_string());
        }
    }
    // Older pi0.5 conversions name the time MLP as pi0's (LeRobot renames them on load too).
    if !tensors.contains("state_proj.weight") {
        for part in ["in", "out"] {
            for p in ["weight", "bias"] {
                tensors.rename(
                    &format!("action_time_mlp_{part}.{p}"),
                    format!("time_mlp_{part}.{p}"),
                );
            }
        }
    }
    let mut st = Store {
        path: file.display().to_string(),
        prefix: match layout {
            PiLayout::LeRobot => "model.",
            PiLayout::Openpi => "",
        },
        tensors,
        device,
    };
    let file_prefix = st.prefix;
    let prefixed = |name: &str| format!("{file_prefix}{name}");

    // Sizes from the shapes.
    let patch_name = format!("{VISION}embeddings.patch_embedding.weight");
    let ps = st.shape(&patch_name)?;
    let (vw, patch) = match ps[..] {
        [w, 3, p, q] if p == q => (w, p),
        _ => {
            return Err(PolicyError::Weights(NnError::Shape {
                path: st.path.clone(),
                name: prefixed(&patch_name),
                expected: vec![ps.first().copied().unwrap_or(0), 3, 14, 14],
                got: ps,
            }));
        }
    };
    let tokens = st.dim(&format!("{VISION}embeddings.position_embedding.weight"), 0)?;
    let side = (tokens as f64).sqrt().round() as usize;
    if side * side != tokens || !vw.is_multiple_of(SIGLIP_HEAD_DIM) {
        return Err(config_error(
            &file,
            "vision",
            format!(
                "{tokens} patch positions of width {vw}: SigLIP needs a square grid and a width \
                 of whole {SIGLIP_HEAD_DIM}-wide heads"
            ),
        ));
    }
    let vision = SiglipConfig {
        width: vw,
        mlp: st.dim(&format!("{VISION}encoder.layers.0.mlp.fc1.weight"), 0)?,
        layers: st.count(&format!("{VISION}encoder.layers."), ".layer_norm1.weight"),
        heads: vw / SIGLIP_HEAD_DIM,
        patch,
        image: side * patch,
    };
    let embed_name = if st.tensors.contains(&format!("{LM}embed_tokens.weight")) {
        format!("{LM}embed_tokens.weight")
    } else {
        // Tied to the output head in some conversions (LeRobot copies it over too).
        UNUSED[0].to_string()
    };
    let (vocab, width) = match st.shape(&embed_name)?[..] {
        [v, w] => (v, w),
        ref other => {
            return Err(PolicyError::Weights(NnError::Shape {
                path: st.path.clone(),
                name: prefixed(&embed_name),
                expected: vec![257_152, 2048],
                got: other.to_vec(),
            }));
        }
    };
    let layers = st.count(&format!("{LM}layers."), ".input_layernorm.weight");
    let head_dim = st.dim(&format!("{LM}layers.0.self_attn.k_proj.weight"), 0)?;
    let q_rows = st.dim(&format!("{LM}layers.0.self_attn.q_proj.weight"), 0)?;
    if head_dim == 0 || !q_rows.is_multiple_of(head_dim) {
        return Err(config_error(
            &file,
            "attention",
            format!("query rows {q_rows} are not whole heads of the key's {head_dim}"),
        ));
    }
    let attention = AttentionConfig {
        layers,
        heads: q_rows / head_dim,
        kv_heads: 1,
        head_dim,
    };
    // pi0 has a state projection and plain expert norms; pi0.5 neither.
    let variant = settings
        .variant
        .unwrap_or(if st.tensors.contains("state_proj.weight") {
            PiVariant::Pi0
        } else {
            PiVariant::Pi05
        });
    let norm_suffix = match variant {
        PiVariant::Pi05 => ".input_layernorm.dense.weight",
        PiVariant::Pi0 => ".input_layernorm.weight",
    };
    let expert_layers = st.count(&format!("{EXPERT}layers."), norm_suffix);
    if expert_layers != layers || layers == 0 {
        return Err(config_error(
            &file,
            "attention.layers",
            format!(
                "PaliGemma has {layers} layers and the {} expert {expert_layers} (tensors \
                 *{norm_suffix}): their attention is joint, so they must be as many",
                variant.name()
            ),
        ));
    }
    let action_dim = st.dim("action_in_proj.weight", 1)?;
    let ew = st.dim("action_in_proj.weight", 0)?;
    let state_dim = match variant {
        PiVariant::Pi05 => None,
        PiVariant::Pi0 => Some(st.dim("state_proj.weight", 1)?),
    };
    let config = PiConfig {
        variant,
        vision,
        backbone: GemmaWidths {
            width,
            mlp: st.dim(&format!("{LM}layers.0.mlp.gate_proj.weight"), 0)?,
        },
        expert: GemmaWidths {
            width: ew,
            mlp: st.dim(&format!("{EXPERT}layers.0.mlp.gate_proj.weight"), 0)?,
        },
        attention,
        vocab,
        action_dim,
        state_dim,
        chunk: settings.chunk,
        steps: settings.steps,
        periods: settings.periods,
        rope_theta: 10_000.0,
    };
    if ew % 2 != 0 {
        return Err(config_error(
            &file,
            "expert.width",
            format!("{ew} is odd: the time embedding needs an even width"),
        ));
    }

    // The weights.
    let a = config.attention.clone();
    let mut vl = Vec::with_capacity(vision.layers);
    for i in 0..vision.layers {
        let n = format!("{VISION}encoder.layers.{i}.");
        vl.push(SiglipLayer {
            norm1: st.layer_norm(&format!("{n}layer_norm1"), vw)?,
            q: st.linear(&format!("{n}self_attn.q_proj"), vw, vw, true)?,
            k: st.linear(&format!("{n}self_attn.k_proj"), vw, vw, true)?,
            v: st.linear(&format!("{n}self_attn.v_proj"), vw, vw, true)?,
            o: st.linear(&format!("{n}self_attn.out_proj"), vw, vw, true)?,
            norm2: st.layer_norm(&format!("{n}layer_norm2"), vw)?,
            fc1: st.linear(&format!("{n}mlp.fc1"), vw, vision.mlp, true)?,
            fc2: st.linear(&format!("{n}mlp.fc2"), vision.mlp, vw, true)?,
        });
    }
    let siglip = Siglip {
        patch_weight: st.param(&patch_name, [vw, 3, patch, patch])?,
        patch_bias: st.param(&format!("{VISION}embeddings.patch_embedding.bias"), [vw])?,
        position: st.param(
            &format!("{VISION}embeddings.position_embedding.weight"),
            [tokens, vw],
        )?,
        layers: vl,
        post_norm: st.layer_norm(&format!("{VISION}post_layernorm"), vw)?,
    };
    let projector = st.linear(PROJECTOR, vw, width, true)?;
    let embed = st.param(&embed_name, [vocab, width])?;
    let mut backbone = Vec::with_capacity(layers);
    let mut expert = Vec::with_capacity(layers);
    for i in 0..layers {
        let n = format!("{LM}layers.{i}.");
        backbone.push(BackboneLayer {
            pre_norm: RmsNorm {
                weight: st.param(&format!("{n}input_layernorm.weight"), [width])?,
            },
            attn: st.attention(&format!("{n}self_attn"), width, &a)?,
            post_norm: RmsNorm {
                weight: st.param(&format!("{n}post_attention_layernorm.weight"), [width])?,
            },
            mlp: st.mlp(&format!("{n}mlp"), width, config.backbone.mlp)?,
        });
        let n = format!("{EXPERT}layers.{i}.");
        expert.push(ExpertLayer {
            pre_norm: st.expert_norm(variant, &format!("{n}input_layernorm"), ew)?,
            attn: st.attention(&format!("{n}self_attn"), ew, &a)?,
            post_norm: st.expert_norm(variant, &format!("{n}post_attention_layernorm"), ew)?,
            mlp: st.mlp(&format!("{n}mlp"), ew, config.expert.mlp)?,
        });
    }
    let model = PiModel {
        vision: siglip,
        projector,
        embed,
        backbone,
        expert,
        expert_norm: st.expert_norm(variant, &format!("{EXPERT}norm"), ew)?,
        action_in: st.linear("action_in_proj", action_dim, ew, true)?,
        action_out: st.linear("action_out_proj", ew, action_dim, true)?,
        time_in: match variant {
            PiVariant::Pi05 => st.linear("time_mlp_in", ew, ew, true)?,
            PiVariant::Pi0 => st.linear("action_time_mlp_in", 2 * ew, ew, true)?,
        },
        time_out: match variant {
            PiVariant::Pi05 => st.linear("time_mlp_out", ew, ew, true)?,
            PiVariant::Pi0 => st.linear("action_time_mlp_out", ew, ew, true)?,
        },
        force: None,
        state_proj: match state_dim {
            Some(sd) => Some(st.linear("state_proj", sd, ew, true)?),
            None => None,
        },
    };
    for u in UNUSED {
        st.tensors.remove(u);
    }
    if let Some(name) = st.tensors.names().next() {
        return Err(PolicyError::Weights(NnError::Unexpected {
            path: st.path.clone(),
            name: prefixed(name),
        }));
    }
    Ok(PiCheckpoint {
        config,
        model,
        dtype,
        layout,
    })
}
