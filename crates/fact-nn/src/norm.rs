use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::{Init, Linear};

pub(crate) const EPS: f64 = 1e-6;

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
        self.modulation(delta_gamma).apply(x).0
    }

    /// The norm's scale `1 + w (+ delta_gamma)`, `(1 or batch, 1, d)`; no shift, no gate.
    pub fn modulation(&self, delta_gamma: Option<&Tensor<2>>) -> Modulation {
        let d = self.weight.shape().dims::<1>()[0];
        let mut scale: Tensor<3> = self.weight.val().add_scalar(1.0).reshape([1, 1, d]);
        if let Some(dg) = delta_gamma {
            let [b, _] = dg.dims();
            scale = scale + dg.clone().reshape([b, 1, d]);
        }
        Modulation {
            scale,
            shift: None,
            gate: None,
        }
    }
}

/// What a norm does to a group of rows: `y = rms(x) * scale + shift`, and the gate its
/// sublayer's residual takes (`x + gate * sublayer(y)`; none means 1). Each of `scale`,
/// `shift`, `gate` is `(1 or batch, 1, d)`, broadcast over the rows. The one place the norms'
/// arithmetic is written: [`RmsNorm`] and [`AdaRmsNorm`] give their modulation, and the
/// policy's fused sampler builds the same from its one-matmul modulation of every norm.
#[derive(Debug, Clone)]
pub struct Modulation {
    /// The multiplier of `rms(x)`, one included.
    pub scale: Tensor<3>,
    /// Added after the scale.
    pub shift: Option<Tensor<3>>,
    /// The residual gate.
    pub gate: Option<Tensor<3>>,
}

impl Modulation {
    /// `x`: `(batch, len, d)` -> `y` and the gate.
    pub fn apply(&self, x: Tensor<3>) -> (Tensor<3>, Option<Tensor<3>>) {
        // One fused kernel (norm, scale and shift) on the CPU; a plain norm's shift is zero.
        let shift = self.shift.clone().unwrap_or_else(|| {
            let d = x.dims()[2];
            Tensor::zeros([1, 1, d], &x.device())
        });
        (
            crate::rms_modulate(x, self.scale.clone(), shift),
            self.gate.clone(),
        )
    }
}

/// A norm over a sequence whose first rows take another modulation than the rest: the
/// policy's suffix, whose context tokens (force history, pi0's state) take no time condition
/// while its action tokens do.
#[derive(Debug, Clone)]
pub struct RowModulation {
    /// The first `lead.0` rows' modulation, if they differ.
    pub lead: Option<(usize, Modulation)>,
    /// Every other row's.
    pub rest: Modulation,
}

impl RowModulation {
    /// One modulation for every row.
    pub fn all(m: Modulation) -> Self {
        Self {
            lead: None,
            rest: m,
        }
    }

    /// `x`: `(batch, len, d)` -> `y` and the gate; with a lead the gate is `(batch, len, d)`
    /// (when both parts have one).
    pub fn apply(&self, x: Tensor<3>) -> (Tensor<3>, Option<Tensor<3>>) {
        let Some((n, lead)) = &self.lead else {
            return self.rest.apply(x);
        };
        let [b, len, d] = x.dims();
        let (yl, gl) = lead.apply(x.clone().narrow(1, 0, *n));
        let (yr, gr) = self.rest.apply(x.narrow(1, *n, len - n));
        let gate = match (gl, gr) {
            (Some(gl), Some(gr)) => Some(Tensor::cat(
                vec![gl.expand([b, *n, d]), gr.expand([b, len - n, d])],
                1,
            )),
            _ => None,
        };
        (Tensor::cat(vec![yl, yr], 1), gate)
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
        let (y, g) = self.modulation(Some(cond), delta_gamma).apply(x);
        (y, g.expect("adaptive norms gate"))
    }

    /// Scale `1 + scale + delta_gamma`, shift and gate from `cond` `(batch, cond_dim)`, or
    /// from the bias alone without a condition (`(1 or batch, 1, d)` each).
    pub fn modulation(
        &self,
        cond: Option<&Tensor<2>>,
        delta_gamma: Option<&Tensor<2>>,
    ) -> Modulation {
        let d = self.modulation.d_out() / 3;
        let m: Tensor<3> = match cond {
            Some(cond) => {
                let [b, _] = cond.dims();
                self.modulation.forward(cond.clone()).reshape([b, 1, 3 * d])
            }
            None => match &self.modulation.bias {
                Some(b) => b.val().reshape([1, 1, 3 * d]),
                None => Tensor::zeros([1, 1, 3 * d], &self.modulation.weight.device()),
            },
        };
        let mut scale = m.clone().narrow(2, 0, d);
        let shift = m.clone().narrow(2, d, d);
        let gate = m.narrow(2, 2 * d, d);
        if let Some(dg) = delta_gamma {
            let [b, _] = dg.dims();
            scale = scale + dg.clone().reshape([b, 1, d]);
        }
        Modulation {
            scale: scale.add_scalar(1.0),
            shift: Some(shift),
            gate: Some(gate),
        }
    }
}

/// Layer normalisation with a learned scale and bias, `(x - mean) / sqrt(var + eps) * w + b`
/// over the last axis, the variance biased (PyTorch's `nn.LayerNorm`; SigLIP's norms, eps
/// 1e-6).
#[derive(Module, Debug)]
pub struct LayerNorm {
    /// `(d)`, one at initialisation.
    pub weight: Param<Tensor<1>>,
    /// `(d)`, zero at initialisation.
    pub bias: Param<Tensor<1>>,
}

impl LayerNorm {
    /// A norm of width `d`.
    pub fn new(init: &mut Init, d: usize) -> Self {
        Self {
            weight: init.constant([d], 1.0),
            bias: init.zeros([d]),
        }
    }

    /// `x`: `(batch, len, d)`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let d = self.weight.shape().dims::<1>()[0];
        let centred = x.clone() - x.mean_dim(2);
        let var = (centred.clone() * centred.clone()).mean_dim(2);
        let y = centred * var.add_scalar(EPS).powf_scalar(-0.5);
        y * self.weight.val().reshape([1, 1, d]) + self.bias.val().reshape([1, 1, d])
    }
}
