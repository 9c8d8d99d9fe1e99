//! LoRA post-training (the paper's protocol: a pretrained base, then LoRA per task): adapters
//! on the attention (q, k, v, o) and MLP (gate, up, down) projections of backbone and expert,
//! merged into the weights for inference.

use serde::{Deserialize, Serialize};

use crate::backbone::AttnWeights;
use crate::model::PolicyModel;
use fact_nn::{GatedMlp, Init};

/// LoRA settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraConfig {
    /// Adapter rank r.
    pub rank: usize,
    /// Scale numerator: the update is `(alpha / r) A B`.
    pub alpha: f32,
}

impl Default for LoraConfig {
    fn default() -> Self {
        Self {
            rank: 8,
            alpha: 16.0,
        }
    }
}

fn adapt_attn(a: AttnWeights, init: &mut Init, l: &LoraConfig) -> AttnWeights {
    AttnWeights {
        q: a.q.with_lora(init, l.rank, l.alpha),
        k: a.k.with_lora(init, l.rank, l.alpha),
        v: a.v.with_lora(init, l.rank, l.alpha),
        o: a.o.with_lora(init, l.rank, l.alpha),
    }
}

fn adapt_mlp(m: GatedMlp, init: &mut Init, l: &LoraConfig) -> GatedMlp {
    GatedMlp {
        gate: m.gate.with_lora(init, l.rank, l.alpha),
        up: m.up.with_lora(init, l.rank, l.alpha),
        down: m.down.with_lora(init, l.rank, l.alpha),
    }
}

fn merge_attn(a: AttnWeights) -> AttnWeights {
    AttnWeights {
        q: a.q.merge_lora(),
        k: a.k.merge_lora(),
        v: a.v.merge_lora(),
        o: a.o.merge_lora(),
    }
}

fn merge_mlp(m: GatedMlp) -> GatedMlp {
    GatedMlp {
        gate: m.gate.merge_lora(),
        up: m.up.merge_lora(),
        down: m.down.merge_lora(),
    }
}

impl PolicyModel {
    /// Add LoRA adapters (drawn from `seed`) to every attention and MLP projection of the
    /// backbone and the expert. B starts at zero, so the model's output is unchanged.
    pub fn with_lora(mut self, lora: &LoraConfig, seed: u64) -> Self {
        let device = self.expert.action_out.weight.device();
        let mut init = Init::new(seed, &device);
        self.backbone.layers = std::mem::take(&mut self.backbone.layers)
            .into_iter()
            .map(|mut layer| {
                layer.attn = adapt_attn(layer.attn, &mut init, lora);
                layer.mlp = adapt_mlp(layer.mlp, &mut init, lora);
                layer
            })
            .collect();
        self.expert.layers = std::mem::take(&mut self.expert.layers)
            .into_iter()
            .map(|mut layer| {
                layer.attn = adapt_attn(layer.attn, &mut init, lora);
                layer.mlp = adapt_mlp(layer.mlp, &mut init, lora);
                layer
            })
            .collect();
        self
    }

    /// Fold every LoRA adapter into its weight (for inference); a model without adapters is
    /// returned unchanged.
    pub fn merge_lora(mut self) -> Self {
        self.backbone.layers = std::mem::take(&mut self.backbone.layers)
            .into_iter()
            .map(|mut layer| {
                layer.attn = merge_attn(layer.attn);
                layer.mlp = merge_mlp(layer.mlp);
                layer
            })
            .collect();
        self.expert.layers = std::mem::take(&mut self.expert.layers)
            .into_iter()
            .map(|mut layer| {
                layer.attn = merge_attn(layer.attn);
                layer.mlp = merge_mlp(layer.mlp);
                layer
            })
            .collect();
        self
    }

    /// Whether any projection carries an adapter.
    pub fn has_lora(&self) -> bool {
        fact_nn::params::param_info(self)
            .iter()
            .any(|p| p.name.contains(".lora."))
    }
}
