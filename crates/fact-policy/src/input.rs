//! What the policy network reads: a batch of observations as tensors, built by
//! [`prepare_input`](crate::prepare_input) from observations (or by hand in tests and benchmarks).
//! It sits apart from the model so that the backbone, the expert and the force methods can read
//! it without importing the model that joins them.

use burn::tensor::{Int, Tensor};

use crate::force::{ForceConditioning, WrenchInput};

/// A batch of observations as tensors.
#[derive(Debug, Clone)]
pub struct PolicyInput {
    /// Batch size.
    pub batch: usize,
    /// `(batch * cameras, 3, s, s)` in [-1, 1], sample-major.
    pub images: Tensor<4>,
    /// `(batch, max_text_tokens)` token ids.
    pub text: Tensor<2, Int>,
    /// `batch * max_text_tokens` flags: real token or padding.
    pub text_valid: Vec<bool>,
    /// `(batch, state_dim)`, normalised.
    pub state: Tensor<2>,
    /// Force conditioning given directly (tests, benchmarks); a model with a force encoder
    /// computes its own from `wrench` instead.
    pub force: ForceConditioning,
    /// F/T input for the model's force encoder.
    pub wrench: Option<WrenchInput>,
}
