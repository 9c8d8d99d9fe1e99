//! The force probe (`fact probe force`): how much a checkpoint's actions depend on the F/T stream, measured on a
//! dataset's contact frames. For each sampled frame the first action of the chunk is sampled
//! (the same noise seed every time) with the frame's own F/T, and with the F/T of a contact
//! frame of another episode put in its place: the whole stream, only the current window, only
//! the history. A policy that ignores force gives the same action every time; one that uses it
//! moves, and (if it uses it well) is closer to the demonstrator with its own reading.

use std::sync::Arc;

use fact_core::SampleSource;
use fact_data::{Dataset, LeRobotSource};
use fact_policy::Policy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::Result;

/// One variant of the F/T input, over the sampled frames (first action, translation, mm).
#[derive(Debug, Clone, Serialize)]
pub struct Variant {
    /// What was put in.
    pub input: &'static str,
    /// Mean distance of the first action's translation from the demonstrator's (mm).
    pub error_mm: f64,
    /// Mean distance from the action with the frame's own F/T (mm): the policy's sensitivity.
    pub moved_mm: f64,
}

/// What `fact probe force` measures.
#[derive(Debug, Clone, Serialize)]
pub struct ForceProbe {
    /// Frames probed.
    pub frames: usize,
    /// Contact frames of the dataset.
    pub contact_frames: usize,
    /// Mean distance of the demonstrator's translation from its mean over the frames (mm): what
    /// a policy that always answers the mean would miss by.
    pub spread_mm: f64,
    /// Own F/T, then the swapped variants.
    pub variants: Vec<Variant>,
}

fn dist_mm(a: &[f32], b: &[f32]) -> f64 {
    1e3 * (0..3)
        .map(|k| ((a[k] - b[k]) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Probe `policy` on `frames` contact frames of `dataset` (frames whose window's mean `fz`
/// exceeds `contact` N). Errors when the dataset has contact frames in fewer than two episodes.
pub fn probe_force(
    policy: &Policy,
    dataset: Arc<Dataset>,
    frames: usize,
    contact: f32,
    seed: u64,
) -> Result<ForceProbe> {
    let src = LeRobotSource::new(vec![dataset.clone()], policy.config().horizon);
    let candidates: Vec<usize> = (0..dataset.len())
        .filter(|&f| fact_core::window_mean(dataset.wrench(f))[2] > contact)
        .collect();
    let episodes: std::collections::BTreeSet<usize> = candidates
        .iter()
        .map(|&f| dataset.episode_of(f).index)
        .collect();
    if episodes.len() < 2 {
        bail!(
            "{}: contact frames (window mean fz over {contact} N) in {} episode(s); the probe swaps F/T between episodes and needs two",
            dataset.root().display(),
            episodes.len()
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let names = [
        "own F/T",
        "another episode's F/T",
        "its current window",
        "its history",
    ];
    let (mut err, mut moved) = ([0.0f64; 4], [0.0f64; 4]);
    let mut labels = Vec::with_capacity(frames);
    for _ in 0..frames {
        let f = candidates[rng.random_range(0..candidates.len())];
        let other = loop {
            let o = candidates[rng.random_range(0..candidates.len())];
            if dataset.episode_of(o).index != dataset.episode_of(f).index {
                break o;
            }
        };
        let own = src.get(f)?.observation;
        let donor = src.get(other)?.observation;
        let mut all = own.clone();
        all.wrench = donor.wrench.clone();
        all.history = donor.history.clone();
        let mut current = own.clone();
        current.wrench = donor.wrench.clone();
        let mut history = own.clone();
        history.history = donor.history;
        let label = dataset.action(f);
        let mut base: Option<Vec<f32>> = None;
        for (k, obs) in [own, all, current, history].iter().enumerate() {
            // No window cached from another variant.
            policy.reset();
            let a = policy.predict(obs, seed ^ f as u64)?.data;
            err[k] += dist_mm(&a, label);
            moved[k] += base.as_deref().map_or(0.0, |b| dist_mm(&a, b));
            if k == 0 {
                base = Some(a);
            }
        }
        labels.push([label[0], label[1], label[2]]);
    }
    let n = frames.max(1) as f64;
    let mean: Vec<f32> = (0..3)
        .map(|k| (labels.iter().map(|l| l[k] as f64).sum::<f64>() / n) as f32)
        .collect();
    let spread = labels.iter().map(|l| dist_mm(l, &mean)).sum::<f64>() / n;
    Ok(ForceProbe {
        frames,
        contact_frames: candidates.len(),
        spread_mm: spread,
        variants: (0..4)
            .map(|k| Variant {
                input: names[k],
                error_mm: err[k] / n,
                moved_mm: moved[k] / n,
            })
            .collect(),
    })
}
