//! Erasing: approach above one end of the perceived mark, descend to contact, then wipe along
//! the mark and back while an integral force regulator holds about 8 N on the pad.

use fact_core::Observation;

use super::{Demonstrator, action, approach_then, descend_until_touch, push_force, tcp, toward};
use crate::math::{V3, add};
use crate::tasks::Goal;

/// Extra lateral command per newton of contact force, to overcome the pad's friction (m/N).
const FRICTION_LEAD: f64 = 0.00035;

/// Contact force the wiping holds (N).
const TARGET_FORCE: f64 = 8.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Wipe { offset: f64, forward: bool },
}

/// The erasing demonstrator.
#[derive(Debug, Clone)]
pub struct EraseDemonstrator {
    err: V3,
    phase: Phase,
    /// Labelling another agent's rollout: the hover point counts as passed from below.
    follow: bool,
}

impl EraseDemonstrator {
    /// With a perception error `err` (m); `follow`: as a labeller
    /// ([`relabeller_for`](super::relabeller_for)).
    pub fn new(err: V3, follow: bool) -> Self {
        Self {
            err,
            phase: Phase::Approach,
            follow,
        }
    }
}

impl Demonstrator for EraseDemonstrator {
    fn pushing(&self) -> bool {
        matches!(self.phase, Phase::Wipe { .. })
    }

    fn released(&self) -> bool {
        false
    }

    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let start = add(goal.entry, add(self.err, [0.0, -0.015, 0.0]));
        let end = add(
            goal.path.first().copied().unwrap_or(goal.entry),
            add(self.err, [0.0, 0.015, 0.0]),
        );
        let f = push_force(obs, 6);
        match self.phase {
            Phase::Approach => {
                approach_then(&mut self.phase, Phase::Descend, p, start, self.follow)
            }
            Phase::Descend => {
                let wipe = Phase::Wipe {
                    offset: 0.0005,
                    forward: true,
                };
                descend_until_touch(&mut self.phase, wipe, f, p, start)
            }
            Phase::Wipe { offset, forward } => {
                // Integral force regulation, its step limited so the push builds up gradually.
                let change = (0.0003 * (TARGET_FORCE - f)).clamp(-0.0003, 0.0003);
                let offset = (offset + change).clamp(0.0, 0.012);
                let goal_y = if forward { end[1] } else { start[1] };
                let forward = if (p[1] - goal_y).abs() < 0.002 {
                    !forward
                } else {
                    forward
                };
                self.phase = Phase::Wipe { offset, forward };
                // Slide at about 25 mm/s; the lateral command leads the pad by what the pad's
                // friction holds back at the current force (mu about 0.5, 1.5 N/mm).
                let xy = toward([p[0], p[1], 0.0], [start[0], goal_y, 0.0], 0.025, 6.0);
                let n = xy[0].hypot(xy[1]);
                let lead = if n > 1e-9 {
                    FRICTION_LEAD * f.max(0.0) / n
                } else {
                    0.0
                };
                action([xy[0] * (1.0 + lead), xy[1] * (1.0 + lead), -offset])
            }
        }
    }
}
