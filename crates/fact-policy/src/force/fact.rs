//! FACT's time-aware force injection (paper section 4.2):
//! - contact state: the current window (27 x 6) mean-pooled to 6 values, a two-layer MLP and a
//!   zero-initialised projection W_gamma to a delta-gamma of the expert's width, shared by all
//!   layers and added to every adaptive norm's scale;
//! - contact history: each of the 30 previous windows encoded by one shared causal TCN (4
//!   dilated residual blocks, kernel 3, dilations 1, 2, 4, 8, hidden 64), its last step
//!   projected to a token; the 30 tokens are prepended to the action expert's input. The
//!   paper's appendix has the TCN ingest "both the current 27-sample window and the H = 30 past
//!   windows", so the current window is a 31st token ([`FactConfig::current_token`]): the mean
//!   the contact-state path sees keeps a few-millisecond click as a 10-15 % dip, the TCN sees its
//!   shape on the very step it happens;
//! - contact gating: for samples whose current window shows no contact (force magnitude under
//!   0.5 N, see [`window_in_contact`](super::window_in_contact)) no gradient reaches any
//!   encoder parameter, while the forward pass is unchanged.

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::silu;
use fact_core::{HISTORY_LEN, WINDOW_LEN, WRENCH_DIM};
use fact_nn::{CausalTcn, Init, Linear, contact_gate};
use serde::{Deserialize, Serialize};

use super::{ForceEncoder, ForceModule, MethodSpec, WrenchInput, zero_gates};
use crate::force::ForceConditioning;
use crate::force::ForceDims;

/// FACT's settings, with the paper's ablation switches (table 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FactConfig {
    /// Use the current reading (delta-gamma); false is "w/o curr. read".
    pub current: bool,
    /// Use the history tokens; false is "w/o history".
    pub history: bool,
    /// Gate gradients on non-contact samples; false is "w/o grad th".
    pub gate: bool,
    /// Contact threshold delta (N).
    pub contact_threshold: f32,
    /// Hidden width of the contact-state MLP (0: the expert width).
    pub mlp_hidden: usize,
    /// TCN hidden width.
    pub tcn_hidden: usize,
    /// TCN residual blocks (dilations 1, 2, 4, ...).
    pub tcn_blocks: usize,
    /// TCN kernel size.
    pub tcn_kernel: usize,
    /// The current window also passes the TCN, as a 31st token after the history's 30 (the
    /// paper's appendix). Checkpoints written before this setting existed read as false.
    pub current_token: bool,
    /// A linear head reads the action chunk from the force tokens alone (the history's and
    /// the current window's, behind the contact gate like every encoder output), so that an
    /// auxiliary loss (`force_aux` in a training config) can teach the TCN what in the F/T
    /// predicts the actions. Not in the paper: its flow loss alone has to find, say, a key's
    /// click from the few frames that hold one. The head feeds nothing else and runs only in
    /// training ([`ForceModule::predicted_actions`](super::ForceModule::predicted_actions));
    /// false (the default) builds no head.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub predict_actions: bool,
    /// How the TCN's steps over a window become its token: `last` (the paper: the last,
    /// causal step) or `max` (each feature's largest value over the window's steps, so that a
    /// detector firing on a few-millisecond click anywhere in the window reaches the token
    /// alike; not in the paper).
    #[serde(skip_serializing_if = "TcnPool::is_last")]
    pub pool: TcnPool,
    /// A hand-made click feature: each window's token gets this many times the window's
    /// largest fall of `fz` (the fall below the running maximum of the window's normalised
    /// `fz`) added to every channel, so that every fall points the same way in the expert.
    /// Not in the paper: the TCN trained by the flow loss alone does not find the key's click
    /// from a hundred demonstrations (`reports/fall-probe/`). 0 (the default) adds nothing.
    #[serde(skip_serializing_if = "is_zero")]
    pub fall_feature: f32,
    /// A hand-made click latch on the contact-state path: its MLP reads, beside the current
    /// window's mean, this many times the largest fall of `fz` (as in
    /// [`fall_feature`](Self::fall_feature)) over the current window and the 30 history
    /// windows, so "a click in the last two seconds" reaches every adaptive norm's scale
    /// through delta-gamma, without the history tokens' attention. Not in the paper. 0 (the
    /// default) adds nothing and keeps the MLP's first layer `(6, hidden)`.
    #[serde(skip_serializing_if = "is_zero")]
    pub fall_gamma: f32,
    /// A flow-time gate on the force path's gradient, beside the contact gate: in training, a
    /// sample whose flow time tau lies below this passes no gradient into the force modules
    /// (their values still reach the expert). At small tau the noisy chunk already shows
    /// which way the chunk goes, and three quarters of the force path's gradient under the
    /// Logit-Normal schedule comes from tau < 0.2 (`reports/fall-probe/`). Not in the paper;
    /// needs `gate = true`. 0 (the default) gates nothing.
    #[serde(skip_serializing_if = "is_zero")]
    pub tau_gate: f32,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

/// A hand-made feature's weight `w` (field `field`): finite and at least 0, and nonzero only
/// where the path it feeds is on (`path_on`; `needs` says which).
fn hand_made_weight(
    field: &'static str,
    w: f32,
    path_on: bool,
    needs: &str,
) -> Result<(), (&'static str, String)> {
    if !w.is_finite() || w < 0.0 {
        return Err((field, format!("must be a finite weight >= 0, got {w}")));
    }
    if w > 0.0 && !path_on {
        return Err((field, needs.into()));
    }
    Ok(())
}

/// How a window's TCN steps become one token ([`FactConfig::pool`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TcnPool {
    /// The last (causal) step: the paper's.
    #[default]
    Last,
    /// Each feature's maximum over the window's steps.
    Max,
}

impl TcnPool {
    fn is_last(&self) -> bool {
        *self == Self::Last
    }
}

impl Default for FactConfig {
    fn default() -> Self {
        Self {
            current: true,
            history: true,
            gate: true,
            contact_threshold: 0.5,
            mlp_hidden: 0,
            tcn_hidden: 64,
            tcn_blocks: 4,
            tcn_kernel: 3,
            current_token: true,
            predict_actions: false,
            pool: TcnPool::Last,
            fall_feature: 0.0,
            fall_gamma: 0.0,
            tau_gate: 0.0,
        }
    }
}

impl FactConfig {
    /// Tokens the history path adds to the expert's context: 30, or 31 with the current
    /// window's; 0 without history.
    pub fn tokens(&self) -> usize {
        if self.history {
            HISTORY_LEN + usize::from(self.current_token)
        } else {
            0
        }
    }

    /// Inputs of the contact-state MLP: the window's 6 means, and the click latch.
    fn state_inputs(&self) -> usize {
        WRENCH_DIM + usize::from(self.fall_gamma > 0.0)
    }

    fn hidden(&self, c: &ForceDims) -> usize {
        if self.mlp_hidden == 0 {
            c.d_expert
        } else {
            self.mlp_hidden
        }
    }
}

impl MethodSpec for FactConfig {
    /// `fact`, or `fact-no-gate`, `fact-no-current`, `fact-no-history`.
    fn label(&self) -> String {
        let mut s = "fact".to_string();
        if !self.gate {
            s += "-no-gate";
        }
        if !self.current {
            s += "-no-current";
        }
        if !self.history {
            s += "-no-history";
        }
        s
    }

    fn build(&self, init: &mut Init, dims: &ForceDims) -> ForceModule {
        ForceModule::Fact(FactEncoder::new(init, self, dims))
    }

    fn counts(&self, dims: &ForceDims) -> Vec<(&'static str, usize)> {
        FactEncoder::counts(self, dims)
    }

    fn extra_tokens(&self) -> usize {
        self.tokens()
    }

    fn contact_threshold(&self) -> f32 {
        self.contact_threshold
    }

    fn tau_gate(&self) -> f32 {
        if self.gate { self.tau_gate } else { 0.0 }
    }

    fn encodes_windows(&self) -> bool {
        self.history
    }

    fn validate(&self, _dims: &ForceDims) -> Result<(), (&'static str, String)> {
        if self.predict_actions && !self.history {
            return Err((
                "force.predict_actions",
                "the head reads the history tokens: predict_actions needs history = true".into(),
            ));
        }
        if self.tcn_blocks == 0 || self.tcn_hidden == 0 || self.tcn_kernel == 0 {
            return Err((
                "force.tcn_*",
                format!(
                    "tcn_blocks, tcn_hidden and tcn_kernel must be at least 1, got {}, {}, {}",
                    self.tcn_blocks, self.tcn_hidden, self.tcn_kernel
                ),
            ));
        }
        hand_made_weight(
            "force.fall_feature",
            self.fall_feature,
            self.history,
            "the feature is added to the history tokens: it needs history = true",
        )?;
        hand_made_weight(
            "force.fall_gamma",
            self.fall_gamma,
            self.current,
            "the latch is read by the contact-state MLP: it needs current = true",
        )?;
        if !(0.0..1.0).contains(&self.tau_gate) {
            return Err((
                "force.tau_gate",
                format!("must be in [0, 1), got {}", self.tau_gate),
            ));
        }
        if self.tau_gate > 0.0 && !self.gate {
            return Err((
                "force.tau_gate",
                "the flow-time gate acts through the contact gate: it needs gate = true".into(),
            ));
        }
        if self.contact_threshold.is_nan() || self.contact_threshold < 0.0 {
            return Err((
                "force.contact_threshold",
                format!("must be >= 0, got {}", self.contact_threshold),
            ));
        }
        Ok(())
    }

    fn encoder_macs(&self, dims: &ForceDims, window_cache: bool) -> u64 {
        let u = |x: usize| x as u64;
        let de = u(dims.d_expert);
        let hidden = u(self.hidden(dims));
        let current = if self.current {
            u(self.state_inputs()) * hidden + hidden * hidden + hidden * de
        } else {
            0
        };
        let history = if self.history {
            let (t, k, th) = (u(WINDOW_LEN), u(self.tcn_kernel), u(self.tcn_hidden));
            let tcn: u64 = match self.pool {
                // Only the last step's receptive field is computed.
                TcnPool::Last => CausalTcn::last_step_macs(
                    WRENCH_DIM,
                    self.tcn_hidden,
                    self.tcn_blocks,
                    self.tcn_kernel,
                    WINDOW_LEN,
                ),
                // Every step, for the maximum over them.
                TcnPool::Max => (0..self.tcn_blocks)
                    .map(|i| {
                        let cin = if i == 0 { u(WRENCH_DIM) } else { th };
                        let skip = if cin != th { cin * th } else { 0 };
                        t * (k * cin * th + k * th * th + skip)
                    })
                    .sum(),
            };
            // One new window per call (the current one, or the newest history window without
            // the current token), the others from the window cache; force-to-noise draws
            // fresh windows each call, so all of them run.
            let windows = if window_cache { 1 } else { u(self.tokens()) };
            windows * (tcn + th * de)
        } else {
            0
        };
        current + history
    }
}

/// FACT's encoder.
#[derive(Module, Debug)]
pub struct FactEncoder {
    /// Contact-state MLP, first layer `(6, hidden)`.
    pub state1: Option<Linear>,
    /// Contact-state MLP, second layer `(hidden, hidden)`.
    pub state2: Option<Linear>,
    /// W_gamma `(hidden, d_expert)`, zero-initialised.
    pub w_gamma: Option<Linear>,
    /// Shared causal TCN over each history window.
    pub tcn: Option<CausalTcn>,
    /// TCN output to a token `(tcn_hidden, d_expert)`.
    pub token: Option<Linear>,
    /// `(layers, heads * head_dim)`: zero-initialised gates on the actions' attention to the
    /// history tokens.
    pub attn_gates: Option<Param<Tensor<2>>>,
    /// The auxiliary head `(tokens * d_expert, horizon * action_dim)`
    /// ([`FactConfig::predict_actions`]).
    pub predict: Option<Linear>,
    /// Whether the contact gate is on.
    pub gate: bool,
    /// Whether the current window is a token too.
    pub current_token: bool,
    /// How the TCN's steps are pooled.
    #[module(skip)]
    pub pool: TcnPool,
    /// The weight of the hand-made fall feature ([`FactConfig::fall_feature`]).
    #[module(skip)]
    pub fall_feature: f32,
    /// The weight of the click latch ([`FactConfig::fall_gamma`]).
    #[module(skip)]
    pub fall_gamma: f32,
}

impl FactEncoder {
    /// Build from the policy config.
    pub fn new(init: &mut Init, f: &FactConfig, c: &ForceDims) -> Self {
        let h = f.hidden(c);
        let (state1, state2, w_gamma) = if f.current {
            (
                Some(Linear::new(init, f.state_inputs(), h, true)),
                Some(Linear::new(init, h, h, true)),
                Some(Linear::zeros(init, h, c.d_expert, true)),
            )
        } else {
            (None, None, None)
        };
        let (tcn, token, attn_gates) = if f.history {
            (
                Some(CausalTcn::new(
                    init,
                    WRENCH_DIM,
                    f.tcn_hidden,
                    f.tcn_blocks,
                    f.tcn_kernel,
                )),
                Some(Linear::new(init, f.tcn_hidden, c.d_expert, true)),
                Some(zero_gates(init, c)),
            )
        } else {
            (None, None, None)
        };
        // Drawn last, so that every other weight is the same with and without it.
        let predict = (f.predict_actions && f.history).then(|| {
            Linear::new(
                init,
                f.tokens() * c.d_expert,
                c.horizon * c.action_dim,
                true,
            )
        });
        Self {
            state1,
            state2,
            w_gamma,
            tcn,
            token,
            attn_gates,
            predict,
            gate: f.gate,
            current_token: f.current_token && f.history,
            pool: f.pool,
            fall_feature: f.fall_feature,
            fall_gamma: f.fall_gamma,
        }
    }

    /// Parameter counts per part.
    pub fn counts(f: &FactConfig, c: &ForceDims) -> Vec<(&'static str, usize)> {
        let h = f.hidden(c);
        let mut v = Vec::new();
        if f.current {
            v.push((
                "force.fact.current",
                Linear::count(f.state_inputs(), h, true)
                    + Linear::count(h, h, true)
                    + Linear::count(h, c.d_expert, true),
            ));
        }
        if f.history {
            v.push((
                "force.fact.history",
                CausalTcn::count(WRENCH_DIM, f.tcn_hidden, f.tcn_blocks, f.tcn_kernel)
                    + Linear::count(f.tcn_hidden, c.d_expert, true)
                    + c.layers * c.heads * c.head_dim,
            ));
            if f.predict_actions {
                v.push((
                    "force.fact.predict",
                    Linear::count(f.tokens() * c.d_expert, c.horizon * c.action_dim, true),
                ));
            }
        }
        v
    }
}

impl FactEncoder {
    /// One token per window of `windows` (`(n, 27, 6)`, its host copy `host`), `(n, d_expert)`:
    /// the TCN's last (causal) step projected. With a [`WindowCache`](super::WindowCache) only
    /// windows not seen before run (a rollout's current window is its next step's newest
    /// history window, so the current token costs nothing more).
    fn window_tokens(
        &self,
        tcn: &CausalTcn,
        tok: &Linear,
        input: &WrenchInput,
        windows_dev: &Tensor<3>,
        host: &[f32],
    ) -> Tensor<2> {
        let encode = |windows: Tensor<3>| -> Tensor<2> {
            let prepared = input.cache.as_ref().map(|c| c.prepared_tcn(tcn));
            let pooled = match (self.pool, prepared) {
                (TcnPool::Last, Some(p)) => tcn.forward_last_prepared(p, windows),
                (TcnPool::Last, None) => tcn.forward_last(windows),
                (TcnPool::Max, p) => {
                    let steps = match p {
                        Some(p) => tcn.forward_prepared(p, windows),
                        None => tcn.forward(windows),
                    };
                    let [n, _, h] = steps.dims();
                    steps.max_dim(1).reshape([n, h])
                }
            };
            tok.forward(pooled)
        };
        // The hand-made fall feature, on every channel of a window's token.
        let fall = |w: &[f32]| self.fall_feature * fact_core::window_largest_fall(w, 2);
        let w = WINDOW_LEN * WRENCH_DIM;
        let Some(cache) = &input.cache else {
            let t = encode(windows_dev.clone());
            if self.fall_feature == 0.0 {
                return t;
            }
            let falls: Vec<f32> = host.chunks_exact(w).map(fall).collect();
            let n = falls.len();
            let device = t.device();
            return t + Tensor::<2>::from_data(
                burn::tensor::TensorData::new(falls, [n, 1]),
                &device,
            );
        };
        let windows: Vec<&[f32]> = host.chunks_exact(w).collect();
        let keys: Vec<u64> = windows.iter().map(|v| super::WindowCache::key(v)).collect();
        let mut tokens: Vec<Option<Vec<f32>>> = keys.iter().map(|k| cache.get(*k)).collect();
        let missing: Vec<usize> = (0..keys.len()).filter(|&i| tokens[i].is_none()).collect();
        let device = windows_dev.device();
        if !missing.is_empty() {
            let data: Vec<f32> = missing
                .iter()
                .flat_map(|&i| windows[i].iter().copied())
                .collect();
            let batch = Tensor::<3>::from_data(
                burn::tensor::TensorData::new(data, [missing.len(), WINDOW_LEN, WRENCH_DIM]),
                &device,
            );
            let fresh = fact_nn::to_vec(encode(batch));
            let d = fresh.len() / missing.len();
            for (j, &i) in missing.iter().enumerate() {
                let mut t = fresh[j * d..(j + 1) * d].to_vec();
                // Cached with the feature in, so a window seen before costs nothing more.
                if self.fall_feature != 0.0 {
                    let f = fall(windows[i]);
                    t.iter_mut().for_each(|v| *v += f);
                }
                cache.insert(keys[i], t.clone());
                tokens[i] = Some(t);
            }
        }
        let d = tokens[0].as_ref().map_or(0, Vec::len);
        let flat: Vec<f32> = tokens.into_iter().flatten().flatten().collect();
        Tensor::from_data(
            burn::tensor::TensorData::new(flat, [keys.len(), d]),
            &device,
        )
    }
}

impl FactEncoder {
    /// Per sample, `fall_gamma` times the largest fall of `fz` over its 30 history windows and
    /// its current window ([`FactConfig::fall_gamma`]).
    fn click_latch(&self, input: &WrenchInput, b: usize) -> Vec<f32> {
        let w = WINDOW_LEN * WRENCH_DIM;
        let fall = |v: &[f32]| fact_core::window_largest_fall(v, 2);
        let history = input.history_host.chunks_exact(w * HISTORY_LEN);
        let current = input.current_host.chunks_exact(w);
        let latch: Vec<f32> = history
            .zip(current)
            .map(|(h, c)| {
                let past = h.chunks_exact(w).map(fall).fold(0.0f32, f32::max);
                self.fall_gamma * past.max(fall(c))
            })
            .collect();
        debug_assert_eq!(latch.len(), b);
        latch
    }

    /// The force action head's chunk `(batch, horizon * action_dim)` from the encoder's
    /// (gated) tokens `(batch, n, d_expert)`; None without the head.
    pub fn predict_actions(&self, tokens: &Tensor<3>) -> Option<Tensor<2>> {
        let [b, n, d] = tokens.dims();
        self.predict
            .as_ref()
            .map(|p| p.forward(tokens.clone().reshape([b, n * d])))
    }
}

impl ForceEncoder for FactEncoder {
    fn encode(&self, c: &ForceDims, input: &WrenchInput) -> ForceConditioning {
        let [b, _, _] = input.current.dims();
        let open = vec![1.0f32; b];
        let mask = if self.gate { &input.contact } else { &open };
        let delta_gamma = match (&self.state1, &self.state2, &self.w_gamma) {
            (Some(l1), Some(l2), Some(wg)) => {
                let mean: Tensor<2> = input.current.clone().mean_dim(1).reshape([b, WRENCH_DIM]);
                let x = if self.fall_gamma == 0.0 {
                    mean
                } else {
                    let latch = Tensor::<2>::from_data(
                        burn::tensor::TensorData::new(self.click_latch(input, b), [b, 1]),
                        &mean.device(),
                    );
                    Tensor::cat(vec![mean, latch], 1)
                };
                let h = silu(l2.forward(silu(l1.forward(x))));
                Some(contact_gate(wg.forward(h), mask))
            }
            _ => None,
        };
        let (extra_tokens, extra_gates) = match (&self.tcn, &self.token, &self.attn_gates) {
            (Some(tcn), Some(tok), Some(g)) => {
                let mut tokens = self
                    .window_tokens(tcn, tok, input, &input.history, &input.history_host)
                    .reshape([b, HISTORY_LEN, c.d_expert]);
                if self.current_token {
                    let current = self
                        .window_tokens(tcn, tok, input, &input.current, &input.current_host)
                        .reshape([b, 1, c.d_expert]);
                    tokens = Tensor::cat(vec![tokens, current], 1);
                }
                let n = tokens.dims()[1];
                let tokens = contact_gate(tokens.reshape([b, n * c.d_expert]), mask)
                    .reshape([b, n, c.d_expert]);
                // The attention gates are encoder parameters too: gate them per sample.
                let [layers, w] = g.dims();
                let gates: Tensor<2> = g.val().reshape([1, layers * w]).expand([b, layers * w]);
                let gates = contact_gate(gates, mask).reshape([b, layers, w]);
                (Some(tokens), Some(gates))
            }
            _ => (None, None),
        };
        ForceConditioning {
            extra_tokens,
            delta_gamma,
            extra_gates,
        }
    }
}
