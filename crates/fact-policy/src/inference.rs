//! The sampler's fast path. Weights are rearranged once per loaded policy so that each Euler
//! step issues few, larger operations: query, key and value projections in one matmul, the
//! MLP's gate and up projections in one matmul, and the modulation of every adaptive expert
//! norm (all layers, pre-attention, pre-MLP and final) in one matmul of the time condition.
//! On burn's eager CPU backend each operation costs a few microseconds whatever its size, so
//! at the small preset's widths the operation count, not the arithmetic, bounds latency.
//!
//! The training path (`PolicyModel::forward`) keeps the plain weights; the cache-equivalence
//! test checks that both give the same actions.

use burn::tensor::Tensor;
use burn::tensor::module::linear;
use fact_nn::{
    GatedMlp, KvCache, LayerKv, fused_sdpa, gelu_tanh, merge_heads, repeat_kv, rms_normalize,
    split_heads,
};

use crate::backbone::AttnWeights;
use crate::config::PolicyConfig;
use crate::expert::{ExpertNorm, gated_residual};
use crate::force::ForceConditioning;
use crate::model::{PolicyInput, PolicyModel};

/// What the sampler keeps per observation: the keys and values of prefix and pi0's state
/// token, those of the extra (force) tokens, and the force conditioning.
#[derive(Debug, Clone)]
pub struct SampleCache {
    /// Prefix (and pi0 state) keys and values per layer.
    pub kv: KvCache,
    /// Extra tokens' keys and values per layer (empty without extras).
    pub extra: Vec<LayerKv>,
    /// The batch's force conditioning.
    pub force: ForceConditioning,
    /// ForceVLA's offset to the expert output before the action head, `(batch, horizon, d)`.
    pub offset: Option<Tensor<3>>,
    /// FACT's delta-gamma laid into the scale slots of the fused modulation, `(batch, 1, 3 d
    /// n)`: added to each step's modulation in one operation instead of once per norm. Only
    /// when every expert norm is adaptive.
    pub dg_modulation: Option<Tensor<3>>,
}

/// One layer's fused projections.
#[derive(Debug, Clone)]
struct FusedLayer {
    /// `(d, (heads + 2 kv_heads) head_dim)`: `[q | k | v]`.
    qkv: Tensor<2>,
    /// `(d, 2 hidden)`: `[gate | up]`.
    gate_up: Tensor<2>,
}

impl FusedLayer {
    /// The layer's projections fused, each with its LoRA adapter when one is unmerged (the
    /// others, `o` and `down`, run through their own LoRA-aware `forward`).
    fn new(attn: &AttnWeights, mlp: &GatedMlp) -> Self {
        Self {
            qkv: Tensor::cat(
                vec![
                    attn.q.effective_weight(),
                    attn.k.effective_weight(),
                    attn.v.effective_weight(),
                ],
                1,
            ),
            gate_up: Tensor::cat(
                vec![mlp.gate.effective_weight(), mlp.up.effective_weight()],
                1,
            ),
        }
    }

    fn qkv(&self, x: Tensor<3>, c: &PolicyConfig) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let (hq, hk) = (c.heads * c.head_dim, c.kv_heads * c.head_dim);
        let y = linear(x, self.qkv.clone(), None);
        let q = split_heads(y.clone().narrow(2, 0, hq), c.heads, c.head_dim);
        let k = repeat_kv(
            split_heads(y.clone().narrow(2, hq, hk), c.kv_heads, c.head_dim),
            c.heads,
        );
        let v = repeat_kv(
            split_heads(y.narrow(2, hq + hk, hk), c.kv_heads, c.head_dim),
            c.heads,
        );
        (q, k, v)
    }

    fn mlp(&self, mlp: &GatedMlp, x: Tensor<3>) -> Tensor<3> {
        let gu = linear(x, self.gate_up.clone(), None);
        let m = gu.dims()[2] / 2;
        mlp.down
            .forward(gelu_tanh(gu.clone().narrow(2, 0, m)) * gu.narrow(2, m, m))
    }
}

/// How an expert norm gets its scale and shift in a step.
#[derive(Debug, Clone)]
enum NormPlan {
    /// Adaptive: slot `index` of the fused modulation.
    Ada(usize),
    /// Plain: `1 + w`, `(1, 1, d)`.
    Plain(Box<Tensor<3>>),
}

/// Weights rearranged for sampling; build once per model with [`InferenceWeights::new`].
#[derive(Debug, Clone)]
pub struct InferenceWeights {
    backbone: Vec<FusedLayer>,
    expert: Vec<FusedLayer>,
    /// Per expert layer: pre-attention and pre-MLP norm plans; then the final norm's.
    norms: Vec<(NormPlan, NormPlan)>,
    final_norm: NormPlan,
    /// `(d, 3 d n)` and `(3 d n)` over the `n` adaptive norms in order (layer pre, layer post,
    /// ..., final), the scale parts of the bias shifted by 1.
    modulation: Option<(Tensor<2>, Tensor<1>)>,
    /// The modulation of every norm at each of the sampler's flow times (they are the same for
    /// every call: 1, 1 - 1/N, ...), `(1, 1, 3 d n)` each; only for adaptive variants.
    per_step: Vec<(f32, Tensor<3>)>,
}

impl InferenceWeights {
    /// Rearrange `model`'s weights (a copy: later changes to the model are not seen).
    pub fn new(model: &PolicyModel) -> Self {
        let backbone = model
            .backbone
            .layers
            .iter()
            .map(|l| FusedLayer::new(&l.attn, &l.mlp))
            .collect();
        let expert = model
            .expert
            .layers
            .iter()
            .map(|l| FusedLayer::new(&l.attn, &l.mlp))
            .collect();
        let d = model.config.d_expert;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        let mut plan = |n: &ExpertNorm| -> NormPlan {
            match (&n.ada, &n.plain) {
                (Some(ada), _) => {
                    weights.push(ada.modulation.weight.val());
                    let b = match &ada.modulation.bias {
                        Some(b) => b.val(),
                        None => Tensor::zeros([3 * d], &ada.modulation.weight.device()),
                    };
                    let one = Tensor::<1>::ones([d], &b.device());
                    let zeros = Tensor::<1>::zeros([2 * d], &b.device());
                    biases.push(b + Tensor::cat(vec![one, zeros], 0));
                    NormPlan::Ada(weights.len() - 1)
                }
                (_, Some(plain)) => NormPlan::Plain(Box::new(
                    plain.weight.val().add_scalar(1.0).reshape([1, 1, d]),
                )),
                _ => unreachable!("expert norm without weights"),
            }
        };
        let norms: Vec<(NormPlan, NormPlan)> = model
            .expert
            .layers
            .iter()
            .map(|l| (plan(&l.pre_norm), plan(&l.post_norm)))
            .collect();
        let final_norm = plan(&model.expert.final_norm);
        let modulation =
            (!weights.is_empty()).then(|| (Tensor::cat(weights, 1), Tensor::cat(biases, 0)));
        let c = &model.config;
        let per_step = match &modulation {
            Some((wm, bm)) if c.variant.adarms() => step_times(c.sample_steps)
                .into_iter()
                .map(|tau| {
                    let device = wm.device();
                    let cond = model.expert.time_condition(c, &[tau], &device);
                    let n = bm.dims()[0];
                    (
                        tau,
                        linear(cond, wm.clone(), Some(bm.clone())).reshape([1, 1, n]),
                    )
                })
                .collect(),
            _ => Vec::new(),
        };
        Self {
            backbone,
            expert,
            norms,
            final_norm,
            modulation,
            per_step,
        }
    }
}

/// A contiguous copy of `x` (once per call, for tensors every Euler step reads).
fn contiguous(x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    Tensor::from_data(x.into_data(), &device)
}

impl InferenceWeights {
    /// Whether every expert norm takes its scale from the fused modulation.
    fn all_adaptive(&self) -> bool {
        let ada = |p: &NormPlan| matches!(p, NormPlan::Ada(_));
        ada(&self.final_norm) && self.norms.iter().all(|(a, b)| ada(a) && ada(b))
    }
}

/// Apply a norm plan: `y = rms(x) * scale + shift`, gate for the residual.
fn apply(
    plan: &NormPlan,
    x: Tensor<3>,
    m: Option<&Tensor<3>>,
    d: usize,
    delta_gamma: Option<&Tensor<3>>,
) -> (Tensor<3>, Option<Tensor<3>>) {
    let (scale, shift, gate) = match plan {
        NormPlan::Ada(i) => {
            let m = m.expect("adaptive norms need the modulation");
            let base = 3 * d * i;
            (
                m.clone().narrow(2, base, d),
                Some(m.clone().narrow(2, base + d, d)),
                Some(m.clone().narrow(2, base + 2 * d, d)),
            )
        }
        NormPlan::Plain(s) => ((**s).clone(), None, None),
    };
    let scale = match delta_gamma {
        Some(dg) => scale + dg.clone(),
        None => scale,
    };
    let y = rms_normalize(x) * scale;
    (
        match shift {
            Some(s) => y + s,
            None => y,
        },
        gate,
    )
}

impl PolicyModel {
    /// Run everything that does not depend on the flow time once: the force encoder, the
    /// prefix through the backbone layers and the context tokens (extras, pi0's state) through
    /// the expert layers, keeping every layer's keys and values.
    pub fn prefix_cache(&self, w: &InferenceWeights, input: &PolicyInput) -> SampleCache {
        let c = &self.config;
        let device = input.state.device();
        let force = self.conditioning(input);
        let extra = force.extra_len();
        let n_ctx = self.context_len(&force);
        let lp = c.prefix_len();
        let dg = force.delta_gamma.as_ref();
        let biases = self.cache_biases(input, &force, &device);
        let mut p = self
            .backbone
            .embed(c, input.images.clone(), input.text.clone(), &input.state);
        let mut ctx = self
            .expert
            .embed_context(c, &input.state, force.extra_tokens.as_ref());
        let full_prefix = self.force.as_ref().is_some_and(|f| f.needs_prefix_output());
        let last = if full_prefix { c.layers } else { c.layers - 1 };
        let mut layers = Vec::with_capacity(c.layers);
        let mut extras = Vec::new();
        for (l, (bl, el)) in self
            .backbone
            .layers
            .iter()
            .zip(&self.expert.layers)
            .enumerate()
        {
            let hp = bl.pre_norm.forward(p.clone(), None);
            let (q, k, v) = w.backbone[l].qkv(hp, c);
            let (k_main, v_main) = match ctx.take() {
                Some(s) => {
                    let (hs, gate_a) = el.pre_norm.forward_context(s.clone(), dg);
                    let (qc, kc, vc) = w.expert[l].qkv(hs, c);
                    // Extras and pi0's state token attend separately: each sees the prefix
                    // and its own group only.
                    let group = |start: usize, len: usize, bias: &Tensor<4>| {
                        let k_all =
                            Tensor::cat(vec![k.clone(), kc.clone().narrow(2, start, len)], 2);
                        let v_all =
                            Tensor::cat(vec![v.clone(), vc.clone().narrow(2, start, len)], 2);
                        fused_sdpa(qc.clone().narrow(2, start, len), k_all, v_all, Some(bias))
                    };
                    let mut parts = Vec::new();
                    if let Some(bx) = &biases.extras {
                        parts.push(group(0, extra, bx));
                    }
                    if let Some(bs) = &biases.state {
                        parts.push(group(extra, n_ctx - extra, bs));
                    }
                    let att = merge_heads(Tensor::cat(parts, 2));
                    let s = gated_residual(s, el.attn.o.forward(att), gate_a);
                    let (hs, gate_m) = el.post_norm.forward_context(s.clone(), dg);
                    ctx = Some(gated_residual(s, w.expert[l].mlp(&el.mlp, hs), gate_m));
                    if extra > 0 {
                        // The gate scales the merged attention output per feature, which is
                        // the same as scaling each head's values: done once here instead of
                        // at every Euler step.
                        let v_extra = vc.clone().narrow(2, 0, extra);
                        let v_extra = match &force.extra_gates {
                            Some(g) => {
                                let gb = g.dims()[0];
                                v_extra
                                    * g.clone()
                                        .narrow(1, l, 1)
                                        .reshape([gb, c.heads, 1, c.head_dim])
                            }
                            None => v_extra,
                        };
                        // Stored contiguous: the attention kernel would otherwise copy these
                        // strided views at every Euler step.
                        extras.push(LayerKv {
                            k: contiguous(kc.clone().narrow(2, 0, extra)),
                            v: contiguous(v_extra),
                        });
                    }
                    if n_ctx > extra {
                        (
                            Tensor::cat(vec![k.clone(), kc.narrow(2, extra, n_ctx - extra)], 2),
                            Tensor::cat(vec![v.clone(), vc.narrow(2, extra, n_ctx - extra)], 2),
                        )
                    } else {
                        (k.clone(), v.clone())
                    }
                }
                None => (k.clone(), v.clone()),
            };
            layers.push(LayerKv {
                k: k_main,
                v: v_main,
            });
            if l < last {
                let att = merge_heads(fused_sdpa(q, k, v, Some(&biases.prefix)));
                p = p + bl.attn.o.forward(att);
                p = p.clone() + w.backbone[l].mlp(&bl.mlp, bl.post_norm.forward(p, None));
            }
        }
        let dg_modulation = match (&force.delta_gamma, &w.modulation) {
            (Some(g), Some(_)) if w.all_adaptive() => {
                let b = g.dims()[0];
                let d = c.d_expert;
                let g = g.clone().reshape([b, 1, d]);
                let zeros = Tensor::<3>::zeros([b, 1, 2 * d], &device);
                let n = 2 * w.norms.len() + 1;
                let mut parts = Vec::with_capacity(2 * n);
                for _ in 0..n {
                    parts.push(g.clone());
                    parts.push(zeros.clone());
                }
                Some(Tensor::cat(parts, 2))
            }
            _ => None,
        };
        SampleCache {
            kv: KvCache {
                layers,
                len: lp + n_ctx - extra,
            },
            extra: extras,
            dg_modulation,
            force,
            offset: if full_prefix {
                self.action_offset(input, p)
            } else {
                None
            },
        }
    }

    /// The velocity field from a cache: only the action tokens run, with one matmul for
    /// every norm's modulation, one for q/k/v and one for gate/up per layer.
    pub fn forward_cached(
        &self,
        w: &InferenceWeights,
        input: &PolicyInput,
        cache: &SampleCache,
        bias: &Tensor<4>,
        noisy: Tensor<3>,
        tau: &[f32],
    ) -> Tensor<3> {
        let c = &self.config;
        let d = c.d_expert;
        let b = input.batch;
        // The force conditioning is the cache's (the encoder's, from the wrench), as in the
        // joint network: `input.force` only carries conditioning set by hand.
        let dg: Option<Tensor<3>> = match &cache.dg_modulation {
            Some(_) => None,
            None => cache
                .force
                .delta_gamma
                .as_ref()
                .map(|g| g.clone().reshape([b, 1, d])),
        };
        let same_tau = tau.iter().all(|t| t.to_bits() == tau[0].to_bits());
        let cached = w
            .per_step
            .iter()
            .find(|(t, _)| same_tau && t.to_bits() == tau[0].to_bits())
            .map(|(_, m)| m.clone());
        let (mut s, m) = match (cached, &w.modulation) {
            (Some(m), _) => (self.expert.action_tokens(noisy), Some(m)),
            (None, Some((wm, bm))) if c.variant.adarms() => {
                let cond = self.expert.time_condition(c, tau, &noisy.device());
                let n = bm.dims()[0];
                let m = linear(cond, wm.clone(), Some(bm.clone())).reshape([b, 1, n]);
                (self.expert.action_tokens(noisy), Some(m))
            }
            _ => (self.expert.embed_actions(c, noisy, tau).tokens, None),
        };
        let m = match (m, &cache.dg_modulation) {
            (Some(m), Some(g)) => Some(m + g.clone()),
            (m, _) => m,
        };
        for (l, (el, kv)) in self.expert.layers.iter().zip(&cache.kv.layers).enumerate() {
            let (pre, post) = &w.norms[l];
            let (hs, gate_a) = apply(pre, s.clone(), m.as_ref(), d, dg.as_ref());
            let (q, k, v) = w.expert[l].qkv(hs, c);
            let k = Tensor::cat(vec![kv.k.clone(), k], 2);
            let v = Tensor::cat(vec![kv.v.clone(), v], 2);
            let mut att = fused_sdpa(q.clone(), k, v, Some(bias));
            if let Some(x) = cache.extra.get(l) {
                // The extras' own softmax; their gates are already in their values.
                att = att + fused_sdpa(q, x.k.clone(), x.v.clone(), None);
            }
            let att = merge_heads(att);
            s = gated_residual(s, el.attn.o.forward(att), gate_a);
            let (hs, gate_m) = apply(post, s.clone(), m.as_ref(), d, dg.as_ref());
            s = gated_residual(s, w.expert[l].mlp(&el.mlp, hs), gate_m);
        }
        let (y, _) = apply(&w.final_norm, s, m.as_ref(), d, dg.as_ref());
        match &cache.offset {
            Some(o) => self.expert.action_out.forward(y + o.clone()),
            None => self.expert.action_out.forward(y),
        }
    }
}

/// The flow times at which an `steps`-step Euler sampler evaluates the velocity:
/// `1 + i dt` with `dt = -1/steps`, i = 0..steps (computed in f32 exactly as the sampler does).
pub fn step_times(steps: usize) -> Vec<f32> {
    let dt = -1.0 / steps as f32;
    (0..steps).map(|i| 1.0 + i as f32 * dt).collect()
}
