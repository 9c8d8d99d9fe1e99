//! A pi0.5 / pi0 checkpoint folder as a policy: observations in physical units in (camera
//! frames of any size, the state, the F/T stream, the instruction), an action chunk in the
//! dataset's units out, through LeRobot's processor; FACT, TA-VLA or ForceVLA on top when the
//! folder holds a force module.
//!
//! A folder fact writes (`fact train --init <pi checkpoint>`) is a LeRobot checkpoint folder
//! (`model.safetensors` with the LoRA adapters merged, `config.json`, the processor files
//! with the post-training dataset's statistics, `tokenizer.json`), so LeRobot loads the
//! backbone as it loads any pi0.5, plus two files of fact's: [`FACT_JSON`] (the cameras in
//! order, the force method, the F/T statistics) and [`FORCE_FILE`] (the force module's
//! weights).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use fact_core::{ActionChunk, Actor, ActorError, Observation, WRENCH_DIM};
use fact_nn::params::{TensorOut, load_into, param_info, param_values, read_safetensors};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{PiConfig, PiInput, PiModel, PiProcessor, PiVariant, load_pi, prepare_image};
use crate::PolicyError;
use crate::force::{ForceConfig, ForceModule, wrench_input};
use crate::normalize::{FeatureStats, NormConfig, NormMode, NormStats};

/// fact's description of a post-trained folder.
pub const FACT_JSON: &str = "fact.json";
/// The force module's weights (fact's names, f32).
pub const FORCE_FILE: &str = "fact_force.safetensors";

/// What [`FACT_JSON`] holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiMeta {
    /// The camera features, in the model's order.
    pub cameras: Vec<String>,
    /// The state's width in the dataset.
    pub state_dim: usize,
    /// The action's width in the dataset.
    pub action_dim: usize,
    /// The force method (none: the plain model).
    pub force: ForceConfig,
    /// How the F/T values are normalised.
    pub wrench_mode: NormMode,
    /// Their statistics per component (fx fy fz tx ty tz).
    pub wrench: FeatureStats,
    /// What made the folder (the training config, the base), for people.
    #[serde(default)]
    pub notes: serde_json::Value,
}

/// A loaded pi0.5 / pi0 policy.
#[derive(Clone)]
pub struct PiPolicy {
    config: PiConfig,
    model: PiModel,
    processor: PiProcessor,
    meta: PiMeta,
    /// The F/T normalisation as fact's force methods read it (state and action identity:
    /// LeRobot's processor normalises those).
    wrench_norm: NormStats,
    /// The folder it was loaded from.
    source: PathBuf,
    device: Device,
}

/// A JSON object's entries in the file's order (serde_json's map sorts them; camera order
/// matters).
struct Ordered(Vec<(String, serde_json::Value)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> Result<Ordered, A::Error> {
                let mut out = Vec::new();
                while let Some(kv) = m.next_entry()? {
                    out.push(kv);
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V)
    }
}

#[derive(Deserialize)]
struct Features {
    #[serde(default)]
    input_features: Option<Ordered>,
    #[serde(default)]
    output_features: Option<Ordered>,
}

fn meta_error(path: &Path, field: &str, message: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.display().to_string(),
        field: field.into(),
        message: message.into(),
    }
}

fn width(path: &Path, field: &str, v: &serde_json::Value) -> Result<usize, PolicyError> {
    match v.get("shape").and_then(|s| s.as_array()).map(Vec::as_slice) {
        Some([n]) if n.as_u64().is_some_and(|n| n > 0) => Ok(n.as_u64().unwrap_or(0) as usize),
        _ => Err(meta_error(
            path,
            field,
            format!("shape {}: expected one positive width", v["shape"]),
        )),
    }
}

/// The cameras, state and action widths `config.json` declares (LeRobot's `input_features`
/// and `output_features`), cameras in the file's order.
fn declared_features(dir: &Path) -> Result<(Vec<String>, usize, usize), PolicyError> {
    let path = dir.join("config.json");
    let text =
        std::fs::read_to_string(&path).map_err(|e| meta_error(&path, "(file)", e.to_string()))?;
    let f: Features = serde_json::from_str(&text)
        .map_err(|e| meta_error(&path, "(file)", format!("not JSON: {e}")))?;
    let inputs = f.input_features.map(|o| o.0).unwrap_or_default();
    let cameras: Vec<String> = inputs
        .iter()
        .filter(|(_, v)| v.get("type").and_then(|t| t.as_str()) == Some("VISUAL"))
        .map(|(k, _)| k.clone())
        .collect();
    if cameras.is_empty() {
        return Err(meta_error(
            &path,
            "input_features",
            "no VISUAL feature: pi0 and pi0.5 need at least one camera",
        ));
    }
    let find = |list: &[(String, serde_json::Value)], key: &str, field: &str| {
        list.iter()
            .find(|(k, _)| k == key)
            .ok_or_else(|| meta_error(&path, field, format!("no {key:?} feature")))
            .and_then(|(_, v)| width(&path, &format!("{field}.{key}"), v))
    };
    let state = find(&inputs, "observation.state", "input_features")?;
    let outputs = f.output_features.map(|o| o.0).unwrap_or_default();
    let action = find(&outputs, "action", "output_features")?;
    Ok((cameras, state, action))
}

impl PiMeta {
    /// The F/T normalisation as fact's force methods read it (state and actions identity:
    /// LeRobot's processor normalises those).
    pub fn wrench_norm(&self) -> NormStats {
        let mut n = NormStats::identity(self.state_dim, self.action_dim);
        n.config = NormConfig {
            wrench: self.wrench_mode,
            ..n.config
        };
        n.wrench = self.wrench.clone();
        n
    }
}

impl PiPolicy {
    /// Load checkpoint folder `dir`: a LeRobot pi0.5 / pi0 folder (the weights, `config.json`,
    /// the processor files and `tokenizer.json`), with fact's force module when the folder
    /// has one ([`FACT_JSON`], [`FORCE_FILE`]).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let ck = load_pi(dir, device)?;
        let processor = PiProcessor::load(dir)?;
        let meta_path = dir.join(FACT_JSON);
        let meta = if meta_path.exists() {
            let text = std::fs::read_to_string(&meta_path)
                .map_err(|e| meta_error(&meta_path, "(file)", e.to_string()))?;
            serde_json::from_str(&text)
                .map_err(|e| meta_error(&meta_path, "(file)", e.to_string()))?
        } else {
            let (cameras, state_dim, action_dim) = declared_features(dir)?;
            PiMeta {
                cameras,
                state_dim,
                action_dim,
                force: ForceConfig::default(),
                wrench_mode: NormMode::Identity,
                wrench: FeatureStats::identity(WRENCH_DIM),
                notes: serde_json::Value::Null,
            }
        };
        let mut policy = Self::new(ck.config, ck.model, processor, meta, dir, device)?;
        if policy.meta.force.enabled() {
            let path = dir.join(FORCE_FILE);
            let (mut tensors, _) = read_safetensors(&path)?;
            let n = policy.prefix_len();
            policy.model = policy
                .model
                .with_force(&policy.config, &policy.meta.force, n, 0)?;
            let force = policy
                .model
                .force
                .take()
                .expect("with_force built the module");
            policy.model.force = Some(load_into(force, &mut tensors, "", &path)?);
            if let Some(name) = tensors.keys().next() {
                return Err(PolicyError::Weights(fact_nn::NnError::Unexpected {
                    path: path.display().to_string(),
                    name: name.clone(),
                }));
            }
        }
        Ok(policy)
    }

    /// A policy from its parts (the model's LoRA adapters are merged; a force module must
    /// match `meta.force`). `source` is the base checkpoint folder (the tensors the model
    /// never reads, the tokenizer and LeRobot's config are copied from it on [`Self::save`]).
    pub fn new(
        config: PiConfig,
        model: PiModel,
        processor: PiProcessor,
        meta: PiMeta,
        source: &Path,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let bad = |field: &str, message: String| PolicyError::Config {
            field: field.into(),
            message,
        };
        if meta.cameras.is_empty() {
            return Err(bad("cameras", "at least one camera".into()));
        }
        if meta.action_dim == 0 || meta.action_dim > config.action_dim {
            return Err(bad(
                "action_dim",
                format!(
                    "{}: the model's actions are {} wide (the dataset's are padded to it)",
                    meta.action_dim, config.action_dim
                ),
            ));
        }
        if let Some(sd) = config.state_dim
            && (meta.state_dim == 0 || meta.state_dim > sd)
        {
            return Err(bad(
                "state_dim",
                format!("{}: pi0's state token is {sd} wide", meta.state_dim),
            ));
        }
        for (name, f) in [("state", &processor.state), ("action", &processor.action)] {
            let want = if name == "state" {
                meta.state_dim
            } else {
                meta.action_dim
            };
            if f.kind != super::NormKind::Identity && f.dims() != want {
                return Err(bad(
                    name,
                    format!(
                        "the processor's statistics have {} values, the data {want}",
                        f.dims()
                    ),
                ));
            }
        }
        if processor.variant != config.variant {
            return Err(bad(
                "variant",
                format!(
                    "the processor is {}'s, the weights {}'s",
                    processor.variant.name(),
                    config.variant.name()
                ),
            ));
        }
        let wrench_norm = meta.wrench_norm();
        Ok(Self {
            config,
            model: model.merge_lora(),
            processor,
            meta,
            wrench_norm,
            source: source.to_path_buf(),
            device: device.clone(),
        })
    }

    /// The model's sizes.
    pub fn config(&self) -> &PiConfig {
        &self.config
    }

    /// The network (adapters merged).
    pub fn model(&self) -> &PiModel {
        &self.model
    }

    /// LeRobot's processor (tokenizer and normalisation).
    pub fn processor(&self) -> &PiProcessor {
        &self.processor
    }

    /// The cameras, widths and force method.
    pub fn meta(&self) -> &PiMeta {
        &self.meta
    }

    /// The prefix length (image tokens of every camera, then the prompt) the force method is
    /// built for.
    pub fn prefix_len(&self) -> usize {
        prefix_len(&self.config, self.meta.cameras.len(), &self.processor)
    }

    /// Model tensors for a batch of observations: each camera frame resized with padding to
    /// the model's resolution in [-1, 1], the prompt (pi0.5: with the normalised state
    /// written into it) tokenized, pi0's state token, the F/T windows when the model reads
    /// force (`seed` feeds force-to-noise). Errors name the observation and field.
    pub fn prepare(
        &self,
        observations: &[&Observation],
        seed: u64,
    ) -> Result<PiInput, PolicyError> {
        prepare(
            &self.config,
            &self.processor,
            &self.meta,
            &self.wrench_norm,
            observations,
            seed,
            &self.device,
        )
    }

    /// One action chunk (`chunk` steps of the dataset's action width, in its units) per
    /// observation; the sampler's noise drawn from `seed`.
    pub fn predict_batch(
        &self,
        observations: &[&Observation],
        seed: u64,
    ) -> Result<Vec<ActionChunk>, PolicyError> {
        let input = self.prepare(observations, seed)?;
        let c = &self.config;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = crate::flow::draw_noise(&mut rng, observations.len(), c.chunk, c.action_dim);
        self.sample_chunks(&input, noise)
    }

    /// One action chunk for `observation` from the given initial noise (`chunk x action_dim`
    /// values, the model's padded width, row-major), in place of a seeded draw: for comparing
    /// with another implementation given the same noise (LeRobot's `predict_action_chunk`
    /// takes it as `noise`). Force-to-noise, if the model uses it, draws from seed 0.
    pub fn predict_with_noise(
        &self,
        observation: &Observation,
        noise: &[f32],
    ) -> Result<ActionChunk, PolicyError> {
        let c = &self.config;
        if noise.len() != c.chunk * c.action_dim {
            return Err(PolicyError::Observation {
                field: "noise".into(),
                message: format!(
                    "{} values, the model's chunk is {} x {}",
                    noise.len(),
                    c.chunk,
                    c.action_dim
                ),
            });
        }
        let input = self.prepare(&[observation], 0)?;
        Ok(self.sample_chunks(&input, noise.to_vec())?.remove(0))
    }

    /// Sample from `noise` (one chunk per sample of `input`) and return the chunks cut to the
    /// dataset's action width, in its units.
    fn sample_chunks(
        &self,
        input: &PiInput,
        noise: Vec<f32>,
    ) -> Result<Vec<ActionChunk>, PolicyError> {
        let c = &self.config;
        let b = input.batch();
        let noise = Tensor::<3>::from_data(
            TensorData::new(noise, [b, c.chunk, c.action_dim]),
            &self.device,
        );
        let out = fact_nn::to_vec(self.model.sample(c, input, noise)?);
        let ad = self.meta.action_dim;
        let mut rows: Vec<f32> = out
            .chunks(c.action_dim)
            .flat_map(|r| r[..ad].iter().copied())
            .collect();
        if self.processor.action.kind != super::NormKind::Identity {
            self.processor.action.unnormalize(&mut rows);
        }
        Ok(rows
            .chunks(c.chunk * ad)
            .map(|data| ActionChunk {
                horizon: c.chunk,
                action_dim: ad,
                data: data.to_vec(),
            })
            .collect())
    }

    /// One action chunk for one observation.
    pub fn predict(
        &self,
        observation: &Observation,
        seed: u64,
    ) -> Result<ActionChunk, PolicyError> {
        Ok(self.predict_batch(&[observation], seed)?.remove(0))
    }

    /// Write the policy to folder `out` as a LeRobot checkpoint folder plus fact's force files
    /// (see the module's doc). `stats`: the state's and actions' statistics in LeRobot's
    /// names (`observation.state.q01`, ...) for the processor files; none keeps the source's.
    /// `notes` go into [`FACT_JSON`]. Every file is written whole or not at all.
    pub fn save(
        &self,
        out: &Path,
        stats: Option<&BTreeMap<String, Vec<f32>>>,
        notes: serde_json::Value,
    ) -> Result<(), PolicyError> {
        let io = |p: &Path, e: std::io::Error| meta_error(p, "(file)", e.to_string());
        std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
        let mut plain = self.model.clone();
        let force = plain.force.take();
        super::save::save_pi_weights(
            &out.join("model.safetensors"),
            Some(&self.source.join("model.safetensors")),
            &self.config,
            &plain,
        )?;
        let features = self.features_json();
        let write_json = |name: &str, v: &serde_json::Value| {
            let p = out.join(name);
            let text = serde_json::to_string_pretty(v).expect("JSON values serialise");
            fact_core::atomic_write(&p, text.as_bytes()).map_err(|e| io(&p, e))
        };
        let read_json = |name: &str| -> Result<serde_json::Value, PolicyError> {
            let p = self.source.join(name);
            let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
            serde_json::from_str(&text).map_err(|e| meta_error(&p, "(file)", e.to_string()))
        };
        // LeRobot's config, with the post-training data's features.
        let mut config = read_json("config.json")?;
        config["input_features"] = features["inputs"].clone();
        config["output_features"] = features["outputs"].clone();
        write_json("config.json", &config)?;
        for (name, step) in [
            ("policy_preprocessor.json", "normalizer_processor"),
            ("policy_postprocessor.json", "unnormalizer_processor"),
        ] {
            let mut pipeline = read_json(name)?;
            let steps = pipeline["steps"]
                .as_array_mut()
                .ok_or_else(|| meta_error(&self.source.join(name), "steps", "missing"))?;
            for s in steps.iter_mut().filter(|s| s["registry_name"] == step) {
                s["config"]["features"] = if step == "normalizer_processor" {
                    features["all"].clone()
                } else {
                    features["outputs"].clone()
                };
                let file = s["state_file"].as_str().unwrap_or_default().to_string();
                if file.is_empty() {
                    continue;
                }
                match stats {
                    Some(stats) => {
                        let t: Vec<TensorOut> = stats
                            .iter()
                            .map(|(k, v)| TensorOut {
                                name: k.clone(),
                                shape: vec![v.len()],
                                values: v,
                            })
                            .collect();
                        fact_nn::params::write_safetensors(&out.join(&file), &t, &BTreeMap::new())?;
                    }
                    None => copy(&self.source.join(&file), &out.join(&file))?,
                }
            }
            write_json(name, &pipeline)?;
        }
        copy(
            &self.source.join("tokenizer.json"),
            &out.join("tokenizer.json"),
        )?;
        if let Some(f) = &force {
            let names = param_info(f);
            let values = param_values(f);
            let t: Vec<TensorOut> = names
                .iter()
                .zip(&values)
                .map(|(i, v)| TensorOut {
                    name: i.name.clone(),
                    shape: i.shape.clone(),
                    values: v,
                })
                .collect();
            fact_nn::params::write_safetensors(&out.join(FORCE_FILE), &t, &BTreeMap::new())?;
        }
        let meta = PiMeta {
            notes,
            ..self.meta.clone()
        };
        write_json(
            FACT_JSON,
            &serde_json::to_value(&meta).expect("the meta serialises"),
        )
    }

    /// LeRobot's feature declarations of this policy's data: `inputs` (cameras, then the
    /// state), `outputs` (the action) and `all` (both).
    fn features_json(&self) -> serde_json::Value {
        let s = self.config.vision.image;
        let mut inputs = serde_json::Map::new();
        for k in &self.meta.cameras {
            inputs.insert(
                k.clone(),
                serde_json::json!({"type": "VISUAL", "shape": [3, s, s]}),
            );
        }
        inputs.insert(
            "observation.state".into(),
            serde_json::json!({"type": "STATE", "shape": [self.meta.state_dim]}),
        );
        let mut outputs = serde_json::Map::new();
        outputs.insert(
            "action".into(),
            serde_json::json!({"type": "ACTION", "shape": [self.meta.action_dim]}),
        );
        let mut all = inputs.clone();
        all.extend(outputs.clone());
        serde_json::json!({"inputs": inputs, "outputs": outputs, "all": all})
    }
}

fn copy(from: &Path, to: &Path) -> Result<(), PolicyError> {
    let bytes = std::fs::read(from).map_err(|e| meta_error(from, "(file)", e.to_string()))?;
    fact_core::atomic_write(to, &bytes).map_err(|e| meta_error(to, "(file)", e.to_string()))
}

/// The prefix length of `cameras` cameras and the processor's prompt.
pub fn prefix_len(c: &PiConfig, cameras: usize, processor: &PiProcessor) -> usize {
    cameras * c.vision.tokens() + processor.max_length
}

/// [`PiPolicy::prepare`] from its parts (training builds its batches with it too).
pub fn prepare(
    c: &PiConfig,
    processor: &PiProcessor,
    meta: &PiMeta,
    wrench: &NormStats,
    observations: &[&Observation],
    seed: u64,
    device: &Device,
) -> Result<PiInput, PolicyError> {
    let b = observations.len();
    let side = c.vision.image;
    let bad = |field: String, message: String| PolicyError::Observation { field, message };
    let mut images = vec![Vec::with_capacity(b * 3 * side * side); meta.cameras.len()];
    let mut states = Vec::with_capacity(b * meta.state_dim);
    let mut frame = Vec::new();
    for (i, o) in observations.iter().enumerate() {
        if o.images.len() != meta.cameras.len() {
            return Err(bad(
                format!("images (sample {i})"),
                format!(
                    "the model takes {} cameras ({}), got {}",
                    meta.cameras.len(),
                    meta.cameras.join(", "),
                    o.images.len()
                ),
            ));
        }
        for (k, img) in o.images.iter().enumerate() {
            if fact_core::Image::bytes_for(img.height, img.width) != Some(img.rgb.len()) {
                return Err(bad(
                    format!("images[{k}] (sample {i})"),
                    format!(
                        "{} bytes do not make a {} x {} RGB image",
                        img.rgb.len(),
                        img.height,
                        img.width
                    ),
                ));
            }
            // Channel-major in [0, 1], as LeRobot's datasets give frames to the policy.
            frame.clear();
            for ch in 0..3 {
                frame.extend(img.rgb.chunks_exact(3).map(|px| f32::from(px[ch]) / 255.0));
            }
            images[k].extend(
                prepare_image(&frame, img.height, img.width, side)
                    .map_err(|e| bad(format!("images[{k}] (sample {i})"), e.to_string()))?,
            );
        }
        if o.state.len() != meta.state_dim {
            return Err(bad(
                format!("state (sample {i})"),
                format!(
                    "the model takes {} values, got {}",
                    meta.state_dim,
                    o.state.len()
                ),
            ));
        }
        states.extend_from_slice(&o.state);
    }
    let tasks: Vec<&str> = observations
        .iter()
        .map(|o| o.instruction.as_str())
        .collect();
    let (tokens, token_mask) = processor.prompts(&tasks, &states)?;
    let state = match (c.variant, c.state_dim) {
        (PiVariant::Pi0, Some(sd)) => {
            let mut padded = Vec::with_capacity(b * sd);
            for s in states.chunks(meta.state_dim.max(1)) {
                let n = processor.normalize_state(s)?;
                padded.extend_from_slice(&n);
                padded.extend(std::iter::repeat_n(0.0, sd - n.len()));
            }
            Some(Tensor::<2>::from_data(
                TensorData::new(padded, [b, sd]),
                device,
            ))
        }
        _ => None,
    };
    let force = if meta.force.enabled() {
        let seeds = crate::force::noise_seeds(seed, b);
        let threshold = ForceModule::threshold(&meta.force);
        Some(wrench_input(
            &meta.force,
            threshold,
            wrench,
            observations,
            &seeds,
            device,
        )?)
    } else {
        None
    };
    Ok(PiInput {
        images: images
            .into_iter()
            .map(|v| Tensor::<4>::from_data(TensorData::new(v, [b, 3, side, side]), device))
            .collect(),
        image_masks: vec![vec![true; b]; meta.cameras.len()],
        tokens,
        token_mask,
        state,
        force,
    })
}

impl Actor for PiPolicy {
    fn reset(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
        self.predict(obs, seed)
            .map_err(|e| ActorError(e.to_string()))
    }
}

impl std::fmt::Debug for PiPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PiPolicy")
            .field("variant", &self.config.variant)
            .field("meta", &self.meta)
            .field("source", &self.source)
            .finish_non_exhaustive()
    }
}
