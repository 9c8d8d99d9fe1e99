use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::{Init, Linear};

const EPS: f64 = 1e-6;

/// `x / sqrt(mean(x^2) + 1e-6)` over the last axis. `x`: `(batch, len, d)`.
pub fn rms_normalize(x: Tensor<3>) -> Tensor<3> {
    let inv = (x.clone() * x.clone())
        .mean_dim(2)
        .add_scalar(EPS)
        .powf_scalar(-0.5);
    x * inv
}

/// Gemma's RMSNorm: `rms(x) * (1 + w)`, `w` zero-initialised, plus an optional per-sample
/// scale correction (FACT's delta-gamma on the pi0 expert).
#[derive(Module, Debug)]
pub struct RmsNorm {
    /// `(d)`, zero at initialisation (identity scale).
    pub weight: Param<Tensor<1>>,
}

impl RmsNorm {
    /// A norm of width `d`.
    pub fn new(init: &mut Init, d: usize) -> Self {
        Self {
            weight: init.zeros([d]),
        }
    }

    /// `x`: `(batch, len, d)`; `delta_gamma`: `(batch, d)` added to the scale.
    pub fn forward(&self, x: Tensor<3>, delta_gamma: Option<&Tensor<2>>) -> Tensor<3> {
        let d = self.weight.shape().dims::<1>()[0];
        let mut scale: Tensor<3> = self.weight.val().add_scalar(1.0).reshape([1, 1, d]);
        if let Some(dg) = delta_gamma {
            let [b, _] = dg.dims();
            scale = scale + dg.clone().reshape([b, 1, d]);
        }
        rms_normalize(x) * scale
    }
}

/// Adaptive RMSNorm as in pi0.5: a zero-initialised `Dense(cond -> 3d)` gives scale, shift and
/// gate; `y = rms(x) * (1 + scale + delta_gamma) + shift`, and the caller's residual is
/// `x + gate * sublayer(y)`. At initialisation scale = shift = gate = 0, so a residual block
/// built on it is the identity.
#[derive(Module, Debug)]
pub struct AdaRmsNorm {
    /// `(cond_dim, 3 d)` and `(3 d)`, zero-initialised.
    pub modulation: Linear,
}

impl AdaRmsNorm {
    /// A norm of width `d` conditioned on a `cond_dim` vector.
    pub fn new(init: &mut Init, d: usize, cond_dim: usize) -> Self {
        Self {
            modulation: Linear::zeros(init, cond_dim, 3 * d, true),
        }
    }

    /// Parameter count, without building it.
    pub fn count(d: usize, cond_dim: usize) -> usize {
        Linear::count(cond_dim, 3 * d, true)
    }

    /// `x`: `(batch, len, d)`, `cond`: `(batch, cond_dim)`, `delta_gamma`: `(batch, d)`.
    /// Returns `y` `(batch, len, d)` and the gate `(batch, 1, d)`.
    pub fn forward(
        &self,
        x: Tensor<3>,
        cond: &Tensor<2>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> (Tensor<3>, Tensor<3>) {
        let [b, _] = cond.dims();
        let d = self.modulation.d_out() / 3;
        let m = self.modulation.forward(cond.clone()).reshape([b, 1, 3 * d]);
        let mut scale = m.clone().narrow(2, 0, d);
        let shift = m.clone().narrow(2, d, d);
        let gate = m.narrow(2, 2 * d, d);
        if let Some(dg) = delta_gamma {
            scale = scale + dg.clone().reshape([b, 1, d]);
        }
        (rms_normalize(x) * scale.add_scalar(1.0) + shift, gate)
    }

    /// The norm without a time condition, for time-independent context tokens: only the
    /// modulation's bias acts (as for a zero condition vector), plus `delta_gamma`.
    /// `x`: `(batch, len, d)`; returns `y` and the gate `(1 or batch, 1, d)`.
    pub fn forward_static(
        &self,
        x: Tensor<3>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> (Tensor<3>, Tensor<3>) {
        let d = self.modulation.d_out() / 3;
        let m: Tensor<3> = match &self.modulation.bias {
            Some(b) => b.val().reshape([1, 1, 3 * d]),
            None => Tensor::zeros([1, 1, 3 * d], &x.device()),
        };
        let mut scale = m.clone().narrow(2, 0, d);
        let shift = m.clone().narrow(2, d, d);
        let gate = m.narrow(2, 2 * d, d);
        if let Some(dg) = delta_gamma {
            let [b, _] = dg.dims();
            scale = scale + dg.clone().reshape([b, 1, d]);
        }
        (rms_normalize(x) * scale.add_scalar(1.0) + shift, gate)
    }
}
