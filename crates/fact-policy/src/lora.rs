//! LoRA post-training (the paper's protocol: a pretrained base, then LoRA per task): adapters
//! on the attention (q, k, v, o) and MLP (gate, up, down) projections of backbone and expert,
//! merged into the weights for inference.

use serde::{Deserialize, Serialize};

use crate::backbone::BackboneLayer;
use crate::expert::ExpertLayer;
use crate::layer::AttnWeights;
use crate::model::PolicyModel;
use crate::pi::PiModel;
use fact_nn::{GatedMlp, Init};

/// LoRA settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraConfig {
    /// Adapter rank r.
    pub rank: usize,
    /// Scale numerator: the update is `(alpha / r) A B`.
    pub alpha: f32,
    /// Adapters on the image encoder's projections too: SigLIP's attention (q, k, v, out) and
    /// MLP (fc1, fc2) in every layer, for a pi0.5 / pi0 checkpoint (fact's CNN encoder has no
    /// such projections). Off by default, as in the paper, which adapts the language model
    /// and the expert.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub vision: bool,
}

impl Default for LoraConfig {
    fn default() -> Self {
        Self {
            rank: 8,
            alpha: 16.0,
            vision: false,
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

/// Apply `attn` and `mlp` to every layer's attention and MLP, backbone and expert alike.
fn map_layers(
    backbone: &mut [BackboneLayer],
    expert: &mut [ExpertLayer],
    mut attn: impl FnMut(AttnWeights) -> AttnWeights,
    mut mlp: impl FnMut(GatedMlp) -> GatedMlp,
) {
    for layer in backbone {
        replace(&mut layer.attn, &mut attn);
        replace(&mut layer.mlp, &mut mlp);
    }
    for layer in expert {
        replace(&mut layer.attn, &mut attn);
        replace(&mut layer.mlp, &mut mlp);
    }
}

impl PolicyModel {
    fn map_projections(
        mut self,
        attn: impl FnMut(AttnWeights) -> AttnWeights,
        mlp: impl FnMut(GatedMlp) -> GatedMlp,
    ) -> Self {
        map_layers(
            &mut self.backbone.layers,
            &mut self.expert.layers,
            attn,
            mlp,
        );
        self
    }

    /// Add LoRA adapters (drawn from `seed`) to every attention and MLP projection of the
    /// backbone and the expert. B starts at zero, so the model's output is unchanged.
    pub fn with_lora(self, lora: &LoraConfig, seed: u64) -> Self {
        let device = self.expert.action_out.weight.device();
        let init = std::cell::RefCell::new(Init::new(seed, &device));
        self.map_projections(
            |a| adapt_attn(a, &mut init.borrow_mut(), lora),
            |m| adapt_mlp(m, &mut init.borrow_mut(), lora),
        )
    }

    /// Fold every LoRA adapter into its weight (for inference); a model without adapters is
    /// returned unchanged.
    pub fn merge_lora(self) -> Self {
        self.map_projections(merge_attn, merge_mlp)
    }

    /// Whether any projection carries an adapter.
    pub fn has_lora(&self) -> bool {
        fact_nn::params::param_info(self)
            .iter()
            .any(|p| p.name.contains(".lora."))
    }
}

impl PiModel {
    /// Add LoRA adapters (drawn from `seed`) to every attention and MLP projection of
    /// PaliGemma's Gemma and the action expert, and with `lora.vision` of SigLIP too (else it
    /// keeps its weights). B starts at zero, so the model's output is unchanged.
    pub fn with_lora(mut self, lora: &LoraConfig, seed: u64) -> Self {
        let device = self.action_out.weight.device();
        let init = std::cell::RefCell::new(Init::new(seed, &device));
        map_layers(
            &mut self.backbone,
            &mut self.expert,
            |a| adapt_attn(a, &mut init.borrow_mut(), lora),
            |m| adapt_mlp(m, &mut init.borrow_mut(), lora),
        );
        if lora.vision {
            let mut adapt =
                |l: fact_nn::Linear| l.with_lora(&mut init.borrow_mut(), lora.rank, lora.alpha);
            map_siglip(&mut self.vision.layers, &mut adapt);
        }
        self
    }

    /// Fold every LoRA adapter into its weight (for inference).
    pub fn merge_lora(mut self) -> Self {
        map_layers(&mut self.backbone, &mut self.expert, merge_attn, merge_mlp);
        map_siglip(&mut self.vision.layers, &mut fact_nn::Linear::merge_lora);
        self
    }

    /// What the paper's post-training trains on this backbone: the LoRA adapters, the force
    /// method's modules and the action projections (in and out); everything else frozen.
    pub fn post_training_trainable(name: &str) -> bool {
        name.contains(".lora.")
            || name.starts_with("force.")
            || name.starts_with("action_in.")
            || name.starts_with("action_out.")
    }
}

/// Apply `f` to every projection of every SigLIP layer (q, k, v, out, fc1, fc2).
fn map_siglip(
    layers: &mut [crate::pi::siglip::SiglipLayer],
    f: &mut impl FnMut(fact_nn::Linear) -> fact_nn::Linear,
) {
    for l in layers {
        for p in [
            &mut l.q, &mut l.k, &mut l.v, &mut l.o, &mut l.fc1, &mut l.fc2,
        ] {
            replace(p, f);
        }
    }
}

/// Replace `*slot` by `f(*slot)`. Modules have no cheap default, so the value is moved out
/// through a clone of its tensor handles (no weights are copied).
fn replace<T: Clone>(slot: &mut T, f: &mut impl FnMut(T) -> T) {
    *slot = f(slot.clone());
}
