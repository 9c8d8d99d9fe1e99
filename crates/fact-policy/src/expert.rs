//! The suffix side: the action expert (narrower transformer weights), its time conditioning
//! (pi0.5 adaptive RMSNorm or pi0 concatenation), the optional state token (pi0), and the
//! action head. Stand-in for pi0.5's gemma-300M expert.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::silu;
use fact_nn::{AdaRmsNorm, GatedMlp, Init, Linear, RmsNorm, sincos_time_embedding};

use crate::backbone::AttnWeights;
use crate::config::PolicyConfig;

/// An expert norm: adaptive (pi0.5, modified pi0) or plain (pi0). Either way FACT's
/// delta-gamma, when given, is added to its scale.
#[derive(Module, Debug)]
pub struct ExpertNorm {
    /// Adaptive RMSNorm (time-conditioned scale, shift, gate).
    pub ada: Option<AdaRmsNorm>,
    /// Plain RMSNorm.
    pub plain: Option<RmsNorm>,
}

impl ExpertNorm {
    fn new(init: &mut Init, c: &PolicyConfig) -> Self {
        if c.variant.adarms() {
            Self {
                ada: Some(AdaRmsNorm::new(init, c.d_expert, c.d_expert)),
                plain: None,
            }
        } else {
            Self {
                ada: None,
                plain: Some(RmsNorm::new(init, c.d_expert)),
            }
        }
    }

    fn count(c: &PolicyConfig) -> usize {
        if c.variant.adarms() {
            AdaRmsNorm::count(c.d_expert, c.d_expert)
        } else {
            c.d_expert
        }
    }

    /// `x`: `(batch, len, d)`; `cond`: `(batch, d)` (needed for the adaptive norm);
    /// `delta_gamma`: `(batch, d)`. Returns `y` and the residual gate `(batch, 1, d)` (None for
    /// a plain norm, meaning gate 1).
    pub fn forward(
        &self,
        x: Tensor<3>,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> (Tensor<3>, Option<Tensor<3>>) {
        match (&self.ada, &self.plain, cond) {
            (Some(ada), _, Some(cond)) => {
                let (y, g) = ada.forward(x, cond, delta_gamma);
                (y, Some(g))
            }
            (_, Some(plain), _) => (plain.forward(x, delta_gamma), None),
            _ => unreachable!("adaptive expert norm without a time condition"),
        }
    }
}

/// `x + gate * y`, or `x + y` without a gate.
pub fn gated_residual(x: Tensor<3>, y: Tensor<3>, gate: Option<Tensor<3>>) -> Tensor<3> {
    match gate {
        Some(g) => x + y * g,
        None => x + y,
    }
}

/// One action-expert layer.
#[derive(Module, Debug)]
pub struct ExpertLayer {
    /// Pre-attention norm.
    pub pre_norm: ExpertNorm,
    /// Attention projections (into the shared attention).
    pub attn: AttnWeights,
    /// Pre-MLP norm.
    pub post_norm: ExpertNorm,
    /// MLP.
    pub mlp: GatedMlp,
}

/// Time conditioning: pi0.5's MLP to a condition vector, or pi0's action-time mixing MLP.
#[derive(Module, Debug)]
pub struct TimeMlp {
    /// pi0.5: `(d, d)`; pi0: `(2 d, d)` over `[action, time]`.
    pub l1: Linear,
    /// `(d, d)`.
    pub l2: Linear,
}

/// The action expert's own parameters.
#[derive(Module, Debug)]
pub struct Expert {
    /// Noisy action to expert width.
    pub action_in: Linear,
    /// `(horizon, d_expert)`: chunk position.
    pub action_pos: Param<Tensor<2>>,
    /// Time conditioning.
    pub time: TimeMlp,
    /// State to a suffix token (pi0 variants).
    pub state_proj: Option<Linear>,
    /// Transformer layers.
    pub layers: Vec<ExpertLayer>,
    /// Final norm.
    pub final_norm: ExpertNorm,
    /// Expert width to action.
    pub action_out: Linear,
}

/// Suffix embeddings ready for the layers.
pub struct SuffixEmbedding {
    /// `(batch, suffix_len, d_expert)`: extras, state (pi0), actions.
    pub tokens: Tensor<3>,
    /// `(batch, d_expert)` time condition for the adaptive norms.
    pub cond: Option<Tensor<2>>,
}

impl Expert {
    /// Build from a validated config.
    pub fn new(init: &mut Init, c: &PolicyConfig) -> Self {
        let d = c.d_expert;
        let action_in = Linear::new(init, c.action_dim, d, true);
        let action_pos = init.normal([c.horizon, d], 0.02);
        let time = TimeMlp {
            l1: Linear::new(init, if c.variant.adarms() { d } else { 2 * d }, d, true),
            l2: Linear::new(init, d, d, true),
        };
        let state_proj =
            (!c.variant.state_in_prefix()).then(|| Linear::new(init, c.state_dim, d, true));
        let layers = (0..c.layers)
            .map(|_| ExpertLayer {
                pre_norm: ExpertNorm::new(init, c),
                attn: AttnWeights::new(init, d, c),
                post_norm: ExpertNorm::new(init, c),
                mlp: GatedMlp::new(init, d, c.mlp_expert),
            })
            .collect();
        let final_norm = ExpertNorm::new(init, c);
        let action_out = Linear::new(init, d, c.action_dim, true);
        Self {
            action_in,
            action_pos,
            time,
            state_proj,
            layers,
            final_norm,
            action_out,
        }
    }

    /// Parameter counts per part, without building anything.
    pub fn counts(c: &PolicyConfig) -> Vec<(&'static str, usize)> {
        let d = c.d_expert;
        let t_in = if c.variant.adarms() { d } else { 2 * d };
        let layer =
            2 * ExpertNorm::count(c) + AttnWeights::count(d, c) + GatedMlp::count(d, c.mlp_expert);
        vec![
            (
                "expert.embed",
                Linear::count(c.action_dim, d, true)
                    + c.horizon * d
                    + Linear::count(t_in, d, true)
                    + Linear::count(d, d, true)
                    + if c.variant.state_in_prefix() {
                        0
                    } else {
                        Linear::count(c.state_dim, d, true)
                    },
            ),
            ("expert.layers", c.layers * layer),
            (
                "expert.head",
                ExpertNorm::count(c) + Linear::count(d, c.action_dim, true),
            ),
        ]
    }

    /// Embed the suffix. `noisy`: `(batch, horizon, action_dim)`; `tau`: `batch` flow times;
    /// `state`: `(batch, state_dim)`; `extra`: `(batch, n_extra, d_expert)`.
    pub fn embed(
        &self,
        c: &PolicyConfig,
        noisy: Tensor<3>,
        tau: &[f32],
        state: &Tensor<2>,
        extra: Option<&Tensor<3>>,
    ) -> SuffixEmbedding {
        let [b, h, _] = noisy.dims();
        let d = c.d_expert;
        let device = noisy.device();
        let actions = self.action_in.forward(noisy) + self.action_pos.val().reshape([1, h, d]);
        let temb = sincos_time_embedding(tau, d, &device);
        let (action_tokens, cond) = if c.variant.adarms() {
            let cond = silu(self.time.l2.forward(silu(self.time.l1.forward(temb))));
            (actions, Some(cond))
        } else {
            let t: Tensor<3> = temb.reshape([b, 1, d]).repeat_dim(1, h);
            let mixed = self
                .time
                .l2
                .forward(silu(self.time.l1.forward(Tensor::cat(vec![actions, t], 2))));
            (mixed, None)
        };
        let mut parts = Vec::new();
        if let Some(e) = extra {
            parts.push(e.clone());
        }
        if let Some(sp) = &self.state_proj {
            parts.push(sp.forward(state.clone()).reshape([b, 1, d]));
        }
        parts.push(action_tokens);
        SuffixEmbedding {
            tokens: Tensor::cat(parts, 1),
            cond,
        }
    }

    /// The action head over the last `horizon` suffix positions: `(batch, suffix_len, d)` ->
    /// `(batch, horizon, action_dim)`.
    pub fn head(
        &self,
        c: &PolicyConfig,
        suffix: Tensor<3>,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> Tensor<3> {
        let [_, len, _] = suffix.dims();
        let (y, _) = self.final_norm.forward(suffix, cond, delta_gamma);
        self.action_out
            .forward(y.narrow(1, len - c.horizon, c.horizon))
    }
}
