//! Flow matching, the one place its conventions are stated.
//!
//! Flow time follows the paper and openpi: `a_tau = (1 - tau) a_0 + tau eps` with
//! `eps ~ N(0, I)`, so tau = 1 is pure noise and tau = 0 the clean chunk. The network
//! predicts the velocity `v(o, a_tau, tau)`, trained against the constant target `eps - a_0`
//! (the paper's eq. 1). Sampling integrates `da/dtau = v` from tau = 1 down to tau = 0 with N
//! Euler steps of `dtau = -1/N`, running the prefix once and reusing its key/value cache.

use burn::tensor::{Tensor, TensorData};
use fact_nn::to_vec;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::inference::InferenceWeights;
pub use crate::inference::step_times;
use crate::input::PolicyInput;
use crate::model::{Heads, PolicyModel};
use crate::schedule::NoiseSchedule;

/// One training batch for the flow loss, everything already normalised.
#[derive(Debug, Clone)]
pub struct FlowTargets {
    /// Clean chunks `a_0`, `(batch, horizon, action_dim)`.
    pub actions: Vec<f32>,
    /// `(batch, horizon)`: 1 where the chunk step is real, 0 where padded.
    pub valid: Vec<f32>,
    /// Noise `eps`, `(batch, horizon, action_dim)`.
    pub noise: Vec<f32>,
    /// Flow times, `batch`.
    pub tau: Vec<f32>,
}

impl FlowTargets {
    /// Draw noise and flow times for `actions` from `rng` under `schedule`.
    pub fn draw<R: Rng + ?Sized>(
        actions: Vec<f32>,
        valid: Vec<f32>,
        batch: usize,
        schedule: &NoiseSchedule,
        rng: &mut R,
    ) -> Self {
        let tau = (0..batch).map(|_| schedule.sample(rng) as f32).collect();
        let noise = (0..actions.len())
            .map(|_| StandardNormal.sample(rng))
            .collect();
        Self {
            actions,
            valid,
            noise,
            tau,
        }
    }
}

impl FlowTargets {
    /// The targets of the samples at `indices` (in that order), for chunks of
    /// `horizon x action_dim`.
    pub fn subset(&self, indices: &[usize], horizon: usize, action_dim: usize) -> Self {
        let per = horizon * action_dim;
        let rows = |v: &[f32], w: usize| -> Vec<f32> {
            indices
                .iter()
                .flat_map(|&i| v[i * w..(i + 1) * w].iter().copied())
                .collect()
        };
        Self {
            actions: rows(&self.actions, per),
            valid: rows(&self.valid, horizon),
            noise: rows(&self.noise, per),
            tau: indices.iter().map(|&i| self.tau[i]).collect(),
        }
    }
}

/// The flow-matching loss: per-sample mean squared error between the predicted velocity and
/// `eps - a_0` over valid chunk steps and all action dims; the batch loss is its mean.
/// Returns `(loss scalar (1), per-sample loss (batch))`.
pub fn flow_loss(
    model: &PolicyModel,
    input: &PolicyInput,
    t: &FlowTargets,
) -> (Tensor<1>, Tensor<1>) {
    let (loss, per_sample, _) = flow_loss_and_heads(model, input, t);
    (loss, per_sample)
}

/// [`flow_loss`], and what the model's auxiliary heads read in the same forward pass
/// ([`PolicyModel::forward_with_heads`]).
pub fn flow_loss_and_heads(
    model: &PolicyModel,
    input: &PolicyInput,
    t: &FlowTargets,
) -> (Tensor<1>, Tensor<1>, Heads) {
    let c = &model.config;
    let (b, h, a) = (input.batch, c.horizon, c.action_dim);
    let device = input.state.device();
    let shape = [b, h, a];
    let a0 = Tensor::<3>::from_data(TensorData::new(t.actions.clone(), shape), &device);
    let eps = Tensor::<3>::from_data(TensorData::new(t.noise.clone(), shape), &device);
    let tau = Tensor::<1>::from_floats(t.tau.as_slice(), &device).reshape([b, 1, 1]);
    let noisy = eps.clone() * tau.clone() + a0.clone() * tau.neg().add_scalar(1.0);
    let target = eps - a0;
    let gated = tau_gated(model, input, &t.tau);
    let input = gated.as_ref().unwrap_or(input);
    let (v, heads) = model.forward_with_heads(input, noisy, &t.tau);
    let per_sample = chunk_error(v - target, &t.valid);
    (per_sample.clone().mean(), per_sample, heads)
}

/// The force method's flow-time gate ([`crate::force::MethodSpec::tau_gate`]): the batch with
/// the contact flags of samples whose tau lies below the gate cleared, so the contact gate
/// keeps their gradient out of the force path; None where the method has no such gate.
fn tau_gated(model: &PolicyModel, input: &PolicyInput, tau: &[f32]) -> Option<PolicyInput> {
    let gate = model.config.force.method.spec()?.tau_gate();
    if gate <= 0.0 {
        return None;
    }
    let mut gated = input.clone();
    let wrench = gated.wrench.as_mut()?;
    for (c, t) in wrench.contact.iter_mut().zip(tau) {
        if *t < gate {
            *c = 0.0;
        }
    }
    Some(gated)
}

/// Per sample, the mean square of `diff` `(batch, horizon, action_dim)` over the valid chunk
/// steps (`valid`: `batch * horizon` flags) and every action dimension, `(batch)`: the flow
/// loss's per-sample measure, and that of the auxiliary heads that predict a chunk.
pub fn chunk_error(diff: Tensor<3>, valid: &[f32]) -> Tensor<1> {
    let [b, h, a] = diff.dims();
    let device = diff.device();
    let counts: Vec<f32> = valid
        .chunks(h)
        .map(|r| (r.iter().sum::<f32>() * a as f32).max(1.0))
        .collect();
    let counts = Tensor::<1>::from_floats(counts.as_slice(), &device);
    let valid = Tensor::<2>::from_data(TensorData::new(valid.to_vec(), [b, h]), &device);
    let sq = diff.square().sum_dim(2).reshape([b, h]) * valid;
    sq.sum_dim(1).reshape([b]) / counts
}

/// Standard normal noise for `batch` chunks, from `rng`.
pub fn draw_noise<R: Rng + ?Sized>(
    rng: &mut R,
    batch: usize,
    horizon: usize,
    action_dim: usize,
) -> Vec<f32> {
    (0..batch * horizon * action_dim)
        .map(|_| StandardNormal.sample(rng))
        .collect()
}

/// Integrate from `noise` (tau = 1) to tau = 0 in `steps` Euler steps, running the prefix once
/// and the action tokens against its cache each step (`weights` from
/// [`InferenceWeights::new`]). Returns normalised chunks
/// `(batch, horizon, action_dim)`, row-major.
pub fn sample(
    model: &PolicyModel,
    weights: &InferenceWeights,
    input: &PolicyInput,
    noise: Vec<f32>,
    steps: usize,
) -> Vec<f32> {
    let cache = model.prefix_cache(weights, input);
    integrate(model, input, noise, steps, |x, tau| {
        model.forward_cached(weights, input, &cache, x, tau)
    })
}

/// The same integration without a cache: the whole joint network runs every step. For the
/// equivalence test and as a reference.
pub fn sample_uncached(
    model: &PolicyModel,
    input: &PolicyInput,
    noise: Vec<f32>,
    steps: usize,
) -> Vec<f32> {
    integrate(model, input, noise, steps, |x, tau| {
        model.forward(input, x, tau)
    })
}

fn integrate(
    model: &PolicyModel,
    input: &PolicyInput,
    noise: Vec<f32>,
    steps: usize,
    velocity: impl Fn(Tensor<3>, &[f32]) -> Tensor<3>,
) -> Vec<f32> {
    let c = &model.config;
    let device = input.state.device();
    let mut x = Tensor::<3>::from_data(
        TensorData::new(noise, [input.batch, c.horizon, c.action_dim]),
        &device,
    );
    let dt = -1.0 / steps as f32;
    for t in step_times(steps) {
        let tau = vec![t; input.batch];
        let v = velocity(x.clone(), &tau);
        x = x + v.mul_scalar(dt);
    }
    to_vec(x)
}
