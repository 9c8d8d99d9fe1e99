//! Button: approach above the perceived cap, descend to contact, then press with a slowly rising
//! force (the commanded offset grows each step) until the latch shows as a force drop; release.

use fact_core::Observation;

use super::{Expert, action, min_push_force, push_force, tcp, toward};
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
                let above = [entry[0], entry[1], entry[2] + 0.03];
                if (p[0] - above[0]).hypot(p[1] - above[1]) < 0.001
                    && (p[2] - above[2]).abs() < 0.002
                {
                    self.phase = Phase::Descend;
                }
                action(toward(p, above, 0.12, 3.0))
            }
            Phase::Descend => {
                if f > 0.5 {
                    self.phase = Phase::Press {
                        offset: 0.0005,
                        peak: f,
                    };
                    return action([0.0; 3]);
                }
                let speed = if p[2] - entry[2] > 0.006 { 0.03 } else { 0.006 };
                action([0.0, 0.0, -speed * super::DT])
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
