//! The sampler's fast path: the cache pass and the Euler steps, both calls of the one joint
//! layer ([`crate::layer::joint_layer`]). The layer weights ([`LayerWeights`], query, key and
//! value in one matmul, gate and up in another) are built once per loaded policy instead of
//! per forward as in training, and the modulation of every adaptive expert norm (all layers,
//! pre-attention, pre-MLP and final) is one matmul of the time condition, precomputed for the
//! sampler's flow times. On burn's eager CPU backend each operation costs a few microseconds
//! whatever its size, so at the small preset's widths the operation count, not the
//! arithmetic, bounds latency. The cache-equivalence test checks that the cached and the
//! uncached (training) paths give the same actions.

use burn::tensor::Tensor;
use burn::tensor::module::linear;
use fact_nn::{KvCache, LayerKv, Modulation, RowModulation};

use crate::backbone::Prefix;
use crate::expert::ExpertNorm;
use crate::force::ForceConditioning;
use crate::input::PolicyInput;
use crate::layer::{AttnGroup, Extras, LayerCall, LayerWeights, Stream, joint_layer};
use crate::model::PolicyModel;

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
    /// The steps' attention bias: the action tokens over the cache and themselves, `(batch, 1,
    /// horizon, cache + horizon)`.
    pub actions_bias: Tensor<4>,
    /// FACT's delta-gamma laid into the scale slots of the fused modulation, `(batch, 1, 3 d
    /// n)`: added to each step's modulation in one operation instead of once per norm. Only
    /// when every expert norm is adaptive.
    pub dg_modulation: Option<Tensor<3>>,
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
    backbone: Vec<LayerWeights>,
    /// Per backbone layer: the pre-attention and pre-MLP norms (they take no condition).
    backbone_norms: Vec<(Modulation, Modulation)>,
    expert: Vec<LayerWeights>,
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
        let backbone = (0..model.config.attention.layers)
            .map(|l| model.backbone.layer_weights(l))
            .collect();
        let backbone_norms = (0..model.config.attention.layers)
            .map(|l| model.backbone.layer_norms(l))
            .collect();
        let expert = model
            .expert
            .layers
            .iter()
            .map(|l| LayerWeights::new(&l.attn, &l.mlp))
            .collect();
        let d = model.config.expert.width;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        let mut plan = |n: &ExpertNorm| -> NormPlan {
            match n {
                ExpertNorm::Ada(ada) => {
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
                ExpertNorm::Plain(plain) => NormPlan::Plain(Box::new(
                    plain.weight.val().add_scalar(1.0).reshape([1, 1, d]),
                )),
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
            backbone_norms,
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

/// A norm plan's modulation in one step: from slot `i` of the fused modulation `m`, or the
/// plain norm's scale; `delta_gamma` `(batch, 1, d)` added to the scale when it is not in `m`
/// already.
fn plan_modulation(
    plan: &NormPlan,
    m: Option<&Tensor<3>>,
    d: usize,
    delta_gamma: Option<&Tensor<3>>,
) -> Modulation {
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
    Modulation { scale, shift, gate }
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
        // The prefix over itself; the extras over the prefix and themselves; pi0's state
        // token over the prefix and itself.
        let mut groups = vec![AttnGroup {
            queries: 0..lp,
            keys: vec![(0, lp)],
            bias: &biases.prefix,
        }];
        if let Some(b) = &biases.extras {
            groups.push(AttnGroup {
                queries: lp..lp + extra,
                keys: vec![(0, lp), (lp, extra)],
                bias: b,
            });
        }
        if let Some(b) = &biases.state {
            groups.push(AttnGroup {
                queries: lp + extra..lp + n_ctx,
                keys: vec![(0, lp), (lp + extra, n_ctx - extra)],
                bias: b,
            });
        }
        let mut p = self.backbone.embed(c, input);
        let mut ctx = self
            .expert
            .embed_context(c, &input.state, force.extra_tokens.as_ref());
        let full_prefix = self.reads_prefix_output();
        let last = if full_prefix {
            c.attention.layers
        } else {
            c.attention.layers - 1
        };
        let mut layers = Vec::with_capacity(c.attention.layers);
        let mut extras = Vec::new();
        for (l, el) in self.expert.layers.iter().enumerate() {
            let (pre, post) = w.backbone_norms[l].clone();
            let out = joint_layer(
                &c.attention,
                LayerCall {
                    prefix: Some(Stream {
                        x: p.clone(),
                        weights: &w.backbone[l],
                        pre: RowModulation::all(pre),
                        post: RowModulation::all(post),
                        rope: None,
                    }),
                    suffix: ctx.take().map(|s| Stream {
                        x: s,
                        weights: &w.expert[l],
                        pre: el.pre_norm.rows(n_ctx, 0, None, dg),
                        post: el.post_norm.rows(n_ctx, 0, None, dg),
                        rope: None,
                    }),
                    past: None,
                    groups: &groups,
                    extras: Extras::Leading {
                        n: extra,
                        gates: force.layer_gates(l),
                    },
                    actions: 0,
                    prefix_out: l < last,
                    fused: true,
                },
            );
            ctx = out.suffix;
            if let Some(next) = out.prefix {
                p = next;
            }
            if let Some(x) = out.extras {
                // Stored contiguous: the attention kernel would otherwise copy these strided
                // views at every Euler step.
                extras.push(LayerKv {
                    k: contiguous(x.k),
                    v: contiguous(x.v),
                });
            }
            // What the steps attend in the main softmax: the prefix and pi0's state token
            // (the extras have their own).
            let LayerKv { k, v } = out.kv;
            layers.push(if extra > 0 {
                let rest = n_ctx - extra;
                let keep = |x: Tensor<4>| {
                    if rest > 0 {
                        Tensor::cat(
                            vec![x.clone().narrow(2, 0, lp), x.narrow(2, lp + extra, rest)],
                            2,
                        )
                    } else {
                        x.narrow(2, 0, lp)
                    }
                };
                LayerKv {
                    k: keep(k),
                    v: keep(v),
                }
            } else {
                LayerKv { k, v }
            });
        }
        let dg_modulation = match (&force.delta_gamma, &w.modulation) {
            (Some(g), Some(_)) if w.all_adaptive() => {
                let b = g.dims()[0];
                let d = c.expert.width;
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
            actions_bias: biases.actions,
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
        noisy: Tensor<3>,
        tau: &[f32],
    ) -> Tensor<3> {
        let c = &self.config;
        let d = c.expert.width;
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
        let hz = c.horizon;
        let everything = [AttnGroup::all(hz, cache.kv.len + hz, &cache.actions_bias)];
        for (l, kv) in cache.kv.layers.iter().enumerate() {
            let (pre, post) = &w.norms[l];
            let out = joint_layer(
                &c.attention,
                LayerCall {
                    prefix: None,
                    suffix: Some(Stream {
                        x: s,
                        weights: &w.expert[l],
                        pre: RowModulation::all(plan_modulation(pre, m.as_ref(), d, dg.as_ref())),
                        post: RowModulation::all(plan_modulation(post, m.as_ref(), d, dg.as_ref())),
                        rope: None,
                    }),
                    past: Some(kv),
                    groups: &everything,
                    // The extras' own softmax; their gates are already in their values.
                    extras: cache.extra.get(l).map_or(Extras::None, Extras::Cached),
                    actions: hz,
                    prefix_out: false,
                    fused: true,
                },
            );
            s = out.suffix.expect("the suffix was carried");
        }
        let final_norm = plan_modulation(&w.final_norm, m.as_ref(), d, dg.as_ref());
        self.expert
            .head_with(c, s, &final_norm, cache.offset.as_ref())
    }
}

/// The flow times at which an `steps`-step Euler sampler evaluates the velocity:
/// `1 + i dt` with `dt = -1/steps`, i = 0..steps (computed in f32 exactly as the sampler does).
pub fn step_times(steps: usize) -> Vec<f32> {
    let dt = -1.0 / steps as f32;
    (0..steps).map(|i| 1.0 + i as f32 * dt).collect()
}
