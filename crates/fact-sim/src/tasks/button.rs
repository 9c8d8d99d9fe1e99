//! Button push: a spring button whose latch clicks once the push passes a hidden threshold
//! (5-10 N); the spring's resistance then vanishes and the cap drops to its latched stop, which
//! shows as a force drop. Pushing past a hidden maximum (threshold + 4-8 N) breaks it, so pressing
//! at full force is not a winning strategy. Success is latched and released.

use std::ops::Range;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;
use fact_mujoco::{Data, Model, ObjKind};

use super::geometry::{Rect, housing};
use super::insertion::ADAPTOR;
use super::{
    FailureMode, Goal, Release, Status, Task, ToolContact, body_geoms, sample_target, timeout_label,
};
use crate::SimError;
use crate::math::V3;
use crate::robot::Tool;

/// Cap travel at which the latch triggers (m); the spring is sized per episode so that the
/// threshold force is reached here.
const LATCH_TRAVEL: f64 = 0.0025;
/// Travel to the latched stop (m).
const STOP_TRAVEL: f64 = 0.005;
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
    max_force: f64,
    cap_qpos: usize,
    cap_dof: usize,
    housing_geoms: Range<usize>,
    cap_geoms: Range<usize>,
    latched: bool,
    touched: bool,
    touched_cap: bool,
    release: Release,
    status: Status,
}

impl Button {
    /// Layout and hidden forces drawn from `rng`.
    pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Self {
        let pos = sample_target(rng, ws);
        let threshold: f64 = rng.random_range(5.0..10.0);
        let max_force = threshold + rng.random_range(4.0..8.0);
        Self {
            pos,
            goal: Goal {
                entry: [pos[0], pos[1], TOP + PROUD],
                path: Vec::new(),
            },
            stiffness: threshold / LATCH_TRAVEL,
            max_force,
            cap_qpos: 0,
            cap_dof: 0,
            housing_geoms: 0..0,
            cap_geoms: 0..0,
            latched: false,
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
            "<body name=\"button_housing\" pos=\"{} {} 0\">",
            self.pos[0], self.pos[1]
        );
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
             <joint name=\"button_cap\" type=\"slide\" axis=\"0 0 -1\" range=\"0 {STOP_TRAVEL}\" stiffness=\"{}\" damping=\"1\" armature=\"0.001\"/>\
             <geom class=\"moving\" type=\"box\" size=\"0.0075 0.0075 {half_h}\" mass=\"0.01\" rgba=\"0.85 0.15 0.12 1\"/></body></body>",
            TOP + PROUD - half_h,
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
        Ok(())
    }

    fn before_step(&mut self, data: &mut Data) {
        // Once latched the spring is disengaged: cancel it and let a light latch spring pull
        // the cap onto its stop.
        let q = data.qpos()[self.cap_qpos];
        data.qfrc_applied_mut()[self.cap_dof] = if self.latched {
            self.stiffness * q + 1.0
        } else {
            0.0
        };
    }

    fn after_step(&mut self, data: &Data, contact: &ToolContact, _tcp: V3, dt: f64) {
        if self.status.done() {
            return;
        }
        if contact.touches(&self.housing_geoms) {
            self.touched = true;
        }
        let on_cap = contact.touches(&self.cap_geoms);
        if on_cap {
            self.touched = true;
            self.touched_cap = true;
        }
        let f = contact.magnitude();
        if contact.sustained > self.max_force {
            self.status = Status::Failed(FailureMode::Force);
            return;
        }
        if !self.latched && data.qpos()[self.cap_qpos] >= LATCH_TRAVEL {
            self.latched = true;
        }
        if self.latched && self.release.update(f, dt) {
            self.status = Status::Success;
        }
    }

    fn status(&self) -> Status {
        self.status
    }

    fn timeout_failure(&self) -> FailureMode {
        timeout_label(self.touched, self.touched_cap)
    }

    fn goal(&self) -> &Goal {
        &self.goal
    }

    fn progress(&self) -> f64 {
        if self.latched { 1.0 } else { 0.0 }
    }
}
