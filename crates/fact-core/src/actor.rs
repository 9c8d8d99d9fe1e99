//! The one interface between whoever decides (an in-process policy, a remote policy server, a
//! scripted controller) and whoever acts (a simulated rollout, the real-time runner).

use thiserror::Error;

use crate::{ActionChunk, Observation};

/// Why an actor produced no chunk (the message names the cause: a file, a key, a server).
#[derive(Debug, Clone, Error)]
#[error("{0}")]
pub struct ActorError(pub String);

/// Something that turns observations into action chunks.
pub trait Actor {
    /// A new episode starts (forget any per-episode state).
    fn reset(&mut self) -> Result<(), ActorError>;
    /// One action chunk for `obs`; `seed` is the sampler's noise seed for this call.
    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError>;
}

impl<A: Actor + ?Sized> Actor for Box<A> {
    fn reset(&mut self) -> Result<(), ActorError> {
        (**self).reset()
    }

    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
        (**self).act(obs, seed)
    }
}

/// The sampler seed of policy call `k` in the episode with seed `seed` (SplitMix64 finaliser).
/// In-process rollouts, remote rollouts and the real-time runner all draw from it, so the same
/// episode seed gives the same noise wherever the policy runs.
pub fn call_seed(seed: u64, k: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(k.wrapping_add(1).wrapping_mul(0xD1B5_4A32_D192_ED69));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
