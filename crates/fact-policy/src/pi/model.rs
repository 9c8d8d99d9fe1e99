//! pi0.5's and pi0's forward passes: the prefix embedding, the training loss at a given noise
//! and time, the prefix's KV cache and the Euler sampler, as LeRobot's `PI05Pytorch` and
//! `PI0Pytorch` compute them.

use burn::module::{Module, Param};
use burn::tensor::activation::silu;
use burn::tensor::module::embedding;
use burn::tensor::{Int, Tensor, TensorData};
use fact_nn::{Init, LayerKv, Linear, Rope, RowModulation, sincos_embedding};

use super::{PiConfig, PiVariant, Siglip};
use crate::PolicyError;
use crate::backbone::BackboneLayer;
use crate::expert::{ExpertLayer, ExpertNorm};
use crate::force::{ForceConditioning, ForceConfig, ForceDims, ForceModule, WrenchInput};
use crate::inference::step_times;
use crate::layer::{
    AttnGroup, Blocks, EXTRA, Extras, LayerCall, LayerWeights, Stream, joint_layer, suffix_blocks,
};

/// A batch as the model takes it (after LeRobot's pre-processor): images already at the
/// model's resolution in [-1, 1], the tokenized prompt and its mask.
#[derive(Debug, Clone)]
pub struct PiInput {
    /// Per camera `(batch, 3, s, s)`.
    pub images: Vec<Tensor<4>>,
    /// Per camera, per sample: whether the camera is present (an absent one's tokens are
    /// masked out, as LeRobot pads a missing camera).
    pub image_masks: Vec<Vec<bool>>,
    /// `batch * prompt` token ids, sample-major.
    pub tokens: Vec<i64>,
    /// `batch * prompt`: which token positions are real.
    pub token_mask: Vec<bool>,
    /// pi0's state `(batch, state_dim)`, normalised and padded (none for pi0.5).
    pub state: Option<Tensor<2>>,
    /// The F/T input a force method reads (none: the plain policy's arithmetic).
    pub force: Option<WrenchInput>,
}

impl PiInput {
    /// Samples in the batch.
    pub fn batch(&self) -> usize {
        self.images.first().map_or(0, |i| i.dims()[0])
    }

    /// Check the batch against the model's sizes; the error names the field and the value.
    pub fn validate(&self, c: &PiConfig) -> Result<(), PolicyError> {
        let bad = |field: &str, message: String| PolicyError::Observation {
            field: field.into(),
            message,
        };
        let b = self.batch();
        if b == 0 {
            return Err(bad("images", "no camera image, or an empty batch".into()));
        }
        let s = c.vision.image;
        for (i, img) in self.images.iter().enumerate() {
            if img.dims() != [b, 3, s, s] {
                return Err(bad(
                    &format!("images[{i}]"),
                    format!(
                        "shape {:?}, the model takes {:?} (RGB at its resolution, in [-1, 1])",
                        img.dims(),
                        [b, 3, s, s]
                    ),
                ));
            }
        }
        if self.image_masks.len() != self.images.len()
            || self.image_masks.iter().any(|m| m.len() != b)
        {
            return Err(bad(
                "image_masks",
                format!(
                    "{} masks for {} cameras of {b} samples",
                    self.image_masks.len(),
                    self.images.len()
                ),
            ));
        }
        if self.tokens.is_empty()
            || !self.tokens.len().is_multiple_of(b)
            || self.token_mask.len() != self.tokens.len()
        {
            return Err(bad(
                "tokens",
                format!(
                    "{} tokens and {} mask flags for {b} samples",
                    self.tokens.len(),
                    self.token_mask.len()
                ),
            ));
        }
        if let Some(t) = self
            .tokens
            .iter()
            .find(|&&t| t < 0 || t as usize >= c.vocab)
        {
            return Err(bad(
                "tokens",
                format!("token id {t} outside the vocabulary of {}", c.vocab),
            ));
        }
        match (c.variant, c.state_dim, &self.state) {
            (PiVariant::Pi0, Some(d), Some(st)) if st.dims() == [b, d] => {}
            (PiVariant::Pi0, d, st) => {
                return Err(bad(
                    "state",
                    format!(
                        "pi0 takes a state token of {d:?} values per sample, got {:?}",
                        st.as_ref().map(|t| t.dims())
                    ),
                ));
            }
            (PiVariant::Pi05, _, Some(_)) => {
                return Err(bad(
                    "state",
                    "pi0.5 reads the state from the prompt (the processor writes it there)".into(),
                ));
            }
            (PiVariant::Pi05, _, None) => {}
        }
        if let Some(w) = &self.force
            && (w.current.dims()[0] != b || w.contact.len() != b)
        {
            return Err(bad(
                "force",
                format!(
                    "F/T input for {} samples, the batch has {b}",
                    w.contact.len()
                ),
            ));
        }
        Ok(())
    }

    fn prompt(&self) -> usize {
        self.tokens.len() / self.batch().max(1)
    }
}

/// The prefix of a batch: its tokens and which are real.
pub struct PiPrefix {
    /// `(batch, len, width)`.
    pub tokens: Tensor<3>,
    /// `batch * len`, sample-major.
    pub pad: Vec<bool>,
}

/// What every Euler step attends: the prefix's keys and values per layer, and the force
/// method's (time-independent) part.
pub struct PiCache {
    /// One per layer, `(batch, heads, prefix, head_dim)`.
    pub layers: Vec<LayerKv>,
    /// `batch * prefix`: which prefix positions are real.
    pub pad: Vec<bool>,
    /// The force tokens' keys and gated values per layer (none without them).
    pub extras: Vec<LayerKv>,
    /// FACT's delta-gamma `(batch, expert width)`.
    pub delta_gamma: Option<Tensor<2>>,
    /// ForceVLA's offset before the action projection `(batch, chunk, expert width)`.
    pub offset: Option<Tensor<3>>,
    /// What every step's suffix (pi0's state token, the actions) attends, and its rotary
    /// positions: the same at each step, so built once here.
    step_bias: Tensor<4>,
    step_rope: Rope,
}

/// pi0.5 or pi0 (LeRobot's parameter layout in [`super::load`]).
#[derive(Module, Debug)]
pub struct PiModel {
    /// SigLIP.
    pub vision: Siglip,
    /// SigLIP width to Gemma width, with bias (PaliGemma's multi-modal projector).
    pub projector: Linear,
    /// `(vocab, width)`, Gemma's token embedding.
    pub embed: Param<Tensor<2>>,
    /// PaliGemma's Gemma layers.
    pub backbone: Vec<BackboneLayer>,
    /// The action expert's layers (adaptive norms in pi0.5, plain in pi0).
    pub expert: Vec<ExpertLayer>,
    /// The expert's final norm.
    pub expert_norm: ExpertNorm,
    /// Noisy action to expert width.
    pub action_in: Linear,
    /// Expert width to action (velocity).
    pub action_out: Linear,
    /// pi0.5's time MLP (`time_mlp_in`, width to width) or pi0's action-time MLP
    /// (`action_time_mlp_in`, `[action, time]` to width): first layer.
    pub time_in: Linear,
    /// Its second.
    pub time_out: Linear,
    /// pi0's state to a suffix token.
    pub state_proj: Option<Linear>,
    /// A force method on top ([`PiModel::with_force`]).
    pub force: Option<ForceModule>,
}

/// The suffix of one flow time: its tokens (pi0's state token first), and the adaptive
/// norms' condition (pi0.5).
struct Suffix {
    tokens: Tensor<3>,
    cond: Option<Tensor<2>>,
    /// Tokens before the actions (pi0's state: 1).
    lead: usize,
}

/// PaliGemma's stream `x` through layer `bl`: Gemma's plain norms, rotary positions.
fn prefix_stream<'a>(
    bl: &BackboneLayer,
    x: Tensor<3>,
    weights: &'a LayerWeights,
    rope: &'a Rope,
) -> Stream<'a> {
    Stream {
        x,
        weights,
        pre: RowModulation::all(bl.pre_norm.modulation(None)),
        post: RowModulation::all(bl.post_norm.modulation(None)),
        rope: Some(rope),
    }
}

/// Per sample, each position's index among the real positions before it (`cumsum(pad) - 1`,
/// openpi's position ids).
fn positions(pad: &[bool], batch: usize) -> Vec<i64> {
    let len = pad.len() / batch;
    let mut out = Vec::with_capacity(pad.len());
    for row in pad.chunks(len) {
        let mut n = 0i64;
        for &p in row {
            n += i64::from(p);
            out.push(n - 1);
        }
    }
    out
}

/// Positions of the suffix after a prefix with real-token flags `prefix_pad`: the force
/// tokens at the prefix's end, `n, n + 1, ...` (`n` real prefix tokens), and the state and
/// action tokens at `n, n + 1, ...` too, exactly where the model without force tokens has
/// them (the force tokens' keys are read only through their own attention).
fn suffix_positions(prefix_pad: &[bool], batch: usize, extra: usize, rest: usize) -> Vec<i64> {
    let lp = prefix_pad.len() / batch;
    let mut out = Vec::with_capacity(batch * (extra + rest));
    for row in prefix_pad.chunks(lp) {
        let n = row.iter().filter(|&&p| p).count() as i64;
        out.extend((0..extra as i64).map(|j| n + j));
        out.extend((0..rest as i64).map(|i| n + i));
    }
    out
}

impl PiModel {
    /// Image tokens of one camera, `(batch, tokens, width)`: SigLIP then the projector.
    pub fn image_tokens(&self, c: &PiConfig, image: Tensor<4>, fused: bool) -> Tensor<3> {
        self.projector
            .forward(self.vision.forward(&c.vision, image, fused))
    }

    /// Images then prompt tokens (embedded and scaled by sqrt(width), as Gemma does).
    pub fn embed_prefix(&self, c: &PiConfig, input: &PiInput, fused: bool) -> PiPrefix {
        let b = input.batch();
        let n_img = c.vision.tokens();
        let lt = input.prompt();
        let mut parts = Vec::with_capacity(input.images.len() + 1);
        for img in &input.images {
            parts.push(self.image_tokens(c, img.clone(), fused));
        }
        let device = self.embed.device();
        let ids: Tensor<2, Int> =
            Tensor::from_data(TensorData::new(input.tokens.clone(), [b, lt]), &device);
        let scale = (c.backbone.width as f64).sqrt() as f32;
        parts.push(embedding(self.embed.val(), ids).mul_scalar(scale));
        let tokens = Tensor::cat(parts, 1);
        let len = input.images.len() * n_img + lt;
        let mut pad = Vec::with_capacity(b * len);
        for s in 0..b {
            for m in &input.image_masks {
                pad.extend(std::iter::repeat_n(m[s], n_img));
            }
            pad.extend_from_slice(&input.token_mask[s * lt..(s + 1) * lt]);
        }
        PiPrefix { tokens, pad }
    }

    /// The sin-cos embedding of flow times `tau`, `(batch, expert width)`.
    fn time_embedding(&self, c: &PiConfig, tau: &[f32]) -> Tensor<2> {
        sincos_embedding(
            tau,
            c.expert.width,
            c.periods.0,
            c.periods.1,
            &self.embed.device(),
        )
    }

    /// The suffix for noisy actions `x_t` at flow times `tau`: pi0.5's action tokens and
    /// time condition `silu(out(silu(in(emb))))`; pi0's state token, then
    /// `out(silu(in([action, emb])))` per action.
    fn suffix(
        &self,
        c: &PiConfig,
        state: Option<&Tensor<2>>,
        x_t: Tensor<3>,
        tau: &[f32],
    ) -> Result<Suffix, PolicyError> {
        let e = self.time_embedding(c, tau);
        let a = self.action_in.forward(x_t);
        match (c.variant, &self.state_proj, state) {
            (PiVariant::Pi05, _, _) => Ok(Suffix {
                tokens: a,
                cond: Some(silu(self.time_out.forward(silu(self.time_in.forward(e))))),
                lead: 0,
            }),
            (PiVariant::Pi0, Some(proj), Some(state)) => {
                let [b, h, d] = a.dims();
                let e: Tensor<3> = e.reshape([b, 1, d]).expand([b, h, d]);
                let mixed = self
                    .time_out
                    .forward(silu(self.time_in.forward(Tensor::cat(vec![a, e], 2))));
                let st: Tensor<3> = proj.forward(state.clone()).reshape([b, 1, d]);
                Ok(Suffix {
                    tokens: Tensor::cat(vec![st, mixed], 1),
                    cond: None,
                    lead: 1,
                })
            }
            (PiVariant::Pi0, _, _) => Err(PolicyError::Observation {
                field: "state".into(),
                message: "pi0 takes the state as a suffix token: none was given".into(),
            }),
        }
    }

    /// The force method's conditioning of a batch (none without a method or an F/T input).
    pub fn conditioning(
        &self,
        c: &PiConfig,
        input: &PiInput,
        prefix_len: usize,
    ) -> ForceConditioning {
        match (&self.force, &input.force) {
            (Some(f), Some(w)) => f.encoder().encode(&force_dims(c, prefix_len), w),
            _ => ForceConditioning::default(),
        }
    }

    /// Each expert layer's two norms over a suffix whose first `n_ctx` rows are
    /// time-independent context (the force tokens: the adaptive norm's bias alone, so the
    /// sampler can cache them), FACT's delta-gamma added to every scale.
    fn expert_norms(
        layer: &ExpertLayer,
        cond: Option<&Tensor<2>>,
        dg: Option<&Tensor<2>>,
        n_ctx: usize,
    ) -> (RowModulation, RowModulation) {
        let rows = |n: &ExpertNorm| {
            let rest = n.modulation(cond, dg);
            if n_ctx == 0 {
                RowModulation::all(rest)
            } else {
                RowModulation {
                    lead: Some((n_ctx, n.modulation(None, dg))),
                    rest,
                }
            }
        };
        (rows(&layer.pre_norm), rows(&layer.post_norm))
    }

    /// The expert's output for the suffix `s`: its last `h` rows (the actions) through the
    /// final norm (delta-gamma added to its scale), ForceVLA's offset added, and the action
    /// projection.
    fn head(
        &self,
        s: Tensor<3>,
        h: usize,
        cond: Option<&Tensor<2>>,
        dg: Option<&Tensor<2>>,
        offset: Option<&Tensor<3>>,
    ) -> Tensor<3> {
        let n = s.dims()[1];
        let s = if n == h { s } else { s.narrow(1, n - h, h) };
        let (y, _) = self.expert_norm.modulation(cond, dg).apply(s);
        match offset {
            Some(o) => self.action_out.forward(y + o.clone()),
            None => self.action_out.forward(y),
        }
    }

    /// Whether the force method reads PaliGemma's last hidden states (ForceVLA), so that the
    /// last layer's prefix runs in full.
    fn reads_prefix_output(&self) -> bool {
        matches!(self.force, Some(ForceModule::ForceVla(_)))
    }

    /// ForceVLA's offset `(batch, chunk, expert width)` from the prefix's last hidden states.
    fn action_offset(&self, c: &PiConfig, input: &PiInput, prefix: Tensor<3>) -> Option<Tensor<3>> {
        let lp = prefix.dims()[1];
        match (&self.force, &input.force) {
            (Some(f), Some(w)) => f.encoder().action_offset(&force_dims(c, lp), prefix, w),
            _ => None,
        }
    }

    /// The velocity `(batch, chunk, action_dim)` and the per-element flow loss
    /// `(u - v)^2`, `u = noise - actions`, at `x_tau = tau noise + (1 - tau) actions`; prefix,
    /// force tokens and the suffix in one pass (training).
    pub fn loss(
        &self,
        c: &PiConfig,
        input: &PiInput,
        actions: Tensor<3>,
        noise: Tensor<3>,
        tau: &[f32],
    ) -> Result<(Tensor<3>, Tensor<3>), PolicyError> {
        input.validate(c)?;
        let device = self.embed.device();
        let [b, h, _] = actions.dims();
        check_chunk(c, b, &actions.dims(), "actions")?;
        check_chunk(c, b, &noise.dims(), "noise")?;
        if tau.len() != b {
            return Err(PolicyError::Observation {
                field: "tau".into(),
                message: format!("{} flow times for {b} samples", tau.len()),
            });
        }
        let t: Tensor<3> =
            Tensor::<1>::from_data(TensorData::new(tau.to_vec(), [b]), &device).reshape([b, 1, 1]);
        let x_t = noise.clone() * t.clone() + actions.clone() * t.neg().add_scalar(1.0);
        let u = noise - actions;
        let prefix = self.embed_prefix(c, input, false);
        let lp = prefix.pad.len() / b;
        let force = self.conditioning(c, input, lp);
        let dg = force.delta_gamma.as_ref();
        let extra = force.extra_len();
        let suffix = self.suffix(c, input.state.as_ref(), x_t, tau)?;
        let cond = suffix.cond;
        let rest = suffix.lead + h;
        let mut s = match &force.extra_tokens {
            Some(x) => Tensor::cat(vec![x.clone(), suffix.tokens], 1),
            None => suffix.tokens,
        };
        let mut p = prefix.tokens;
        let n = lp + extra + rest;
        let bias = Blocks::new(b, &prefix.pad, &suffix_blocks(extra, suffix.lead, h)).bias(
            0..n,
            &(0..n).collect::<Vec<_>>(),
            &device,
        );
        let a = &c.attention;
        let rope_p = Rope::new(
            &positions(&prefix.pad, b),
            b,
            a.head_dim,
            c.rope_theta,
            &device,
        );
        let rope_s = Rope::new(
            &suffix_positions(&prefix.pad, b, extra, rest),
            b,
            a.head_dim,
            c.rope_theta,
            &device,
        );
        let groups = [AttnGroup::all(n, n, &bias)];
        let layers = self.backbone.len();
        for (l, (bl, el)) in self.backbone.iter().zip(&self.expert).enumerate() {
            let wp = LayerWeights::new(&bl.attn, &bl.mlp);
            let ws = LayerWeights::new(&el.attn, &el.mlp);
            let (pre, post) = Self::expert_norms(el, cond.as_ref(), dg, extra);
            let out = joint_layer(
                a,
                LayerCall {
                    prefix: Some(prefix_stream(bl, p.clone(), &wp, &rope_p)),
                    suffix: Some(Stream {
                        x: s,
                        weights: &ws,
                        pre,
                        post,
                        rope: Some(&rope_s),
                    }),
                    past: None,
                    groups: &groups,
                    extras: Extras::Leading {
                        n: extra,
                        gates: force.layer_gates(l),
                    },
                    actions: h,
                    prefix_out: l + 1 < layers || self.reads_prefix_output(),
                    fused: false,
                },
            );
            s = out.suffix.expect("the suffix was carried");
            if let Some(next) = out.prefix {
                p = next;
            }
        }
        let offset = self.action_offset(c, input, p);
        let v = self.head(s, h, cond.as_ref(), dg, offset.as_ref());
        let err = u - v.clone();
        Ok((v, err.clone() * err))
    }

    /// The cache pass: every layer's keys and values of the prefix (rotated to their
    /// positions), and of the force tokens (their values gated), what the Euler steps attend;
    /// the force tokens see the prefix and each other, as in training.
    pub fn prefix_cache(&self, c: &PiConfig, input: &PiInput) -> Result<PiCache, PolicyError> {
        input.validate(c)?;
        let device = self.embed.device();
        let b = input.batch();
        let prefix = self.embed_prefix(c, input, true);
        let lp = prefix.pad.len() / b;
        let force = self.conditioning(c, input, lp);
        let dg = force.delta_gamma.clone();
        let extra = force.extra_len();
        let a = &c.attention;
        // The prefix over itself; the force tokens over the prefix and themselves.
        let keys: Vec<usize> = (0..lp + extra).collect();
        let blocks = Blocks::new(b, &prefix.pad, &vec![EXTRA; extra]);
        let bias_p = blocks.bias(0..lp, &keys[..lp], &device);
        let bias_e = blocks.bias(lp..lp + extra, &keys, &device);
        let rope_p = Rope::new(
            &positions(&prefix.pad, b),
            b,
            a.head_dim,
            c.rope_theta,
            &device,
        );
        let rope_e = Rope::new(
            &suffix_positions(&prefix.pad, b, extra, 0),
            b,
            a.head_dim,
            c.rope_theta,
            &device,
        );
        let mut groups = vec![AttnGroup {
            queries: 0..lp,
            keys: vec![(0, lp)],
            bias: &bias_p,
        }];
        if extra > 0 {
            groups.push(AttnGroup {
                queries: lp..lp + extra,
                keys: vec![(0, lp + extra)],
                bias: &bias_e,
            });
        }
        let mut p = prefix.tokens;
        let mut e = force.extra_tokens.clone();
        let mut layers = Vec::with_capacity(self.backbone.len());
        let mut extras = Vec::new();
        let n = self.backbone.len();
        for (l, (bl, el)) in self.backbone.iter().zip(&self.expert).enumerate() {
            let wp = LayerWeights::new(&bl.attn, &bl.mlp);
            let we = LayerWeights::new(&el.attn, &el.mlp);
            let (pre, post) = Self::expert_norms(el, None, dg.as_ref(), 0);
            let out = joint_layer(
                a,
                LayerCall {
                    prefix: Some(prefix_stream(bl, p.clone(), &wp, &rope_p)),
                    suffix: e.take().map(|x| Stream {
                        x,
                        weights: &we,
                        pre,
                        post,
                        rope: Some(&rope_e),
                    }),
                    past: None,
                    groups: &groups,
                    extras: Extras::Leading {
                        n: extra,
                        gates: force.layer_gates(l),
                    },
                    actions: 0,
                    prefix_out: l + 1 < n || self.reads_prefix_output(),
                    fused: true,
                },
            );
            e = out.suffix;
            if let Some(x) = out.extras {
                extras.push(x);
            }
            let LayerKv { k, v } = out.kv;
            layers.push(if extra > 0 {
                LayerKv {
                    k: k.narrow(2, 0, lp),
                    v: v.narrow(2, 0, lp),
                }
            } else {
                LayerKv { k, v }
            });
            if let Some(next) = out.prefix {
                p = next;
            }
        }
        let offset = self.action_offset(c, input, p);
        // Every step's suffix: pi0's state token and the actions, over the prefix and itself.
        let lead = usize::from(c.variant == PiVariant::Pi0);
        let ls = lead + c.chunk;
        let step_keys: Vec<usize> = (0..lp + ls).collect();
        let step_bias = Blocks::new(b, &prefix.pad, &suffix_blocks(0, lead, c.chunk)).bias(
            lp..lp + ls,
            &step_keys,
            &device,
        );
        let step_rope = Rope::new(
            &suffix_positions(&prefix.pad, b, 0, ls),
            b,
            a.head_dim,
            c.rope_theta,
            &device,
        );
        Ok(PiCache {
            layers,
            pad: prefix.pad,
            extras,
            delta_gamma: dg,
            offset,
            step_bias,
            step_rope,
        })
    }

    /// The velocity `(batch, chunk, action_dim)` at `x_t` and flow time `tau` (one per
    /// sample), the suffix attending the cached prefix (and the cached force tokens through
    /// their gated attention).
    pub fn velocity(
        &self,
        c: &PiConfig,
        cache: &PiCache,
        state: Option<&Tensor<2>>,
        x_t: Tensor<3>,
        tau: &[f32],
    ) -> Result<Tensor<3>, PolicyError> {
        let [b, h, _] = x_t.dims();
        check_chunk(c, b, &x_t.dims(), "x_t")?;
        if b != cache.step_bias.dims()[0] || tau.len() != b {
            return Err(PolicyError::Observation {
                field: "x_t".into(),
                message: format!(
                    "{b} samples and {} flow times against a cache of {} samples",
                    tau.len(),
                    cache.step_bias.dims()[0]
                ),
            });
        }
        let lp = cache.pad.len() / b;
        let suffix = self.suffix(c, state, x_t, tau)?;
        let ls = suffix.lead + h;
        let a = &c.attention;
        let groups = [AttnGroup::all(ls, lp + ls, &cache.step_bias)];
        let cond = suffix.cond;
        let dg = cache.delta_gamma.as_ref();
        let mut s = suffix.tokens;
        for (l, (el, kv)) in self.expert.iter().zip(&cache.layers).enumerate() {
            let w = LayerWeights::new(&el.attn, &el.mlp);
            let (pre, post) = Self::expert_norms(el, cond.as_ref(), dg, 0);
            let out = joint_layer(
                a,
                LayerCall {
                    prefix: None,
                    suffix: Some(Stream {
                        x: s,
                        weights: &w,
                        pre,
                        post,
                        rope: Some(&cache.step_rope),
                    }),
                    past: Some(kv),
                    groups: &groups,
                    extras: cache.extras.get(l).map_or(Extras::None, Extras::Cached),
                    actions: h,
                    prefix_out: false,
                    fused: true,
                },
            );
            s = out.suffix.expect("the suffix was carried");
        }
        Ok(self.head(s, h, cond.as_ref(), dg, cache.offset.as_ref()))
    }

    /// Actions `(batch, chunk, action_dim)` from `noise` by `c.steps` Euler steps from
    /// tau = 1 to 0, `x <- x + dt v` with `dt = -1 / steps`.
    pub fn sample(
        &self,
        c: &PiConfig,
        input: &PiInput,
        noise: Tensor<3>,
    ) -> Result<Tensor<3>, PolicyError> {
        let cache = self.prefix_cache(c, input)?;
        let b = noise.dims()[0];
        let dt = -1.0 / c.steps as f32;
        let mut x = noise;
        for t in step_times(c.steps) {
            let v = self.velocity(c, &cache, input.state.as_ref(), x.clone(), &vec![t; b])?;
            x = x + v.mul_scalar(dt);
        }
        Ok(x)
    }

    /// The same model with a force method on top (FACT, TA-VLA or ForceVLA), its modules
    /// drawn from `seed` and zero-initialised where they meet the model (FACT's W_gamma, the
    /// attention gates on the force tokens, ForceVLA's projection into the expert), so that
    /// the model samples exactly what it sampled without them. `prefix_len` is the prefix length the method is built for (images and prompt).
    pub fn with_force(
        mut self,
        c: &PiConfig,
        force: &ForceConfig,
        prefix_len: usize,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        let Some(spec) = force.method.spec() else {
            self.force = None;
            return Ok(self);
        };
        let dims = force_dims(c, prefix_len);
        spec.validate(&dims)
            .map_err(|(field, message)| PolicyError::Config {
                field: field.into(),
                message,
            })?;
        let mut init = Init::new(seed, &self.embed.device());
        self.force = ForceModule::new(&mut init, force, &dims);
        Ok(self)
    }
}

/// A chunk-shaped tensor `(batch, chunk, action_dim)` checked against the model.
fn check_chunk(c: &PiConfig, b: usize, dims: &[usize; 3], field: &str) -> Result<(), PolicyError> {
    if *dims != [b, c.chunk, c.action_dim] {
        return Err(PolicyError::Observation {
            field: field.into(),
            message: format!(
                "shape {dims:?}, the model takes {:?}",
                [b, c.chunk, c.action_dim]
            ),
        });
    }
    Ok(())
}

/// The sizes a force method is built against, for a prefix of `prefix_len` tokens.
pub fn force_dims(c: &PiConfig, prefix_len: usize) -> ForceDims {
    ForceDims {
        d_backbone: c.backbone.width,
        d_expert: c.expert.width,
        layers: c.attention.layers,
        heads: c.attention.heads,
        head_dim: c.attention.head_dim,
        horizon: c.chunk,
        action_dim: c.action_dim,
        prefix_len,
    }
}

impl PiModel {
    /// A model of sizes `c` with weights drawn from `seed` (PyTorch's default ranges; the
    /// norms at their identity, the adaptive norms' dense layers at zero as LeRobot
    /// initialises them): for timing and memory at the real shapes without a checkpoint.
    pub fn random(c: &PiConfig, seed: u64, device: &burn::tensor::Device) -> Self {
        use fact_nn::{AdaRmsNorm, GatedMlp, LayerNorm, RmsNorm};

        use super::siglip::SiglipLayer;
        use crate::layer::AttnWeights;
        let mut init = Init::new(seed, device);
        let v = c.vision;
        let layers = (0..v.layers)
            .map(|_| SiglipLayer {
                norm1: LayerNorm::new(&mut init, v.width),
                q: Linear::new(&mut init, v.width, v.width, true),
                k: Linear::new(&mut init, v.width, v.width, true),
                v: Linear::new(&mut init, v.width, v.width, true),
                o: Linear::new(&mut init, v.width, v.width, true),
                norm2: LayerNorm::new(&mut init, v.width),
                fc1: Linear::new(&mut init, v.width, v.mlp, true),
                fc2: Linear::new(&mut init, v.mlp, v.width, true),
            })
            .collect();
        let bound = 1.0 / ((3 * v.patch * v.patch) as f32).sqrt();
        let vision = Siglip {
            patch_weight: init.uniform([v.width, 3, v.patch, v.patch], bound),
            patch_bias: init.uniform([v.width], bound),
            position: init.normal([v.tokens(), v.width], 0.02),
            layers,
            post_norm: LayerNorm::new(&mut init, v.width),
        };
        let a = &c.attention;
        let attn = |init: &mut Init, d: usize| AttnWeights::new(init, d, a);
        let (w, ew) = (c.backbone.width, c.expert.width);
        let norm = |init: &mut Init| match c.variant {
            PiVariant::Pi05 => ExpertNorm::Ada(AdaRmsNorm::new(init, ew, ew)),
            PiVariant::Pi0 => ExpertNorm::Plain(RmsNorm::new(init, ew)),
        };
        let backbone = (0..a.layers)
            .map(|_| BackboneLayer {
                pre_norm: RmsNorm::new(&mut init, w),
                attn: attn(&mut init, w),
                post_norm: RmsNorm::new(&mut init, w),
                mlp: GatedMlp::new(&mut init, w, c.backbone.mlp),
            })
            .collect();
        let expert = (0..a.layers)
            .map(|_| ExpertLayer {
                pre_norm: norm(&mut init),
                attn: attn(&mut init, ew),
                post_norm: norm(&mut init),
                mlp: GatedMlp::new(&mut init, ew, c.expert.mlp),
            })
            .collect();
        let time_in = match c.variant {
            PiVariant::Pi05 => ew,
            PiVariant::Pi0 => 2 * ew,
        };
        Self {
            projector: Linear::new(&mut init, v.width, w, true),
            embed: init.normal([c.vocab, w], 0.02),
            vision,
            backbone,
            expert,
            expert_norm: norm(&mut init),
            action_in: Linear::new(&mut init, c.action_dim, ew, true),
            action_out: Linear::new(&mut init, ew, c.action_dim, true),
            time_in: Linear::new(&mut init, time_in, ew, true),
            time_out: Linear::new(&mut init, ew, ew, true),
            state_proj: c.state_dim.map(|sd| Linear::new(&mut init, sd, ew, true)),
            force: None,
        }
    }
}
