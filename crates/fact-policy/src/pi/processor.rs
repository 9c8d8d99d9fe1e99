//! LeRobot's pi0.5 and pi0 pre- and post-processors, read from the files LeRobot saves beside
//! a checkpoint. pi0.5: the state normalised to [-1, 1] by its 1st and 99th percentiles, discretised
//! into 256 bins and written into the prompt (`"Task: {task}, State: {bins};\nAction: "`, as
//! openpi's `PaligemmaTokenizer` and LeRobot's `Pi05PrepareStateTokenizerProcessorStep` write
//! it), the prompt tokenized with the PaliGemma tokenizer (`tokenizer.json` in the folder; the
//! Hugging Face `tokenizers` crate) and padded on the right to `max_length`; actions
//! unnormalised by their percentiles. pi0: the task ending in a newline is the prompt, the
//! state (normalised by mean and std) its own token. Every normalisation mode of LeRobot's is
//! read from the pipeline's `norm_map`.
//!
//! Files: `policy_preprocessor.json` (its `tokenizer_processor` step's `max_length`, its
//! `normalizer_processor` step's `state_file`), `policy_postprocessor.json` (its
//! `unnormalizer_processor` step's `state_file`), the two statistics files they name, and
//! `tokenizer.json`.

use std::path::Path;

use fact_nn::params::read_safetensors;

use crate::PolicyError;

/// A camera frame `(3, h, w)` in [0, 1], channel-major, as pi0 and pi0.5 take it: resized
/// without distortion to fit `side` x `side` (bilinear, half-pixel centres, no antialiasing:
/// PyTorch's `interpolate(mode="bilinear", align_corners=False)`), clipped to [0, 1], padded
/// with black around it (centred, the odd pixel at the bottom and right: openpi's
/// `resize_with_pad`), then mapped to [-1, 1] (SigLIP's range). Returns `3 * side * side`
/// values; a frame whose length is not `3 h w`, or an empty one, is refused. This is the
/// model-side resize of LeRobot's (and openpi's) PyTorch policies; a camera frame resized on
/// the client with PIL's antialiasing filter, as openpi's JAX clients do, is
/// `fact_core::Image::resized_with_pad`, which gives other values when shrinking.
pub fn prepare_image(
    frame: &[f32],
    h: usize,
    w: usize,
    side: usize,
) -> Result<Vec<f32>, PolicyError> {
    if h == 0 || w == 0 || side == 0 || frame.len() != 3 * h * w {
        return Err(PolicyError::Observation {
            field: "image".into(),
            message: format!(
                "{} values for a 3 x {h} x {w} frame (to {side} x {side})",
                frame.len()
            ),
        });
    }
    let ratio = f64::max(w as f64 / side as f64, h as f64 / side as f64);
    let (rh, rw) = (
        ((h as f64 / ratio) as usize).max(1),
        ((w as f64 / ratio) as usize).max(1),
    );
    // Source coordinates and weights per output row and column (PyTorch's
    // `area_pixel_compute_source_index`, in f32).
    let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32)> {
        let scale = n_in as f32 / n_out as f32;
        (0..n_out)
            .map(|o| {
                let src = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
                let i0 = (src as usize).min(n_in - 1);
                let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
                (i0, i1, src - i0 as f32)
            })
            .collect()
    };
    let (ty, tx) = (taps(h, rh), taps(w, rw));
    let (top, left) = ((side - rh) / 2, (side - rw) / 2);
    let mut out = vec![-1.0f32; 3 * side * side];
    for ch in 0..3 {
        let plane = &frame[ch * h * w..(ch + 1) * h * w];
        for (y, &(y0, y1, ly)) in ty.iter().enumerate() {
            for (x, &(x0, x1, lx)) in tx.iter().enumerate() {
                let v = (1.0 - ly) * ((1.0 - lx) * plane[y0 * w + x0] + lx * plane[y0 * w + x1])
                    + ly * ((1.0 - lx) * plane[y1 * w + x0] + lx * plane[y1 * w + x1]);
                out[ch * side * side + (top + y) * side + left + x] = v.clamp(0.0, 1.0) * 2.0 - 1.0;
            }
        }
    }
    Ok(out)
}

/// How LeRobot normalises a feature (`NormalizationMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormKind {
    /// Unchanged.
    Identity,
    /// `(x - mean) / (std + eps)` (pi0's state and actions).
    MeanStd,
    /// `2 (x - min) / (max - min) - 1`.
    MinMax,
    /// `2 (x - q01) / (q99 - q01) - 1` (pi0.5's state and actions).
    Quantiles,
    /// The same with the 10th and 90th percentiles.
    Quantile10,
}

impl NormKind {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "IDENTITY" => Self::Identity,
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "QUANTILES" => Self::Quantiles,
            "QUANTILE10" => Self::Quantile10,
            _ => return None,
        })
    }

    /// The statistics it reads, low then high (`None` for identity).
    pub fn stats(self) -> Option<(&'static str, &'static str)> {
        match self {
            Self::Identity => None,
            Self::MeanStd => Some(("mean", "std")),
            Self::MinMax => Some(("min", "max")),
            Self::Quantiles => Some(("q01", "q99")),
            Self::Quantile10 => Some(("q10", "q90")),
        }
    }
}

/// A feature's normalisation: its mode and the two statistics it reads (mean and std, min
/// and max, or two percentiles), with LeRobot's arithmetic in LeRobot's order.
/// Deliberately not fact's own [`crate::NormStats`], whose scales have floors and whose
/// constant dimensions are treated apart: a LeRobot checkpoint must see its inputs exactly as
/// LeRobot made them in training.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureNorm {
    /// The mode.
    pub kind: NormKind,
    /// Mean, min or the lower percentile, per dimension.
    pub lo: Vec<f32>,
    /// Std, max or the upper percentile, per dimension.
    pub hi: Vec<f32>,
    /// LeRobot's epsilon.
    pub eps: f32,
}

impl FeatureNorm {
    /// Dimensions it has statistics for.
    pub fn dims(&self) -> usize {
        self.lo.len()
    }

    fn range(&self, j: usize) -> f32 {
        let d = self.hi[j] - self.lo[j];
        if d == 0.0 { self.eps } else { d }
    }

    /// `x` normalised (its first `dims()` values).
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        let n = x.len().min(self.dims());
        (0..n)
            .map(|j| {
                let v = x[j];
                match self.kind {
                    NormKind::Identity => v,
                    NormKind::MeanStd => (v - self.lo[j]) / (self.hi[j] + self.eps),
                    NormKind::MinMax | NormKind::Quantiles | NormKind::Quantile10 => {
                        2.0 * (v - self.lo[j]) / self.range(j) - 1.0
                    }
                }
            })
            .collect()
    }

    /// The inverse, in place, on `dims()`-wide rows of `y`.
    pub fn unnormalize(&self, y: &mut [f32]) {
        for row in y.chunks_mut(self.dims().max(1)) {
            for (j, v) in row.iter_mut().enumerate().take(self.dims()) {
                *v = match self.kind {
                    NormKind::Identity => *v,
                    NormKind::MeanStd => *v * self.hi[j] + self.lo[j],
                    NormKind::MinMax => (*v + 1.0) / 2.0 * self.range(j) + self.lo[j],
                    NormKind::Quantiles | NormKind::Quantile10 => {
                        (*v + 1.0) * self.range(j) / 2.0 + self.lo[j]
                    }
                };
            }
        }
    }
}

/// The pi0 / pi0.5 processor of a checkpoint folder.
#[derive(Clone)]
pub struct PiProcessor {
    tokenizer: tokenizers::Tokenizer,
    /// Which model's prompt (pi0.5 writes the state into it, pi0 only the task).
    pub variant: super::PiVariant,
    /// Prompt positions (LeRobot's `tokenizer_max_length`: 200 for pi0.5, 48 for pi0).
    pub max_length: usize,
    /// The state's normalisation.
    pub state: FeatureNorm,
    /// The actions'.
    pub action: FeatureNorm,
    pad_id: u32,
}

fn error(path: &Path, field: &str, message: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.display().to_string(),
        field: field.to_string(),
        message: message.into(),
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value, PolicyError> {
    let text = std::fs::read_to_string(path).map_err(|e| error(path, "(file)", e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| error(path, "(file)", format!("not JSON: {e}")))
}

/// The step of a LeRobot pipeline file with this registry name.
fn step<'a>(
    json: &'a serde_json::Value,
    path: &Path,
    name: &str,
) -> Result<&'a serde_json::Value, PolicyError> {
    json.get("steps")
        .and_then(|s| s.as_array())
        .and_then(|steps| {
            steps
                .iter()
                .find(|s| s.get("registry_name").and_then(|n| n.as_str()) == Some(name))
        })
        .ok_or_else(|| error(path, "steps", format!("no {name:?} step")))
}

/// The normalisation of feature `key` (of type `kind`: `STATE`, `ACTION`) by a pipeline step:
/// its mode from the step's `norm_map`, its statistics from the step's `state_file`.
fn feature_norm(
    dir: &Path,
    pipeline: &Path,
    step_json: &serde_json::Value,
    key: &str,
    kind: &str,
) -> Result<FeatureNorm, PolicyError> {
    let cfg = step_json.get("config");
    let eps = cfg
        .and_then(|c| c.get("eps"))
        .and_then(|e| e.as_f64())
        .unwrap_or(1e-8) as f32;
    let mode_name = cfg
        .and_then(|c| c.get("norm_map"))
        .and_then(|m| m.get(kind))
        .and_then(|m| m.as_str())
        .unwrap_or("IDENTITY");
    let mode = NormKind::parse(mode_name).ok_or_else(|| {
        error(
            pipeline,
            &format!("norm_map.{kind}"),
            format!(
                "{mode_name:?} is not one of IDENTITY, MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10"
            ),
        )
    })?;
    let Some((lo_name, hi_name)) = mode.stats() else {
        return Ok(FeatureNorm {
            kind: mode,
            lo: Vec::new(),
            hi: Vec::new(),
            eps,
        });
    };
    let file = step_json
        .get("state_file")
        .and_then(|f| f.as_str())
        .ok_or_else(|| error(pipeline, "state_file", "missing"))?;
    let path = dir.join(file);
    let (t, _) = read_safetensors(&path)?;
    let get = |q: &str| {
        let name = format!("{key}.{q}");
        t.get(&name).map(|x| x.values.clone()).ok_or_else(|| {
            PolicyError::Weights(fact_nn::NnError::Missing {
                path: path.display().to_string(),
                name,
            })
        })
    };
    let (lo, hi) = (get(lo_name)?, get(hi_name)?);
    if lo.len() != hi.len() {
        return Err(error(
            &path,
            key,
            format!("{lo_name} has {} values, {hi_name} {}", lo.len(), hi.len()),
        ));
    }
    Ok(FeatureNorm {
        kind: mode,
        lo,
        hi,
        eps,
    })
}

impl PiProcessor {
    /// Read the processor files of checkpoint folder `dir`.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let pre_path = dir.join("policy_preprocessor.json");
        let pre = read_json(&pre_path)?;
        let post_path = dir.join("policy_postprocessor.json");
        let post = read_json(&post_path)?;
        // Steps fact does not carry out must be off: actions relative to the state would come
        // out of the model as deltas and be read as absolute.
        for (json, path, name) in [
            (&pre, &pre_path, "relative_actions_processor"),
            (&post, &post_path, "absolute_actions_processor"),
        ] {
            if let Ok(s) = step(json, path, name)
                && s.get("config")
                    .and_then(|c| c.get("enabled"))
                    .and_then(|e| e.as_bool())
                    .unwrap_or(false)
            {
                return Err(error(
                    path,
                    &format!("{name}.enabled"),
                    "true: fact does not convert relative actions (LeRobot's use_relative_actions); \
                     post-train with absolute actions",
                ));
            }
        }
        let tok_step = step(&pre, &pre_path, "tokenizer_processor")?;
        let cfg = tok_step.get("config");
        let max_length = cfg
            .and_then(|c| c.get("max_length"))
            .and_then(|m| m.as_u64())
            .filter(|&m| m > 0)
            .ok_or_else(|| {
                error(
                    &pre_path,
                    "tokenizer_processor.max_length",
                    "missing or not positive",
                )
            })? as usize;
        let side = cfg
            .and_then(|c| c.get("padding_side"))
            .and_then(|s| s.as_str())
            .unwrap_or("right");
        if side != "right" {
            return Err(error(
                &pre_path,
                "tokenizer_processor.padding_side",
                format!("{side:?}: fact pads prompts on the right, as pi0.5 does"),
            ));
        }
        let state = feature_norm(
            dir,
            &pre_path,
            step(&pre, &pre_path, "normalizer_processor")?,
            "observation.state",
            "STATE",
        )?;
        let action = feature_norm(
            dir,
            &post_path,
            step(&post, &post_path, "unnormalizer_processor")?,
            "action",
            "ACTION",
        )?;
        // pi0's pipeline has its newline step, pi0.5's its state-into-prompt step.
        let variant = if step(
            &pre,
            &pre_path,
            "pi05_prepare_state_tokenizer_processor_step",
        )
        .is_ok()
        {
            super::PiVariant::Pi05
        } else {
            super::PiVariant::Pi0
        };
        let tok_path = dir.join("tokenizer.json");
        let tokenizer = tokenizers::Tokenizer::from_file(&tok_path).map_err(|e| {
            error(
                &tok_path,
                "(file)",
                format!("{e} (put PaliGemma's tokenizer.json beside the checkpoint)"),
            )
        })?;
        let pad_id = tokenizer
            .token_to_id("<pad>")
            .ok_or_else(|| error(&tok_path, "<pad>", "the tokenizer has no <pad> token"))?;
        Ok(Self {
            tokenizer,
            variant,
            max_length,
            state,
            action,
            pad_id,
        })
    }

    /// The same processor with the state's and the actions' statistics taken from `stats`
    /// (LeRobot's names: `observation.state.q01`, `action.mean`, ...), each feature keeping its
    /// normalisation mode: what LeRobot does when it post-trains a checkpoint on a new dataset.
    pub fn with_stats(
        &self,
        stats: &std::collections::BTreeMap<String, Vec<f32>>,
    ) -> Result<Self, PolicyError> {
        let renorm = |f: &FeatureNorm, key: &str| -> Result<FeatureNorm, PolicyError> {
            let Some((lo, hi)) = f.kind.stats() else {
                return Ok(f.clone());
            };
            let get = |q: &str| {
                stats
                    .get(&format!("{key}.{q}"))
                    .cloned()
                    .ok_or_else(|| PolicyError::Stats {
                        field: format!("{key}.{q}"),
                        message: "missing from the dataset's statistics".into(),
                    })
            };
            Ok(FeatureNorm {
                kind: f.kind,
                lo: get(lo)?,
                hi: get(hi)?,
                eps: f.eps,
            })
        };
        Ok(Self {
            state: renorm(&self.state, "observation.state")?,
            action: renorm(&self.action, "action")?,
            ..self.clone()
        })
    }

    /// pi0's prompt: the task, ending in a newline (LeRobot's `Pi0NewLineProcessor`).
    pub fn prompt_pi0(task: &str) -> String {
        if task.ends_with('\n') {
            task.to_string()
        } else {
            format!("{task}\n")
        }
    }

    /// pi0.5's prompt for `task` and a state already normalised to [-1, 1]: each value in
    /// one of 256 bins over [-1, 1] (`np.digitize(x, linspace(-1, 1, 257)[:-1]) - 1`, so a
    /// value below -1 reads -1 and one above 1 reads 255, as LeRobot writes them).
    pub fn prompt(task: &str, normalized_state: &[f32]) -> String {
        let cleaned = task.trim().replace(['_', '\n'], " ");
        let bins: Vec<String> = normalized_state
            .iter()
            .map(|&x| {
                // The bin edges as NumPy computes linspace in f64: -1 + 2 i / 256.
                let x = f64::from(x);
                let edges_below = (0..256)
                    .take_while(|&i| x >= -1.0 + 2.0 * f64::from(i) / 256.0)
                    .count() as i64;
                (edges_below - 1).to_string()
            })
            .collect();
        format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
    }

    /// Token ids and the real-token mask of `prompts`, each `max_length` long (truncated,
    /// padded on the right with `<pad>`), sample-major.
    pub fn tokenize(&self, prompts: &[String]) -> Result<(Vec<i64>, Vec<bool>), PolicyError> {
        let mut ids = Vec::with_capacity(prompts.len() * self.max_length);
        let mut mask = Vec::with_capacity(prompts.len() * self.max_length);
        for p in prompts {
            let enc =
                self.tokenizer
                    .encode(p.as_str(), true)
                    .map_err(|e| PolicyError::Observation {
                        field: "task".into(),
                        message: format!("the tokenizer refused {p:?}: {e}"),
                    })?;
            let got = enc.get_ids();
            let n = got.len().min(self.max_length);
            ids.extend(got[..n].iter().map(|&i| i64::from(i)));
            ids.extend(std::iter::repeat_n(
                i64::from(self.pad_id),
                self.max_length - n,
            ));
            mask.extend(std::iter::repeat_n(true, n));
            mask.extend(std::iter::repeat_n(false, self.max_length - n));
        }
        Ok((ids, mask))
    }

    /// The state normalised as the pre-processor does.
    pub fn normalize_state(&self, state: &[f32]) -> Result<Vec<f32>, PolicyError> {
        if self.state.kind != NormKind::Identity && state.len() != self.state.dims() {
            return Err(PolicyError::Observation {
                field: "state".into(),
                message: format!(
                    "{} values, the checkpoint's statistics have {}",
                    state.len(),
                    self.state.dims()
                ),
            });
        }
        Ok(if self.state.kind == NormKind::Identity {
            state.to_vec()
        } else {
            self.state.normalize(state)
        })
    }

    /// Prompt tokens and mask for a batch of tasks and raw states (`dims`-wide rows; pi0.5
    /// writes them into the prompt, pi0 takes them as its state token and ignores them here).
    pub fn prompts(
        &self,
        tasks: &[&str],
        states: &[f32],
    ) -> Result<(Vec<i64>, Vec<bool>), PolicyError> {
        if self.variant == super::PiVariant::Pi0 {
            let prompts: Vec<String> = tasks.iter().map(|t| Self::prompt_pi0(t)).collect();
            return self.tokenize(&prompts);
        }
        let dims = self.state.dims();
        if states.len() != tasks.len() * dims {
            return Err(PolicyError::Observation {
                field: "state".into(),
                message: format!(
                    "{} values for {} tasks of {dims}-dimensional states",
                    states.len(),
                    tasks.len()
                ),
            });
        }
        let mut prompts = Vec::with_capacity(tasks.len());
        for (task, s) in tasks.iter().zip(states.chunks(dims.max(1))) {
            prompts.push(Self::prompt(task, &self.normalize_state(s)?));
        }
        self.tokenize(&prompts)
    }

    /// A chunk of the model's actions (`chunk * action_dim` padded rows) unnormalised into the
    /// dataset's units, each row cut to the dataset's action width.
    pub fn unnormalize_actions(&self, actions: &[f32], action_dim: usize) -> Vec<f32> {
        let n = if self.action.kind == NormKind::Identity {
            action_dim
        } else {
            self.action.dims()
        };
        let mut out: Vec<f32> = actions
            .chunks(action_dim.max(1))
            .flat_map(|row| row[..n.min(row.len())].iter().copied())
            .collect();
        if self.action.kind != NormKind::Identity {
            self.action.unnormalize(&mut out);
        }
        out
    }
}
