//! Button: approach above the perceived cap, descend to contact, then press with a slowly rising
//! force (the commanded offset grows each step) until the latch shows as a force drop; release.

use fact_core::Observation;

use super::{Expert, action, approach, descend, min_push_force, push_force, tcp};
use crate::math::{V3, add};
use crate::tasks::Goal;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Press { offset: f64, peak: f64 },
    Release { steps: usize },
    Hold,
}

/// The button demonstrator.
#[derive(Debug, Clone)]
pub struct ButtonExpert {
    err: V3,
    phase: Phase,
}

impl ButtonExpert {
    /// With a perception error `err` (m).
    pub fn new(err: V3) -> Self {
        Self {
            err,
            phase: Phase::Approach,
        }
    }
}

impl Expert for ButtonExpert {
    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let entry = add(goal.entry, self.err);
        let f = push_force(obs, 6);
        match self.phase {
            Phase::Approach => {
                let (a, arrived) = approach(p, entry);
                if arrived {
                    self.phase = Phase::Descend;
                }
                a
            }
            Phase::Descend => {
                if f > 0.5 {
                    self.phase = Phase::Press {
                        offset: 0.0005,
                        peak: f,
                    };
                    return action([0.0; 3]);
                }
                descend(p, entry)
            }
            Phase::Press { offset, peak } => {
                let peak = peak.max(f);
                if peak > 2.5 && min_push_force(obs) < 0.6 * peak {
                    self.phase = Phase::Release { steps: 0 };
                    return action([0.0, 0.0, 0.002]);
                }
                self.phase = Phase::Press {
                    offset: offset + 0.00012,
                    peak,
                };
                action([0.0, 0.0, -offset])
            }
            Phase::Release { steps } => {
                self.phase = if steps > 8 {
                    Phase::Hold
                } else {
                    Phase::Release { steps: steps + 1 }
                };
                action([0.0, 0.0, 0.002])
            }
            Phase::Hold => action([0.0; 3]),
        }
    }
}
