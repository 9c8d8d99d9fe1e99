//! Failure diagnosis from the force trace alone (the paper's figure 2), so that it applies to
//! real-robot logs, where no simulator says why an episode failed.
//!
//! The rules, applied to a failed episode's per-step force magnitude `|F|`:
//! 1. `no_contact`: `|F|` never reaches `contact` (1 N): the policy never touched the object.
//! 2. `force` (over-push): `|F|` reached the task's force limit and the episode ended near
//!    its maximum: the part was pushed past its seat, the button broken, the board gouged; or,
//!    where the episodes' time limit is known, the episode ended more than a second before it,
//!    stopped by the task: a part broken, or the key pushed on through its seat's click and
//!    overtravel at a sliding force far below any limit.
//! 3. Still pressing at the end: over the last `tail` seconds the tool is in contact for at
//!    least `persistence` of the steps, with a median force of at least `pressing`. Then
//!    - `precision` when the contact force has a lateral part (`lateral` of the axial one or
//!      more, in the sensor frame): the part presses on the rim or chamfer beside the opening,
//!      whose reaction is tilted, and cannot go further;
//!    - `force` (under-push) when it presses straight along the tool axis: aligned, but not
//!      hard enough to seat, latch or erase.
//! 4. `force` (under-push): contact happened but the force did not stay up: the part entered
//!    and the policy stopped short, so no seating rise came.
//!
//! The thresholds were set on the paper run's first 15 evaluations (88 failures: the earlier
//! rule without the lateral test, persistence 0.8 and 1.5 N, agreed on 65, this one on 87) and
//! are checked on every later one through the summaries' agreement.
//!
//! Ground-truth labels map onto the same classes: `precision` and `force` to themselves,
//! `approach` to `no_contact`, `timeout` and `unstable` to `other`. Agreement is the share of
//! failed episodes where the diagnosis equals the mapped label.

use std::collections::BTreeMap;

use fact_core::TaskId;
use serde::{Deserialize, Serialize};

use crate::rollout::ForceTrace;

/// Thresholds of the rules (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiagnoseConfig {
    /// Contact threshold on `|F|` (N).
    pub contact: f32,
    /// Seconds at the end of the trace judged for a lasting push.
    pub tail: f64,
    /// Smallest median `|F|` over the tail (N) that counts as still pressing.
    pub pressing: f32,
    /// Share of the tail's steps that must be in contact to count as still pressing.
    pub persistence: f32,
    /// Share of the task's force limit at which the episode counts as over-pushed.
    pub limit_share: f32,
    /// Smallest ratio of the tail's lateral contact force to its axial one that counts as
    /// pressing on a rim (sum of `|(Fx, Fy)|` over sum of `|Fz|` on the contact steps).
    pub lateral: f32,
    /// The episodes' time limit (s), where known (`fact eval` sets it; real-robot logs leave
    /// it out): a failed episode whose trace ends more than a second before it was stopped by
    /// the task itself, which in the simulator means a part broken or over-inserted.
    pub time_limit: Option<f64>,
}

impl Default for DiagnoseConfig {
    fn default() -> Self {
        Self {
            contact: 1.0,
            tail: 3.0,
            pressing: 1.0,
            persistence: 0.5,
            limit_share: 0.85,
            lateral: 0.03,
            time_limit: None,
        }
    }
}

/// The force limit of each task's hardware (N): the lowest force that breaks it in any episode
/// ([`fact_sim::tasks::min_break_force`]: key 15 N, plug 9 N, USB 7 N, button 5.5 N, board 20 N).
pub fn force_limit(task: TaskId) -> f32 {
    fact_sim::tasks::min_break_force(task) as f32
}

/// The diagnosis classes.
pub const CLASSES: [&str; 4] = ["precision", "force", "no_contact", "other"];

/// A failed episode's failure mode, from its force trace (module docs).
pub fn diagnose(trace: &ForceTrace, task: TaskId, cfg: &DiagnoseConfig) -> &'static str {
    let f = trace.magnitude();
    let max = f.iter().copied().fold(0.0f32, f32::max);
    if max < cfg.contact {
        return "no_contact";
    }
    let last = *f.last().unwrap_or(&0.0);
    if max >= cfg.limit_share * force_limit(task) && last >= 0.8 * max {
        return "force";
    }
    if cfg
        .time_limit
        .is_some_and(|t| (f.len() as f64) / trace.hz < t - 1.0)
    {
        return "force";
    }
    let n = ((cfg.tail * trace.hz).round() as usize).clamp(1, f.len());
    let start = f.len() - n;
    let mut tail = f[start..].to_vec();
    let touching = tail.iter().filter(|&&v| v >= cfg.contact).count() as f32 / n as f32;
    tail.sort_by(f32::total_cmp);
    let median = tail[n / 2];
    if median < cfg.pressing || touching < cfg.persistence {
        return "force";
    }
    let (mut lateral, mut axial) = (0.0f32, 0.0f32);
    for (v, &m) in trace.force[start..].iter().zip(&f[start..]) {
        if m >= cfg.contact {
            lateral += v[0].hypot(v[1]);
            axial += v[2].abs();
        }
    }
    if lateral >= cfg.lateral * axial {
        "precision"
    } else {
        "force"
    }
}

/// A ground-truth failure label in the diagnosis classes.
pub fn map_label(label: &str) -> &'static str {
    match label {
        "precision" => "precision",
        "force" => "force",
        "approach" => "no_contact",
        _ => "other",
    }
}

/// Diagnoses set beside ground truth.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// Failed episodes with a ground-truth label.
    pub labelled: usize,
    /// Of those, the diagnosis matched.
    pub agreed: usize,
    /// `confusion[truth][diagnosis]` counts.
    pub confusion: BTreeMap<String, BTreeMap<String, usize>>,
    /// Diagnoses of all failed episodes, labelled or not.
    pub diagnosed: BTreeMap<String, usize>,
}

impl Agreement {
    /// Add one failed episode: its diagnosis and, when known, its ground-truth label.
    pub fn add(&mut self, diagnosis: &str, truth: Option<&str>) {
        *self.diagnosed.entry(diagnosis.to_string()).or_default() += 1;
        if let Some(t) = truth {
            let t = map_label(t);
            self.labelled += 1;
            if t == diagnosis {
                self.agreed += 1;
            }
            *self
                .confusion
                .entry(t.to_string())
                .or_default()
                .entry(diagnosis.to_string())
                .or_default() += 1;
        }
    }

    /// Share of labelled failures where the diagnosis matched (none without labels).
    pub fn rate(&self) -> Option<f64> {
        (self.labelled > 0).then(|| self.agreed as f64 / self.labelled as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trace of axial force `f(i)` with a lateral part of 10 % (a tilted rim contact).
    fn trace(f: impl Fn(usize) -> f32, n: usize) -> ForceTrace {
        tilted(f, n, 0.1)
    }

    /// A trace of axial force `f(i)` with a lateral part `share` of it.
    fn tilted(f: impl Fn(usize) -> f32, n: usize, share: f32) -> ForceTrace {
        ForceTrace {
            hz: 15.0,
            force: (0..n)
                .map(|i| {
                    let z = f(i);
                    [share * z * 0.6, share * z * 0.8, z]
                })
                .collect(),
        }
    }

    #[test]
    fn no_contact_when_force_stays_small() {
        let t = trace(|i| 0.1 * (i % 3) as f32, 300);
        assert_eq!(
            diagnose(&t, TaskId::Plug, &Default::default()),
            "no_contact"
        );
    }

    #[test]
    fn saturated_rim_push_is_precision() {
        // Contact at step 100, force builds to 7 N and stays there (below the plug's lowest
        // break, 9 N: at the rim a harder push breaks the socket, a force failure).
        let t = trace(
            |i| {
                if i < 100 {
                    0.0
                } else {
                    (0.5 * (i - 100) as f32).min(7.0)
                }
            },
            900,
        );
        assert_eq!(diagnose(&t, TaskId::Plug, &Default::default()), "precision");
    }

    #[test]
    fn a_noisy_search_on_the_plate_with_bumps_is_precision() {
        // A policy sliding over the plate pressing 1.5 to 5 N, bumping at 30 N now and then:
        // what the small CPU policy does beside the hole.
        let t = trace(
            |i| match i {
                0..100 => 0.2,
                _ if i % 97 == 0 => 30.0,
                _ => 1.5 + 3.5 * ((i * 37 % 11) as f32 / 10.0),
            },
            900,
        );
        assert_eq!(diagnose(&t, TaskId::Plug, &Default::default()), "precision");
    }

    #[test]
    fn a_straight_push_short_of_the_latch_is_force_and_the_same_push_tilted_is_precision() {
        // The button pressed along the tool axis at 4-6 N to the end, below its latch force.
        let push = |i: usize| {
            if i < 100 {
                0.0
            } else {
                4.0 + (i % 5) as f32 * 0.5
            }
        };
        let cfg = DiagnoseConfig::default();
        assert_eq!(
            diagnose(&tilted(push, 900, 0.005), TaskId::Button, &cfg),
            "force"
        );
        // The same force with a 10 % lateral part is a push on the rim beside the hole.
        assert_eq!(
            diagnose(&tilted(push, 900, 0.1), TaskId::Plug, &cfg),
            "precision"
        );
    }

    #[test]
    fn intermittent_contact_while_searching_is_precision() {
        // The key sliding over the plate beside its slot: in contact 60 % of the time at 2 N.
        let t = trace(|i| if i % 5 < 3 { 2.0 } else { 0.3 }, 900);
        assert_eq!(diagnose(&t, TaskId::Key, &Default::default()), "precision");
    }

    #[test]
    fn stopping_short_is_force() {
        // Friction-fit sliding at 7 N, then the policy stops pushing: the force relaxes.
        let t = trace(|i| if (100..300).contains(&i) { 7.0 } else { 0.3 }, 900);
        assert_eq!(diagnose(&t, TaskId::Plug, &Default::default()), "force");
    }

    #[test]
    fn ending_at_the_limit_is_force() {
        let t = trace(|i| i as f32 * 0.1, 200);
        assert_eq!(diagnose(&t, TaskId::Key, &Default::default()), "force");
        // A ramp that saturates below the plug's lowest break (9 N) is not at its limit.
        let t = trace(|i| (i as f32 * 0.1).min(6.0), 400);
        assert_eq!(diagnose(&t, TaskId::Plug, &Default::default()), "precision");
    }

    #[test]
    fn an_episode_stopped_early_by_the_task_is_force() {
        // The key sliding at 3 N with a 10 % lateral part (rubbing in the keyway) until the
        // lock broke 10 s into a 60 s episode: without the time limit it reads as a rim push.
        let slide = |i: usize| if i < 60 { 0.0 } else { 3.0 };
        let t = tilted(slide, 150, 0.1);
        let mut cfg = DiagnoseConfig::default();
        assert_eq!(diagnose(&t, TaskId::Key, &cfg), "precision");
        cfg.time_limit = Some(60.0);
        assert_eq!(diagnose(&t, TaskId::Key, &cfg), "force");
        // The same push lasting to the time limit stays a rim push.
        let t = tilted(slide, 900, 0.1);
        assert_eq!(diagnose(&t, TaskId::Key, &cfg), "precision");
    }

    #[test]
    fn agreement_counts_matches_and_maps_labels() {
        let mut a = Agreement::default();
        a.add("precision", Some("precision"));
        a.add("force", Some("precision"));
        a.add("no_contact", Some("approach"));
        a.add("force", None);
        assert_eq!((a.labelled, a.agreed), (3, 2));
        assert_eq!(a.confusion["precision"]["force"], 1);
        assert_eq!(a.diagnosed["force"], 2);
        assert!((a.rate().unwrap() - 2.0 / 3.0).abs() < 1e-12);
    }
}
