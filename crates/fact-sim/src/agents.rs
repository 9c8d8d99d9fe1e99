//! Scripted agents that never read the F/T sensor, to check that a task needs force: if one of
//! them solves a task as often as the force demonstrator, a policy can solve it without force
//! and FACT's force injection has nothing to show there.
//!
//! Every agent is the task's demonstrator driven by a force it *reconstructs* from its own
//! commands and the observed pose, `fz = scale x K x (z - z_ref - c dz)`, with `K` the
//! controller's stiffness, `z_ref` where its last command `dz` put the reference (an impedance
//! controller's force law, exact in a quasi-static push on an ideal arm) and `c dz` the tracking
//! lag of free motion, `c` fitted by least squares while the tool is more than 15 mm above its
//! target (in free space); the demonstrator is given the smaller of the last two estimates, so
//! the transient of a deceleration is not taken for a contact (a contact lasts). That is the whole agent for
//! [`Family::Reconstruct`]. The other families take over once the demonstrator reaches its
//! contact phase (after approach, descent and search) and push with a constant commanded offset
//! (a constant force on an ideal arm, reached by a ramp as slow as the demonstrators') until
//! their own pose- or time-based rule says stop:
//! - [`Family::Stall`]: until the tool has stopped advancing for some steps;
//! - [`Family::Depth`]: until a fixed depth below the surface first touched;
//! - [`Family::Height`]: until a fixed height below the entry point (the object's known place,
//!   as a policy that learnt the demonstrations' absolute heights would use it);
//! - [`Family::Time`]: for a fixed time;
//! - [`Family::Periodic`]: memoryless, push for a while, release briefly, push again.
//! - [`Family::Probe`]: push until the tool has advanced a short step (or stopped advancing),
//!   let go for a moment, and push on from there: each let-go asks the task whether it is done,
//!   so a task whose success window is longer than the step is solved without knowing where it
//!   is (the strategy the learned force-free policies found on the key).
//!
//! On board erasing the families other than `Reconstruct` wipe as the demonstrator does with a
//! constant offset instead of its force regulation (there is nothing to stop).
//!
//! [`ForceFree::act`] blinds whatever observation it is given ([`blind`]: wrench and history
//! zeroed) before anything reads it, so no agent can read the sensor by mistake.

use fact_core::{ForceWindow, Observation, TaskId, WINDOW_LEN, WRENCH_DIM};

use serde::{Deserialize, Serialize};

use crate::demonstrators::{DT, Demonstrator, plain_demonstrator_for, tcp};
use crate::math::V3;
use crate::tasks::Goal;

/// A family of force-free agents.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// Push until the pose stops advancing.
    Stall,
    /// Push to a fixed depth below the surface first touched.
    Depth,
    /// Push to a fixed height below the entry point.
    Height,
    /// Push for a fixed time.
    Time,
    /// Push and release periodically, forever.
    Periodic,
    /// Push by a short step of the pose, let go, repeat.
    Probe,
    /// The demonstrator on a force reconstructed from commands and pose.
    Reconstruct,
}

impl Family {
    /// Every family, in table order.
    pub const ALL: [Family; 7] = [
        Family::Stall,
        Family::Depth,
        Family::Height,
        Family::Time,
        Family::Periodic,
        Family::Probe,
        Family::Reconstruct,
    ];

    /// The family's name.
    pub fn name(self) -> &'static str {
        match self {
            Family::Stall => "pose stall",
            Family::Depth => "fixed depth",
            Family::Height => "fixed height",
            Family::Time => "fixed time",
            Family::Periodic => "periodic push",
            Family::Probe => "probing push",
            Family::Reconstruct => "reconstructed force",
        }
    }

    /// Whether the family applies to the task (erasing has nothing to stop).
    pub fn applies(self, task: TaskId) -> bool {
        task != TaskId::Erase || matches!(self, Family::Periodic | Family::Reconstruct)
    }
}

/// One agent of a family: the family's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentSpec {
    /// The family.
    pub family: Family,
    /// Commanded push offset below the measured pose (m); unused by `Reconstruct`.
    pub offset: f64,
    /// The family's second parameter: steps without progress (`Stall`), depth below the surface
    /// (m, `Depth`), height below the entry point (m, `Height`), push time (s, `Time`), push time per cycle (s, `Periodic`), the advance per push (m, `Probe`), or the scale of
    /// the reconstructed force (`Reconstruct`).
    pub param: f64,
}

impl AgentSpec {
    /// The parameters, printed.
    pub fn describe(&self) -> String {
        let o = format!("offset {:.2} mm", self.offset * 1e3);
        match self.family {
            Family::Stall => format!("{o}, stop after {} still steps", self.param),
            Family::Depth => format!("{o}, depth {:.1} mm", self.param * 1e3),
            Family::Height => format!("{o}, {:.1} mm below the entry", self.param * 1e3),
            Family::Time => format!("{o}, for {:.1} s", self.param),
            Family::Periodic => format!("{o}, {:.1} s on, 0.5 s off", self.param),
            Family::Probe => format!(
                "{o}, {:.1} mm a push, {PROBE_OFF:.1} s off",
                self.param * 1e3
            ),
            Family::Reconstruct => format!("force scale {:.2}", self.param),
        }
    }
}

/// The observation an agent may see: the wrench window and its history zeroed.
pub fn blind(obs: &Observation) -> Observation {
    let mut o = obs.clone();
    o.wrench = ForceWindow::zeros();
    for w in o.history.iter_mut() {
        *w = ForceWindow::zeros();
    }
    o
}

/// Height above the target from which the tool is surely in free space (m).
const FREE_SPACE: f64 = 0.015;
/// Steps a release lifts the tool by 0.5 mm before holding still.
const RELEASE_STEPS: usize = 10;
/// A still step advances less than this (m).
const STILL: f64 = 0.0002;
/// Off time of a periodic push (s).
const PERIODIC_OFF: f64 = 0.5;
/// How long a probing push lets go (s): longer than the insertions' release test (0.3 s).
const PROBE_OFF: f64 = 0.5;
/// Still steps after which a probing push gives up its step and lets go.
const PROBE_STILL: usize = 8;
/// A push's offset grows by at most this much a step (m): about 0.2 N at the default
/// stiffness, as slowly as the demonstrators' (a sudden offset of millimetres makes the
/// compliant arm strike the part at two to three times the static force).
const RAMP: f64 = 0.00015;
/// The offset a push starts from (m).
const START_OFFSET: f64 = 0.0005;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// The demonstrator drives (approach, descent, search).
    Demonstrator,
    /// The family's own push, since `start` (s), from the surface at `surface` (m), the
    /// commanded offset now `offset` (m, ramping up to the agent's).
    Push {
        start: f64,
        surface: f64,
        offset: f64,
    },
    /// Lifting off for `steps` more steps, then holding.
    Release { steps: usize },
    /// A periodic push's pause since `start` (s).
    Pause { start: f64, surface: f64 },
    /// A probing push letting go (holding where it is) since `start` (s).
    LetGo { start: f64 },
}

/// A force-free agent (module docs).
pub struct ForceFree {
    task: TaskId,
    spec: AgentSpec,
    inner: Box<dyn Demonstrator>,
    stiffness: f64,
    /// Observed position and commanded displacement of the previous step.
    last: Option<(V3, V3)>,
    phase: Phase,
    time: f64,
    depths: Vec<f64>,
    /// Least-squares sums of the free-space lag fit: sum of lag x command, of command^2.
    lag_fit: (f64, f64),
    /// The previous step's reconstructed force (N).
    last_force: f64,
    /// Height of the entry point (m).
    entry: f64,
    /// Consecutive steps in which the tool advanced less than half its downward command.
    stalled: usize,
}

impl ForceFree {
    /// The agent `spec` on `task`, its demonstrator's perception error drawn from `seed` (as the
    /// demonstrator's own), for a controller of translational `stiffness` (N/m).
    pub fn new(task: TaskId, spec: AgentSpec, seed: u64, stiffness: f64) -> Self {
        Self {
            task,
            spec,
            inner: plain_demonstrator_for(task, seed),
            stiffness,
            last: None,
            phase: Phase::Demonstrator,
            time: 0.0,
            depths: Vec::new(),
            lag_fit: (0.0, 0.0),
            last_force: 0.0,
            entry: 0.0,
            stalled: 0,
        }
    }

    /// Whether the agent has released for good (it only holds from now on).
    pub fn finished(&self) -> bool {
        matches!(self.phase, Phase::Release { steps: 0 })
    }

    /// The push force reconstructed from the last command and the pose now (N, sensor frame:
    /// positive pushing along the tool).
    fn reconstructed(&mut self, p: V3, goal: &Goal) -> f64 {
        let scale = if self.spec.family == Family::Reconstruct {
            self.spec.param
        } else {
            1.0
        };
        let Some((p0, dx)) = self.last else {
            return 0.0;
        };
        let lag = p[2] - (p0[2] + dx[2]);
        if p[2] - goal.entry[2] > FREE_SPACE && dx[2] != 0.0 {
            self.lag_fit.0 += lag * dx[2];
            self.lag_fit.1 += dx[2] * dx[2];
        }
        let c = if self.lag_fit.1 > 0.0 {
            self.lag_fit.0 / self.lag_fit.1
        } else {
            0.0
        };
        scale * self.stiffness * (lag - c * dx[2])
    }

    /// The next action; the observation's wrench and history are never read (see [`blind`]).
    pub fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        self.entry = goal.entry[2];
        // Whatever the caller passed, the demonstrator sees only the reconstruction.
        let mut seen = blind(obs);
        let now = self.reconstructed(p, goal);
        let fz = now.min(self.last_force) as f32;
        self.last_force = now;
        let held = self
            .last
            .is_some_and(|(p0, dx)| dx[2] < 0.0 && p0[2] - p[2] < -0.5 * dx[2]);
        self.stalled = if held { self.stalled + 1 } else { 0 };
        for i in 0..WINDOW_LEN {
            seen.wrench.0[i * WRENCH_DIM + 2] = fz;
        }
        let a = self.inner.act(&seen, goal);
        let out = self.step(p, a);
        self.last = Some((p, [out[0] as f64, out[1] as f64, out[2] as f64]));
        self.time += DT;
        out
    }

    /// Starts a push from the surface at `surface` (m); returns its first offset (m).
    fn begin_push(&mut self, surface: f64) -> f64 {
        let offset = START_OFFSET.min(self.spec.offset);
        self.phase = Phase::Push {
            start: self.time,
            surface,
            offset,
        };
        self.depths.clear();
        offset
    }

    fn step(&mut self, p: V3, demo: [f32; 7]) -> [f32; 7] {
        let push = |z: f64, base: [f32; 7], erase: bool| -> [f32; 7] {
            if erase {
                let mut a = base;
                a[2] = z as f32;
                a
            } else {
                [0.0, 0.0, z as f32, 0.0, 0.0, 0.0, 0.0]
            }
        };
        let erase = self.task == TaskId::Erase;
        match self.phase {
            Phase::Demonstrator => {
                // The push starts once the demonstrator would push and the pose confirms the
                // contact: the last two downward commands each advanced the tool by less than
                // half.
                if self.spec.family == Family::Reconstruct
                    || !self.inner.pushing()
                    || self.stalled < 2
                {
                    return demo;
                }
                let offset = self.begin_push(p[2]);
                push(-offset, demo, erase)
            }
            Phase::Push {
                start,
                surface,
                offset,
            } => {
                self.depths.push(surface - p[2]);
                let t = self.time - start;
                let n = self.spec.param.round().max(1.0) as usize;
                let stop = match self.spec.family {
                    Family::Stall => {
                        self.depths.len() > n
                            && self.depths[self.depths.len() - 1]
                                - self.depths[self.depths.len() - 1 - n]
                                < STILL
                    }
                    Family::Depth => surface - p[2] >= self.spec.param,
                    Family::Height => self.entry - p[2] >= self.spec.param,
                    Family::Time => t >= self.spec.param,
                    Family::Periodic => {
                        if !erase && t >= self.spec.param {
                            self.phase = Phase::Pause {
                                start: self.time,
                                surface,
                            };
                            return push(0.0005, demo, erase);
                        }
                        false
                    }
                    Family::Probe => {
                        let still = self.depths.len() > PROBE_STILL
                            && self.depths[self.depths.len() - 1]
                                - self.depths[self.depths.len() - 1 - PROBE_STILL]
                                < STILL;
                        if surface - p[2] >= self.spec.param || still {
                            self.phase = Phase::LetGo { start: self.time };
                            return [0.0; 7];
                        }
                        false
                    }
                    Family::Reconstruct => false,
                };
                if stop {
                    self.phase = Phase::Release {
                        steps: RELEASE_STEPS,
                    };
                    return push(0.0005, demo, erase);
                }
                let offset = (offset + RAMP).min(self.spec.offset);
                self.phase = Phase::Push {
                    start,
                    surface,
                    offset,
                };
                push(-offset, demo, erase)
            }
            Phase::Pause { start, surface } => {
                if self.time - start >= PERIODIC_OFF {
                    let offset = START_OFFSET.min(self.spec.offset);
                    self.phase = Phase::Push {
                        start: self.time,
                        surface,
                        offset,
                    };
                    return push(-offset, demo, erase);
                }
                push(0.0005, demo, erase)
            }
            Phase::LetGo { start } => {
                if self.time - start >= PROBE_OFF {
                    let offset = self.begin_push(p[2]);
                    return push(-offset, demo, erase);
                }
                [0.0; 7]
            }
            Phase::Release { steps } => {
                if steps == 0 {
                    return [0.0; 7];
                }
                self.phase = Phase::Release { steps: steps - 1 };
                push(0.0005, demo, erase)
            }
        }
    }
}
