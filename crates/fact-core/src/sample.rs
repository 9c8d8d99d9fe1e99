use crate::{ActionChunk, CoreError, Observation};

/// One training sample: an observation and the action chunk that followed it.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// What the policy saw.
    pub observation: Observation,
    /// The demonstrated chunk, `(horizon, action_dim)`, padded at episode end.
    pub actions: ActionChunk,
    /// Which chunk steps are real (false where the episode had ended and the chunk was padded).
    pub action_valid: Vec<bool>,
    /// From the tool centre point to the entry point of the object the episode placed (m),
    /// where the data knows the object's place (simulated demonstrations): the target of
    /// localisation co-training. None elsewhere.
    pub goal_offset: Option<[f32; 3]>,
}

/// A set of samples a trainer draws batches from, by index.
///
/// Implemented by the synthetic source (fact-train) and the LeRobot reader (fact-data).
pub trait SampleSource: Send + Sync {
    /// Number of samples.
    fn len(&self) -> usize;
    /// Whether the source is empty.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Sample `index` (0..len). Deterministic: the same index gives the same sample.
    fn get(&self, index: usize) -> Result<Sample, CoreError>;
    /// A short description for logs.
    fn describe(&self) -> String;
}

/// Several samples, for a trainer to turn into tensors.
pub type Batch = Vec<Sample>;
