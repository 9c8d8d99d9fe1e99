//! ForceVLA (arXiv 2505.22159) on this backbone: the current F/T reading (the window's mean,
//! 6 values) becomes one token through `Linear(6, d_backbone)`; LIMoE, one pre-LN transformer
//! encoder block over the backbone's prefix output plus that token whose feed-forward part is a
//! 4-expert top-1 mixture of experts, then `Dense(d_backbone -> d_expert)`; its output at the last
//! `horizon` positions is added to the action expert's output before the action head.
//!
//! Departures, for determinism and simplicity: every expert is evaluated and the top-1 choice
//! applied as a mask, so no token is dropped (capacity is unbounded, not 1.0), and there is no
//! router jitter. The final Dense is zero-initialised, so a fresh ForceVLA acts like its base.

use burn::module::Module;
use burn::tensor::activation::softmax;
use burn::tensor::{Tensor, TensorData};
use fact_core::WRENCH_DIM;
use fact_nn::{GatedMlp, Init, Linear, RmsNorm, sdpa};
use serde::{Deserialize, Serialize};

use super::{ForceEncoder, ForceModule, MethodSpec, WrenchInput};
use crate::force::ForceDims;
use fact_nn::{merge_heads, split_heads};

/// ForceVLA's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForceVlaConfig {
    /// Experts in the mixture.
    pub experts: usize,
    /// Hidden width of each expert's gated MLP (0: half the backbone width, which puts the
    /// added parameters at pi0.5's widths near the paper's 45 M).
    pub expert_hidden: usize,
}

impl Default for ForceVlaConfig {
    fn default() -> Self {
        Self {
            experts: 4,
            expert_hidden: 0,
        }
    }
}

impl ForceVlaConfig {
    fn hidden(&self, c: &ForceDims) -> usize {
        if self.expert_hidden == 0 {
            (c.d_backbone / 2).max(1)
        } else {
            self.expert_hidden
        }
    }
}

impl MethodSpec for ForceVlaConfig {
    fn label(&self) -> String {
        "forcevla".into()
    }

    fn build(&self, init: &mut Init, dims: &ForceDims) -> ForceModule {
        ForceModule::ForceVla(ForceVlaEncoder::new(init, self, dims))
    }

    fn counts(&self, dims: &ForceDims) -> Vec<(&'static str, usize)> {
        ForceVlaEncoder::counts(self, dims)
    }

    fn reads_prefix_output(&self) -> bool {
        true
    }

    fn validate(&self, dims: &ForceDims) -> Result<(), (&'static str, String)> {
        if self.experts == 0 || dims.horizon > dims.prefix_len + 1 {
            return Err((
                "force.experts",
                format!(
                    "ForceVLA needs at least one expert and horizon <= prefix + 1 = {}, got {} experts, horizon {}",
                    dims.prefix_len + 1,
                    self.experts,
                    dims.horizon
                ),
            ));
        }
        Ok(())
    }

    fn encoder_macs(&self, dims: &ForceDims, _window_cache: bool) -> u64 {
        let u = |x: usize| x as u64;
        let (db, de) = (u(dims.d_backbone), u(dims.d_expert));
        let l = u(dims.prefix_len) + 1;
        let eh = u(self.hidden(dims));
        let hq = u(dims.heads * dims.head_dim);
        let mlp = 3 * db * eh;
        // Every expert runs on every token (the top-1 choice is a mask).
        u(WRENCH_DIM) * db
            + l * (3 * db * hq + hq * db + db * u(self.experts) + u(self.experts) * mlp)
            + 2 * l * l * hq
            + l * db * de
    }
}

/// ForceVLA's encoder and LIMoE block.
#[derive(Module, Debug)]
pub struct ForceVlaEncoder {
    /// `(6, d_backbone)`: the force token.
    pub token: Linear,
    /// Pre-attention norm.
    pub norm1: RmsNorm,
    /// `(d_backbone, 3 heads * head_dim)` query, key, value.
    pub qkv: Linear,
    /// `(heads * head_dim, d_backbone)`.
    pub out: Linear,
    /// Pre-MoE norm.
    pub norm2: RmsNorm,
    /// `(d_backbone, experts)` router.
    pub router: Linear,
    /// The experts.
    pub experts: Vec<GatedMlp>,
    /// `(d_backbone, d_expert)`, zero-initialised.
    pub to_expert: Linear,
}

impl ForceVlaEncoder {
    /// Build from the policy config.
    pub fn new(init: &mut Init, f: &ForceVlaConfig, c: &ForceDims) -> Self {
        let d = c.d_backbone;
        let hd = c.heads * c.head_dim;
        Self {
            token: Linear::new(init, WRENCH_DIM, d, true),
            norm1: RmsNorm::new(init, d),
            qkv: Linear::new(init, d, 3 * hd, false),
            out: Linear::new(init, hd, d, false),
            norm2: RmsNorm::new(init, d),
            router: Linear::new(init, d, f.experts, false),
            experts: (0..f.experts)
                .map(|_| GatedMlp::new(init, d, f.hidden(c)))
                .collect(),
            to_expert: Linear::zeros(init, d, c.d_expert, true),
        }
    }

    /// Parameter counts.
    pub fn counts(f: &ForceVlaConfig, c: &ForceDims) -> Vec<(&'static str, usize)> {
        let d = c.d_backbone;
        let hd = c.heads * c.head_dim;
        vec![
            ("force.forcevla.token", Linear::count(WRENCH_DIM, d, true)),
            (
                "force.forcevla.limoe",
                2 * d
                    + Linear::count(d, 3 * hd, false)
                    + Linear::count(hd, d, false)
                    + Linear::count(d, f.experts, false)
                    + f.experts * GatedMlp::count(d, f.hidden(c))
                    + Linear::count(d, c.d_expert, true),
            ),
        ]
    }
}

/// ForceVLA acts after the expert, through the offset; it gives no conditioning.
impl ForceEncoder for ForceVlaEncoder {
    /// The offset added to the expert's output before the action head, `(batch, horizon,
    /// d_expert)`, from the prefix output `(batch, prefix_len, d_backbone)`.
    fn action_offset(
        &self,
        c: &ForceDims,
        prefix: Tensor<3>,
        input: &WrenchInput,
    ) -> Option<Tensor<3>> {
        let [b, lp, d] = prefix.dims();
        let reading: Tensor<2> = input.current.clone().mean_dim(1).reshape([b, WRENCH_DIM]);
        let token = self.token.forward(reading).reshape([b, 1, d]);
        let x = Tensor::cat(vec![prefix, token], 1);
        let l = lp + 1;
        // Pre-LN self-attention.
        let hd = c.heads * c.head_dim;
        let y = self.qkv.forward(self.norm1.forward(x.clone(), None));
        let q = split_heads(y.clone().narrow(2, 0, hd), c.heads, c.head_dim);
        let k = split_heads(y.clone().narrow(2, hd, hd), c.heads, c.head_dim);
        let v = split_heads(y.narrow(2, 2 * hd, hd), c.heads, c.head_dim);
        let x = x + self.out.forward(merge_heads(sdpa(q, k, v, None)));
        // Pre-LN top-1 mixture of experts.
        let h = self.norm2.forward(x.clone(), None);
        let probs = softmax(self.router.forward(h.clone()), 2);
        let p = fact_nn::to_vec(probs.clone().detach());
        let e = self.experts.len();
        let mut onehot = vec![0.0f32; b * l * e];
        for (t, row) in p.chunks(e).enumerate() {
            let best = row
                .iter()
                .enumerate()
                .fold(0, |bi, (i, v)| if *v > row[bi] { i } else { bi });
            onehot[t * e + best] = 1.0;
        }
        let mask = Tensor::<3>::from_data(TensorData::new(onehot, [b, l, e]), &x.device());
        let weights = probs * mask;
        let mut moe = Tensor::<3>::zeros([b, l, d], &x.device());
        for (i, expert) in self.experts.iter().enumerate() {
            moe = moe + expert.forward(h.clone()) * weights.clone().narrow(2, i, 1);
        }
        let x = x + moe;
        let out = self.to_expert.forward(x);
        Some(out.narrow(1, l - c.horizon, c.horizon))
    }
}
