use burn::tensor::{Device, Tensor, TensorData};

/// Rotary position embedding (Su et al. 2021, "RoFormer") as Gemma applies it to queries and
/// keys: each head's vector is split into halves `(x1, x2)` and rotated by the angles
/// `p * theta^(-2i/dh)`, `y = x cos + [-x2, x1] sin` with `cos` and `sin` repeated over both
/// halves (Hugging Face's `rotate_half` layout, which LeRobot's and openpi's PyTorch models
/// use).
#[derive(Debug, Clone)]
pub struct Rope {
    /// `(batch, 1, len, head_dim)`.
    cos: Tensor<4>,
    /// `(batch, 1, len, head_dim)`.
    sin: Tensor<4>,
}

impl Rope {
    /// Angles for `positions` (`batch * len`, sample-major) with base `theta` (Gemma: 10,000).
    /// Computed on the host in f32 in the reference's order: the inverse frequencies
    /// `1 / theta^(2i/dh)`, their products with the position, then cos and sin.
    pub fn new(
        positions: &[i64],
        batch: usize,
        head_dim: usize,
        theta: f32,
        device: &Device,
    ) -> Self {
        assert!(
            head_dim.is_multiple_of(2) && batch > 0 && positions.len().is_multiple_of(batch),
            "rope: head_dim {head_dim} even, {} positions over {batch} samples",
            positions.len()
        );
        let len = positions.len() / batch;
        let half = head_dim / 2;
        let inv: Vec<f32> = (0..half)
            .map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32))
            .collect();
        let n = positions.len() * head_dim;
        let (mut cos, mut sin) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for &p in positions {
            for _ in 0..2 {
                for &f in &inv {
                    let a = p as f32 * f;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
        let shape = [batch, 1, len, head_dim];
        Self {
            cos: Tensor::from_data(TensorData::new(cos, shape), device),
            sin: Tensor::from_data(TensorData::new(sin, shape), device),
        }
    }

    /// Positions covered per sample.
    pub fn len(&self) -> usize {
        self.cos.dims()[2]
    }

    /// Whether it covers no position.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `x`: `(batch, heads, len, head_dim)`, rotated.
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let dh = x.dims()[3];
        let half = dh / 2;
        let rotated = Tensor::cat(
            vec![
                x.clone().narrow(3, half, half).neg(),
                x.clone().narrow(3, 0, half),
            ],
            3,
        );
        x * self.cos.clone() + rotated * self.sin.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotates_each_half_pair_by_its_angle_and_keeps_norms() {
        let dev = crate::device(crate::DeviceKind::Flex, false);
        let dh = 4;
        let rope = Rope::new(&[0, 3], 1, dh, 10_000.0, &dev);
        let x: Tensor<4> = Tensor::from_data(
            TensorData::new(
                vec![1.0f32, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0, 4.0],
                [1, 1, 2, dh],
            ),
            &dev,
        );
        let y = crate::to_vec(rope.apply(x));
        // Position 0: unchanged.
        for (a, b) in y[..4].iter().zip([1.0, 2.0, 3.0, 4.0]) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        // Position 3: pair (x0, x2) rotated by 3 rad, pair (x1, x3) by 3 / 100 rad.
        let (c0, s0) = (3.0f32.cos(), 3.0f32.sin());
        let (c1, s1) = (0.03f32.cos(), 0.03f32.sin());
        let want = [
            1.0 * c0 - 3.0 * s0,
            2.0 * c1 - 4.0 * s1,
            3.0 * c0 + 1.0 * s0,
            4.0 * c1 + 2.0 * s1,
        ];
        for (a, b) in y[4..].iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{y:?} against {want:?}");
        }
        let norm = |v: &[f32]| v.iter().map(|a| a * a).sum::<f32>();
        assert!((norm(&y[4..]) - 30.0).abs() < 1e-4);
    }
}
