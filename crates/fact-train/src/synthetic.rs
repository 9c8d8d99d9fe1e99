//! A synthetic [`SampleSource`] whose action chunks are a known function of the observation,
//! for smoke runs and tests before (and beside) real demonstrations.
//!
//! For sample i: state `s ~ U(-1, 1)^state_dim`, task `i mod 2` (two instructions), and
//! `a[h][j] = 0.01 tanh(sum_k M[j][k] s_k) (1 - h / H) + 0.002 (2 task - 1)` for the motion
//! dims, gripper `a[h][last] = task`. M is drawn once from the seed. The exterior image is a
//! solid colour from the first three state values, the wrist image a fixed gradient.
//!
//! Half the samples (index / 2 even) are in contact: the current F/T window reads
//! `fz = -(1 + 4 |s_0|)` N and `fx = 0.3 s_1` N, reached over the last ten history windows; the
//! others read sensor noise of 0.05 N, below the 0.5 N contact threshold.

use fact_core::{
    ActionChunk, CoreError, ForceWindow, HISTORY_LEN, Image, Observation, Sample, SampleSource,
    WINDOW_LEN, WRENCH_DIM,
};
use fact_policy::PolicyConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Size and seed of the synthetic set; shapes come from the policy config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticConfig {
    /// Number of samples.
    pub samples: usize,
    /// Seed of the function and the samples.
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            samples: 4096,
            seed: 1234,
        }
    }
}

/// The two instructions, by task index.
pub const INSTRUCTIONS: [&str; 2] = [
    "push the button until it latches",
    "insert the key into the lock",
];

/// The synthetic source.
#[derive(Debug, Clone)]
pub struct SyntheticSource {
    config: SyntheticConfig,
    state_dim: usize,
    horizon: usize,
    action_dim: usize,
    cameras: usize,
    image_size: usize,
    /// `(action_dim - 1, state_dim)`.
    m: Vec<f32>,
}

impl SyntheticSource {
    /// A source shaped for `policy`.
    pub fn new(config: SyntheticConfig, policy: &PolicyConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let motion = policy.action_dim.saturating_sub(1).max(1);
        let scale = 1.5 / (policy.state_dim as f32).sqrt();
        let m = (0..motion * policy.state_dim)
            .map(|_| {
                let z: f32 = StandardNormal.sample(&mut rng);
                z * scale
            })
            .collect();
        Self {
            config,
            state_dim: policy.state_dim,
            horizon: policy.horizon,
            action_dim: policy.action_dim,
            cameras: policy.vision.cameras,
            image_size: policy.vision.image_size,
            m,
        }
    }

    /// The known chunk for an observation of this source (`task` 0 or 1).
    pub fn expected(&self, state: &[f32], task: usize) -> ActionChunk {
        let motion = self.action_dim.saturating_sub(1).max(1);
        let mut data = Vec::with_capacity(self.horizon * self.action_dim);
        for h in 0..self.horizon {
            let ramp = 1.0 - h as f32 / self.horizon as f32;
            for j in 0..self.action_dim {
                if j < motion && (self.action_dim == 1 || j < self.action_dim - 1) {
                    let dot: f32 = (0..self.state_dim)
                        .map(|k| self.m[j * self.state_dim + k] * state[k])
                        .sum();
                    data.push(0.01 * dot.tanh() * ramp + 0.002 * (2.0 * task as f32 - 1.0));
                } else {
                    data.push(task as f32);
                }
            }
        }
        ActionChunk {
            horizon: self.horizon,
            action_dim: self.action_dim,
            data,
        }
    }

    /// The observation and task of sample `index`.
    pub fn observation(&self, index: usize) -> (Observation, usize) {
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.config.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let state: Vec<f32> = (0..self.state_dim)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let task = index % 2;
        let s = self.image_size;
        let mut images = Vec::with_capacity(self.cameras);
        for cam in 0..self.cameras {
            let mut rgb = Vec::with_capacity(s * s * 3);
            for y in 0..s {
                for x in 0..s {
                    if cam == 0 {
                        for c in 0..3 {
                            let v = state.get(c).copied().unwrap_or(0.0);
                            rgb.push(((v + 1.0) * 127.5) as u8);
                        }
                    } else {
                        rgb.extend([(x * 255 / s) as u8, (y * 255 / s) as u8, 128]);
                    }
                }
            }
            images.push(Image {
                height: s,
                width: s,
                rgb,
            });
        }
        let contact = (index / 2).is_multiple_of(2);
        let (fz, fx) = if contact {
            (
                -(1.0 + 4.0 * state[0].abs()),
                0.3 * state.get(1).copied().unwrap_or(0.0),
            )
        } else {
            (0.0, 0.0)
        };
        let mut window = |level: f32| {
            let mut w = Vec::with_capacity(WINDOW_LEN * WRENCH_DIM);
            for _ in 0..WINDOW_LEN {
                for k in 0..WRENCH_DIM {
                    let base = match k {
                        0 => fx * level,
                        2 => fz * level,
                        _ => 0.0,
                    };
                    let z: f32 = StandardNormal.sample(&mut rng);
                    w.push(base + 0.05 * z);
                }
            }
            ForceWindow(w)
        };
        let history = (0..HISTORY_LEN)
            .map(|h| window(((h as f32 - (HISTORY_LEN - 10) as f32) / 10.0).clamp(0.0, 1.0)))
            .collect();
        let wrench = window(1.0);
        (
            Observation {
                images,
                state,
                wrench,
                history,
                instruction: INSTRUCTIONS[task].to_string(),
            },
            task,
        )
    }
}

impl SampleSource for SyntheticSource {
    fn len(&self) -> usize {
        self.config.samples
    }

    fn get(&self, index: usize) -> Result<Sample, CoreError> {
        if index >= self.config.samples {
            return Err(CoreError::Source {
                source_name: self.describe(),
                message: format!("index {index} out of range (len {})", self.config.samples),
            });
        }
        let (observation, task) = self.observation(index);
        let actions = self.expected(&observation.state, task);
        Ok(Sample {
            observation,
            action_valid: vec![true; self.horizon],
            goal_offset: None,
            actions,
        })
    }

    fn describe(&self) -> String {
        format!(
            "synthetic ({} samples, seed {})",
            self.config.samples, self.config.seed
        )
    }
}
