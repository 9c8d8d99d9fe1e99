//! Button push: a spring button whose latch triggers once the push passes a hidden threshold
//! (4-12 N) at a hidden travel (1.5-3.5 mm); the spring's resistance then vanishes for 0.1 mm
//! of travel and the cap lands on its overtravel spring, as stiff as the return spring and
//! loaded as it was: a click of a few milliseconds, seen in the 400 Hz F/T stream, while the pose
//! moves by a tenth of a millimetre and the button feels as stiff after the click as before (so
//! a tool that stops advancing says nothing about the latch). A stiff stop ends the overtravel
//! 3 mm further on. The housing sits on a spring of hidden
//! stiffness (2-10 kN/m), so the depth a push reaches says little about the cap's travel. A push
//! that stays 1.5-2.5 N (hidden) above the threshold (100 ms low-pass) breaks the button, so
//! pressing with maximum force is not a viable strategy (the paper's words): the push must rise
//! until the click and stop there. Success is latched and released.

use std::ops::Range;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;
use fact_mujoco::{Data, Model, ObjKind};

use super::geometry::{Rect, box_geom, housing};
use super::insertion::{ADAPTOR, SEAT_STIFFNESS};
use super::mechanism::{MOUNT_LIFT, Mount, Stop};
use super::{
    FailureMode, Goal, Release, Status, Task, ToolContact, body_geoms, failure_label, sample_target,
};
use crate::SimError;
use crate::math::V3;
use crate::robot::Tool;

/// Cap travel at which the latch triggers, uniform (m); the spring is sized per episode so that
/// the threshold force is reached there.
const LATCH_TRAVEL: (f64, f64) = (0.0015, 0.0035);
/// Latch threshold, uniform (N).
pub const THRESHOLD: (f64, f64) = (4.0, 12.0);
/// How far above the threshold a sustained push breaks the button, uniform (N).
pub const BREAK_MARGIN: (f64, f64) = (1.5, 2.5);
/// The free travel from the latch onto the overtravel spring (m).
const DROP: f64 = 0.0001;
/// Travel of the overtravel spring before the stiff stop (m).
const OVERTRAVEL: f64 = 0.003;
/// Hidden stiffness of the spring under the housing, uniform (N/m).
const MOUNT_STIFFNESS: (f64, f64) = (2_000.0, 10_000.0);
/// How long the cap must stay at its latch travel for the latch to catch (s): a jab that
/// passes the travel for an instant does not latch, a push that holds the threshold force does.
const LATCH_DWELL: f64 = 0.05;
/// Inertia of the cap's joint (kg): with the cap's 10 g, enough that the stiff stop's explicit
/// spring stays stable at 1 kHz (omega dt about 0.9).
const CAP_ARMATURE: f64 = 0.05;
/// Housing top height (m).
const TOP: f64 = 0.03;
/// Cap height above the housing at rest (m).
const PROUD: f64 = 0.004;

/// The button task for one episode.
#[derive(Debug, Clone)]
pub struct Button {
    pos: [f64; 2],
    goal: Goal,
    stiffness: f64,
    latch_travel: f64,
    max_force: f64,
    stop: Stop,
    mount: Mount,
    cap_qpos: usize,
    cap_dof: usize,
    housing_geoms: Range<usize>,
    cap_geoms: Range<usize>,
    latched: bool,
    /// The tool touches the cap now.
    on_cap: bool,
    at_latch: f64,
    /// Cap travel when the latch caught (m).
    caught_at: f64,
    touched: bool,
    touched_cap: bool,
    release: Release,
    status: Status,
}

impl Button {
    /// Layout and hidden forces drawn from `rng`.
    pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Self {
        let pos = sample_target(rng, ws);
        let threshold: f64 = rng.random_range(THRESHOLD.0..THRESHOLD.1);
        let max_force = threshold + rng.random_range(BREAK_MARGIN.0..BREAK_MARGIN.1);
        let latch_travel = rng.random_range(LATCH_TRAVEL.0..LATCH_TRAVEL.1);
        let mount = rng.random_range(MOUNT_STIFFNESS.0..MOUNT_STIFFNESS.1);
        Self {
            pos,
            goal: Goal {
                entry: [pos[0], pos[1], MOUNT_LIFT + TOP + PROUD],
                path: Vec::new(),
            },
            stiffness: threshold / latch_travel,
            latch_travel,
            max_force,
            stop: Stop {
                at: latch_travel + DROP + OVERTRAVEL,
                stiffness: SEAT_STIFFNESS,
                damping: (SEAT_STIFFNESS * (CAP_ARMATURE + 0.01)).sqrt(),
            },
            mount: Mount::new(mount),
            cap_qpos: 0,
            cap_dof: 0,
            housing_geoms: 0..0,
            cap_geoms: 0..0,
            latched: false,
            on_cap: false,
            at_latch: 0.0,
            caught_at: 0.0,
            touched: false,
            touched_cap: false,
            release: Release::new(0.5, 0.2),
            status: Status::Running,
        }
    }
}

impl Task for Button {
    fn id(&self) -> TaskId {
        TaskId::Button
    }

    fn tool(&self) -> Tool {
        Tool {
            geoms: format!(
                "{ADAPTOR}<geom class=\"tool\" type=\"capsule\" fromto=\"0 0 0.044 0 0 0.08\" size=\"0.004\" mass=\"0.02\" rgba=\"0.2 0.2 0.25 1\"/>"
            ),
            tip: 0.084,
        }
    }

    fn objects_xml(&self) -> String {
        let grey = "0.9 0.9 0.88 1";
        let outer = Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.03,
            hy: 0.03,
        };
        let hole = Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.009,
            hy: 0.009,
        };
        let plate = 0.004;
        let cavity = Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.01,
            hy: 0.01,
        };
        let mut x = format!(
            "<body name=\"button_housing\" pos=\"{} {} {MOUNT_LIFT}\">{}",
            self.pos[0],
            self.pos[1],
            Mount::joint_xml("button_mount")
        );
        // The post the sprung housing stands on (visual only).
        x.push_str(&box_geom(
            "visual",
            "0.2 0.2 0.22 1",
            (-0.026, 0.026),
            (-0.026, 0.026),
            (-MOUNT_LIFT, 0.0),
        ));
        x.push_str(&housing(
            "fixture",
            grey,
            outer,
            cavity,
            &[hole],
            [TOP - plate - 0.012, TOP - plate, TOP],
        ));
        let half_h = 0.006;
        x.push_str(&format!(
            "<body name=\"button_cap\" pos=\"0 0 {}\">\
             <joint name=\"button_cap\" type=\"slide\" axis=\"0 0 -1\" range=\"0 {}\" stiffness=\"{}\" damping=\"1\" armature=\"{CAP_ARMATURE}\"/>\
             <geom class=\"moving\" type=\"box\" size=\"0.0075 0.0075 {half_h}\" mass=\"0.01\" rgba=\"0.85 0.15 0.12 1\"/></body></body>",
            TOP + PROUD - half_h,
            self.latch_travel + DROP + OVERTRAVEL + 0.002,
            self.stiffness
        ));
        x
    }

    fn bind(&mut self, model: &Model) -> Result<(), SimError> {
        let j = model.id(ObjKind::Joint, "button_cap")?;
        self.cap_qpos = model.joint_qpos_adr(j);
        self.cap_dof = model.joint_dof_adr(j);
        self.housing_geoms = body_geoms(model, "button_housing")?;
        self.cap_geoms = body_geoms(model, "button_cap")?;
        self.mount.bind(model, "button_mount")?;
        Ok(())
    }

    fn before_step(&mut self, data: &mut Data) {
        // Once latched the return spring is disengaged (cancelled) and a light latch spring
        // pulls the cap through its free travel onto the overtravel spring: the same spring,
        // shifted by the drop.
        let q = data.qpos()[self.cap_qpos];
        let qd = data.qvel()[self.cap_dof];
        let latch = if self.latched {
            let engaged = q - self.caught_at - DROP;
            self.stiffness * q
                + if engaged > 0.0 {
                    -self.stiffness * (q - DROP)
                } else {
                    1.0
                }
        } else {
            0.0
        };
        data.qfrc_applied_mut()[self.cap_dof] = latch + self.stop.force(q, qd);
        self.mount.apply(data);
    }

    fn after_step(&mut self, data: &Data, contact: &ToolContact, _tcp: V3, dt: f64) {
        if self.status.done() {
            return;
        }
        if contact.touches(&self.housing_geoms) {
            self.touched = true;
        }
        let on_cap = contact.touches(&self.cap_geoms);
        self.on_cap = on_cap;
        if on_cap {
            self.touched = true;
            self.touched_cap = true;
        }
        let f = contact.magnitude();
        if contact.sustained > self.max_force {
            self.status = Status::Failed(failure_label(self.touched, self.touched_cap));
            return;
        }
        if !self.latched {
            self.at_latch = if data.qpos()[self.cap_qpos] >= self.latch_travel {
                self.at_latch + dt
            } else {
                0.0
            };
            if self.at_latch >= LATCH_DWELL {
                self.latched = true;
                self.caught_at = data.qpos()[self.cap_qpos];
            }
        }
        if self.latched && self.release.update(f, dt) {
            self.status = Status::Success;
        }
    }

    fn status(&self) -> Status {
        self.status
    }

    fn timeout_failure(&self) -> FailureMode {
        failure_label(self.touched, self.touched_cap)
    }

    fn goal(&self) -> &Goal {
        &self.goal
    }

    fn reached(&self) -> bool {
        self.latched
    }

    fn engaged(&self) -> bool {
        self.on_cap
    }

    fn progress(&self) -> f64 {
        if self.latched { 1.0 } else { 0.0 }
    }
}
