use fact_core::ActionFrame;
use serde::{Deserialize, Serialize};

use fact_mujoco::Data;

use super::trajectory::{Reference, Segment};
use crate::SimError;
use crate::error::{require_non_negative, require_positive};
use crate::math::{
    M3, V3, add, cholesky_apply, cholesky_factor, exp_so3, log_so3, mat_mul, norm, scale, sub,
    transpose,
};
use crate::robot::SceneIds;
use crate::robot::fr3::TAU_LIMITS;

/// Controller gains and limits.
///
/// Rotation follows the paper exactly: `a_u = alpha_des - kp_rot e_R - kv_rot (w - w_des)`, then
/// `f = Lambda a_u`. For translation the paper's `Lambda kp` stiffness was measured to vary from
/// about 1.5 kN/m at the home pose to 12 kN/m near the table (the FR3's operational-space mass
/// in z grows severalfold as the arm folds down), which made contact forces depend on where the
/// task sits, and `Lambda kv` damping left a slow overdamped mode (0.2-0.4 s) that carried any
/// tracking error over many policy steps. Translation is therefore a Cartesian impedance with a
/// constant stiffness and, per axis, critical damping for the current operational-space mass:
/// `f = Lambda a_des - K e - D (v - v_des)`, `D_i = 2 zeta sqrt(K Lambda_ii)`. Compliant in
/// contact: the default 1.5 kN/m means 1.5 N per millimetre of commanded push.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ControlConfig {
    /// Translational stiffness (N/m), the same everywhere in the workspace.
    pub stiffness_pos: f64,
    /// Translational damping ratio (1 = critical).
    pub damping_ratio: f64,
    /// Rotational stiffness gain (1/s^2).
    pub kp_rot: f64,
    /// Rotational damping gain (1/s).
    pub kv_rot: f64,
    /// Null-space posture stiffness (N m / rad).
    pub kp_null: f64,
    /// Null-space posture damping (N m s / rad).
    pub kv_null: f64,
    /// Largest accepted displacement per policy step (m); longer commands are scaled down.
    pub max_step_pos: f64,
    /// Largest accepted rotation per policy step (rad).
    pub max_step_rot: f64,
    /// Damping added to `J M^-1 J^T` before inverting it (robust near singularities).
    pub lambda_damping: f64,
    /// What a command's translation is relative to (see [`ActionFrame`]).
    #[serde(skip_serializing_if = "ActionFrame::is_measured")]
    pub action_frame: ActionFrame,
    /// In the [`ActionFrame::Reference`] frame, the largest gap kept between the position
    /// reference and the measured position (m): a push held against a wall winds the reference
    /// up to at most the stiffness times this (30 N at the defaults, the force of the largest
    /// single command in the measured frame).
    pub max_windup_pos: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            stiffness_pos: 1500.0,
            damping_ratio: 1.0,
            kp_rot: 400.0,
            kv_rot: 40.0,
            kp_null: 10.0,
            kv_null: 2.0,
            max_step_pos: 0.02,
            max_step_rot: 0.2,
            lambda_damping: 1e-4,
            action_frame: ActionFrame::Measured,
            max_windup_pos: 0.02,
        }
    }
}

impl ControlConfig {
    /// Checks every field; errors name the field and value.
    pub fn validate(&self) -> Result<(), SimError> {
        require_positive(&[
            ("control.stiffness_pos", self.stiffness_pos),
            ("control.damping_ratio", self.damping_ratio),
            ("control.kp_rot", self.kp_rot),
            ("control.kv_rot", self.kv_rot),
            ("control.max_step_pos", self.max_step_pos),
            ("control.max_step_rot", self.max_step_rot),
            ("control.max_windup_pos", self.max_windup_pos),
        ])?;
        require_non_negative(&[
            ("control.kp_null", self.kp_null),
            ("control.kv_null", self.kv_null),
            ("control.lambda_damping", self.lambda_damping),
        ])
    }
}

/// The operational-space impedance controller with its trajectory generator.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControlConfig,
    ids: SceneIds,
    segment: Segment,
    posture: [f64; 7],
    nv: usize,
    /// Right-hand sides for one `M^-1` solve, `(7, nv)`: the six rows of the TCP Jacobian `J`
    /// (translation then rotation) and the null-space posture torque `tau0`.
    rhs: Vec<f64>,
    /// `M^-1` applied to each row of `rhs`, `(7, nv)`.
    sol: Vec<f64>,
}

impl Controller {
    /// A controller for a scene; call [`Controller::hold`] once the arm is in place.
    pub fn new(cfg: ControlConfig, ids: SceneIds, nv: usize) -> Result<Self, SimError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            ids,
            segment: Segment::hold(0.0, [0.0; 3], [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            posture: crate::robot::fr3::Q_READY,
            nv,
            rhs: vec![0.0; 7 * nv],
            sol: vec![0.0; 7 * nv],
        })
    }

    /// Holds the tool's current pose and takes the current joints as the null-space posture.
    pub fn hold(&mut self, data: &Data) {
        let p = data.site_pos(self.ids.tcp);
        let r = data.site_mat(self.ids.tcp);
        self.segment = Segment::hold(data.time(), p, r);
        for (k, &a) in self.ids.arm_qpos.iter().enumerate() {
            self.posture[k] = data.qpos()[a];
        }
    }

    /// The reference now.
    pub fn reference(&self, t: f64) -> Reference {
        self.segment.at(t)
    }

    /// A new policy command: move by `dx` (m) from the tool's measured position (or, in the
    /// [`ActionFrame::Reference`] frame, from the position reference) and rotate by `dalpha`
    /// (axis-angle, rad, world frame) from the reference orientation, over `duration` seconds
    /// (one policy period). Commands longer than the per-step limits are scaled down (in
    /// either frame, the goal's distance from the measured position is what is limited).
    ///
    /// In the measured frame position goals start from the measured pose, so in contact a
    /// command is a push whose force is the stiffness times `dx`. Orientation goals start from
    /// the reference: from the measured orientation, every step's small rotational tracking
    /// error became the next goal and the tool's yaw drifted about 2 mrad per step under
    /// `dalpha = 0` (10 degrees in an approach, enough to jam a key). If the reference strays
    /// more than `MAX_ROT_WINDUP` from the measured orientation (a tool held in contact), it
    /// restarts from the measured one; a position reference (in the reference frame) is kept
    /// within `max_windup_pos` of the measured position the same way.
    pub fn command(&mut self, data: &Data, dx: V3, dalpha: V3, duration: f64) {
        let t = data.time();
        let from = self.segment.at(t);
        let dalpha = clamp_norm(dalpha, self.cfg.max_step_rot);
        let p_meas = data.site_pos(self.ids.tcp);
        let r_meas = data.site_mat(self.ids.tcp);
        // The goal's offset from the measured position, within the per-step limit.
        let step = match self.cfg.action_frame {
            ActionFrame::Measured => dx,
            ActionFrame::Reference => sub(add(self.position_base(&from.p, &p_meas), dx), p_meas),
        };
        let step = clamp_norm(step, self.cfg.max_step_pos);
        let p1 = add(p_meas, step);
        let cmd = scale(step, 1.0 / duration);
        let windup = norm(log_so3(&mat_mul(&from.r, &transpose(&r_meas))));
        let base = if windup > MAX_ROT_WINDUP {
            r_meas
        } else {
            from.r
        };
        let r1 = mat_mul(&exp_so3(dalpha), &base);
        // The rotation from the current reference to the goal, in world frame.
        let rotvec = log_so3(&mat_mul(&r1, &transpose(&from.r)));
        // Arrive with the velocity of the reference's own displacement: in free space that is
        // dx / T and consecutive commands chain smoothly; in contact, where the measured pose
        // stops and p1 stays put, the reference comes to rest instead of swinging through a
        // velocity it cannot have (which, through Lambda a_des, pushed hard into the surface).
        // Per axis the smaller of dx / T and the reference's displacement over T (zero when
        // they disagree in sign), so a tool that runs ahead of its reference cannot feed back
        // into ever larger end velocities.
        let disp = scale(sub(p1, from.p), 1.0 / duration);
        let v1 = [0, 1, 2].map(|k| {
            if disp[k] * cmd[k] <= 0.0 {
                0.0
            } else if disp[k].abs() < cmd[k].abs() {
                disp[k]
            } else {
                cmd[k]
            }
        });
        self.segment = Segment::new(t, &from, p1, v1, rotvec, duration);
    }

    /// Where a reference-frame command's translation starts: the position reference, pulled
    /// to within `max_windup_pos` of the measured position.
    fn position_base(&self, reference: &V3, measured: &V3) -> V3 {
        add(
            *measured,
            clamp_norm(sub(*reference, *measured), self.cfg.max_windup_pos),
        )
    }

    /// The translation `dx` of a measured-frame command expressed in this controller's frame,
    /// now: the command [`Controller::command`] then executes exactly as the measured-frame one
    /// would have.
    pub fn from_measured(&self, data: &Data, dx: V3) -> V3 {
        match self.cfg.action_frame {
            ActionFrame::Measured => dx,
            ActionFrame::Reference => {
                let p_meas = data.site_pos(self.ids.tcp);
                let goal = add(p_meas, dx);
                let from = self.segment.at(data.time());
                sub(goal, self.position_base(&from.p, &p_meas))
            }
        }
    }

    /// Computes and writes the joint torques (to `ctrl`) for the current state. Call between
    /// `step1` and `step2`.
    pub fn apply(&mut self, data: &mut Data) {
        let nv = self.nv;
        let c = self.cfg;
        let reference = self.segment.at(data.time());
        let (jac, tau0) = self.rhs.split_at_mut(6 * nv);
        let (jp, jr) = jac.split_at_mut(3 * nv);
        data.jac_site(self.ids.tcp, jp, jr)
            .expect("buffers sized for nv");
        let (qpos, qvel) = (data.qpos(), data.qvel());
        let mut twist = [0.0; 6];
        for (r, tw) in twist.iter_mut().enumerate() {
            *tw = (0..nv).map(|k| jac[r * nv + k] * qvel[k]).sum();
        }
        tau0.fill(0.0);
        for k in 0..7 {
            let (qa, da) = (self.ids.arm_qpos[k], self.ids.arm_dof[k]);
            tau0[da] = c.kp_null * (self.posture[k] - qpos[qa]) - c.kv_null * qvel[da];
        }
        let ep = sub(data.site_pos(self.ids.tcp), reference.p);
        let rm: M3 = data.site_mat(self.ids.tcp);
        let er = log_so3(&mat_mul(&rm, &transpose(&reference.r)));
        // One solve gives M^-1 J^T (rows 0..6) and M^-1 tau0 (row 6).
        data.solve_m(&mut self.sol, &self.rhs, 7)
            .expect("buffers sized for nv");
        let (jac, tau0) = self.rhs.split_at(6 * nv);
        let row =
            |m: &[f64], a: usize, b: &[f64]| -> f64 { (0..nv).map(|k| m[a * nv + k] * b[k]).sum() };
        // Lambda^-1 = J M^-1 J^T.
        let mut lam_inv = [[0.0f64; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                lam_inv[i][j] = row(jac, i, &self.sol[j * nv..(j + 1) * nv]);
            }
        }
        let ok = cholesky_factor(&mut lam_inv, c.lambda_damping);
        let mut f = [0.0; 6];
        let mut g = [0.0; 6];
        if ok {
            for k in 0..3 {
                f[k] = reference.a[k];
                f[3 + k] = reference.alpha[k]
                    - c.kp_rot * er[k]
                    - c.kv_rot * (twist[3 + k] - reference.w[k]);
            }
            cholesky_apply(&lam_inv, &mut f);
            for k in 0..3 {
                // Lambda_kk, for critical damping along axis k.
                let mut e = [0.0; 6];
                e[k] = 1.0;
                cholesky_apply(&lam_inv, &mut e);
                let d = 2.0 * c.damping_ratio * (c.stiffness_pos * e[k].max(0.0)).sqrt();
                f[k] -= c.stiffness_pos * ep[k] + d * (twist[k] - reference.v[k]);
            }
            // Null-space posture torque, projected with the dynamically consistent null space:
            // tau_null = tau0 - J^T Lambda J M^-1 tau0.
            let minv_tau0 = &self.sol[6 * nv..];
            for (r, gr) in g.iter_mut().enumerate() {
                *gr = row(jac, r, minv_tau0);
            }
            cholesky_apply(&lam_inv, &mut g);
        }
        let bias = data.qfrc_bias();
        let mut tau = [0.0; 7];
        for k in 0..7 {
            let da = self.ids.arm_dof[k];
            let jt_f: f64 = (0..6).map(|r| jac[r * nv + da] * (f[r] - g[r])).sum();
            tau[k] = (jt_f + tau0[da] + bias[da]).clamp(-TAU_LIMITS[k], TAU_LIMITS[k]);
        }
        data.ctrl_mut()[..7].copy_from_slice(&tau);
    }
}

/// Largest accepted gap between the reference and the measured orientation (rad).
const MAX_ROT_WINDUP: f64 = 0.1;

fn clamp_norm(v: V3, max: f64) -> V3 {
    let n = norm(v);
    if n > max && n > 0.0 {
        scale(v, max / n)
    } else {
        v
    }
}
