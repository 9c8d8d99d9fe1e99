//! TA-VLA (arXiv 2509.07962) on this backbone: the force history, 10 frames over about 2 s
//! (every third of the 30 previous windows, each mean-pooled to 6 values), flattened to 60
//! values, `Linear(60, 2w)`, swish, `Linear(2w, w)`, one token in the action-expert suffix.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::silu;
use fact_core::{HISTORY_LEN, WRENCH_DIM};
use fact_nn::{Init, Linear};
use serde::{Deserialize, Serialize};

use super::{ForceEncoder, ForceModule, MethodSpec, WrenchInput, zero_gates};
use crate::force::ForceConditioning;
use crate::force::ForceDims;

/// TA-VLA's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaVlaConfig {
    /// History frames (taken evenly from the 30 previous windows, newest last).
    pub frames: usize,
}

impl Default for TaVlaConfig {
    fn default() -> Self {
        Self { frames: 10 }
    }
}

impl MethodSpec for TaVlaConfig {
    fn label(&self) -> String {
        "tavla".into()
    }

    fn build(&self, init: &mut Init, dims: &ForceDims) -> ForceModule {
        ForceModule::TaVla(TaVlaEncoder::new(init, self, dims))
    }

    fn counts(&self, dims: &ForceDims) -> Vec<(&'static str, usize)> {
        TaVlaEncoder::counts(self, dims)
    }

    fn extra_tokens(&self) -> usize {
        1
    }

    fn validate(&self, _dims: &ForceDims) -> Result<(), (&'static str, String)> {
        if self.frames == 0 || self.frames > HISTORY_LEN {
            return Err((
                "force.frames",
                format!("must be between 1 and {HISTORY_LEN}, got {}", self.frames),
            ));
        }
        Ok(())
    }

    fn encoder_macs(&self, dims: &ForceDims, _window_cache: bool) -> u64 {
        let w = dims.d_expert as u64;
        (self.frames * WRENCH_DIM) as u64 * 2 * w + 2 * w * w
    }
}

/// TA-VLA's encoder.
#[derive(Module, Debug)]
pub struct TaVlaEncoder {
    /// `(frames * 6, 2 d_expert)`.
    pub l1: Linear,
    /// `(2 d_expert, d_expert)`.
    pub l2: Linear,
    /// `(layers, heads * head_dim)`, zero-initialised gates on the actions' attention to the token.
    pub attn_gates: Param<Tensor<2>>,
    /// Frames used.
    pub frames: usize,
}

impl TaVlaEncoder {
    /// Build from the policy config.
    pub fn new(init: &mut Init, t: &TaVlaConfig, c: &ForceDims) -> Self {
        let w = c.d_expert;
        Self {
            l1: Linear::new(init, t.frames * WRENCH_DIM, 2 * w, true),
            l2: Linear::new(init, 2 * w, w, true),
            attn_gates: zero_gates(init, c),
            frames: t.frames,
        }
    }

    /// Parameter counts.
    pub fn counts(t: &TaVlaConfig, c: &ForceDims) -> Vec<(&'static str, usize)> {
        let w = c.d_expert;
        vec![(
            "force.tavla",
            Linear::count(t.frames * WRENCH_DIM, 2 * w, true)
                + Linear::count(2 * w, w, true)
                + c.layers * c.heads * c.head_dim,
        )]
    }
}

impl ForceEncoder for TaVlaEncoder {
    fn encode(&self, c: &ForceDims, input: &WrenchInput) -> ForceConditioning {
        let [b, _, _] = input.current.dims();
        // (b * 30, 27, 6) -> per-window means (b, 30, 6) -> frames evenly spaced, newest last.
        let means: Tensor<3> =
            input
                .history
                .clone()
                .mean_dim(1)
                .reshape([b, HISTORY_LEN, WRENCH_DIM]);
        let stride = (HISTORY_LEN / self.frames.max(1)).max(1);
        let picks: Vec<Tensor<3>> = (0..self.frames)
            .map(|k| {
                let idx = HISTORY_LEN - 1 - (self.frames - 1 - k) * stride;
                means.clone().narrow(1, idx, 1)
            })
            .collect();
        let flat: Tensor<2> = Tensor::cat(picks, 1).reshape([b, self.frames * WRENCH_DIM]);
        let token = self
            .l2
            .forward(silu(self.l1.forward(flat)))
            .reshape([b, 1, c.d_expert]);
        ForceConditioning {
            extra_tokens: Some(token),
            delta_gamma: None,
            extra_gates: Some(self.attn_gates.val().unsqueeze()),
        }
    }
}
