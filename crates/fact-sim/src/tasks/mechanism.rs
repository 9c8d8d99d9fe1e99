//! Mechanism pieces the tasks share, all applied as joint forces at 1 kHz: stick-slip friction,
//! a stiff end stop, and a fixture mounted on a vertical spring of hidden stiffness (what the part sits on gives way, so the depth a push
//! reaches depends on the force as well as on the part).

use fact_mujoco::{Data, Model, ObjKind};

use crate::SimError;

/// Elastic-plastic (bristle) Coulomb friction on one joint: the joint sticks to an anchor
/// through a stiff spring whose force saturates at the friction level; beyond it the anchor
/// slides along. Stable at 1 kHz and exactly still below the level (MuJoCo's own joint friction
/// is a soft constraint that creeps under load).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StickSlip {
    /// Friction level (N).
    pub level: f64,
    /// Stick-phase stiffness (N/m).
    pub stiffness: f64,
    /// Stick-phase damping (N s/m).
    pub damping: f64,
    anchor: f64,
}

impl StickSlip {
    pub(crate) fn new(level: f64, stiffness: f64, damping: f64) -> Self {
        Self {
            level,
            stiffness,
            damping,
            anchor: 0.0,
        }
    }

    /// Sticks at `q` with no force held.
    pub(crate) fn stick_at(&mut self, q: f64) {
        self.anchor = q;
    }

    /// The friction force at position `q` and velocity `qd`.
    pub(crate) fn force(&mut self, q: f64, qd: f64) -> f64 {
        let limit = self.level / self.stiffness;
        let stretch = q - self.anchor;
        if stretch.abs() > limit {
            self.anchor = q - limit.copysign(stretch);
        }
        -self.stiffness * (q - self.anchor) - self.damping * qd
    }
}

/// A stiff end stop at `at` (joint coordinate, m): a penalty spring with damping, for joints
/// whose MuJoCo limit (a soft constraint, about 0.7 kN/m at these masses) would let a part
/// travel millimetres past its seat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Stop {
    /// Where the stop is (m).
    pub at: f64,
    /// Its stiffness (N/m).
    pub stiffness: f64,
    /// Its damping (N s/m), acting only while pressed.
    pub damping: f64,
}

impl Stop {
    /// The stop's force on the joint (negative: back against the push).
    pub(crate) fn force(&self, q: f64, qd: f64) -> f64 {
        let pen = q - self.at;
        if pen <= 0.0 {
            return 0.0;
        }
        (-self.stiffness * pen - self.damping * qd.max(0.0)).min(0.0)
    }
}

/// A fixture on a vertical spring: a slide joint (positive = pressed down) whose spring holds
/// it at rest with its weight compensated, so it sits exactly at its nominal height until
/// pushed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Mount {
    /// Spring stiffness (N/m).
    pub stiffness: f64,
    /// Damping (N s/m): critical on the mount's inertia.
    damping: f64,
    qpos: usize,
    dof: usize,
}

/// Mass-like inertia of a mount joint (kg).
const MOUNT_ARMATURE: f64 = 0.2;
/// Travel of a mount before it bottoms out (m).
pub(crate) const MOUNT_TRAVEL: f64 = 0.012;
/// Height at which a mounted fixture floats above the table (m), more than its travel.
pub(crate) const MOUNT_LIFT: f64 = 0.015;

impl Mount {
    pub(crate) fn new(stiffness: f64) -> Self {
        Self {
            stiffness,
            damping: 2.0 * (stiffness * MOUNT_ARMATURE).sqrt(),
            qpos: 0,
            dof: 0,
        }
    }

    /// The joint element, to be placed first in the mounted body.
    pub(crate) fn joint_xml(name: &str) -> String {
        format!(
            "<joint name=\"{name}\" type=\"slide\" axis=\"0 0 -1\" range=\"-0.002 {MOUNT_TRAVEL}\" damping=\"0\" armature=\"{MOUNT_ARMATURE}\"/>"
        )
    }

    /// Resolves the joint.
    pub(crate) fn bind(&mut self, model: &Model, name: &str) -> Result<(), SimError> {
        let j = model.id(ObjKind::Joint, name)?;
        self.qpos = model.joint_qpos_adr(j);
        self.dof = model.joint_dof_adr(j);
        Ok(())
    }

    /// The spring, its damping (critical on the mount's inertia) and the weight compensation.
    pub(crate) fn apply(&self, data: &mut Data) {
        let q = data.qpos()[self.qpos];
        let qd = data.qvel()[self.dof];
        let bias = data.qfrc_bias()[self.dof];
        data.qfrc_applied_mut()[self.dof] = bias - self.stiffness * q - self.damping * qd;
    }

    /// How far the fixture is pressed down (m).
    pub(crate) fn offset(&self, data: &Data) -> f64 {
        data.qpos()[self.qpos]
    }
}
