//! The joint transformer layer, written once (as openpi's `Block`): training, the sampler's
//! cache pass and each Euler step are calls of [`joint_layer`] that differ only in which token
//! streams they carry, the keys and values they attend besides their own, and their mask.
//!
//! - Training ([`PolicyModel::forward`](crate::PolicyModel::forward)): the prefix (backbone
//!   weights) and the whole suffix (expert weights: context tokens, then actions) under the
//!   joint block mask, nothing cached.
//! - The cache pass ([`PolicyModel::prefix_cache`](crate::PolicyModel::prefix_cache)): the
//!   prefix and the suffix's context tokens (FACT's force history, pi0's state), which never
//!   see the actions; their keys and values are what the steps attend.
//! - An Euler step ([`PolicyModel::forward_cached`](crate::PolicyModel::forward_cached)): the
//!   action tokens alone, against the cached keys and values.
//!
//! In every call the action tokens attend the extra (force) tokens through a separate,
//! gated softmax ([`Extras`]), so that with zero gates the extras change nothing.
//! The weights are a [`LayerWeights`] view of the layer's parameters, LoRA adapters folded in:
//! built per forward in training (autodiff reaches the parameters through it) and once per
//! policy for sampling.

use std::ops::Range;

use burn::module::Module;
use burn::tensor::Device;
use burn::tensor::Tensor;
use burn::tensor::module::linear;
use fact_nn::{
    GatedMlp, Init, LayerKv, Linear, Rope, RowModulation, attention_bias, fused_sdpa, gated_gelu,
    merge_heads, repeat_kv, sdpa, split_heads,
};

use crate::config::AttentionConfig;

/// Query, key and value projections plus the output projection of one stream.
#[derive(Module, Debug)]
pub struct AttnWeights {
    /// `(d, heads * head_dim)`.
    pub q: Linear,
    /// `(d, kv_heads * head_dim)`.
    pub k: Linear,
    /// `(d, kv_heads * head_dim)`.
    pub v: Linear,
    /// `(heads * head_dim, d)`.
    pub o: Linear,
}

impl AttnWeights {
    /// Projections for a stream of width `d`.
    pub fn new(init: &mut Init, d: usize, a: &AttentionConfig) -> Self {
        let (hq, hk) = (a.heads * a.head_dim, a.kv_heads * a.head_dim);
        Self {
            q: Linear::new(init, d, hq, false),
            k: Linear::new(init, d, hk, false),
            v: Linear::new(init, d, hk, false),
            o: Linear::new(init, hq, d, false),
        }
    }

    /// Parameter count, without building it.
    pub fn count(d: usize, a: &AttentionConfig) -> usize {
        2 * d * a.heads * a.head_dim + 2 * d * a.kv_heads * a.head_dim
    }
}

/// One stream's projections in one layer, each the effective weight of its parameters (LoRA
/// included): query, key and value in one `(d, (heads + 2 kv_heads) head_dim)` matrix, the
/// MLP's gate and up in one `(d, 2 hidden)`, then the output and down projections.
#[derive(Debug, Clone)]
pub struct LayerWeights {
    qkv: Tensor<2>,
    gate_up: Tensor<2>,
    o: Tensor<2>,
    down: Tensor<2>,
}

impl LayerWeights {
    /// The view of a stream's attention and MLP parameters (no biases: Gemma's projections
    /// have none, and the constructors make none).
    pub fn new(attn: &AttnWeights, mlp: &GatedMlp) -> Self {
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
            o: attn.o.effective_weight(),
            down: mlp.down.effective_weight(),
        }
    }

    /// Queries `(b, heads, len, dh)`, and keys and values repeated to the query heads; with
    /// `rope`, queries and keys rotated to their positions (before the keys are repeated).
    fn qkv(
        &self,
        x: Tensor<3>,
        a: &AttentionConfig,
        rope: Option<&Rope>,
    ) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let (hq, hk) = (a.heads * a.head_dim, a.kv_heads * a.head_dim);
        let y = linear(x, self.qkv.clone(), None);
        let mut q = split_heads(y.clone().narrow(2, 0, hq), a.heads, a.head_dim);
        let mut k = split_heads(y.clone().narrow(2, hq, hk), a.kv_heads, a.head_dim);
        if let Some(r) = rope {
            q = r.apply(q);
            k = r.apply(k);
        }
        let k = repeat_kv(k, a.heads);
        let v = repeat_kv(
            split_heads(y.narrow(2, hq + hk, hk), a.kv_heads, a.head_dim),
            a.heads,
        );
        (q, k, v)
    }

    /// Gemma's gated MLP, `down(gelu_tanh(gate x) * up x)`, the activation one fused kernel on
    /// the CPU.
    fn mlp(&self, x: Tensor<3>) -> Tensor<3> {
        let gu = linear(x, self.gate_up.clone(), None);
        linear(gated_gelu(gu), self.down.clone(), None)
    }
}

/// One stream's input to a layer: its hidden states, its weights, and its two norms.
pub struct Stream<'a> {
    /// `(batch, len, d)`.
    pub x: Tensor<3>,
    /// The stream's projections in this layer.
    pub weights: &'a LayerWeights,
    /// The pre-attention norm.
    pub pre: RowModulation,
    /// The pre-MLP norm.
    pub post: RowModulation,
    /// Rotary position embedding of the stream's queries and keys (PaliGemma's Gemma layers;
    /// fact's own models have learned positions instead and pass none).
    pub rope: Option<&'a Rope>,
}

/// The extra (force) tokens the action tokens attend through their own softmax.
// Built once per layer call and moved into it: the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
pub enum Extras<'a> {
    /// None.
    None,
    /// The suffix's first `n` tokens, with this layer's gates `(1 or batch, heads * dh)`
    /// (none: gate 1).
    Leading {
        /// How many.
        n: usize,
        /// This layer's gates.
        gates: Option<Tensor<2>>,
    },
    /// Their keys and gated values from the cache pass.
    Cached(&'a LayerKv),
}

/// One call of [`joint_layer`].
pub struct LayerCall<'a> {
    /// The prefix (backbone weights), if this call carries it.
    pub prefix: Option<Stream<'a>>,
    /// The suffix (expert weights), if this call carries it.
    pub suffix: Option<Stream<'a>>,
    /// Keys and values earlier calls computed, attended before this call's own.
    pub past: Option<&'a LayerKv>,
    /// The attention, as groups of queries each over the keys it may see (one group of every
    /// query over every key in training and in the steps; in the cache pass the prefix, the
    /// extras and pi0's state each over the prefix and their own, so that adding extras leaves
    /// the others' arithmetic exactly as without them).
    pub groups: &'a [AttnGroup<'a>],
    /// The extra tokens.
    pub extras: Extras<'a>,
    /// How many of the suffix's last tokens are action tokens (the extras' queries).
    pub actions: usize,
    /// Whether the prefix's output is needed (the last layer's feeds nothing but ForceVLA).
    pub prefix_out: bool,
    /// [`fused_sdpa`] (sampling: the fastest kernel of the device) or the differentiable
    /// [`sdpa`] (training).
    pub fused: bool,
}

/// Queries `queries` (rows of the call's prefix then suffix) over the keys in `keys` (spans
/// `(start, len)` of positions in `past`, then the call's prefix, then its suffix), under `bias`
/// `(batch, 1, queries, keys)`. The groups' queries are consecutive and in order.
#[derive(Debug, Clone)]
pub struct AttnGroup<'a> {
    /// Query rows.
    pub queries: Range<usize>,
    /// Key positions, as `(start, len)` spans in order.
    pub keys: Vec<(usize, usize)>,
    /// Which of those keys each query sees.
    pub bias: &'a Tensor<4>,
}

impl<'a> AttnGroup<'a> {
    /// All `queries` over all `keys` positions.
    pub fn all(queries: usize, keys: usize, bias: &'a Tensor<4>) -> Self {
        Self {
            queries: 0..queries,
            keys: vec![(0, keys)],
            bias,
        }
    }
}

/// What [`joint_layer`] returns.
pub struct LayerOut {
    /// The prefix's hidden states after the layer (when carried and asked for).
    pub prefix: Option<Tensor<3>>,
    /// The suffix's.
    pub suffix: Option<Tensor<3>>,
    /// This call's keys and values, prefix then suffix rows, `(batch, heads, len, dh)`.
    pub kv: LayerKv,
    /// With [`Extras::Leading`]: the extras' keys and gated values, for a cache.
    pub extras: Option<LayerKv>,
}

fn attend(
    fused: bool,
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    bias: Option<&Tensor<4>>,
) -> Tensor<4> {
    if fused {
        fused_sdpa(q, k, v, bias)
    } else {
        sdpa(q, k, v, bias)
    }
}

/// `x + gate * y`, or `x + y` without a gate.
fn gated_residual(x: Tensor<3>, y: Tensor<3>, gate: Option<Tensor<3>>) -> Tensor<3> {
    match gate {
        Some(g) => x + y * g,
        None => x + y,
    }
}

/// A stream's attention output projected and added, then its MLP: the layer's arithmetic
/// after the attention.
fn finish(s: Stream<'_>, att: Tensor<4>, gate_a: Option<Tensor<3>>) -> Tensor<3> {
    let x = gated_residual(
        s.x,
        linear(merge_heads(att), s.weights.o.clone(), None),
        gate_a,
    );
    let (h, gate_m) = s.post.apply(x.clone());
    gated_residual(x, s.weights.mlp(h), gate_m)
}

/// One joint layer: each carried stream normed and projected with its own weights, one
/// attention over all of them (after `past`), the action tokens' gated attention to the
/// extras, then each stream's output projection and MLP.
pub fn joint_layer(c: &AttentionConfig, call: LayerCall<'_>) -> LayerOut {
    let LayerCall {
        prefix,
        suffix,
        past,
        groups,
        extras,
        actions,
        prefix_out,
        fused,
    } = call;
    let project = |s: &Stream<'_>| {
        let (h, gate) = s.pre.apply(s.x.clone());
        let (q, k, v) = s.weights.qkv(h, c, s.rope);
        (q, k, v, gate)
    };
    let p = prefix.as_ref().map(project);
    let s = suffix.as_ref().map(project);
    let lp = p.as_ref().map_or(0, |p| p.0.dims()[2]);
    let own: Vec<&(Tensor<4>, Tensor<4>, Tensor<4>, Option<Tensor<3>>)> =
        p.iter().chain(s.iter()).collect();
    let cat = |parts: Vec<Tensor<4>>| {
        if parts.len() == 1 {
            parts.into_iter().next().expect("one part")
        } else {
            Tensor::cat(parts, 2)
        }
    };
    let q = cat(own.iter().map(|t| t.0.clone()).collect());
    let kv = LayerKv {
        k: cat(own.iter().map(|t| t.1.clone()).collect()),
        v: cat(own.iter().map(|t| t.2.clone()).collect()),
    };
    let (k_all, v_all) = match past {
        Some(past) => (
            Tensor::cat(vec![past.k.clone(), kv.k.clone()], 2),
            Tensor::cat(vec![past.v.clone(), kv.v.clone()], 2),
        ),
        None => (kv.k.clone(), kv.v.clone()),
    };
    let n_keys = k_all.dims()[2];
    let pick = |x: &Tensor<4>, spans: &[(usize, usize)]| -> Tensor<4> {
        let parts: Vec<Tensor<4>> = spans
            .iter()
            .map(|&(start, len)| {
                if start == 0 && len == n_keys {
                    x.clone()
                } else {
                    x.clone().narrow(2, start, len)
                }
            })
            .collect();
        cat(parts)
    };
    let n_queries = q.dims()[2];
    let mut att = cat(groups
        .iter()
        .map(|g| {
            let q = if g.queries.len() == n_queries {
                q.clone()
            } else {
                q.clone().narrow(2, g.queries.start, g.queries.len())
            };
            attend(
                fused,
                q,
                pick(&k_all, &g.keys),
                pick(&v_all, &g.keys),
                Some(g.bias),
            )
        })
        .collect());
    // The extras' keys and gated values (the gate scales the merged output per feature, the
    // same as scaling each head's values).
    let extra_kv = match (&extras, &s) {
        (Extras::Leading { n, gates }, Some((_, k, v, _))) if *n > 0 => {
            let v = v.clone().narrow(2, 0, *n);
            let v = match gates {
                Some(g) => {
                    let gb = g.dims()[0];
                    v * g.clone().reshape([gb, c.heads, 1, c.head_dim])
                }
                None => v,
            };
            Some(LayerKv {
                k: k.clone().narrow(2, 0, *n),
                v,
            })
        }
        _ => None,
    };
    let seen = match &extras {
        Extras::Cached(kv) => Some(*kv),
        _ => extra_kv.as_ref(),
    };
    if let (Some(x), Some((qs, _, _, _))) = (seen, &s)
        && actions > 0
    {
        let ls = qs.dims()[2];
        let qa = qs.clone().narrow(2, ls - actions, actions);
        let ax = attend(fused, qa, x.k.clone(), x.v.clone(), None);
        let total = att.dims()[2];
        att = if total == actions {
            att + ax
        } else {
            Tensor::cat(
                vec![
                    att.clone().narrow(2, 0, total - actions),
                    att.narrow(2, total - actions, actions) + ax,
                ],
                2,
            )
        };
    }
    let total = att.dims()[2];
    let prefix = match (prefix, p) {
        (Some(stream), Some((_, _, _, gate))) if prefix_out => {
            Some(finish(stream, att.clone().narrow(2, 0, lp), gate))
        }
        _ => None,
    };
    let suffix = match (suffix, s) {
        (Some(stream), Some((_, _, _, gate))) => {
            Some(finish(stream, att.narrow(2, lp, total - lp), gate))
        }
        _ => None,
    };
    LayerOut {
        prefix,
        suffix,
        kv,
        extras: extra_kv,
    }
}

/// The attention blocks of the joint sequence (openpi's `att_masks` summed, with fact's extra
/// tokens between): the prefix, the extra (force) tokens, pi0's state token, the actions.
pub(crate) const PREFIX: u8 = 0;
/// See [`PREFIX`].
pub(crate) const EXTRA: u8 = 1;
/// See [`PREFIX`].
pub(crate) const STATE: u8 = 2;
/// See [`PREFIX`].
pub(crate) const ACTION: u8 = 3;

/// The suffix's blocks: `extra` extra tokens, `state` state tokens (pi0: 1), `actions`.
pub(crate) fn suffix_blocks(extra: usize, state: usize, actions: usize) -> Vec<u8> {
    std::iter::repeat_n(EXTRA, extra)
        .chain(std::iter::repeat_n(STATE, state))
        .chain(std::iter::repeat_n(ACTION, actions))
        .collect()
}

/// Which joint position may see which, for one batch: the block of every position and
/// whether it is a real token, built once per forward or cache pass and read by each of its
/// attention biases. A query sees a real key whose block is not after its own, except that
/// extra tokens are seen only by each other (the action tokens reach them through the gated
/// attention of [`Extras`]), so that adding them leaves every other token's arithmetic as it
/// was. Fact's models and the real pi0 / pi0.5 ([`crate::pi`]) share it.
pub(crate) struct Blocks {
    batch: usize,
    /// `prefix_len + suffix_len` block ids.
    block: Vec<u8>,
    /// `batch * (prefix_len + suffix_len)` flags, sample-major.
    valid: Vec<bool>,
}

impl Blocks {
    /// The prefix (real where `prefix_valid`, `batch * prefix_len` flags, says) followed by a
    /// suffix of blocks `suffix`, all real.
    pub(crate) fn new(batch: usize, prefix_valid: &[bool], suffix: &[u8]) -> Self {
        let lp = prefix_valid.len() / batch.max(1);
        let block: Vec<u8> = std::iter::repeat_n(PREFIX, lp)
            .chain(suffix.iter().copied())
            .collect();
        let mut valid = Vec::with_capacity(batch * block.len());
        for row in prefix_valid.chunks(lp.max(1)).take(batch) {
            valid.extend_from_slice(row);
            valid.extend(std::iter::repeat_n(true, suffix.len()));
        }
        Self {
            batch,
            block,
            valid,
        }
    }

    /// Attention bias for queries `q_range` over the joint positions `keys`.
    pub(crate) fn bias(
        &self,
        q_range: Range<usize>,
        keys: &[usize],
        device: &Device,
    ) -> burn::tensor::Tensor<4> {
        let (block, l) = (&self.block, self.block.len());
        let lq = q_range.len();
        let mut allowed = Vec::with_capacity(self.batch * lq * keys.len());
        for s in 0..self.batch {
            for i in q_range.clone() {
                for &j in keys {
                    let extra_key = block[j] == EXTRA && block[i] != EXTRA;
                    allowed.push(self.valid[s * l + j] && block[j] <= block[i] && !extra_key);
                }
            }
        }
        attention_bias(&allowed, self.batch, lq, keys.len(), device)
    }
}
