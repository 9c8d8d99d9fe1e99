//! Training configuration: plain serde data, read from TOML, unknown fields rejected.

use std::path::Path;

use fact_policy::{ForceMethod, LoraConfig, NoiseSchedule, PolicyConfig};
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::synthetic::SyntheticConfig;

/// AdamW and learning-rate schedule. Defaults are PyTorch's AdamW (betas 0.9 / 0.999, eps
/// 1e-8, weight decay 0.01), set explicitly because burn's own AdamW defaults differ
/// (eps 1e-5, weight decay 1e-4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps from 0 to `lr`.
    pub warmup_steps: u64,
    /// Learning rate at the end of the cosine decay, as a fraction of `lr`.
    pub final_lr_fraction: f64,
    /// First moment decay.
    pub beta1: f64,
    /// Second moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (0 disables).
    pub grad_clip: f64,
    /// Exponential moving average of the weights (e.g. 0.999), none when absent.
    pub ema: Option<f64>,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            warmup_steps: 100,
            final_lr_fraction: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            grad_clip: 1.0,
            ema: None,
        }
    }
}

/// Where training samples come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceConfig {
    /// Synthetic samples whose chunks are a known function of the observation.
    Synthetic(SyntheticConfig),
    /// LeRobot v3.0 datasets (from `fact collect`, or recorded elsewhere), one after the other:
    /// several tasks' datasets make the multi-task pretraining set. Relative paths are taken
    /// from the working directory.
    Lerobot {
        /// Dataset folders.
        paths: Vec<String>,
        /// Which of the datasets' features are the cameras, state, action and F/T (default
        /// fact's own names). The policy's state and action widths and its camera count follow
        /// the data ([`crate::fit_to_data`]).
        #[serde(default, skip_serializing_if = "fact_data::FeatureMap::is_default")]
        features: fact_data::FeatureMap,
    },
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self::Synthetic(SyntheticConfig::default())
    }
}

/// A whole training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// A policy preset name (`tiny`, `small`, `pi05_base`) used when `policy` is absent.
    pub preset: String,
    /// Full policy config; overrides `preset`.
    pub policy: Option<PolicyConfig>,
    /// Noise schedule of the flow time.
    pub schedule: NoiseSchedule,
    /// Optimizer.
    pub optim: OptimConfig,
    /// Total optimizer steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Seed of weights, batches, noise and flow times.
    pub seed: u64,
    /// Data-parallel workers per step: the batch is split into this many fixed shards whose
    /// gradients are computed on separate threads and summed in order. A config value, not
    /// the machine's core count, so that the same config gives the same bytes everywhere.
    pub workers: usize,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Append a metrics line every this many steps.
    pub log_every: u64,
    /// Measure the per-tau-bin gradient shares every this many steps (0 disables).
    pub diag_every: u64,
    /// Samples used to compute the normalisation statistics.
    pub stats_samples: usize,
    /// Training data.
    pub source: SourceConfig,
    /// Start from this base checkpoint (the paper's pretrained pi0.5 stand-in): every
    /// parameter of matching name and shape is copied, new modules (force encoders) are
    /// initialised from `seed`, and the base's normalisation statistics are kept.
    pub init: Option<String>,
    /// Start the image encoder (CNN, token head, image-token embeddings) from this file,
    /// written by `fact probe localise --save-encoder`: an encoder pretrained to find the
    /// objects, as pi0.5's vision-language backbone comes pretrained on web data that includes
    /// object localisation. The rest of the policy starts from `seed`, and everything is
    /// trained. Not with `init` (a base brings its own encoder).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_vision: Option<String>,
    /// LoRA post-training: adapters on the attention and MLP projections, the base frozen,
    /// force modules trained fully. None trains every parameter.
    pub lora: Option<LoraConfig>,
    /// Random-shift augmentation (DrQ, Kostrikov et al. 2020; Diffusion Policy's random
    /// crop): every training image moved by a whole number of pixels drawn uniformly from
    /// `-image_shift..=image_shift` in x and in y, each camera on its own, the edge pixels
    /// repeated into the gap. 0 (the default) leaves images as recorded.
    #[serde(skip_serializing_if = "is_zero")]
    pub image_shift: usize,
    /// Localisation co-training: the weight of a second loss beside the flow loss, the mean
    /// squared error of the backbone's localisation head
    /// ([`PolicyConfig::localise_head`](fact_policy::PolicyConfig::localise_head), added to the
    /// policy) against each frame's offset from the tool to the object, in units of 10 cm.
    /// pi0.5's backbone is co-trained on web data that includes pointing at and boxing
    /// objects; this stands in for it on simulated data, which knows every object's place.
    /// The datasets must record their simulator (`meta/simulator.json`) and seeds. Not with
    /// LoRA (the head would stay frozen). None (the default) trains the flow loss alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub localise: Option<f32>,
    /// Force-token action prediction (not in the paper): the weight of a second loss beside
    /// the flow loss, the mean squared error of a linear head that reads the normalised
    /// action chunk from FACT's force tokens alone
    /// ([`FactConfig::predict_actions`](fact_policy::force::FactConfig::predict_actions),
    /// added to the policy). The flow loss leaves the TCN to find what in the F/T matters
    /// (a key's click) from the few frames that show it, through the expert's attention; this
    /// teaches it directly. FACT with history only. None (the default) trains the flow loss
    /// alone, as the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_aux: Option<f32>,
    /// The action dimensions the force action loss (`force_aux`) is measured on, in the
    /// dataset's order (fact's datasets: 0-2 the tool's x, y, z steps, so `[2]` is the push
    /// axis of all five tasks); the head still predicts the whole chunk. None (the default):
    /// every dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_aux_dims: Option<Vec<usize>>,
    /// The force action loss (`force_aux`) over the chunk's first this many actions only
    /// (for example the 8 a rollout executes before it samples again); None (the default):
    /// the whole horizon. FACT's encoder trained alone on the key's demonstrations reads the
    /// click about twice as well from the first 8 steps' push as from all 16
    /// (`reports/fall-probe/`, `click_encoder`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_aux_steps: Option<usize>,
    /// The first this many of `steps` train FACT's force encoder alone (not in the paper): the
    /// force action loss of `force_aux` through the encoder and its head, with neither the
    /// backbone nor the expert run, so the encoder reads the F/T before the flow loss asks
    /// the expert to use it, as a localising image encoder is pretrained. The learning-rate
    /// schedule (warm-up and decay) runs over these steps and then again over the rest.
    /// Needs `force_aux`; None (the default): no pretraining.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_pretrain: Option<u64>,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            preset: "small".into(),
            policy: None,
            schedule: NoiseSchedule::pi05(),
            optim: OptimConfig::default(),
            steps: 1000,
            batch_size: 32,
            seed: 0,
            workers: 2,
            checkpoint_every: 200,
            log_every: 10,
            diag_every: 50,
            stats_samples: 2048,
            source: SourceConfig::default(),
            init: None,
            init_vision: None,
            lora: None,
            image_shift: 0,
            localise: None,
            force_aux: None,
            force_aux_dims: None,
            force_aux_steps: None,
            force_pretrain: None,
        }
    }
}

/// The first float in a TOML document that is NaN or infinite, as an error naming its field
/// (`optim.eps is nan: every number must be finite`). TOML spells them `nan` and `inf`; no
/// setting of fact means either.
pub fn reject_non_finite(table: &toml::Table) -> Result<(), NonFiniteField> {
    fn walk(at: &str, v: &toml::Value) -> Result<(), NonFiniteField> {
        match v {
            toml::Value::Float(x) if !x.is_finite() => Err(NonFiniteField {
                field: at.to_string(),
                value: *x,
            }),
            toml::Value::Table(t) => t.iter().try_for_each(|(k, v)| {
                walk(
                    &if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    },
                    v,
                )
            }),
            toml::Value::Array(a) => a
                .iter()
                .enumerate()
                .try_for_each(|(i, v)| walk(&format!("{at}[{i}]"), v)),
            _ => Ok(()),
        }
    }
    table.iter().try_for_each(|(k, v)| walk(k, v))
}

/// A TOML number that is NaN or infinite, with its dotted field name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} is {value}: every number must be finite")]
pub struct NonFiniteField {
    /// Dotted field name (`optim.eps`, `sweep[2]`).
    pub field: String,
    /// The value (NaN or infinite).
    pub value: f64,
}

impl TrainConfig {
    /// Read a TOML file; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::Io {
            path: path.display().to_string(),
            source: e,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            TrainError::Config { message, .. } => TrainError::Config {
                path: path.display().to_string(),
                message,
            },
            other => other,
        })
    }

    /// Parse TOML text. Non-finite numbers (`nan`, `inf`) are refused in every field.
    pub fn from_toml(text: &str) -> Result<Self, TrainError> {
        let bad = |message: String| TrainError::Config {
            path: "<config>".into(),
            message,
        };
        let raw: toml::Table = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        reject_non_finite(&raw).map_err(|e| bad(e.to_string()))?;
        let c: Self = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// The policy config: `policy` if given, else the preset.
    pub fn policy_config(&self) -> Result<PolicyConfig, TrainError> {
        let p = match &self.policy {
            Some(p) => p.clone(),
            None => PolicyConfig::preset(&self.preset)?,
        };
        let mut p = p;
        p.localise_head |= self.localise.is_some();
        // Without history there is no head to add; `validate` says so.
        if self.force_aux.is_some()
            && let ForceMethod::Fact(f) = &mut p.force.method
            && f.history
        {
            f.predict_actions = true;
        }
        p.validate()?;
        Ok(p)
    }

    /// Check every field; errors name the field and value.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |message: String| {
            Err(TrainError::Config {
                path: "<config>".into(),
                message,
            })
        };
        let policy = self.policy_config()?;
        if self.lora.as_ref().is_some_and(|l| l.vision)
            && !self
                .init
                .as_deref()
                .is_some_and(|i| fact_policy::pi::is_pi_checkpoint(Path::new(i)))
        {
            return bad(
                "lora.vision adapts SigLIP's projections of a pi0.5 / pi0 checkpoint folder given as init; fact's own CNN encoder has none".into(),
            );
        }
        // Sizes come from the file: what training would hold (weights, gradients, two Adam
        // moments, EMA, one replica per further worker) must fit in the machine, or the
        // process would abort allocating it.
        let counts = fact_policy::PolicyModel::param_counts(&policy);
        let params = counts
            .iter()
            .fold(0u64, |a, (_, n)| a.saturating_add(*n as u64));
        let copies = 5 + self.workers.saturating_sub(1) as u64;
        let needed = params.saturating_mul(4).saturating_mul(copies);
        if let Some(mem) = fact_core::machine_memory_bytes()
            && needed > mem
        {
            let (part, n) = counts
                .iter()
                .max_by_key(|(_, n)| *n)
                .copied()
                .unwrap_or(("?", 0));
            return bad(format!(
                "the policy has {params} parameters ({part} alone {n}; see its vocab_size, widths and layers): training it needs about {} GB, this machine has {} GB",
                needed / 1_000_000_000,
                mem / 1_000_000_000
            ));
        }
        if let Err(e) = self.schedule.validate() {
            return bad(e.to_string());
        }
        if self.steps == 0 {
            return bad("steps must be at least 1, got 0".into());
        }
        if self.batch_size == 0 {
            return bad("batch_size must be at least 1, got 0".into());
        }
        if let (Some(base), Some(vision)) = (&self.init, &self.init_vision) {
            return bad(format!(
                "init_vision = {vision:?} with init = {base:?}: a run initialised from a base takes the base's image encoder"
            ));
        }
        if self.image_shift >= policy.vision.image_size {
            return bad(format!(
                "image_shift must be below the image size {}, got {}",
                policy.vision.image_size, self.image_shift
            ));
        }
        if let Some(w) = self.localise {
            if !(w > 0.0 && w.is_finite()) {
                return bad(format!("localise must be > 0 (a loss weight), got {w}"));
            }
            if self.lora.is_some() {
                return bad(format!(
                    "localise = {w} with lora: LoRA post-training freezes the localisation head; co-train the base"
                ));
            }
        }
        if let Some(w) = self.force_aux {
            if !(w > 0.0 && w.is_finite()) {
                return bad(format!("force_aux must be > 0 (a loss weight), got {w}"));
            }
            let history = matches!(&policy.force.method, ForceMethod::Fact(f) if f.history);
            if !history {
                return bad(format!(
                    "force_aux = {w} with force method {}: the head reads FACT's history tokens; use [policy.force.method.fact] with history = true",
                    policy.force.label()
                ));
            }
        }
        // The settings of the force action loss need its weight.
        if self.force_aux.is_none() {
            let set = [
                ("force_pretrain", self.force_pretrain.map(|n| n.to_string())),
                (
                    "force_aux_steps",
                    self.force_aux_steps.map(|k| k.to_string()),
                ),
                (
                    "force_aux_dims",
                    self.force_aux_dims.as_ref().map(|d| format!("{d:?}")),
                ),
            ];
            if let Some((name, value)) = set.iter().find_map(|(n, v)| v.as_ref().map(|v| (n, v))) {
                return bad(format!(
                    "{name} = {value} without force_aux: it shapes the force action loss; set that loss's weight too"
                ));
            }
        }
        if let Some(n) = self.force_pretrain
            && (n == 0 || n >= self.steps)
        {
            return bad(format!(
                "force_pretrain must be 1..{} (fewer than steps = {}), got {n}",
                self.steps, self.steps
            ));
        }
        if let Some(k) = self.force_aux_steps
            && !(1..=policy.horizon).contains(&k)
        {
            return bad(format!(
                "force_aux_steps must be 1..={} (the chunk's horizon), got {k}",
                policy.horizon
            ));
        }
        if let Some(dims) = &self.force_aux_dims {
            let a = policy.action_dim;
            let mut seen = vec![false; a];
            if dims.is_empty() {
                return bad("force_aux_dims is empty: name at least one action dimension".into());
            }
            for &d in dims {
                if d >= a {
                    return bad(format!(
                        "force_aux_dims holds {d}, but the actions have {a} dimensions (0..{a})"
                    ));
                }
                if std::mem::replace(&mut seen[d], true) {
                    return bad(format!("force_aux_dims holds {d} twice"));
                }
            }
        }
        if let Some(l) = &self.lora
            && l.rank == 0
        {
            return bad("lora.rank must be at least 1, got 0".into());
        }
        if self.workers == 0 || self.workers > self.batch_size {
            return bad(format!(
                "workers must be between 1 and batch_size = {}, got {}",
                self.batch_size, self.workers
            ));
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every must be at least 1, got 0".into());
        }
        if self.log_every == 0 {
            return bad("log_every must be at least 1, got 0".into());
        }
        let o = &self.optim;
        if !(o.lr > 0.0 && o.lr.is_finite()) {
            return bad(format!("optim.lr must be > 0, got {}", o.lr));
        }
        if !(0.0..1.0).contains(&o.beta1) || !(0.0..1.0).contains(&o.beta2) {
            return bad(format!(
                "optim.beta1 and beta2 must be in [0, 1), got {} and {}",
                o.beta1, o.beta2
            ));
        }
        if o.eps <= 0.0 {
            return bad(format!("optim.eps must be > 0, got {}", o.eps));
        }
        if let Some(e) = o.ema
            && !(0.0..1.0).contains(&e)
        {
            return bad(format!("optim.ema must be in [0, 1), got {e}"));
        }
        Ok(())
    }
}
