use burn::tensor::Tensor;

/// A per-sample gradient gate: the forward value is `x` unchanged, but the gradient reaching
/// `x` is multiplied by `mask` (0 or 1 per sample), `detach(x) + mask * (x - detach(x))`.
/// `x`: `(batch, d)`, `mask`: `(batch)` of 0.0 / 1.0.
pub fn contact_gate(x: Tensor<2>, mask: &[f32]) -> Tensor<2> {
    let [b, _] = x.dims();
    let device = x.device();
    let m: Tensor<2> = Tensor::<1>::from_floats(mask, &device).reshape([b, 1]);
    let frozen = x.clone().detach();
    frozen.clone() + (x - frozen) * m
}
