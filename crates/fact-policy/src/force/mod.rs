//! Force encoders: how F/T readings reach the policy. Each method is one file: its settings
//! implement [`MethodSpec`] (what the config, the cost count and the builder need: its label,
//! token count, contact threshold, checks, parameter and multiply-add counts) and its modules
//! [`ForceEncoder`] (what the model and the sampler call: the conditioning, and a head-side
//! offset from the prefix output). The methods are listed once, in [`ForceMethod`],
//! [`ForceMethod::spec`] and [`ForceModule::encoder`]; nothing else matches on them.
//!
//! Every encoder hands the model a [`ForceConditioning`](crate::ForceConditioning): a
//! delta-gamma added to every expert norm's scale, extra context tokens, or both. Extra tokens
//! reach the action tokens through a separate attention whose output is scaled by a
//! zero-initialised per-layer gate, so a model fresh from a base checkpoint gives exactly the
//! base model's actions.

mod fact;
mod forcevla;
mod tavla;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use fact_core::{HISTORY_LEN, Observation, WINDOW_LEN, WRENCH_DIM};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

pub use fact::{FactConfig, FactEncoder, TcnPool};
pub use forcevla::{ForceVlaConfig, ForceVlaEncoder};
pub use tavla::{TaVlaConfig, TaVlaEncoder};

use crate::PolicyError;
use crate::normalize::NormStats;

/// What a force encoder hands the policy (FACT's extension point). Without it the model is
/// exactly the plain policy.
#[derive(Debug, Clone, Default)]
pub struct ForceConditioning {
    /// `(batch, n, d_expert)` tokens placed before the action tokens.
    pub extra_tokens: Option<Tensor<3>>,
    /// `(batch, d_expert)` added to every expert norm's scale.
    pub delta_gamma: Option<Tensor<2>>,
    /// `(batch or 1, layers, heads * head_dim)`: per layer, the gate on the action tokens'
    /// attention to the extra tokens (ones when absent). Encoders zero-initialise it.
    pub extra_gates: Option<Tensor<3>>,
}

impl ForceConditioning {
    /// Number of extra suffix tokens.
    pub fn extra_len(&self) -> usize {
        self.extra_tokens.as_ref().map_or(0, |t| t.dims()[1])
    }

    /// Layer `layer`'s gates on the extra tokens, `(batch or 1, heads * head_dim)`.
    pub fn layer_gates(&self, layer: usize) -> Option<Tensor<2>> {
        self.extra_gates.as_ref().map(|g| {
            let [gb, _, w] = g.dims();
            g.clone().narrow(1, layer, 1).reshape([gb, w])
        })
    }
}

/// Which force method a policy uses. In TOML: `method = "none"`, or a table
/// `[policy.force.method.fact]` / `[policy.force.method.ta_vla]` with the method's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ForceMethod {
    /// No force input: the plain pi0 / pi0.5 policy.
    #[default]
    None,
    /// FACT: time-aware force injection (current reading -> delta-gamma, history -> TCN tokens,
    /// contact gate).
    Fact(FactConfig),
    /// TA-VLA: a force history flattened through an MLP into one expert token.
    TaVla(TaVlaConfig),
    /// ForceVLA: a force token and a LIMoE block over the prefix output, added to the expert's
    /// output before the action head.
    ForceVla(ForceVlaConfig),
}

/// The force part of a policy config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForceConfig {
    /// The method.
    pub method: ForceMethod,
    /// Force-to-noise (paper appendix "Noise Ablation"): replace the whole F/T stream by i.i.d.
    /// N(0, 1) values of the same shapes, in training and evaluation.
    pub noise: bool,
}

impl Default for ForceConfig {
    fn default() -> Self {
        Self {
            method: ForceMethod::None,
            noise: false,
        }
    }
}

impl ForceConfig {
    /// Whether the policy reads F/T at all.
    pub fn enabled(&self) -> bool {
        !matches!(self.method, ForceMethod::None)
    }

    /// Whether the method encodes the history windows one by one (FACT with history), so a
    /// rollout can reuse them from call to call.
    pub fn method_uses_history(&self) -> bool {
        self.method.spec().is_some_and(|m| m.encodes_windows()) && !self.noise
    }

    /// A short name: the method's ([`ForceMethod`]'s `Display`), with `+noise`.
    pub fn label(&self) -> String {
        let m = &self.method;
        if self.noise {
            format!("{m}+noise")
        } else {
            m.to_string()
        }
    }
}

impl ForceMethod {
    /// The method's settings as a [`MethodSpec`]; None for the plain policy.
    pub fn spec(&self) -> Option<&dyn MethodSpec> {
        match self {
            ForceMethod::None => None,
            ForceMethod::Fact(c) => Some(c),
            ForceMethod::TaVla(c) => Some(c),
            ForceMethod::ForceVla(c) => Some(c),
        }
    }

    /// The name of every method with its default settings, the plain policy first: what
    /// command lines and protocol files accept (with `ta-vla` for `tavla`, and the FACT
    /// ablations' suffixes combined in this order, e.g. `fact-no-gate-no-history`).
    pub const NAMES: [&'static str; 7] = [
        "none",
        "fact",
        "fact-no-gate",
        "fact-no-current",
        "fact-no-history",
        "tavla",
        "forcevla",
    ];
}

/// The method's name: `none`, `fact` (with its ablations' suffixes), `tavla`, `forcevla`.
impl std::fmt::Display for ForceMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.spec() {
            None => f.write_str("none"),
            Some(m) => f.write_str(&m.label()),
        }
    }
}

/// A method by its name ([`ForceMethod::NAMES`]), with default settings; the inverse of
/// `Display`.
impl std::str::FromStr for ForceMethod {
    type Err = PolicyError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        let unknown = || PolicyError::UnknownName {
            kind: "force method",
            name: name.to_string(),
            choices: "none, fact, fact-no-gate, fact-no-current, fact-no-history, tavla or forcevla",
        };
        Ok(match name {
            "none" => ForceMethod::None,
            "tavla" | "ta-vla" => ForceMethod::TaVla(TaVlaConfig::default()),
            "forcevla" => ForceMethod::ForceVla(ForceVlaConfig::default()),
            _ => {
                let mut rest = name.strip_prefix("fact").ok_or_else(unknown)?;
                let mut c = FactConfig::default();
                let mut take = |suffix: &str| match rest.strip_prefix(suffix) {
                    Some(r) => {
                        rest = r;
                        false
                    }
                    None => true,
                };
                c.gate = take("-no-gate");
                c.current = take("-no-current");
                c.history = take("-no-history");
                if !rest.is_empty() {
                    return Err(unknown());
                }
                ForceMethod::Fact(c)
            }
        })
    }
}

/// F/T input of a batch, normalised, plus the contact flags of the current window.
#[derive(Debug, Clone)]
pub struct WrenchInput {
    /// `(batch, 27, 6)`: the current window.
    pub current: Tensor<3>,
    /// `(batch * 30, 27, 6)`: the previous windows, oldest first, sample-major.
    pub history: Tensor<3>,
    /// Per sample: 1 when the current window shows contact, else 0.
    pub contact: Vec<f32>,
    /// Host copy of `history`, row-major, for [`WindowCache`] look-ups.
    pub history_host: Vec<f32>,
    /// Host copy of `current`, row-major, for [`WindowCache`] look-ups.
    pub current_host: Vec<f32>,
    /// Encoded history windows kept across calls (inference only; training passes None).
    pub cache: Option<WindowCache>,
}

/// Tokens of F/T history windows already encoded, keyed by the window's exact values. A robot's
/// history shifts by one window per 15 Hz step, so in a rollout 29 of FACT's 30 windows were
/// encoded the step before and only the new one runs through the TCN. Bounded: the oldest
/// entries go first. Only for inference: the encoder's weights must not change while it lives.
#[derive(Debug, Clone, Default)]
pub struct WindowCache {
    inner: std::sync::Arc<std::sync::Mutex<WindowCacheInner>>,
    /// The TCN's weights laid out for inference, built at the first encoded window.
    tcn: std::sync::Arc<std::sync::OnceLock<fact_nn::PreparedTcn>>,
}

#[derive(Debug, Default)]
struct WindowCacheInner {
    tokens: std::collections::HashMap<u64, Vec<f32>>,
    order: std::collections::VecDeque<u64>,
}

/// Windows kept: a few histories' worth.
const WINDOW_CACHE_CAPACITY: usize = 4 * HISTORY_LEN;

impl WindowCache {
    /// FNV-1a over the window's f32 bit patterns.
    pub fn key(window: &[f32]) -> u64 {
        crate::tokenizer::fnv1a(window.iter().flat_map(|v| v.to_bits().to_le_bytes()))
    }

    /// The cached token of `key`.
    pub fn get(&self, key: u64) -> Option<Vec<f32>> {
        self.inner.lock().ok()?.tokens.get(&key).cloned()
    }

    /// Remember `token` for `key`, evicting the oldest entries beyond the capacity.
    pub fn insert(&self, key: u64, token: Vec<f32>) {
        let Ok(mut g) = self.inner.lock() else { return };
        if g.tokens.insert(key, token).is_none() {
            g.order.push_back(key);
        }
        while g.order.len() > WINDOW_CACHE_CAPACITY {
            if let Some(old) = g.order.pop_front() {
                g.tokens.remove(&old);
            }
        }
    }

    /// The TCN's inference weights, prepared from `tcn` the first time.
    pub fn prepared_tcn(&self, tcn: &fact_nn::CausalTcn) -> &fact_nn::PreparedTcn {
        self.tcn.get_or_init(|| tcn.prepare())
    }

    /// Number of windows held.
    pub fn len(&self) -> usize {
        self.inner.lock().map(|g| g.tokens.len()).unwrap_or(0)
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forget the encoded windows (a new episode). The prepared weights stay: the cache's
    /// encoder must not change while it lives.
    pub fn clear(&self) {
        if let Ok(mut g) = self.inner.lock() {
            g.tokens.clear();
            g.order.clear();
        }
    }
}

/// Contact, as the gate defines it: the bias-removed force magnitude `|(fx, fy, fz)|` of some
/// sample of the window exceeds `threshold` (0.5 N in the paper). Torques are not used: a
/// held tool's torque offsets would read as contact.
pub fn window_in_contact(window: &[f32], threshold: f32) -> bool {
    window
        .chunks_exact(WRENCH_DIM)
        .any(|f| (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() > threshold)
}

/// The force-to-noise seeds of a batch of `n` observations sampled with `seed`, one per
/// observation (what [`wrench_input`] takes), the same for every policy type.
pub fn noise_seeds(seed: u64, n: usize) -> Vec<u64> {
    (0..n as u64)
        .map(|i| seed ^ (i + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .collect()
}

/// Build the F/T input of `observations`: normalised with `norm`, or, when `config.noise`,
/// replaced by N(0, 1) noise drawn per observation from `noise_seeds[i]` (per sample, so a
/// batch split into shards draws the same noise). Errors name the observation and field.
pub fn wrench_input(
    config: &ForceConfig,
    threshold: f32,
    norm: &NormStats,
    observations: &[&Observation],
    noise_seeds: &[u64],
    device: &Device,
) -> Result<WrenchInput, PolicyError> {
    let bad = |message: String| PolicyError::Observation {
        field: "wrench".into(),
        message,
    };
    let b = observations.len();
    let w = WINDOW_LEN * WRENCH_DIM;
    let mut current = Vec::with_capacity(b * w);
    let mut history = Vec::with_capacity(b * HISTORY_LEN * w);
    let mut contact = Vec::with_capacity(b);
    for (i, o) in observations.iter().enumerate() {
        if o.wrench.0.len() != w {
            return Err(bad(format!(
                "wrench (sample {i}): {} values, expected 27 x 6",
                o.wrench.0.len()
            )));
        }
        if o.history.len() != HISTORY_LEN || o.history.iter().any(|h| h.0.len() != w) {
            return Err(bad(format!(
                "history (sample {i}): expected {HISTORY_LEN} windows of 27 x 6, got {} windows",
                o.history.len()
            )));
        }
        let mut cur = o.wrench.0.clone();
        let mut hist: Vec<f32> = o.history.iter().flat_map(|h| h.0.iter().copied()).collect();
        if config.noise {
            let mut rng =
                ChaCha8Rng::seed_from_u64(noise_seeds.get(i).copied().unwrap_or(i as u64));
            cur.iter_mut()
                .chain(hist.iter_mut())
                .for_each(|v| *v = StandardNormal.sample(&mut rng));
            contact.push(f32::from(u8::from(window_in_contact(&cur, threshold))));
        } else {
            contact.push(f32::from(u8::from(window_in_contact(&cur, threshold))));
            norm.normalize_wrench(&mut cur);
            norm.normalize_wrench(&mut hist);
        }
        current.extend(cur);
        history.extend(hist);
    }
    Ok(WrenchInput {
        current_host: current.clone(),
        current: Tensor::from_data(
            TensorData::new(current, [b, WINDOW_LEN, WRENCH_DIM]),
            device,
        ),
        history_host: history.clone(),
        cache: None,
        history: Tensor::from_data(
            TensorData::new(history, [b * HISTORY_LEN, WINDOW_LEN, WRENCH_DIM]),
            device,
        ),
        contact,
    })
}

/// The policy's sizes a force method is built against
/// ([`PolicyConfig::force_dims`](crate::PolicyConfig::force_dims)): the force modules see these,
/// not the whole policy config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ForceDims {
    /// Backbone width.
    pub d_backbone: usize,
    /// Action expert width.
    pub d_expert: usize,
    /// Transformer layers (one attention gate each).
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Width of each head.
    pub head_dim: usize,
    /// Action chunk length.
    pub horizon: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Prefix tokens (images, text, pi0.5's state).
    pub prefix_len: usize,
}

/// A force method's settings, as the rest of the policy sees them. Implemented by each
/// method's config type ([`FactConfig`], [`TaVlaConfig`], [`ForceVlaConfig`]).
pub trait MethodSpec {
    /// The method's name (`fact` with its ablations' suffixes, `tavla`, `forcevla`).
    fn label(&self) -> String;
    /// Its modules for a policy of sizes `dims`.
    fn build(&self, init: &mut fact_nn::Init, dims: &ForceDims) -> ForceModule;
    /// Parameter counts per part, from the settings alone.
    fn counts(&self, dims: &ForceDims) -> Vec<(&'static str, usize)>;
    /// Tokens it adds to the expert's context.
    fn extra_tokens(&self) -> usize {
        0
    }
    /// The contact threshold it gates on (N); methods without a gate report 0.5 for the
    /// contact flags they do not use.
    fn contact_threshold(&self) -> f32 {
        0.5
    }
    /// The flow time below which a training sample's gradient is kept out of its modules,
    /// through its contact gate (FACT's `tau_gate`); 0: none.
    fn tau_gate(&self) -> f32 {
        0.0
    }
    /// Whether it encodes the history windows one by one, so that a rollout can reuse them
    /// from call to call ([`WindowCache`]).
    fn encodes_windows(&self) -> bool {
        false
    }
    /// Whether its modules read the backbone's final prefix output
    /// ([`ForceEncoder::action_offset`]), so the last backbone layer must run in full.
    fn reads_prefix_output(&self) -> bool {
        false
    }
    /// Its settings checked against the policy's sizes: on error the field and what is wrong.
    fn validate(&self, dims: &ForceDims) -> Result<(), (&'static str, String)> {
        let _ = dims;
        Ok(())
    }
    /// The multiply-adds its modules add to one sampler call (`window_cache`: windows seen
    /// in an earlier call are reused, as in a rollout).
    fn encoder_macs(&self, dims: &ForceDims, window_cache: bool) -> u64;
}

/// What every force encoder does.
pub trait ForceEncoder {
    /// The conditioning for a batch: `input`'s wrench window, history and contact flags
    /// encoded for the expert (attention gates: one per layer of `config.layers`). None by
    /// default (a method acting only after the expert).
    fn encode(&self, config: &ForceDims, input: &WrenchInput) -> ForceConditioning {
        let _ = (config, input);
        ForceConditioning::default()
    }

    /// An offset added to the expert's output before the action head, `(batch, horizon,
    /// d_expert)`, from the final prefix hidden states `(batch, prefix_len, d_backbone)`
    /// (ForceVLA's LIMoE); None by default.
    fn action_offset(
        &self,
        config: &ForceDims,
        prefix: Tensor<3>,
        input: &WrenchInput,
    ) -> Option<Tensor<3>> {
        let _ = (config, prefix, input);
        None
    }
}

/// The force encoder of a policy, one variant per method.
// One per model: the variants' size difference costs nothing worth a Box.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum ForceModule {
    /// FACT.
    Fact(FactEncoder),
    /// TA-VLA.
    TaVla(TaVlaEncoder),
    /// ForceVLA.
    ForceVla(ForceVlaEncoder),
}

impl ForceModule {
    /// The method's modules behind their trait.
    pub fn encoder(&self) -> &dyn ForceEncoder {
        match self {
            Self::Fact(e) => e,
            Self::TaVla(e) => e,
            Self::ForceVla(e) => e,
        }
    }

    /// The action chunk `(batch, horizon * action_dim)` (normalised) that FACT's force action
    /// head ([`FactConfig::predict_actions`]) reads from the conditioning's force tokens; None
    /// without the head. Training's auxiliary loss alone asks for it, so sampling never runs it.
    pub fn predicted_actions(&self, force: &ForceConditioning) -> Option<Tensor<2>> {
        match (self, &force.extra_tokens) {
            (Self::Fact(e), Some(tokens)) => e.predict_actions(tokens),
            _ => None,
        }
    }

    /// Build the encoder `force` names (None for the plain policy) for a policy of sizes `c`.
    pub fn new(init: &mut fact_nn::Init, force: &ForceConfig, c: &ForceDims) -> Option<Self> {
        force.method.spec().map(|m| m.build(init, c))
    }

    /// Parameter counts per part, from the configs alone.
    pub fn counts(force: &ForceConfig, c: &ForceDims) -> Vec<(&'static str, usize)> {
        force.method.spec().map_or_else(Vec::new, |m| m.counts(c))
    }

    /// The contact threshold the method gates on (N); methods without a gate report 0.5 for
    /// the contact flags they do not use.
    pub fn threshold(force: &ForceConfig) -> f32 {
        force.method.spec().map_or(0.5, |m| m.contact_threshold())
    }
}

/// Zero-initialised attention gates `(layers, heads * head_dim)` for extra tokens.
pub(crate) fn zero_gates(
    init: &mut fact_nn::Init,
    c: &ForceDims,
) -> burn::module::Param<Tensor<2>> {
    init.zeros([c.layers, c.heads * c.head_dim])
}
