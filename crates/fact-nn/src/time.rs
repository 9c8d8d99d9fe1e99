use burn::tensor::{Device, Tensor, TensorData};

/// openpi's sin-cos embedding of the flow time: periods geometric from `min_period` (4e-3) to
/// `max_period` (4.0), `[sin(2 pi t / p), cos(2 pi t / p)]`.
/// `tau`: `(batch)` values; returns `(batch, dim)`. `dim` must be even.
pub fn sincos_time_embedding(tau: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    sincos_embedding(tau, dim, 4e-3, 4.0, device)
}

/// The same embedding with other periods (a checkpoint's `min_period` and `max_period`),
/// computed in f64 as openpi does and rounded to f32.
pub fn sincos_embedding(
    tau: &[f32],
    dim: usize,
    min_p: f64,
    max_p: f64,
    device: &Device,
) -> Tensor<2> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(tau.len() * dim);
    for &t in tau {
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let frac = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = min_p * (max_p / min_p).powf(frac);
            let arg = t as f64 / period * 2.0 * std::f64::consts::PI;
            sin.push(arg.sin() as f32);
            cos.push(arg.cos() as f32);
        }
        out.extend(sin);
        out.extend(cos);
    }
    Tensor::from_data(TensorData::new(out, [tau.len(), dim]), device)
}
