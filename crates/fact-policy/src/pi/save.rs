//! Writing a pi0.5 / pi0 model's weights as LeRobot names them (the inverse of
//! [`super::load`]): `model.safetensors` with `model.`-prefixed names, PyTorch's `(out, in)`
//! linear weights, f32. The tensors the model never reads (the language models' output heads
//! and PaliGemma's final norm) are copied from the base checkpoint the model was loaded from,
//! so LeRobot's strict loader finds every name it expects. Written tensor by tensor
//! ([`SafetensorsWriter`]): `pi05_base` is 13 GB in f32, more than a second copy in memory
//! would leave room for.

use std::path::Path;

use burn::module::Param;
use burn::tensor::Tensor;
use fact_nn::params::{SafetensorsWriter, read_safetensors_named};
use fact_nn::{LayerNorm, Linear, to_vec};

use super::load::{EXPERT, LM, PROJECTOR, UNUSED, VISION};
use super::{PiConfig, PiModel, PiVariant};
use crate::PolicyError;
use crate::expert::ExpertNorm;
use crate::layer::AttnWeights;

/// A tensor to write: its LeRobot name, shape, and how to compute its values (when it is
/// written, one at a time).
type Pending<'a> = (String, Vec<usize>, Box<dyn Fn() -> Vec<f32> + 'a>);

/// Where the walk over the model's tensors sends each one.
trait Sink<'a> {
    /// Tensor `name` of `shape`; `values` computes its values (LeRobot's layout) when needed.
    fn tensor(
        &mut self,
        name: String,
        shape: Vec<usize>,
        values: Box<dyn Fn() -> Vec<f32> + 'a>,
    ) -> Result<(), PolicyError>;
}

impl<'a> Sink<'a> for Vec<Pending<'a>> {
    fn tensor(
        &mut self,
        name: String,
        shape: Vec<usize>,
        values: Box<dyn Fn() -> Vec<f32> + 'a>,
    ) -> Result<(), PolicyError> {
        self.push((name, shape, values));
        Ok(())
    }
}

fn param<'a, const D: usize>(
    sink: &mut dyn Sink<'a>,
    name: String,
    p: &'a Param<Tensor<D>>,
) -> Result<(), PolicyError> {
    let shape = p.val().dims().to_vec();
    sink.tensor(name, shape, Box::new(|| to_vec(p.val())))
}

/// fact's `(in, out)` [`Linear`] as PyTorch's `nn.Linear` (`weight` `(out, in)`, `bias`).
fn linear<'a>(sink: &mut dyn Sink<'a>, name: &str, l: &'a Linear) -> Result<(), PolicyError> {
    if l.lora.is_some() {
        return Err(PolicyError::Config {
            field: name.to_string(),
            message: "carries an unmerged LoRA adapter: merge the adapters before saving".into(),
        });
    }
    let [d_in, d_out] = l.weight.val().dims();
    sink.tensor(
        format!("{name}.weight"),
        vec![d_out, d_in],
        Box::new(move || {
            let w = to_vec(l.weight.val());
            let mut t = vec![0.0; w.len()];
            for i in 0..d_in {
                for o in 0..d_out {
                    t[o * d_in + i] = w[i * d_out + o];
                }
            }
            t
        }),
    )?;
    if let Some(b) = &l.bias {
        param(sink, format!("{name}.bias"), b)?;
    }
    Ok(())
}

fn layer_norm<'a>(
    sink: &mut dyn Sink<'a>,
    name: &str,
    n: &'a LayerNorm,
) -> Result<(), PolicyError> {
    param(sink, format!("{name}.weight"), &n.weight)?;
    param(sink, format!("{name}.bias"), &n.bias)
}

fn attention<'a>(
    sink: &mut dyn Sink<'a>,
    name: &str,
    a: &'a AttnWeights,
) -> Result<(), PolicyError> {
    linear(sink, &format!("{name}.q_proj"), &a.q)?;
    linear(sink, &format!("{name}.k_proj"), &a.k)?;
    linear(sink, &format!("{name}.v_proj"), &a.v)?;
    linear(sink, &format!("{name}.o_proj"), &a.o)
}

fn mlp<'a>(
    sink: &mut dyn Sink<'a>,
    name: &str,
    m: &'a fact_nn::GatedMlp,
) -> Result<(), PolicyError> {
    linear(sink, &format!("{name}.gate_proj"), &m.gate)?;
    linear(sink, &format!("{name}.up_proj"), &m.up)?;
    linear(sink, &format!("{name}.down_proj"), &m.down)
}

fn expert_norm<'a>(
    sink: &mut dyn Sink<'a>,
    name: &str,
    n: &'a ExpertNorm,
) -> Result<(), PolicyError> {
    match n {
        ExpertNorm::Ada(a) => linear(sink, &format!("{name}.dense"), &a.modulation),
        ExpertNorm::Plain(p) => param(sink, format!("{name}.weight"), &p.weight),
    }
}

/// Every tensor the model holds, in LeRobot's names without the leading `model.`.
fn walk<'a>(c: &PiConfig, m: &'a PiModel, sink: &mut dyn Sink<'a>) -> Result<(), PolicyError> {
    let v = &m.vision;
    param(
        sink,
        format!("{VISION}embeddings.patch_embedding.weight"),
        &v.patch_weight,
    )?;
    param(
        sink,
        format!("{VISION}embeddings.patch_embedding.bias"),
        &v.patch_bias,
    )?;
    param(
        sink,
        format!("{VISION}embeddings.position_embedding.weight"),
        &v.position,
    )?;
    for (i, l) in v.layers.iter().enumerate() {
        let n = format!("{VISION}encoder.layers.{i}.");
        layer_norm(sink, &format!("{n}layer_norm1"), &l.norm1)?;
        linear(sink, &format!("{n}self_attn.q_proj"), &l.q)?;
        linear(sink, &format!("{n}self_attn.k_proj"), &l.k)?;
        linear(sink, &format!("{n}self_attn.v_proj"), &l.v)?;
        linear(sink, &format!("{n}self_attn.out_proj"), &l.o)?;
        layer_norm(sink, &format!("{n}layer_norm2"), &l.norm2)?;
        linear(sink, &format!("{n}mlp.fc1"), &l.fc1)?;
        linear(sink, &format!("{n}mlp.fc2"), &l.fc2)?;
    }
    layer_norm(sink, &format!("{VISION}post_layernorm"), &v.post_norm)?;
    linear(sink, PROJECTOR, &m.projector)?;
    param(sink, format!("{LM}embed_tokens.weight"), &m.embed)?;
    for (i, (bl, el)) in m.backbone.iter().zip(&m.expert).enumerate() {
        let n = format!("{LM}layers.{i}.");
        param(
            sink,
            format!("{n}input_layernorm.weight"),
            &bl.pre_norm.weight,
        )?;
        attention(sink, &format!("{n}self_attn"), &bl.attn)?;
        param(
            sink,
            format!("{n}post_attention_layernorm.weight"),
            &bl.post_norm.weight,
        )?;
        mlp(sink, &format!("{n}mlp"), &bl.mlp)?;
        let n = format!("{EXPERT}layers.{i}.");
        expert_norm(sink, &format!("{n}input_layernorm"), &el.pre_norm)?;
        attention(sink, &format!("{n}self_attn"), &el.attn)?;
        expert_norm(sink, &format!("{n}post_attention_layernorm"), &el.post_norm)?;
        mlp(sink, &format!("{n}mlp"), &el.mlp)?;
    }
    expert_norm(sink, &format!("{EXPERT}norm"), &m.expert_norm)?;
    linear(sink, "action_in_proj", &m.action_in)?;
    linear(sink, "action_out_proj", &m.action_out)?;
    let time = match c.variant {
        PiVariant::Pi05 => "time_mlp",
        PiVariant::Pi0 => "action_time_mlp",
    };
    linear(sink, &format!("{time}_in"), &m.time_in)?;
    linear(sink, &format!("{time}_out"), &m.time_out)?;
    if let Some(s) = &m.state_proj {
        linear(sink, "state_proj", s)?;
    }
    Ok(())
}

/// Write `model`'s weights (LoRA merged, no force module: those go in their own file) to
/// `path` in LeRobot's layout, with the tensors it never reads copied from `base`, the
/// `model.safetensors` it was loaded from (absent there, or with no base, they are left out,
/// as openpi's conversions leave them).
pub fn save_pi_weights(
    path: &Path,
    base: Option<&Path>,
    c: &PiConfig,
    model: &PiModel,
) -> Result<(), PolicyError> {
    let unused = match base {
        Some(base) => read_safetensors_named(base, &|n| {
            UNUSED.contains(&n) || UNUSED.iter().any(|u| n.strip_prefix("model.") == Some(*u))
        })?,
        None => Default::default(),
    };
    let unused: Vec<(String, fact_nn::params::TensorIn)> = unused
        .into_iter()
        .map(|(k, v)| {
            (
                k.strip_prefix("model.").map_or(k.clone(), str::to_string),
                v,
            )
        })
        .collect();
    let mut pending: Vec<Pending<'_>> = Vec::new();
    walk(c, model, &mut pending)?;
    for (k, v) in &unused {
        pending.tensor(k.clone(), v.shape.clone(), Box::new(|| v.values.clone()))?;
    }
    // In name order, as LeRobot's (PyTorch's safetensors) files are: LeRobot loads tied
    // tensors (PaliGemma's embedding and output head) in the file's order, so where a file's
    // two differ the order decides which one it keeps.
    for p in &mut pending {
        p.0 = format!("model.{}", p.0);
    }
    pending.sort_by(|a, b| a.0.cmp(&b.0));
    let entries: Vec<(String, Vec<usize>)> = pending
        .iter()
        .map(|(k, s, _)| (k.clone(), s.clone()))
        .collect();
    let mut writer = SafetensorsWriter::create(path, &entries, &Default::default())?;
    for (name, _, values) in &pending {
        writer.put(name, &values())?;
    }
    Ok(writer.finish()?)
}
