//! Button: approach above the perceived cap, descend to contact, then press with a slowly rising
//! force (the commanded offset grows each step, about 0.15 N) until the latch's click shows in
//! the 400 Hz window (its max - min: a 400 Hz sample may catch the click's spike rather than its
//! dip); release, a person's reaction time after the click (the press goes on until then).

use fact_core::Observation;

use super::{
    Demonstrator, Reaction, Slip, action, approach_then, click, descend, descend_until_touch,
    push_force, tcp,
};
use crate::math::{V3, add};
use crate::tasks::Goal;

/// The press's commanded offset at its start (m): about 0.75 N.
const START_OFFSET: f64 = 0.0005;
/// Steps after a slip's return onto the cap in which the force's swings are not read as the
/// latch.
const SETTLE_STEPS: u32 = 1;
/// Growth of the press's offset per step (m): about 0.15 N.
const PRESS_STEP: f64 = 0.0001;
/// Growth per step while a press is built up again after a slip (m).
const REBUILD_STEP: f64 = 0.0004;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Press {
        offset: f64,
        peak: f64,
    },
    /// Step `k` of `slip` in a press of `offset`; after it the demonstrator comes
    /// down onto the cap again and presses on as hard as before.
    Slip {
        slip: Slip,
        offset: f64,
        peak: f64,
        k: u32,
    },
    /// Coming down onto the cap after a slip, to take up a press of `offset`.
    Return {
        offset: f64,
        peak: f64,
    },
    Release {
        steps: usize,
    },
    Hold,
}

/// The button demonstrator.
#[derive(Debug, Clone)]
pub struct ButtonDemonstrator {
    err: V3,
    phase: Phase,
    reaction: Reaction,
    /// The press's slip, while it is still to come.
    slip: Option<Slip>,
    /// Press steps so far.
    presses: u32,
    /// After a slip, the offset the press had reached (m): it is built up again to it fast,
    /// and swings are not read as the latch until then and [`SETTLE_STEPS`] after.
    regain: f64,
    /// Steps after the press is built up again in which swings are not read as the latch.
    settle: u32,
    /// What the last step meant, where it executed a slip.
    intended: Option<[f32; 7]>,
    /// Labelling another agent's rollout: the hover point counts as passed from below, and
    /// the latch is what the simulator last said ([`Demonstrator::told`]).
    follow: bool,
    /// What the simulator last said of the latch (a labeller only).
    truth: bool,
}

impl ButtonDemonstrator {
    /// With a perception error `err` (m), releasing `reaction` after the click, with `slip`
    /// in the press if given.
    /// `follow`: as a labeller ([`relabeller_for`](super::relabeller_for)).
    pub(crate) fn new(err: V3, reaction: Reaction, slip: Option<Slip>, follow: bool) -> Self {
        Self {
            err,
            follow,
            truth: false,
            phase: Phase::Approach,
            reaction,
            slip,
            presses: 0,
            regain: 0.0,
            settle: 0,
            intended: None,
        }
    }
}

impl Demonstrator for ButtonDemonstrator {
    fn pushing(&self) -> bool {
        matches!(
            self.phase,
            Phase::Press { .. }
                | Phase::Slip { .. }
                | Phase::Return { .. }
                | Phase::Release { .. }
                | Phase::Hold
        )
    }

    fn intended(&self) -> Option<[f32; 7]> {
        self.intended
    }

    fn told(&mut self, truth: super::Truth) {
        self.truth = truth.reached;
    }

    fn released(&self) -> bool {
        matches!(self.phase, Phase::Release { .. } | Phase::Hold)
    }

    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let entry = add(goal.entry, self.err);
        let f = push_force(obs, 6);
        self.intended = None;
        match self.phase {
            Phase::Approach => {
                approach_then(&mut self.phase, Phase::Descend, p, entry, self.follow)
            }
            Phase::Descend => {
                let press = Phase::Press {
                    offset: START_OFFSET,
                    peak: f,
                };
                descend_until_touch(&mut self.phase, press, f, p, entry)
            }
            Phase::Press { offset, peak } => {
                let peak = peak.max(f);
                let rebuilding = offset < self.regain;
                if rebuilding && offset + REBUILD_STEP >= self.regain {
                    self.settle = SETTLE_STEPS;
                }
                let settling = rebuilding || self.settle > 0;
                if !rebuilding {
                    self.settle = self.settle.saturating_sub(1);
                }
                let latched = if self.follow {
                    self.truth
                } else {
                    !settling && peak > 2.5 && click(obs, peak)
                };
                if self.reaction.due(latched) {
                    self.phase = Phase::Release { steps: 0 };
                    return action([0.0, 0.0, 0.002]);
                }
                self.presses += 1;
                if let Some(slip) = self.slip
                    && self.presses > 3 * slip.after
                    && !self.reaction.felt()
                {
                    self.slip = None;
                    self.phase = Phase::Slip {
                        slip,
                        offset,
                        peak,
                        k: 0,
                    };
                    return self.act(obs, goal);
                }
                let step = if rebuilding {
                    REBUILD_STEP.min(self.regain - offset)
                } else {
                    PRESS_STEP
                };
                self.phase = Phase::Press {
                    offset: offset + step,
                    peak,
                };
                action([0.0, 0.0, -offset])
            }
            Phase::Slip {
                slip,
                offset,
                peak,
                k,
            } => {
                // The slip executes; the recording keeps what the demonstrator means to do
                // from here: come down onto the cap again.
                let meant = descend(p, entry);
                match slip.step(k, 0.002) {
                    Some(dx) => {
                        self.phase = Phase::Slip {
                            slip,
                            offset,
                            peak,
                            k: k + 1,
                        };
                        self.intended = Some(meant);
                        action(dx)
                    }
                    None => {
                        self.phase = Phase::Return { offset, peak };
                        meant
                    }
                }
            }
            Phase::Return { offset, peak } => {
                if f > 0.3 {
                    // Back on the cap: build the press up again to what it was, four times as
                    // fast as at first; that rise is not the latch.
                    self.phase = Phase::Press {
                        offset: START_OFFSET,
                        peak,
                    };
                    self.regain = offset;
                    return action([0.0, 0.0, -START_OFFSET]);
                }
                descend(p, entry)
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
