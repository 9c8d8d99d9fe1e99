//! LeRobot's pi0.5 pre- and post-processor, read from the files LeRobot saves beside a
//! checkpoint: the state normalised to [-1, 1] by its 1st and 99th percentiles, discretised
//! into 256 bins and written into the prompt (`"Task: {task}, State: {bins};\nAction: "`, as
//! openpi's `PaligemmaTokenizer` and LeRobot's `Pi05PrepareStateTokenizerProcessorStep` write
//! it), the prompt tokenized with the PaliGemma tokenizer (`tokenizer.json` in the folder; the
//! Hugging Face `tokenizers` crate) and padded on the right to `max_length`; actions
//! unnormalised by their percentiles.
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
/// values; a frame whose length is not `3 h w`, or an empty one, is refused.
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

/// A feature's 1st and 99th percentiles.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantiles {
    /// Per dimension.
    pub q01: Vec<f32>,
    /// Per dimension.
    pub q99: Vec<f32>,
}

impl Quantiles {
    /// `2 (x - q01) / (q99 - q01) - 1`, LeRobot's `QUANTILES` mode (`eps` in place of a zero
    /// range).
    /// (The first `q01.len()` values of `x`.)
    pub fn normalize(&self, x: &[f32], eps: f32) -> Vec<f32> {
        x.iter()
            .zip(self.q01.iter().zip(&self.q99))
            .map(|(&v, (&lo, &hi))| {
                let d = hi - lo;
                let d = if d == 0.0 { eps } else { d };
                2.0 * (v - lo) / d - 1.0
            })
            .collect()
    }

    /// The inverse, `(y + 1) (q99 - q01) / 2 + q01`, on `dims`-wide rows of `y`.
    pub fn unnormalize(&self, y: &mut [f32], eps: f32) {
        let n = self.q01.len().max(1);
        for row in y.chunks_mut(n) {
            for (v, (&lo, &hi)) in row.iter_mut().zip(self.q01.iter().zip(&self.q99)) {
                let d = hi - lo;
                let d = if d == 0.0 { eps } else { d };
                *v = (*v + 1.0) * d / 2.0 + lo;
            }
        }
    }
}

/// The pi0.5 processor of a checkpoint folder.
pub struct PiProcessor {
    tokenizer: tokenizers::Tokenizer,
    /// Prompt positions (LeRobot's `tokenizer_max_length`, 200 for pi0.5).
    pub max_length: usize,
    /// The state's percentiles.
    pub state: Quantiles,
    /// The actions' percentiles.
    pub action: Quantiles,
    /// LeRobot's normaliser epsilon.
    pub eps: f32,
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

fn quantiles(
    dir: &Path,
    pipeline: &Path,
    step_json: &serde_json::Value,
    key: &str,
) -> Result<(Quantiles, f32), PolicyError> {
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
    let (q01, q99) = (get("q01")?, get("q99")?);
    if q01.len() != q99.len() {
        return Err(error(
            &path,
            key,
            format!("q01 has {} values, q99 {}", q01.len(), q99.len()),
        ));
    }
    let eps = step_json
        .get("config")
        .and_then(|c| c.get("eps"))
        .and_then(|e| e.as_f64())
        .unwrap_or(1e-8) as f32;
    Ok((Quantiles { q01, q99 }, eps))
}

impl PiProcessor {
    /// Read the processor files of checkpoint folder `dir`.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let pre_path = dir.join("policy_preprocessor.json");
        let pre = read_json(&pre_path)?;
        let post_path = dir.join("policy_postprocessor.json");
        let post = read_json(&post_path)?;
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
        let (state, eps) = quantiles(
            dir,
            &pre_path,
            step(&pre, &pre_path, "normalizer_processor")?,
            "observation.state",
        )?;
        let (action, _) = quantiles(
            dir,
            &post_path,
            step(&post, &post_path, "unnormalizer_processor")?,
            "action",
        )?;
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
            max_length,
            state,
            action,
            eps,
            pad_id,
        })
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
        if state.len() != self.state.q01.len() {
            return Err(PolicyError::Observation {
                field: "state".into(),
                message: format!(
                    "{} values, the checkpoint's statistics have {}",
                    state.len(),
                    self.state.q01.len()
                ),
            });
        }
        Ok(self.state.normalize(state, self.eps))
    }

    /// Prompt tokens and mask for a batch of tasks and raw states (`dims`-wide rows).
    pub fn prompts(
        &self,
        tasks: &[&str],
        states: &[f32],
    ) -> Result<(Vec<i64>, Vec<bool>), PolicyError> {
        let dims = self.state.q01.len();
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
        for (task, s) in tasks.iter().zip(states.chunks(dims)) {
            prompts.push(Self::prompt(task, &self.normalize_state(s)?));
        }
        self.tokenize(&prompts)
    }

    /// A chunk of the model's actions (`chunk * action_dim` padded rows) unnormalised into the
    /// dataset's units, each row cut to the dataset's action width.
    pub fn unnormalize_actions(&self, actions: &[f32], action_dim: usize) -> Vec<f32> {
        let n = self.action.q01.len();
        let mut out: Vec<f32> = actions
            .chunks(action_dim)
            .flat_map(|row| row[..n.min(row.len())].iter().copied())
            .collect();
        self.action.unnormalize(&mut out, self.eps);
        out
    }
}
