//! The policy as a user sees it: observations in physical units in, an action chunk in
//! physical units out, with the training's normalisation statistics.

use burn::tensor::{Device, Int, Tensor, TensorData};
use fact_core::{ActionChunk, Actor, ActorError, Image, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::PolicyError;
use crate::config::PolicyConfig;
use crate::flow;
use crate::force::ForceConditioning;
use crate::force::{ForceModule, WindowCache, wrench_input};
use crate::inference::InferenceWeights;
use crate::input::PolicyInput;
use crate::model::PolicyModel;
use crate::normalize::NormStats;
use crate::tokenizer::Tokenizer;

/// Map an image to `(3, size, size)` floats in [-1, 1], appended to `out`; an image of
/// another size is first resized as openpi's `resize_with_pad` does
/// ([`Image::resized_with_pad`]: bilinear, aspect ratio kept, padded with black), in
/// training and serving alike.
pub fn push_image(img: &Image, size: usize, out: &mut Vec<f32>) {
    let resized;
    let img = if img.height == size && img.width == size {
        img
    } else {
        resized = img.resized_with_pad(size);
        &resized
    };
    for ch in 0..3 {
        for px in img.rgb.chunks_exact(3) {
            out.push(px[ch] as f32 / 127.5 - 1.0);
        }
    }
}

/// Turn observations into model tensors: images resized and scaled, the instruction
/// tokenised, the state normalised with `norm`, and the F/T windows when the policy reads
/// force (`noise_seeds`, one per observation, feed force-to-noise). Errors name the field.
pub fn prepare_input(
    config: &PolicyConfig,
    norm: &NormStats,
    observations: &[&Observation],
    noise_seeds: &[u64],
    device: &Device,
) -> Result<PolicyInput, PolicyError> {
    let b = observations.len();
    let s = config.vision.image_size;
    let tok = Tokenizer::new(config.language.vocab_size, config.language.max_tokens);
    let mut images = Vec::with_capacity(b * config.vision.cameras * 3 * s * s);
    let mut ids = Vec::with_capacity(b * config.language.max_tokens);
    let mut valid = Vec::with_capacity(b * config.language.max_tokens);
    let mut state = Vec::with_capacity(b * config.state_dim);
    for (i, o) in observations.iter().enumerate() {
        if o.images.len() != config.vision.cameras {
            return Err(PolicyError::Observation {
                field: format!("images (sample {i})"),
                message: format!(
                    "the model expects {} cameras, got {}",
                    config.vision.cameras,
                    o.images.len()
                ),
            });
        }
        for (k, img) in o.images.iter().enumerate() {
            // Checked: a crafted observation may claim any height and width.
            if fact_core::Image::bytes_for(img.height, img.width) != Some(img.rgb.len())
                || img.height == 0
                || img.width == 0
            {
                return Err(PolicyError::Observation {
                    field: format!("images[{k}] (sample {i})"),
                    message: format!(
                        "{} bytes do not make a {} x {} RGB image",
                        img.rgb.len(),
                        img.height,
                        img.width
                    ),
                });
            }
            push_image(img, s, &mut images);
        }
        if o.state.len() != config.state_dim {
            return Err(PolicyError::Observation {
                field: format!("state (sample {i})"),
                message: format!(
                    "the model expects {} values, got {}",
                    config.state_dim,
                    o.state.len()
                ),
            });
        }
        let mut st = o.state.clone();
        norm.normalize_state(&mut st);
        state.extend(st);
        let t = tok.encode(&o.instruction);
        ids.extend(t.ids.iter().map(|&v| v as i64));
        valid.extend(t.valid);
    }
    let wrench = if config.force.enabled() {
        let threshold = ForceModule::threshold(&config.force);
        Some(wrench_input(
            &config.force,
            threshold,
            norm,
            observations,
            noise_seeds,
            device,
        )?)
    } else {
        None
    };
    Ok(PolicyInput {
        batch: b,
        images: Tensor::from_data(
            TensorData::new(images, [b * config.vision.cameras, 3, s, s]),
            device,
        ),
        text: Tensor::<2, Int>::from_data(
            TensorData::new(ids, [b, config.language.max_tokens]),
            device,
        ),
        text_valid: valid,
        state: Tensor::from_data(TensorData::new(state, [b, config.state_dim]), device),
        force: ForceConditioning::default(),
        wrench,
    })
}

/// A trained policy: network, normalisation statistics, device. Its fields are private, so the
/// sampler's weights ([`InferenceWeights`], built once from the merged model) can never drift
/// from the model they were built from.
#[derive(Debug)]
pub struct Policy {
    /// The network (LoRA adapters merged).
    model: PolicyModel,
    /// Its weights rearranged for the sampler.
    inference: InferenceWeights,
    /// Encoded F/T history windows kept across calls (FACT); cleared by [`Policy::reset`].
    window_cache: WindowCache,
    /// The statistics it was trained with.
    norm: NormStats,
    /// Where it runs.
    device: Device,
}

impl Policy {
    /// A policy from a model and its training statistics (LoRA adapters are merged).
    pub fn new(model: PolicyModel, norm: NormStats, device: Device) -> Self {
        let model = model.merge_lora();
        let inference = InferenceWeights::new(&model);
        Self {
            model,
            inference,
            window_cache: WindowCache::default(),
            norm,
            device,
        }
    }

    /// A second handle on the same weights with its own, empty history cache: one per client
    /// of a policy server, so that one client's episode reset never touches another's.
    pub fn fork(&self) -> Self {
        Self {
            model: self.model.clone(),
            inference: self.inference.clone(),
            window_cache: WindowCache::default(),
            norm: self.norm.clone(),
            device: self.device.clone(),
        }
    }

    /// The policy's config.
    pub fn config(&self) -> &PolicyConfig {
        &self.model.config
    }

    /// The network (its LoRA adapters merged).
    pub fn model(&self) -> &PolicyModel {
        &self.model
    }

    /// The sampler's arrangement of the network's weights.
    pub fn inference(&self) -> &InferenceWeights {
        &self.inference
    }

    /// The encoded F/T history windows kept since the last [`Policy::reset`].
    pub fn window_cache(&self) -> &WindowCache {
        &self.window_cache
    }

    /// The normalisation statistics it was trained with.
    pub fn norm(&self) -> &NormStats {
        &self.norm
    }

    /// Where it runs.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Tensors for a batch of observations (force-to-noise draws from `seed`).
    pub fn prepare(
        &self,
        observations: &[&Observation],
        seed: u64,
    ) -> Result<PolicyInput, PolicyError> {
        let seeds = crate::force::noise_seeds(seed, observations.len());
        let mut input = prepare_input(
            &self.model.config,
            &self.norm,
            observations,
            &seeds,
            &self.device,
        )?;
        if let Some(w) = input.wrench.as_mut()
            && !self.model.config.force.noise
        {
            w.cache = Some(self.window_cache.clone());
        }
        Ok(input)
    }

    /// Start a new episode: forget the encoded history windows.
    pub fn reset(&self) {
        self.window_cache.clear();
    }

    /// One action chunk in physical units for each observation, the sampler's noise drawn
    /// from `seed`.
    pub fn predict_batch(
        &self,
        observations: &[&Observation],
        seed: u64,
    ) -> Result<Vec<ActionChunk>, PolicyError> {
        let input = self.prepare(observations, seed)?;
        Ok(self.predict_input(&input, seed))
    }

    /// Sample from prepared tensors (used by force-conditioned callers).
    pub fn predict_input(&self, input: &PolicyInput, seed: u64) -> Vec<ActionChunk> {
        let c = &self.model.config;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = flow::draw_noise(&mut rng, input.batch, c.horizon, c.action_dim);
        let mut out = flow::sample(&self.model, &self.inference, input, noise, c.sample_steps);
        self.norm.denormalize_actions(&mut out);
        out.chunks(c.horizon * c.action_dim)
            .map(|chunk| ActionChunk {
                horizon: c.horizon,
                action_dim: c.action_dim,
                data: chunk.to_vec(),
            })
            .collect()
    }

    /// One action chunk for one observation.
    pub fn predict(
        &self,
        observation: &Observation,
        seed: u64,
    ) -> Result<ActionChunk, PolicyError> {
        Ok(self.predict_batch(&[observation], seed)?.remove(0))
    }
}

impl Actor for Policy {
    fn reset(&mut self) -> Result<(), ActorError> {
        Policy::reset(self);
        Ok(())
    }

    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
        self.predict(obs, seed)
            .map_err(|e| ActorError(e.to_string()))
    }
}
