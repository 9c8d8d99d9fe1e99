//! Fused operations with hand-written backward passes, as a burn backend extension: each one
//! replaces a chain of small element-wise graph operations (each an allocation, a pass over
//! memory and a node of the autodiff graph, then the same again backward) by one kernel
//! forward and one backward. The CPU backend (`flex`) runs the kernels; every other device
//! takes the composed operations they replace, and tests hold both to each other.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};
use burn_flex::FlexTensor;

use crate::mlp::{GELU_C1 as C1, GELU_C2 as C2};

/// The fused operations.
#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// Gemma's gated activation over the last axis of `x` `(.., 2 m)`:
    /// `gelu_tanh(x[.., :m]) * x[.., m:]`, `(.., m)`.
    fn gated_gelu(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// RMS normalisation over the last axis of `x` `(b, l, d)`, then `* scale + shift`, each
    /// `(1 or b, 1, d)`.
    fn rms_modulate(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// Attention weights: `softmax(scores * scale + bias)` over the last axis, `scores`
    /// `(b, h, q, k)`, `bias` `(1 or b, 1, q, k)` (the same for every head; the gradient does
    /// not reach it: it is a mask).
    fn attention_softmax(
        scores: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        scale: f32,
    ) -> FloatTensor<Self>;
}

/// The backward kernels of [`FusedOps`]: what the autodiff backend's recorded steps call on
/// the backend it wraps (no autodiff of their own: nothing in fact differentiates twice).
pub trait FusedGrads: Backend {
    /// The gradient of [`FusedOps::gated_gelu`] at `x` for the output gradient `grad`.
    fn gated_gelu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;
    /// The gradients of [`FusedOps::rms_modulate`] for `x`, `scale` and `shift` (each of its
    /// input's shape) for the output gradient `grad`.
    fn rms_modulate_backward(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// The gradient of [`FusedOps::attention_softmax`] for its scores, from its output `y` and
    /// the output gradient `grad`: `scale * y * (grad - sum(grad * y))`.
    fn attention_softmax_backward(
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: f32,
    ) -> FloatTensor<Self>;
}

/// `(b, l, d)` of an RMS-normalised input and the batch sizes of its scale and shift.
fn rms_dims(
    x: &FlexTensor,
    scale: &FlexTensor,
    shift: &FlexTensor,
) -> (usize, usize, usize, usize, usize) {
    let dims = |t: &FlexTensor| t.layout().shape().to_vec();
    let (xs, ss, hs) = (dims(x), dims(scale), dims(shift));
    assert!(
        xs.len() == 3 && ss.len() == 3 && hs.len() == 3,
        "rms_modulate takes 3-D tensors"
    );
    let (b, l, d) = (xs[0], xs[1], xs[2]);
    for (name, s) in [("scale", &ss), ("shift", &hs)] {
        assert!(
            (s[0] == 1 || s[0] == b) && s[1] == 1 && s[2] == d,
            "rms_modulate: {name} {s:?} for x {xs:?}"
        );
    }
    (b, l, d, ss[0], hs[0])
}

/// The composed path's `1 / sqrt(mean(x^2) + eps)` of one row.
#[inline]
fn inv_rms(row: &[f32]) -> f32 {
    let mean = row.iter().map(|v| v * v).sum::<f32>() / row.len() as f32;
    (mean + crate::norm::EPS as f32).powf(-0.5)
}

/// `x` with a contiguous f32 layout (a copy only when it is strided).
fn contiguous(x: FlexTensor) -> FlexTensor {
    assert_eq!(x.dtype(), DType::F32, "fused ops take f32 tensors");
    if x.as_slice::<f32>().is_some() {
        x
    } else {
        x.to_contiguous()
    }
}

/// The values of a tensor made [`contiguous`].
fn values(x: &FlexTensor) -> &[f32] {
    x.as_slice::<f32>().expect("a contiguous f32 tensor")
}

/// A backward kernel's result, of `x`'s shape: `kernel` on the values of `x` and of the output
/// gradient `grad` (both made contiguous) and the length of `x`'s last axis.
fn with_grad(
    x: FlexTensor,
    grad: FlexTensor,
    kernel: impl FnOnce(&[f32], &[f32], usize) -> Vec<f32>,
) -> FlexTensor {
    let shape = x.layout().shape().to_vec();
    let last = *shape.last().expect("a tensor with an axis");
    let (x, grad) = (contiguous(x), contiguous(grad));
    tensor(kernel(values(&x), values(&grad), last), shape)
}

/// A new f32 tensor of `shape` from `v`.
fn tensor(v: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape))
}

/// `exp(x)`, branch-free so that loops of it vectorise (libm's `expf` is one scalar call per
/// element, the largest single cost of the activations). In f64: `x / ln 2` rounded to the
/// nearest integer `n` by adding and subtracting 1.5 * 2^52 (whose low bits then hold `n`), a
/// degree-10 Taylor polynomial of `exp(x - n ln 2)` (|x - n ln 2| <= ln 2 / 2: error below
/// 1e-12), and `2^n` put in the exponent bits; then rounded to f32, which gives the correctly
/// rounded `exp(x)` but where the value lies within 1e-12 of a rounding boundary. `x` is clamped
/// to [-87, 88] (so the result is a normal f32); NaN stays NaN.
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let x = f64::from(x.clamp(-87.0, 88.0));
    let t = x * std::f64::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = x - n * std::f64::consts::LN_2;
    // 1/k! for k = 10 down to 1.
    const INV_FACT: [f64; 10] = [
        2.755_731_922_398_589e-7,
        2.755_731_922_398_589e-6,
        2.480_158_730_158_73e-5,
        1.984_126_984_126_984e-4,
        1.388_888_888_888_889e-3,
        8.333_333_333_333_333e-3,
        4.166_666_666_666_666e-2,
        0.166_666_666_666_666_66,
        0.5,
        1.0,
    ];
    let mut p = INV_FACT[0];
    for c in &INV_FACT[1..] {
        p = p * r + c;
    }
    p = p * r + 1.0;
    let k = (t.to_bits() as i64).wrapping_sub(ROUND.to_bits() as i64);
    (p * f64::from_bits(((k + 1023) as u64) << 52)) as f32
}

/// burn-flex's sigmoid (the composed path's), both branches computed and one chosen, so that
/// it vectorises: `1 / (1 + e^-x)` for `x >= 0`, `e^x / (1 + e^x)` below.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    let e = exp_approx(-x.abs());
    if x >= 0.0 {
        1.0 / (1.0 + e)
    } else {
        e / (1.0 + e)
    }
}

/// `gelu_tanh(x)` and the sigmoid in it, the composed path's arithmetic step for step:
/// `x sigmoid((x x C2 + C1) x)`.
#[inline(always)]
fn gelu_parts(x: f32) -> (f32, f32) {
    let inner = (x * x * C2 as f32 + C1 as f32) * x;
    let s = sigmoid(inner);
    (x * s, s)
}

/// `out = gelu_tanh(g) * u`, element by element.
#[inline(always)]
fn gelu_gate_row(g: &[f32], u: &[f32], out: &mut [f32]) {
    for ((o, &g), &u) in out.iter_mut().zip(g).zip(u) {
        *o = gelu_parts(g).0 * u;
    }
}

/// The gradients of [`gelu_gate_row`] for its output gradient `dy`.
#[inline(always)]
fn gelu_gate_grad_row(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
    for ((((dg, du), &x), &up), &dy) in dg.iter_mut().zip(du).zip(g).zip(u).zip(dy) {
        let (gelu, s) = gelu_parts(x);
        // d/dx x sigmoid(a(x)) = s + x s (1 - s) a'(x), a'(x) = C1 + 3 C2 x^2.
        let slope = s + x * s * (1.0 - s) * (C1 as f32 + 3.0 * C2 as f32 * x * x);
        *dg = dy * up * slope;
        *du = dy * gelu;
    }
}

/// The widest vector unit this CPU has, for the element-wise kernels: the same arithmetic at
/// every width (no fused multiply-adds), so every path gives the same bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Simd {
    /// The baseline (SSE2 on x86-64).
    Base,
    /// 256-bit AVX2.
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// 512-bit AVX-512.
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Simd {
    /// What this CPU runs, chosen once.
    pub(crate) fn detect() -> Self {
        static CHOICE: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
        *CHOICE.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    return Simd::Avx512;
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    return Simd::Avx2;
                }
            }
            Simd::Base
        })
    }
}

/// One function body compiled for each [`Simd`] width and called through `$simd`.
macro_rules! simd_dispatch {
    ($simd:expr, fn($($arg:ident: $ty:ty),*) $body:block) => {{
        #[inline(always)]
        fn body($($arg: $ty),*) $body
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        fn avx2($($arg: $ty),*) { body($($arg),*) }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        fn avx512($($arg: $ty),*) { body($($arg),*) }
        move |$($arg: $ty),*| match $simd {
            Simd::Base => body($($arg),*),
            // SAFETY: `Simd::detect` chose these only where the CPU has the feature.
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => unsafe { avx2($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => unsafe { avx512($($arg),*) },
        }
    }};
}

/// [`FusedOps::gated_gelu`]'s kernel on rows of `2 m` values, at the width `simd`.
pub(crate) fn gated_gelu_rows(simd: Simd, v: &[f32], m: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; v.len() / 2];
    let run = simd_dispatch!(simd, fn(v: &[f32], out: &mut [f32], m: usize) {
        for (row, o) in v.chunks_exact(2 * m).zip(out.chunks_exact_mut(m)) {
            let (g, u) = row.split_at(m);
            gelu_gate_row(g, u, o);
        }
    });
    run(v, &mut out, m);
    out
}

/// [`FusedGrads::gated_gelu_backward`]'s kernel, at the width `simd`.
pub(crate) fn gated_gelu_grad_rows(simd: Simd, v: &[f32], dy: &[f32], m: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; v.len()];
    let run = simd_dispatch!(simd, fn(v: &[f32], dy: &[f32], out: &mut [f32], m: usize) {
        for ((row, dy), dx) in v
            .chunks_exact(2 * m)
            .zip(dy.chunks_exact(m))
            .zip(out.chunks_exact_mut(2 * m))
        {
            let (g, u) = row.split_at(m);
            let (dg, du) = dx.split_at_mut(m);
            gelu_gate_grad_row(g, u, dy, dg, du);
        }
    });
    run(v, dy, &mut out, m);
    out
}

/// [`FusedOps::attention_softmax`]'s kernel: `rows` rows of `k` scores, row `r`'s bias row
/// `bias_row(r)`, at the width `simd`. burn-flex's order: the maximum, then `exp(x - max)`,
/// their sum, and each times its inverse.
fn softmax_rows(
    simd: Simd,
    s: &[f32],
    bias: &[f32],
    scale: f32,
    k: usize,
    bias_row: &dyn Fn(usize) -> usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; s.len()];
    let run = simd_dispatch!(simd, fn(s: &[f32], b: &[f32], o: &mut [f32], scale: f32) {
        // Element-wise passes apart from the reductions, so that they vectorise (an f32 sum
        // in order does not; it stays in order, as burn-flex's).
        for ((o, &s), &b) in o.iter_mut().zip(s).zip(b) {
            *o = s * scale + b;
        }
        let max = o.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        for o in o.iter_mut() {
            *o = exp_approx(*o - max);
        }
        let sum: f32 = o.iter().sum();
        let inv = 1.0 / sum;
        for o in o.iter_mut() {
            *o *= inv;
        }
    });
    for (r, (s, o)) in s.chunks_exact(k).zip(out.chunks_exact_mut(k)).enumerate() {
        let b = &bias[bias_row(r) * k..][..k];
        run(s, b, o, scale);
    }
    out
}

/// [`FusedGrads::attention_softmax_backward`]'s kernel on rows of `k`, at the width `simd`.
fn softmax_grad_rows(simd: Simd, y: &[f32], dy: &[f32], scale: f32, k: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; y.len()];
    let run = simd_dispatch!(simd, fn(y: &[f32], dy: &[f32], o: &mut [f32], scale: f32) {
        let dot: f32 = y.iter().zip(dy).map(|(y, d)| y * d).sum();
        for ((o, &y), &d) in o.iter_mut().zip(y).zip(dy) {
            *o = scale * y * (d - dot);
        }
    });
    for ((y, dy), o) in y
        .chunks_exact(k)
        .zip(dy.chunks_exact(k))
        .zip(out.chunks_exact_mut(k))
    {
        run(y, dy, o, scale);
    }
    out
}

impl FusedOps for Flex {
    fn gated_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let mut shape = x.layout().shape().to_vec();
        let two_m = *shape.last().expect("a tensor with an axis");
        assert!(
            two_m.is_multiple_of(2),
            "gated_gelu: the last axis ({two_m}) is not even"
        );
        let x = contiguous(x);
        let out = gated_gelu_rows(Simd::detect(), values(&x), two_m / 2);
        *shape.last_mut().expect("an axis") = two_m / 2;
        tensor(out, shape)
    }

    fn attention_softmax(
        scores: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        scale: f32,
    ) -> FloatTensor<Self> {
        let shape = scores.layout().shape().to_vec();
        let bshape = bias.layout().shape().to_vec();
        assert!(
            shape.len() == 4
                && bshape.len() == 4
                && (bshape[0] == 1 || bshape[0] == shape[0])
                && bshape[1] == 1
                && bshape[2..] == shape[2..],
            "attention_softmax: bias {bshape:?} for scores {shape:?}"
        );
        let (h, q, k) = (shape[1], shape[2], shape[3]);
        let per_batch = bshape[0] != 1;
        let (scores, bias) = (contiguous(scores), contiguous(bias));
        // Row r is (sample, head, query) = (r / (h q), r / q % h, r % q).
        let bias_row = move |r: usize| {
            let query = r % q;
            if per_batch {
                r / (h * q) * q + query
            } else {
                query
            }
        };
        let out = softmax_rows(
            Simd::detect(),
            values(&scores),
            values(&bias),
            scale,
            k,
            &bias_row,
        );
        tensor(out, shape)
    }

    fn rms_modulate(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        rms_modulate_kernel(&contiguous(x), &contiguous(scale), &contiguous(shift))
    }
}

impl FusedGrads for Flex {
    fn gated_gelu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        with_grad(x, grad, |x, dy, two_m| {
            gated_gelu_grad_rows(Simd::detect(), x, dy, two_m / 2)
        })
    }

    fn attention_softmax_backward(
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: f32,
    ) -> FloatTensor<Self> {
        with_grad(y, grad, |y, dy, k| {
            softmax_grad_rows(Simd::detect(), y, dy, scale, k)
        })
    }

    fn rms_modulate_backward(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (x, scale, grad) = (contiguous(x), contiguous(scale), contiguous(grad));
        let (b, l, d, sb, hb) = rms_dims(&x, &scale, &shift);
        let (v, sc, dy) = (values(&x), values(&scale), values(&grad));
        let mut dx = vec![0.0f32; v.len()];
        let mut dscale = vec![0.0f32; sb * d];
        let mut dshift = vec![0.0f32; hb * d];
        for s in 0..b {
            let g = &sc[(s % sb) * d..][..d];
            let ds = &mut dscale[(s % sb) * d..][..d];
            let dh = &mut dshift[(s % hb) * d..][..d];
            let rows = s * l * d..(s + 1) * l * d;
            for ((row, dy), dx) in v[rows.clone()]
                .chunks_exact(d)
                .zip(dy[rows.clone()].chunks_exact(d))
                .zip(dx[rows].chunks_exact_mut(d))
            {
                let inv = inv_rms(row);
                // n = x inv; dn = dy scale; dx = inv (dn - n mean(dn n)).
                let mut dot = 0.0f32;
                for j in 0..d {
                    let n = row[j] * inv;
                    ds[j] += dy[j] * n;
                    dh[j] += dy[j];
                    dot += dy[j] * g[j] * n;
                }
                let mean = dot / d as f32;
                for j in 0..d {
                    dx[j] = inv * (dy[j] * g[j] - row[j] * inv * mean);
                }
            }
        }
        (
            tensor(dx, vec![b, l, d]),
            tensor(dscale, vec![sb, 1, d]),
            tensor(dshift, vec![hb, 1, d]),
        )
    }
}

/// The forward kernel of [`FusedOps::rms_modulate`].
fn rms_modulate_kernel(x: &FlexTensor, scale: &FlexTensor, shift: &FlexTensor) -> FlexTensor {
    let (b, l, d, sb, hb) = rms_dims(x, scale, shift);
    let (v, sc, sh) = (values(x), values(scale), values(shift));
    let mut out = Vec::with_capacity(v.len());
    for s in 0..b {
        let sc = &sc[(s % sb) * d..][..d];
        let sh = &sh[(s % hb) * d..][..d];
        for row in v[s * l * d..(s + 1) * l * d].chunks_exact(d) {
            let inv = inv_rms(row);
            out.extend(
                row.iter()
                    .zip(sc)
                    .zip(sh)
                    .map(|((x, g), h)| x * inv * g + h),
            );
        }
    }
    tensor(out, vec![b, l, d])
}

/// The backward of a one-input fused operation, and which of its tensors it keeps.
#[derive(Debug, Clone, Copy)]
enum UnaryBackward {
    /// [`FusedOps::gated_gelu`]: keeps its input.
    GatedGelu,
    /// [`FusedOps::attention_softmax`]: keeps its output.
    Softmax { scale: f32 },
}

impl<B: Backend + FusedGrads> Backward<B, 1> for UnaryBackward {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [parent] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        if let Some(parent) = parent {
            let g = match self {
                Self::GatedGelu => B::gated_gelu_backward(ops.state, grad),
                Self::Softmax { scale } => B::attention_softmax_backward(ops.state, grad, scale),
            };
            grads.register::<B>(parent.id, g);
        }
    }
}

/// `forward` of the inner backend on `x`, recorded for [`UnaryBackward`] `op`.
fn record_unary<B: Backend + FusedOps + FusedGrads, C: CheckpointStrategy>(
    op: UnaryBackward,
    x: FloatTensor<Autodiff<B, C>>,
    forward: impl FnOnce(FloatTensor<B>) -> FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>> {
    let (x, node) = x.into_parts();
    match op.prepare::<C>([node]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let out = forward(x.clone());
            let state = match op {
                UnaryBackward::GatedGelu => x,
                UnaryBackward::Softmax { .. } => out.clone(),
            };
            prep.finish(state, out)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(x)),
    }
}

#[derive(Debug)]
struct RmsModulateBackward;

impl<B: Backend + FusedGrads> Backward<B, 3> for RmsModulateBackward {
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [px, pscale, pshift] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, scale, shift) = ops.state;
        let (dx, dscale, dshift) = B::rms_modulate_backward(x, scale, shift, grad);
        for (parent, g) in [(px, dx), (pscale, dscale), (pshift, dshift)] {
            if let Some(parent) = parent {
                grads.register::<B>(parent.id, g);
            }
        }
    }
}

impl<B: Backend + FusedOps + FusedGrads, C: CheckpointStrategy> FusedOps for Autodiff<B, C> {
    fn attention_softmax(
        scores: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        scale: f32,
    ) -> FloatTensor<Self> {
        // The bias is a mask: no gradient reaches it.
        let bias = bias.into_primitive();
        record_unary::<B, C>(UnaryBackward::Softmax { scale }, scores, |s| {
            B::attention_softmax(s, bias, scale)
        })
    }

    fn rms_modulate(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (x, nx) = x.into_parts();
        let (scale, ns) = scale.into_parts();
        let (shift, nh) = shift.into_parts();
        match RmsModulateBackward
            .prepare::<C>([nx, ns, nh])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let out = B::rms_modulate(x.clone(), scale.clone(), shift.clone());
                prep.finish((x, scale, shift), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::rms_modulate(x, scale, shift)),
        }
    }

    fn gated_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        record_unary::<B, C>(UnaryBackward::GatedGelu, x, B::gated_gelu)
    }
}

/// `gelu_tanh(x[.., :m]) * x[.., m:]` for `x` `(.., 2 m)`, composed from burn's operations
/// (the reference for [`gated_gelu`], and what devices other than `flex` run).
pub fn gated_gelu_composed<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let m = x.dims()[D - 1] / 2;
    crate::gelu_tanh(x.clone().narrow(D - 1, 0, m)) * x.narrow(D - 1, m, m)
}

/// Gemma's gated activation `gelu_tanh(x[.., :m]) * x[.., m:]` for `x` `(.., 2 m)` (the output
/// of a fused gate-and-up projection): one kernel on the CPU backend, with its own backward.
pub fn gated_gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if crate::is_flex(&x.device()) {
        Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::gated_gelu(
            x.into_dispatch(),
        ))
    } else {
        gated_gelu_composed(x)
    }
}

/// `rms_normalize(x) * scale + shift`, composed from burn's operations (the reference for
/// [`rms_modulate`]).
pub fn rms_modulate_composed(x: Tensor<3>, scale: Tensor<3>, shift: Tensor<3>) -> Tensor<3> {
    crate::rms_normalize(x) * scale + shift
}

/// `rms_normalize(x) * scale + shift` for `x` `(b, l, d)` and `scale`, `shift` `(1 or b, 1, d)`:
/// one kernel on the CPU backend, with its own backward.
pub fn rms_modulate(x: Tensor<3>, scale: Tensor<3>, shift: Tensor<3>) -> Tensor<3> {
    if crate::is_flex(&x.device()) {
        Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::rms_modulate(
            x.into_dispatch(),
            scale.into_dispatch(),
            shift.into_dispatch(),
        ))
    } else {
        rms_modulate_composed(x, scale, shift)
    }
}

/// `softmax(scores * scale + bias)` over the last axis (the reference for
/// [`attention_softmax`]), composed from burn's operations.
pub fn attention_softmax_composed(scores: Tensor<4>, bias: &Tensor<4>, scale: f32) -> Tensor<4> {
    burn::tensor::activation::softmax(scores.mul_scalar(scale) + bias.clone(), 3)
}

/// Attention weights `softmax(scores * scale + bias)` over the last axis for `scores`
/// `(b, h, q, k)` and a mask `bias` `(1 or b, 1, q, k)` (0 or a large negative; no gradient
/// reaches it): one kernel on the CPU backend, with its own backward.
pub fn attention_softmax(scores: Tensor<4>, bias: &Tensor<4>, scale: f32) -> Tensor<4> {
    if crate::is_flex(&scores.device()) {
        Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::attention_softmax(
            scores.into_dispatch(),
            bias.clone().detach().into_dispatch(),
            scale,
        ))
    } else {
        attention_softmax_composed(scores, &bias.clone().detach(), scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exponential_is_correctly_rounded_and_keeps_nan() {
        let mut worst = 0.0f64;
        for i in -87_000..=88_000 {
            let x = i as f32 / 1000.0;
            let want = f64::from(x).exp();
            let got = f64::from(exp_approx(x));
            worst = worst.max((got - want).abs() / want);
        }
        // Rounded from a value within 1e-12: half an ulp of f32 (6e-8) and no more.
        assert!(worst < 6.0e-8, "worst relative error {worst:e}");
        assert!(exp_approx(f32::NAN).is_nan());
        assert!(exp_approx(-1e4) > 0.0 && exp_approx(1e4).is_finite());
    }

    #[test]
    fn every_vector_width_gives_the_same_bits() {
        // What the CPU runs against the baseline every CPU has, on values that reach the
        // clamps, the sigmoid's tails and rows longer than one vector.
        let m = 37;
        let v: Vec<f32> = (0..8 * 2 * m)
            .map(|i| ((i * 7919) % 2001) as f32 / 10.0 - 100.0)
            .collect();
        let dy: Vec<f32> = (0..8 * m).map(|i| ((i * 31) % 17) as f32 - 8.0).collect();
        let mut widths = vec![Simd::Base, Simd::detect()];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            widths.push(Simd::Avx2);
        }
        let base = (
            gated_gelu_rows(Simd::Base, &v, m),
            gated_gelu_grad_rows(Simd::Base, &v, &dy, m),
            softmax_rows(Simd::Base, &v, &dy, 0.3, m, &|r| r % 8),
            softmax_grad_rows(Simd::Base, &v, &dy, 0.3, m),
        );
        assert!(
            base.0
                .iter()
                .chain(&base.1)
                .chain(&base.2)
                .all(|x| x.is_finite())
        );
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for w in widths {
            let got = (
                gated_gelu_rows(w, &v, m),
                gated_gelu_grad_rows(w, &v, &dy, m),
                softmax_rows(w, &v, &dy, 0.3, m, &|r| r % 8),
                softmax_grad_rows(w, &v, &dy, 0.3, m),
            );
            assert_eq!(bits(&got.0), bits(&base.0), "{w:?}: gated GELU");
            assert_eq!(bits(&got.1), bits(&base.1), "{w:?}: its gradients");
            assert_eq!(bits(&got.2), bits(&base.2), "{w:?}: softmax");
            assert_eq!(bits(&got.3), bits(&base.3), "{w:?}: its gradients");
        }
    }
}
