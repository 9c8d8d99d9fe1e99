//! Insertion (plug, USB, key): approach above the perceived hole, descend to contact, spiral
//! search while pressing lightly if the tip rests on the rim, then push, and release once the
//! seat is felt. Friction-fit parts (plug, USB): the fit's friction is learnt while the part
//! slides under load, and the seat is a stall with the force 1.5 N above it; near those forces
//! the push rises slowly (0.1 N a step), so it stops well short of the break. The key slides
//! against the tumblers and its seat is a click in the F/T window (a fall of over a fifth of
//! the sliding force within the window): the push stops at the click. The release follows the
//! felt seat after a person's reaction time ([`REACTION_STEPS`](super::REACTION_STEPS)); the push
//! goes on as before until then.

use fact_core::Observation;

use super::{
    Demonstrator, Reaction, Slip, action, approach_then, descend, push_force, tcp, window_fall,
};
use crate::math::{V3, add};
use crate::tasks::Goal;

/// After a slip, the push counts as taken up again within this of its depth before it (m).
const REGAINED: f64 = 0.0003;
/// Most push steps given to regain the depth of before a slip.
const REGAIN_STEPS: u32 = 40;
/// The push's commanded offset at its start (m): about 1.5 N.
const START_OFFSET: f64 = 0.001;
/// Steps after a slip's depth is regained in which falls are not read as the seat.
const SETTLE_STEPS: u32 = 2;

/// Pushing speed (m/s).
const PUSH_SPEED: f64 = 0.005;
/// Largest commanded offset below the measured pose while pushing (m): about 15 N.
const MAX_OFFSET: f64 = 0.01;
/// The push force per metre of commanded offset the constants here assume (N/m: 1 mm, about
/// 1.5 N), by which a labeller reads the offset that is pushing from the force it feels.
const PUSH_STIFFNESS: f64 = 1500.0;
/// A fall within the window of this share of the sliding force is the seat's click.
const CLICK_SHARE: f64 = 0.2;
/// How far above the fit's sliding friction a stalled push marks the seat (N).
const SEAT_RISE: f64 = 1.5;
/// Above this force the push's offset grows by at most [`FINE_STEP`] a step (N).
const FINE_FORCE: f64 = 4.0;
/// Largest growth of the push's offset per step near the seating forces (m): about 0.1 N.
const FINE_STEP: f64 = 0.00007;
/// Three steps in a row that each advance at least this far slide under load (m).
const SLIDING: f64 = 0.00015;

/// Commanded offset into the surface while searching (m): about 1.5 N on the rim.
const SEARCH_PRESS: f64 = 0.001;
/// Spiral pitch of the search (m).
const SEARCH_PITCH: f64 = 0.0007;
/// The search restarts from the centre beyond this radius (m).
const SEARCH_RADIUS: f64 = 0.004;

/// Force that marks first contact during the descent (N).
const CONTACT_FORCE: f64 = 0.4;

/// Steps a caught tip is given to sink before the search slides on.
const SINK_STEPS: i32 = 8;

/// What ends the push.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// Push through a friction fit until the seat is felt, then release.
    FrictionFit,
    /// Push against friction until the seat clicks, then release.
    ClickSeat,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    /// Spiral search; `sink` counts steps spent letting a caught tip sink, negative values
    /// are steps of sliding on after a catch that did not go in.
    Search {
        theta: f64,
        sink: i32,
    },
    Push {
        offset: f64,
    },
    /// Step `k` of `slip` in a push of `offset`, taken up again after it.
    Slip {
        slip: Slip,
        offset: f64,
        k: u32,
    },
    Release,
    Hold,
}

/// The insertion demonstrator.
#[derive(Debug, Clone)]
pub struct InsertDemonstrator {
    err: V3,
    style: Style,
    phase: Phase,
    /// Height of the surface felt at first contact (m): the search measures depth from it, not
    /// from the perceived entry height, whose error would read as a drop.
    surface: Option<f64>,
    /// Depths of the last five push steps, newest last (m).
    recent: [f64; 5],
    /// Push forces of the last five push steps, newest last (N).
    recent_force: [f64; 5],
    pushes: usize,
    /// The largest force felt while the part slid under load (N): the fit's friction.
    sliding: f64,
    /// The release follows the felt seat after a person's reaction time.
    reaction: Reaction,
    /// The push's slip, while it is still to come.
    slip: Option<Slip>,
    /// After a slip, the depth the push had reached before it (m) and the steps left to regain
    /// it: until then falls are not read as the seat (the part slides back fast, and its
    /// breakaway and the offset's own changes would read as clicks).
    regain: Option<(f64, u32)>,
    /// Steps after the depth is regained in which falls are not read as the seat.
    settle: u32,
    /// Push steps since the part began to slide under load.
    slide_steps: u32,
    /// What the last step meant, where it executed a slip.
    intended: Option<[f32; 7]>,
    /// Labelling another agent's rollout: the hover point counts as passed from below, and
    /// the seat is what the simulator last said ([`Demonstrator::told`]).
    follow: bool,
    /// What the simulator last said of the seat (a labeller only).
    truth: bool,
}

impl InsertDemonstrator {
    /// With a perception error `err` (m), releasing `reaction` after the seat is felt, with
    /// `slip` in the push if given.
    /// `follow`: as a labeller ([`relabeller_for`](super::relabeller_for)).
    pub(crate) fn new(
        err: V3,
        style: Style,
        reaction: Reaction,
        slip: Option<Slip>,
        follow: bool,
    ) -> Self {
        Self {
            err,
            follow,
            truth: false,
            style,
            phase: Phase::Approach,
            surface: None,
            recent: [0.0; 5],
            recent_force: [0.0; 5],
            pushes: 0,
            sliding: 0.0,
            reaction,
            slip,
            regain: None,
            settle: 0,
            slide_steps: 0,
            intended: None,
        }
    }
}

impl Demonstrator for InsertDemonstrator {
    fn pushing(&self) -> bool {
        matches!(
            self.phase,
            Phase::Push { .. } | Phase::Slip { .. } | Phase::Release | Phase::Hold
        )
    }

    fn intended(&self) -> Option<[f32; 7]> {
        self.intended
    }

    fn told(&mut self, truth: super::Truth) {
        self.truth = truth.reached;
        // In the hole before its own rules said so (the policy found the keyway): push from
        // here. Out of it while pushing (slid out, or pressing beside it): search again.
        match self.phase {
            Phase::Approach | Phase::Descend | Phase::Search { .. } if truth.engaged => {
                self.phase = Phase::Push {
                    offset: START_OFFSET,
                };
            }
            Phase::Push { .. } if !truth.engaged && !truth.reached => {
                self.phase = Phase::Search {
                    theta: 0.0,
                    sink: 0,
                };
                self.pushes = 0;
            }
            _ => {}
        }
    }

    fn released(&self) -> bool {
        matches!(self.phase, Phase::Release | Phase::Hold)
    }

    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let entry = add(goal.entry, self.err);
        let f = push_force(obs, 6);
        let depth = entry[2] - p[2];
        self.intended = None;
        match self.phase {
            Phase::Approach => {
                approach_then(&mut self.phase, Phase::Descend, p, entry, self.follow)
            }
            Phase::Descend => {
                // The descent's 0.4 mm steps press about 0.6 N on whatever stops them.
                if f > CONTACT_FORCE {
                    self.surface = Some(p[2]);
                    self.phase = if depth < 0.0015 {
                        Phase::Search {
                            theta: 0.0,
                            sink: 0,
                        }
                    } else {
                        Phase::Push {
                            offset: START_OFFSET,
                        }
                    };
                    return action([0.0; 3]);
                }
                if depth > 0.0025 {
                    self.phase = Phase::Push {
                        offset: START_OFFSET,
                    };
                }
                descend(p, entry)
            }
            Phase::Search { theta, sink } => {
                let depth = self.surface.map_or(depth, |z| z - p[2]);
                if depth > 0.001 {
                    self.phase = Phase::Push {
                        offset: START_OFFSET,
                    };
                    return action([0.0, 0.0, -0.001]);
                }
                if depth > 0.0004 && sink >= 0 {
                    // The tip has started to drop into the opening: stop sliding and let it
                    // sink; if it stays caught on an edge, slide on along the spiral.
                    self.phase = Phase::Search {
                        theta,
                        sink: if sink >= SINK_STEPS {
                            -SINK_STEPS
                        } else {
                            sink + 1
                        },
                    };
                    return action([0.0, 0.0, -SEARCH_PRESS]);
                }
                let sink = (sink + 1).min(0);
                // Archimedean spiral r = pitch * theta / (2 pi), 0.6 mm of arc per step.
                let r = SEARCH_PITCH * theta / std::f64::consts::TAU;
                let next = theta + 0.0006 / r.max(0.0006);
                self.phase = Phase::Search {
                    theta: if r > SEARCH_RADIUS { 0.0 } else { next },
                    sink,
                };
                let t = [entry[0] + r * theta.cos(), entry[1] + r * theta.sin()];
                let dx = (t[0] - p[0]).clamp(-0.0015, 0.0015);
                let dy = (t[1] - p[1]).clamp(-0.0015, 0.0015);
                action([dx, dy, -SEARCH_PRESS])
            }
            Phase::Push { offset } => {
                // Push at about 5 mm/s: the commanded offset below the measured pose grows while
                // the part does not advance (the force builds against the fit) and shrinks
                // when it moves freely.
                self.recent.rotate_left(1);
                self.recent[4] = depth;
                self.recent_force.rotate_left(1);
                self.recent_force[4] = f;
                self.pushes += 1;
                let progress = if self.pushes > 1 {
                    self.recent[4] - self.recent[3]
                } else {
                    0.0
                };
                // After a slip the push goes on; falls are not read as the seat until the
                // depth of before the slip is regained, and for a few steps after (the part
                // slides back fast and the push eases as it does).
                let settling = match self.regain {
                    Some((d, left)) if left > 0 && depth < d - REGAINED => {
                        self.regain = Some((d, left - 1));
                        true
                    }
                    Some(_) => {
                        self.regain = None;
                        self.settle = SETTLE_STEPS;
                        true
                    }
                    None if self.settle > 0 => {
                        self.settle -= 1;
                        true
                    }
                    None => false,
                };
                let mut change = 0.6 * (PUSH_SPEED * super::DT - progress);
                if f > FINE_FORCE {
                    change = change.min(FINE_STEP);
                }
                // A labeller pushes on from the push it feels, not from its own offset, which
                // the policy it rides along never executed: its label is "a little harder" or
                // "a little softer" than what is pushing now.
                let from = if self.follow {
                    f / PUSH_STIFFNESS
                } else {
                    offset
                };
                let offset = (from + change).clamp(0.0003, MAX_OFFSET);
                self.phase = Phase::Push { offset };
                let steady = self.pushes > 3
                    && self
                        .recent
                        .windows(2)
                        .skip(1)
                        .all(|w| w[1] - w[0] > SLIDING);
                // Resistance felt through three steps of steady motion (not a touch-down).
                let held = self.recent_force[2..]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min);
                if steady && held > 1.0 {
                    self.sliding = self.sliding.max(held);
                }
                let seated = match self.style {
                    _ if self.follow => self.truth,
                    Style::ClickSeat => {
                        !settling
                            && self.sliding > 0.0
                            && window_fall(obs) > (CLICK_SHARE * self.sliding).max(0.4)
                    }
                    Style::FrictionFit => {
                        let stalled =
                            self.pushes > 4 && (self.recent[4] - self.recent[1]).abs() < 0.0002;
                        self.sliding > 0.0 && stalled && f > self.sliding + SEAT_RISE
                    }
                };
                if self.reaction.due(seated) {
                    self.phase = Phase::Release;
                    return action([0.0; 3]);
                }
                if self.sliding > 0.0 {
                    self.slide_steps += 1;
                }
                if let Some(slip) = self.slip
                    && self.slide_steps > slip.after
                    && !self.reaction.felt()
                {
                    self.slip = None;
                    self.regain = Some((depth, REGAIN_STEPS));
                    self.phase = Phase::Slip { slip, offset, k: 0 };
                    return self.act(obs, goal);
                }
                action([0.0, 0.0, -offset])
            }
            Phase::Slip { slip, offset, k } => {
                // The slip executes; the recording keeps what the demonstrator means to do
                // from here: push on as hard as before.
                let meant = action([0.0, 0.0, -offset]);
                match slip.step(k, 0.0015) {
                    Some(dx) => {
                        self.phase = Phase::Slip {
                            slip,
                            offset,
                            k: k + 1,
                        };
                        self.intended = Some(meant);
                        action(dx)
                    }
                    None => {
                        // The depths of the slip are not progress.
                        self.phase = Phase::Push { offset };
                        self.pushes = 0;
                        meant
                    }
                }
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
