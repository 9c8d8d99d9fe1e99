//! Insertion (plug, USB, key): approach above the perceived hole, descend to contact, spiral
//! search while pressing lightly if the tip rests on the rim, then push. Friction-fit parts are
//! pushed until seated; the key is pushed until the hard stop shows (force rising with the tip
//! stalled) and then released.

use fact_core::Observation;

use super::{Expert, action, approach, descend, push_force, tcp};
use crate::math::{V3, add};
use crate::tasks::Goal;

/// Pushing speed (m/s).
const PUSH_SPEED: f64 = 0.005;
/// Largest commanded offset below the measured pose while pushing (m): about 15 N.
const MAX_OFFSET: f64 = 0.01;
/// Force that, with the tip stalled, marks the key's hard stop (N).
const STOP_FORCE: f64 = 5.0;

/// What ends the push.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// Push until seated (the episode ends on seating).
    FrictionFit,
    /// Push until the hard stop, then release.
    HardStop,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Search { theta: f64 },
    Push { offset: f64 },
    Release,
    Hold,
}

/// The insertion demonstrator.
#[derive(Debug, Clone)]
pub struct InsertExpert {
    err: V3,
    style: Style,
    phase: Phase,
    depths: Vec<f64>,
}

impl InsertExpert {
    /// With a perception error `err` (m).
    pub fn new(err: V3, style: Style) -> Self {
        Self {
            err,
            style,
            phase: Phase::Approach,
            depths: Vec::new(),
        }
    }
}

impl Expert for InsertExpert {
    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let entry = add(goal.entry, self.err);
        let f = push_force(obs, 6);
        let depth = entry[2] - p[2];
        match self.phase {
            Phase::Approach => {
                let (a, arrived) = approach(p, entry);
                if arrived {
                    self.phase = Phase::Descend;
                }
                a
            }
            Phase::Descend => {
                if f > 1.5 {
                    self.phase = if depth < 0.0015 {
                        Phase::Search { theta: 0.0 }
                    } else {
                        Phase::Push { offset: 0.001 }
                    };
                    return action([0.0; 3]);
                }
                if depth > 0.0025 {
                    self.phase = Phase::Push { offset: 0.001 };
                }
                descend(p, entry)
            }
            Phase::Search { theta } => {
                if depth > 0.001 {
                    self.phase = Phase::Push { offset: 0.001 };
                    return action([0.0, 0.0, -0.001]);
                }
                // Archimedean spiral r = pitch * theta / (2 pi), 0.6 mm of arc per step.
                let pitch = 0.0007;
                let r = pitch * theta / std::f64::consts::TAU;
                let next = theta + 0.0006 / r.max(0.0006);
                self.phase = Phase::Search {
                    theta: if r > 0.004 { 0.0 } else { next },
                };
                let t = [entry[0] + r * theta.cos(), entry[1] + r * theta.sin()];
                let dx = (t[0] - p[0]).clamp(-0.0015, 0.0015);
                let dy = (t[1] - p[1]).clamp(-0.0015, 0.0015);
                action([dx, dy, -0.0015])
            }
            Phase::Push { offset } => {
                // Push at about 5 mm/s: the commanded offset below the measured pose grows while
                // the part does not advance (the force builds against the fit) and shrinks
                // when it moves freely.
                self.depths.push(depth);
                let n = self.depths.len();
                let progress = if n > 1 {
                    self.depths[n - 1] - self.depths[n - 2]
                } else {
                    0.0
                };
                let offset =
                    (offset + 0.6 * (PUSH_SPEED * super::DT - progress)).clamp(0.0003, MAX_OFFSET);
                self.phase = Phase::Push { offset };
                if self.style == Style::HardStop && n > 4 {
                    let stalled = (self.depths[n - 1] - self.depths[n - 5]).abs() < 0.0003;
                    if stalled && f > STOP_FORCE {
                        self.phase = Phase::Release;
                    }
                }
                action([0.0, 0.0, -offset])
            }
            Phase::Release => {
                if f < 0.3 {
                    self.phase = Phase::Hold;
                    return action([0.0; 3]);
                }
                action([0.0, 0.0, 0.0015])
            }
            Phase::Hold => action([0.0; 3]),
        }
    }
}
