//! The suffix side: the action expert (narrower transformer weights), its time conditioning
//! (pi0.5 adaptive RMSNorm or pi0 concatenation), the optional state token (pi0), and the
//! action head. Stand-in for pi0.5's gemma-300M expert.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::silu;
use fact_nn::{
    AdaRmsNorm, GatedMlp, Init, Linear, Modulation, RmsNorm, RowModulation, sincos_time_embedding,
};

use crate::config::PolicyConfig;
use crate::layer::AttnWeights;

/// An expert norm: adaptive (pi0.5, modified pi0) or plain (pi0). Either way FACT's
/// delta-gamma, when given, is added to its scale. (Its parameters are named after the variant:
/// `pre_norm.Ada.*`, `pre_norm.Plain.*`; checkpoints before format 3 named them `ada` and
/// `plain` and are renamed on load.)
#[derive(Module, Debug)]
// Two or three per layer: the plain variant's unused bytes do not matter, and burn's derive
// takes no boxed variant.
#[allow(clippy::large_enum_variant)]
pub enum ExpertNorm {
    /// Adaptive RMSNorm (time-conditioned scale, shift, gate).
    Ada(AdaRmsNorm),
    /// Plain RMSNorm.
    Plain(RmsNorm),
}

impl ExpertNorm {
    fn new(init: &mut Init, c: &PolicyConfig) -> Self {
        if c.variant.adarms() {
            Self::Ada(AdaRmsNorm::new(init, c.expert.width, c.expert.width))
        } else {
            Self::Plain(RmsNorm::new(init, c.expert.width))
        }
    }

    fn count(c: &PolicyConfig) -> usize {
        if c.variant.adarms() {
            AdaRmsNorm::count(c.expert.width, c.expert.width)
        } else {
            c.expert.width
        }
    }

    /// The norm's modulation of action tokens (`cond` `(batch, d)`, the time condition the
    /// adaptive norm needs) or, with `cond` None, of time-independent context tokens (force
    /// history, pi0's state: the adaptive norm's bias alone, so their keys and values can be
    /// cached with the prefix). FACT's `delta_gamma` `(batch, d)` is added to the scale.
    pub fn modulation(
        &self,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> Modulation {
        match self {
            Self::Ada(ada) => ada.modulation(cond, delta_gamma),
            Self::Plain(plain) => plain.modulation(delta_gamma),
        }
    }

    /// The norm over a suffix of `n_ctx` context tokens followed by `n_act` action tokens.
    pub fn rows(
        &self,
        n_ctx: usize,
        n_act: usize,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> RowModulation {
        let context = || self.modulation(None, delta_gamma);
        match (n_ctx, n_act) {
            (_, 0) => RowModulation::all(context()),
            (0, _) => RowModulation::all(self.modulation(cond, delta_gamma)),
            _ => RowModulation {
                lead: Some((n_ctx, context())),
                rest: self.modulation(cond, delta_gamma),
            },
        }
    }
}

/// One action-expert layer.
#[derive(Module, Debug)]
pub struct ExpertLayer {
    /// Pre-attention norm.
    pub pre_norm: ExpertNorm,
    /// Attention projections (into the shared attention).
    pub attn: AttnWeights,
    /// Pre-MLP norm (Gemma's `post_attention_layernorm`, after which it is named).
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

/// Action-token embeddings for one flow time.
pub struct ActionEmbedding {
    /// `(batch, horizon, d_expert)`.
    pub tokens: Tensor<3>,
    /// `(batch, d_expert)` time condition for the adaptive norms.
    pub cond: Option<Tensor<2>>,
}

impl Expert {
    /// Build from a validated config.
    pub fn new(init: &mut Init, c: &PolicyConfig) -> Self {
        let d = c.expert.width;
        let action_in = Linear::new(init, c.action_dim, d, true);
        let action_pos = init.normal([c.horizon, d], 0.02);
        let time = TimeMlp {
            l1: Linear::new(init, if c.variant.adarms() { d } else { 2 * d }, d, true),
            l2: Linear::new(init, d, d, true),
        };
        let state_proj =
            (!c.variant.state_in_prefix()).then(|| Linear::new(init, c.state_dim, d, true));
        let layers = (0..c.attention.layers)
            .map(|_| ExpertLayer {
                pre_norm: ExpertNorm::new(init, c),
                attn: AttnWeights::new(init, d, &c.attention),
                post_norm: ExpertNorm::new(init, c),
                mlp: GatedMlp::new(init, d, c.expert.mlp),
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
        let d = c.expert.width;
        let t_in = if c.variant.adarms() { d } else { 2 * d };
        let layer = 2 * ExpertNorm::count(c)
            + AttnWeights::count(d, &c.attention)
            + GatedMlp::count(d, c.expert.mlp);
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
            ("expert.layers", c.attention.layers * layer),
            (
                "expert.head",
                ExpertNorm::count(c) + Linear::count(d, c.action_dim, true),
            ),
        ]
    }

    /// The time-independent context tokens placed before the actions: the extra (force)
    /// tokens, then pi0's state token. `state`: `(batch, state_dim)`; `extra`:
    /// `(batch, n_extra, d_expert)`. Returns `(batch, n_ctx, d_expert)` or None when empty.
    pub fn embed_context(
        &self,
        c: &PolicyConfig,
        state: &Tensor<2>,
        extra: Option<&Tensor<3>>,
    ) -> Option<Tensor<3>> {
        let [b, _] = state.dims();
        let mut parts = Vec::new();
        if let Some(e) = extra {
            parts.push(e.clone());
        }
        if let Some(sp) = &self.state_proj {
            parts.push(sp.forward(state.clone()).reshape([b, 1, c.expert.width]));
        }
        (!parts.is_empty()).then(|| Tensor::cat(parts, 1))
    }

    /// Noisy actions to expert width plus the chunk position, before any time input.
    /// `noisy`: `(batch, horizon, action_dim)` -> `(batch, horizon, d_expert)`.
    pub fn action_tokens(&self, noisy: Tensor<3>) -> Tensor<3> {
        let [_, h, _] = noisy.dims();
        let d = self.action_pos.shape().dims::<2>()[1];
        self.action_in.forward(noisy) + self.action_pos.val().reshape([1, h, d])
    }

    /// The adaptive norms' time condition: two Linear + swish layers over the sin-cos
    /// embedding of `tau` (one per sample), `(batch, d_expert)`.
    pub fn time_condition(
        &self,
        c: &PolicyConfig,
        tau: &[f32],
        device: &burn::tensor::Device,
    ) -> Tensor<2> {
        let temb = sincos_time_embedding(tau, c.expert.width, device);
        silu(self.time.l2.forward(silu(self.time.l1.forward(temb))))
    }

    /// Embed the noisy actions at flow times `tau`. `noisy`: `(batch, horizon, action_dim)`.
    pub fn embed_actions(
        &self,
        c: &PolicyConfig,
        noisy: Tensor<3>,
        tau: &[f32],
    ) -> ActionEmbedding {
        let [b, h, _] = noisy.dims();
        let d = c.expert.width;
        let device = noisy.device();
        let actions = self.action_tokens(noisy);
        if c.variant.adarms() {
            ActionEmbedding {
                tokens: actions,
                cond: Some(self.time_condition(c, tau, &device)),
            }
        } else {
            let temb = sincos_time_embedding(tau, d, &device);
            let t: Tensor<3> = temb.reshape([b, 1, d]).expand([b, h, d]);
            let mixed = self
                .time
                .l2
                .forward(silu(self.time.l1.forward(Tensor::cat(vec![actions, t], 2))));
            ActionEmbedding {
                tokens: mixed,
                cond: None,
            }
        }
    }

    /// The action head over the last `horizon` suffix positions: `(batch, suffix_len, d)` ->
    /// `(batch, horizon, action_dim)`.
    /// `offset` `(batch, horizon, d_expert)` (ForceVLA's) is added after the final norm.
    pub fn head(
        &self,
        c: &PolicyConfig,
        suffix: Tensor<3>,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
        offset: Option<&Tensor<3>>,
    ) -> Tensor<3> {
        self.head_with(
            c,
            suffix,
            &self.final_norm.modulation(cond, delta_gamma),
            offset,
        )
    }

    /// [`Expert::head`] with the final norm's modulation given (the sampler's comes from its
    /// fused modulation of every norm).
    pub fn head_with(
        &self,
        c: &PolicyConfig,
        suffix: Tensor<3>,
        norm: &Modulation,
        offset: Option<&Tensor<3>>,
    ) -> Tensor<3> {
        let [_, len, _] = suffix.dims();
        let actions = suffix.narrow(1, len - c.horizon, c.horizon);
        let (y, _) = norm.apply(actions);
        match offset {
            Some(o) => self.action_out.forward(y + o.clone()),
            None => self.action_out.forward(y),
        }
    }
}
