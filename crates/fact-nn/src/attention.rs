use burn::tensor::{Device, Tensor, TensorData};

/// Scaled dot-product attention with an additive bias.
///
/// `q`: `(batch, heads, len_q, head_dim)`, `k` and `v`: `(batch, heads, len_k, head_dim)`,
/// `bias`: `(batch, 1, len_q, len_k)` of 0 (attend) or a large negative number (masked).
/// Returns `(batch, heads, len_q, head_dim)`. Written from matmul and softmax so that it has
/// exact gradients on every backend (checked by a finite-difference test).
pub fn sdpa(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, bias: Option<&Tensor<4>>) -> Tensor<4> {
    let [_, _, lq, head_dim] = q.dims();
    let lk = k.dims()[2];
    let scale = (1.0 / (head_dim as f64).sqrt()) as f32;
    let scores = q.matmul(k.swap_dims(2, 3));
    // Scale, mask and softmax in one fused kernel on the CPU.
    let weights = match bias {
        Some(b) => crate::attention_softmax(scores, b, scale),
        None => {
            let none = Tensor::<4>::zeros([1, 1, lq, lk], &scores.device());
            crate::attention_softmax(scores, &none, scale)
        }
    };
    weights.matmul(v)
}

/// The additive attention bias from a per-sample "may attend" table.
/// `allowed`: `batch * len_q * len_k` flags, row-major; returns `(batch, 1, len_q, len_k)`.
pub fn attention_bias(
    allowed: &[bool],
    batch: usize,
    len_q: usize,
    len_k: usize,
    device: &Device,
) -> Tensor<4> {
    debug_assert_eq!(allowed.len(), batch * len_q * len_k);
    let v: Vec<f32> = allowed
        .iter()
        .map(|&a| if a { 0.0 } else { -1e9 })
        .collect();
    Tensor::from_data(TensorData::new(v, [batch, 1, len_q, len_k]), device)
}

/// Keys and values of one layer, `(batch, heads, len, head_dim)` each.
#[derive(Debug, Clone)]
pub struct LayerKv {
    /// Keys.
    pub k: Tensor<4>,
    /// Values.
    pub v: Tensor<4>,
}

/// The prefix's keys and values for every layer, computed once per observation and reused by
/// every denoising step.
#[derive(Debug, Clone)]
pub struct KvCache {
    /// One entry per layer.
    pub layers: Vec<LayerKv>,
    /// Prefix length.
    pub len: usize,
}

/// Split `(batch, len, heads * dh)` into `(batch, heads, len, dh)`.
pub fn split_heads(x: Tensor<3>, heads: usize, dh: usize) -> Tensor<4> {
    let [b, l, _] = x.dims();
    x.reshape([b, l, heads, dh]).swap_dims(1, 2)
}

/// Merge `(batch, heads, len, dh)` into `(batch, len, heads * dh)`.
pub fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, l, dh] = x.dims();
    x.swap_dims(1, 2).reshape([b, l, h * dh])
}

/// Attention for the inference path: on the CPU backend the composition of [`sdpa`] (two
/// matrix products around fact's fused, vectorised softmax kernel), which measured faster
/// than burn's fused CPU kernel, whose scalar `expf` showed in the sampling profile (9.7 % of
/// a FACT sampling run in its loop, 4.2 % in `expf`); on other devices burn's fused kernel.
/// The training path uses [`sdpa`] too, its gradients finite-difference tested; the
/// cache-equivalence tests check that training and cached sampling agree.
pub fn fused_sdpa(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, bias: Option<&Tensor<4>>) -> Tensor<4> {
    if crate::is_flex(&q.device()) {
        return sdpa(q, k, v, bias);
    }
    let [b, h, lq, _] = q.dims();
    let lk = k.dims()[2];
    burn::tensor::module::attention(
        q,
        k,
        v,
        None,
        bias.map(|bias| bias.clone().expand([b, h, lq, lk])),
        burn::tensor::ops::AttentionModuleOptions::default(),
    )
}

/// Repeat key/value heads for grouped-query attention: `(b, kv, l, dh)` -> `(b, heads, l, dh)`.
pub fn repeat_kv(x: Tensor<4>, heads: usize) -> Tensor<4> {
    let [b, kv, l, dh] = x.dims();
    if kv == heads {
        return x;
    }
    let rep = heads / kv;
    let x: Tensor<5> = x.reshape([b, kv, 1, l, dh]).repeat_dim(2, rep);
    x.reshape([b, heads, l, dh])
}
