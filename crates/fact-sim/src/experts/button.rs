//! Button: approach above the perceived cap, descend to contact, then press with a slowly rising
//! force (the commanded offset grows each step, about 0.15 N) until the latch's click shows in
//! the 400 Hz window (its max - min: a 400 Hz sample may catch the click's spike rather than its
//! dip); release, a person's reaction time after the click (the press goes on until then).

use fact_core::Observation;

use super::{Expert, Reaction, action, approach, click, descend, push_force, tcp};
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
    reaction: Reaction,
}

impl ButtonExpert {
    /// With a perception error `err` (m), releasing `reaction` after the click.
    pub(crate) fn new(err: V3, reaction: Reaction) -> Self {
        Self {
            err,
            phase: Phase::Approach,
            reaction,
        }
    }
}

impl Expert for ButtonExpert {
    fn pushing(&self) -> bool {
        matches!(
            self.phase,
            Phase::Press { .. } | Phase::Release { .. } | Phase::Hold
        )
    }

    fn released(&self) -> bool {
        matches!(self.phase, Phase::Release { .. } | Phase::Hold)
    }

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
                if f > 0.3 {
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
                if self.reaction.due(peak > 2.5 && click(obs, peak)) {
                    self.phase = Phase::Release { steps: 0 };
                    return action([0.0, 0.0, 0.002]);
                }
                self.phase = Phase::Press {
                    offset: offset + 0.0001,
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
