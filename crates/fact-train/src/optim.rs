//! AdamW on host buffers with PyTorch's semantics, global-norm clipping, a warm-up + cosine
//! learning rate, and a weight EMA. Kept on the host so that its whole state goes into the
//! checkpoint and a resumed run continues bit for bit.

use crate::config::OptimConfig;

/// Learning rate for 0-based `step` of `total`: linear warm-up to `lr`, then cosine decay to
/// `lr * final_lr_fraction` at `total`.
pub fn learning_rate(o: &OptimConfig, step: u64, total: u64) -> f64 {
    if o.warmup_steps > 0 && step < o.warmup_steps {
        return o.lr * (step + 1) as f64 / o.warmup_steps as f64;
    }
    let span = total.saturating_sub(o.warmup_steps).max(1) as f64;
    let progress = ((step - o.warmup_steps.min(step)) as f64 / span).min(1.0);
    let floor = o.lr * o.final_lr_fraction;
    floor + (o.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// The L2 norm of all gradients together.
pub fn global_norm(grads: &[Option<Vec<f32>>]) -> f64 {
    grads
        .iter()
        .flatten()
        .map(|g| g.iter().map(|v| (*v as f64) * (*v as f64)).sum::<f64>())
        .sum::<f64>()
        .sqrt()
}

/// The factor that clips a gradient of global norm `norm` to `o.grad_clip` (1 when it is
/// within it or clipping is off).
pub fn clip_scale(o: &OptimConfig, norm: f64) -> f64 {
    if o.grad_clip > 0.0 && norm > o.grad_clip {
        o.grad_clip / (norm + 1e-6)
    } else {
        1.0
    }
}

/// Moment buffers, one per parameter (empty until the parameter first gets a gradient).
#[derive(Debug, Clone, Default)]
pub struct AdamState {
    /// First moments.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
}

impl AdamState {
    /// Buffers for parameters of the given sizes.
    pub fn zeros(sizes: &[usize]) -> Self {
        Self {
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One AdamW step `t` (1-based) at learning rate `lr`; gradients already clipped by
    /// `clip_scale`. Parameters without a gradient (frozen) are left alone.
    pub fn step(
        &mut self,
        o: &OptimConfig,
        t: u64,
        lr: f64,
        clip_scale: f64,
        params: &mut [Vec<f32>],
        grads: &[Option<Vec<f32>>],
    ) {
        let (b1, b2) = (o.beta1, o.beta2);
        let bc1 = 1.0 - b1.powi(t as i32);
        let bc2 = 1.0 - b2.powi(t as i32);
        let decay = (1.0 - lr * o.weight_decay) as f32;
        let (b1f, b2f) = (b1 as f32, b2 as f32);
        let step_size = (lr / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        let eps = o.eps as f32;
        let scale = clip_scale as f32;
        for (i, g) in grads.iter().enumerate() {
            let Some(g) = g else { continue };
            let (p, m, v) = (&mut params[i], &mut self.m[i], &mut self.v[i]);
            for k in 0..p.len() {
                let gk = g[k] * scale;
                m[k] = b1f * m[k] + (1.0 - b1f) * gk;
                v[k] = b2f * v[k] + (1.0 - b2f) * gk * gk;
                p[k] = p[k] * decay - step_size * m[k] / (v[k].sqrt() / bc2_sqrt + eps);
            }
        }
    }
}

/// `ema = decay * ema + (1 - decay) * params`.
pub fn ema_update(ema: &mut [Vec<f32>], params: &[Vec<f32>], decay: f64) {
    let d = decay as f32;
    for (e, p) in ema.iter_mut().zip(params) {
        for (a, b) in e.iter_mut().zip(p) {
            *a = d * *a + (1.0 - d) * b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_shape() {
        let o = OptimConfig {
            lr: 1.0,
            warmup_steps: 10,
            final_lr_fraction: 0.1,
            ..OptimConfig::default()
        };
        assert!((learning_rate(&o, 0, 100) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&o, 9, 100) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&o, 10, 100) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&o, 55, 100) - 0.55).abs() < 1e-12);
        assert!((learning_rate(&o, 100, 100) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn adamw_matches_hand_computation() {
        // One parameter, two steps, PyTorch's AdamW formulas by hand.
        let o = OptimConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            ..OptimConfig::default()
        };
        let mut p = vec![vec![1.0f32]];
        let mut s = AdamState::zeros(&[1]);
        s.step(&o, 1, 0.1, 1.0, &mut p, &[Some(vec![0.5])]);
        // m = 0.05, v = 0.00025, mhat = 0.5, vhat = 0.25 -> p = 1 * (1 - 0.001) - 0.1 * 0.5 / 0.5
        assert!((p[0][0] - (0.999 - 0.1)).abs() < 1e-6, "{}", p[0][0]);
        s.step(&o, 2, 0.1, 1.0, &mut p, &[None]);
        assert!(
            (p[0][0] - 0.899).abs() < 1e-6,
            "frozen parameters do not move"
        );
    }
}
