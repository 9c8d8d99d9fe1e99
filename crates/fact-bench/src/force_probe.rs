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

/// The largest fall of the push force `fz` within one window (N): how far a sample lies below
/// the highest sample before it. A seat's click, a slip or a let-go makes one; steady sliding
/// does not.
pub fn window_fall(window: &[f32]) -> f32 {
    fact_core::window_largest_fall(window, 2)
}

/// One F/T input of the fall probe, over its frames: what the chunk's executed actions do.
#[derive(Debug, Clone, Serialize)]
pub struct FallVariant {
    /// What was put in.
    pub input: &'static str,
    /// Mean push over the executed actions (mm below the measured pose).
    pub push_mm: f64,
    /// Share of frames whose executed actions let go (one pushing under 0.5 mm).
    pub let_go: f64,
}

/// Where a frame of the fall probe has its fall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum FallPlace {
    /// In one of the newest history windows, the current window steady.
    #[serde(rename = "history")]
    History,
    /// In the current window.
    #[serde(rename = "current window")]
    Current,
    /// Nowhere in the current window or the whole history (there a fall is put in).
    #[serde(rename = "nowhere")]
    Nowhere,
}

impl FallPlace {
    /// What the probe does to the frame's F/T.
    pub fn change(self) -> &'static str {
        match self {
            Self::Nowhere => "a fall put in",
            Self::History | Self::Current => "fall taken out",
        }
    }
}

/// One kind of frame of the fall probe.
#[derive(Debug, Clone, Serialize)]
pub struct FallRow {
    /// Where the fall is.
    pub fall_in: FallPlace,
    /// Frames of the dataset of this kind.
    pub candidates: usize,
    /// Frames probed.
    pub frames: usize,
    /// The demonstrator's chunks on those frames.
    pub demonstrator: FallVariant,
    /// The policy with the frame's own F/T, then with the fall taken out.
    pub variants: Vec<FallVariant>,
}

/// What `fact probe force --fall` measures: whether a fall in the F/T stream (a click) changes
/// what the policy does next, with the fall where it is and taken out.
#[derive(Debug, Clone, Serialize)]
pub struct FallProbe {
    /// The fall that counts (N).
    pub fall_n: f32,
    /// How many of the newest history windows are searched.
    pub within: usize,
    /// Actions executed per chunk (the measured span).
    pub execute: usize,
    /// Falls in the history, in the current window, and nowhere.
    pub rows: Vec<FallRow>,
}

/// Below this push an action counts as a let-go (mm).
const LET_GO_MM: f64 = 0.5;

/// The mean push (mm) of the first `execute` actions of `chunk` (rows of `action_dim`, the
/// translation's z third), and whether one of them lets go (pushes under 0.5 mm).
pub fn executed(chunk: &[f32], action_dim: usize, execute: usize) -> (f64, bool) {
    let steps: Vec<f64> = chunk
        .chunks_exact(action_dim)
        .take(execute)
        .map(|a| -1e3 * a[2] as f64)
        .collect();
    let n = steps.len().max(1) as f64;
    (
        steps.iter().sum::<f64>() / n,
        steps.iter().any(|&p| p < LET_GO_MM),
    )
}

/// A dataset's pushing frames by where their fall lies ([`fall_frames`]), ascending.
#[derive(Debug, Clone, Default)]
pub struct FallFrames {
    /// A fall in one of the newest history windows, the current window steady.
    pub history: Vec<usize>,
    /// A fall in the current window.
    pub current: Vec<usize>,
    /// No fall of half the size in the current window or the whole history.
    pub nowhere: Vec<usize>,
}

/// The pushing frames of `dataset` (window mean `fz` over `contact` N) with a fall of at
/// least `fall_n` N in one of the newest `within` history windows (the current window under
/// half of it), in the current window, or nowhere (no fall of half of it in 30 windows), chosen
/// from the dataset's F/T alone (each window's fall once, the history as the training samples
/// make it, [`fact_data::history_frames`]).
pub fn fall_frames(
    dataset: &Dataset,
    contact: f32,
    fall_n: f32,
    within: usize,
) -> Result<FallFrames> {
    if within == 0 || within > fact_core::HISTORY_LEN {
        bail!(
            "within must be 1..={} (the history's windows), got {within}",
            fact_core::HISTORY_LEN
        );
    }
    let half = fall_n / 2.0;
    let falls: Vec<f32> = (0..dataset.len())
        .map(|f| window_fall(dataset.wrench(f)))
        .collect();
    let mut out = FallFrames::default();
    for f in 0..dataset.len() {
        if fact_core::window_mean(dataset.wrench(f))[2] <= contact {
            continue;
        }
        let history: Vec<f32> = fact_data::history_frames(f, dataset.episode_of(f).frames.start)
            .map(|h| falls[h])
            .collect();
        let fall = falls[f];
        if fall >= fall_n {
            out.current.push(f);
        } else if fall < half
            && history[history.len() - within..]
                .iter()
                .any(|&x| x >= fall_n)
        {
            out.history.push(f);
        } else if fall < half && history.iter().all(|&x| x < half) {
            out.nowhere.push(f);
        }
    }
    Ok(out)
}

/// Take the falls of a fall of `fall_n` N out of `obs`'s history: every history window with a
/// fall of over half of it replaced by the current window.
pub fn take_out_history_falls(obs: &mut fact_core::Observation, fall_n: f32) {
    for w in obs.history.iter_mut() {
        if window_fall(&w.0) >= fall_n / 2.0 {
            *w = obs.wrench.clone();
        }
    }
}

/// Probe `policy` on pushing frames of `dataset` (window mean `fz` over `contact` N) whose
/// F/T holds a fall of at least `fall_n` N: in one of the newest `within` history windows
/// (the current window steady, under half of it), or in the current window. Each frame's
/// chunk is sampled with its own F/T and with the fall taken out: every falling history window
/// (over half of `fall_n`) replaced by the current window, or the current window by the newest
/// history window. Frames without a fall anywhere get one put in: their newest history window
/// replaced by a falling window of another frame. Reported over the first `execute` actions,
/// with the same noise per frame.
#[allow(clippy::too_many_arguments)]
pub fn probe_fall(
    policy: &Policy,
    dataset: Arc<Dataset>,
    frames: usize,
    contact: f32,
    fall_n: f32,
    within: usize,
    execute: usize,
    seed: u64,
) -> Result<FallProbe> {
    let c = policy.config();
    let (horizon, action_dim) = (c.horizon, c.action_dim);
    if execute == 0 || execute > horizon {
        bail!("execute must be 1..={horizon} (the policy's horizon), got {execute}");
    }
    let src = LeRobotSource::new(vec![dataset.clone()], horizon);
    let FallFrames {
        history: in_history,
        current: in_current,
        nowhere: clean,
    } = fall_frames(&dataset, contact, fall_n, within)?;
    if in_current.is_empty() {
        bail!(
            "{}: no pushing frame (window mean fz over {contact} N) has a fall of {fall_n} N in its window",
            dataset.root().display()
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    for (fall_in, candidates) in [
        (FallPlace::History, &in_history),
        (FallPlace::Current, &in_current),
        (FallPlace::Nowhere, &clean),
    ] {
        let mut picked = candidates.clone();
        // A seeded partial shuffle: the first `frames` are the probe's.
        for i in 0..picked.len().min(frames) {
            let j = rng.random_range(i..picked.len());
            picked.swap(i, j);
        }
        picked.truncate(frames);
        let (mut demo, mut own, mut out) = ([0.0f64; 2], [0.0f64; 2], [0.0f64; 2]);
        for &f in &picked {
            let s = src.get(f)?;
            let (p, l) = executed(&s.actions.data, action_dim, execute);
            demo[0] += p;
            demo[1] += f64::from(u8::from(l));
            let obs = s.observation;
            let mut changed = obs.clone();
            match fall_in {
                FallPlace::History => take_out_history_falls(&mut changed, fall_n),
                FallPlace::Current => {
                    if let Some(last) = obs.history.last() {
                        changed.wrench = last.clone();
                    }
                }
                FallPlace::Nowhere => {
                    // The other way round: the newest history window replaced by a falling
                    // window of another frame.
                    let donor = in_current[rng.random_range(0..in_current.len())];
                    if let Some(last) = changed.history.last_mut() {
                        *last = fact_core::ForceWindow(dataset.wrench(donor).to_vec());
                    }
                }
            }
            for (acc, o) in [(&mut own, &obs), (&mut out, &changed)] {
                policy.reset();
                let a = policy.predict(o, seed ^ f as u64)?.data;
                let (p, l) = executed(&a, action_dim, execute);
                acc[0] += p;
                acc[1] += f64::from(u8::from(l));
            }
        }
        let n = picked.len().max(1) as f64;
        let v = |input: &'static str, a: [f64; 2]| FallVariant {
            input,
            push_mm: a[0] / n,
            let_go: a[1] / n,
        };
        rows.push(FallRow {
            fall_in,
            candidates: candidates.len(),
            frames: picked.len(),
            demonstrator: v("demonstrator", demo),
            variants: vec![v("own F/T", own), v(fall_in.change(), out)],
        });
    }
    Ok(FallProbe {
        fall_n,
        within,
        execute,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(fz: &[f32]) -> Vec<f32> {
        fz.iter()
            .flat_map(|&z| [0.1, -0.2, z, 0.0, 0.0, 0.0])
            .collect()
    }

    #[test]
    fn a_window_falls_by_its_deepest_dip_below_an_earlier_sample() {
        // Steady sliding and a rising push do not fall; a click does, by its depth.
        assert_eq!(window_fall(&window(&[2.5; 27])), 0.0);
        let rising: Vec<f32> = (0..27).map(|i| 1.0 + 0.1 * i as f32).collect();
        assert_eq!(window_fall(&window(&rising)), 0.0);
        let mut click = vec![2.6f32; 27];
        click[12] = 1.8;
        click[13] = 1.0;
        click[14] = 1.7;
        assert!((window_fall(&window(&click)) - 1.6).abs() < 1e-6);
        // A let-go falls by all it had.
        let release: Vec<f32> = (0..27).map(|i| (2.0 - 0.2 * i as f32).max(0.0)).collect();
        assert!((window_fall(&window(&release)) - 2.0).abs() < 1e-6);
    }

    #[test]
    fn the_executed_actions_say_how_hard_they_push_and_whether_they_let_go() {
        // Actions of 7: dz is the third; a push is a negative dz.
        let chunk = |dz: &[f32]| -> Vec<f32> {
            dz.iter()
                .flat_map(|&z| [0.0, 0.0, z, 0.0, 0.0, 0.0, 0.0])
                .collect()
        };
        let (push, let_go) = executed(&chunk(&[-0.002, -0.002, -0.002, 0.0]), 7, 3);
        assert!((push - 2.0).abs() < 1e-6 && !let_go);
        let (push, let_go) = executed(&chunk(&[-0.002, -0.002, -0.0001, 0.0]), 7, 3);
        assert!((push - 4.1 / 3.0).abs() < 1e-6 && let_go);
    }
}
