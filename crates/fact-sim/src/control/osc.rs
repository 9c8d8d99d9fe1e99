use serde::{Deserialize, Serialize};

use fact_mujoco::Data;

use super::trajectory::{Reference, Segment};
use crate::SimError;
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
/// in z grows from about 5 to 40 kg as the arm folds down), which made contact forces depend on
/// where the task sits. The stiffness is therefore a constant Cartesian `stiffness_pos` (N/m)
/// outside `Lambda`, the damping stays `Lambda kv_pos`: `f = Lambda (a_des - kv (v - v_des)) -
/// K (x - x_des)`. Compliant in contact: 1.5 kN/m means 1.5 N per mm of commanded push.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ControlConfig {
    /// Translational stiffness (N/m), the same everywhere in the workspace.
    pub stiffness_pos: f64,
    /// Translational damping gain (1/s).
    pub kv_pos: f64,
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
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            stiffness_pos: 1500.0,
            kv_pos: 35.0,
            kp_rot: 400.0,
            kv_rot: 40.0,
            kp_null: 10.0,
            kv_null: 2.0,
            max_step_pos: 0.02,
            max_step_rot: 0.2,
            lambda_damping: 1e-4,
        }
    }
}

impl ControlConfig {
    /// Checks every field; errors name the field and value.
    pub fn validate(&self) -> Result<(), SimError> {
        let fields = [
            ("control.stiffness_pos", self.stiffness_pos),
            ("control.kv_pos", self.kv_pos),
            ("control.kp_rot", self.kp_rot),
            ("control.kv_rot", self.kv_rot),
            ("control.max_step_pos", self.max_step_pos),
            ("control.max_step_rot", self.max_step_rot),
        ];
        for (field, v) in fields {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Config {
                    field,
                    value: v.to_string(),
                    reason: "must be positive and finite".into(),
                });
            }
        }
        for (field, v) in [
            ("control.kp_null", self.kp_null),
            ("control.kv_null", self.kv_null),
            ("control.lambda_damping", self.lambda_damping),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Config {
                    field,
                    value: v.to_string(),
                    reason: "must be non-negative and finite".into(),
                });
            }
        }
        Ok(())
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
    jacp: Vec<f64>,
    jacr: Vec<f64>,
    /// `J` restricted to rows: (6, nv).
    jac: Vec<f64>,
    /// `M^-1 J^T` stored as (6, nv).
    minv_jt: Vec<f64>,
    tmp_a: Vec<f64>,
    tmp_b: Vec<f64>,
    qvel: Vec<f64>,
    last_tau: [f64; 7],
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
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
            jac: vec![0.0; 6 * nv],
            minv_jt: vec![0.0; 6 * nv],
            tmp_a: vec![0.0; nv],
            tmp_b: vec![0.0; nv],
            qvel: vec![0.0; nv],
            last_tau: [0.0; 7],
        })
    }

    /// The gains in use.
    pub fn config(&self) -> &ControlConfig {
        &self.cfg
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

    /// The torques of the last control step (N m).
    pub fn last_torques(&self) -> [f64; 7] {
        self.last_tau
    }

    /// A new policy command: move by `dx` (m) and rotate by `dalpha` (axis-angle, rad, world
    /// frame) from the tool's measured pose, over `duration` seconds (one policy period).
    /// Commands longer than the per-step limits are scaled down to them.
    pub fn command(&mut self, data: &Data, dx: V3, dalpha: V3, duration: f64) {
        let t = data.time();
        let from = self.segment.at(t);
        let dx = clamp_norm(dx, self.cfg.max_step_pos);
        let dalpha = clamp_norm(dalpha, self.cfg.max_step_rot);
        let p_meas = data.site_pos(self.ids.tcp);
        let r_meas = data.site_mat(self.ids.tcp);
        let p1 = add(p_meas, dx);
        let r1 = mat_mul(&exp_so3(dalpha), &r_meas);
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
        let cmd = scale(dx, 1.0 / duration);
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

    /// Computes and writes the joint torques (to `ctrl`) for the current state. Call between
    /// `step1` and `step2`.
    pub fn apply(&mut self, data: &mut Data) {
        let nv = self.nv;
        let reference = self.segment.at(data.time());
        data.jac_site(self.ids.tcp, &mut self.jacp, &mut self.jacr)
            .expect("buffers sized for nv");
        self.jac[..3 * nv].copy_from_slice(&self.jacp);
        self.jac[3 * nv..].copy_from_slice(&self.jacr);
        self.qvel.copy_from_slice(data.qvel());
        let qvel = &self.qvel;
        let mut twist = [0.0; 6];
        for (r, tw) in twist.iter_mut().enumerate() {
            *tw = (0..nv).map(|k| self.jac[r * nv + k] * qvel[k]).sum();
        }
        let x = data.site_pos(self.ids.tcp);
        let rm: M3 = data.site_mat(self.ids.tcp);
        let ep = sub(x, reference.p);
        let er = log_so3(&mat_mul(&rm, &transpose(&reference.r)));
        let c = &self.cfg;
        let mut acc = [0.0; 6];
        for k in 0..3 {
            acc[k] = reference.a[k] - c.kv_pos * (twist[k] - reference.v[k]);
            acc[3 + k] =
                reference.alpha[k] - c.kp_rot * er[k] - c.kv_rot * (twist[3 + k] - reference.w[k]);
        }
        // Lambda^-1 = J M^-1 J^T.
        let (jac, minv_jt) = (&self.jac, &mut self.minv_jt);
        data.solve_m(minv_jt, jac, 6).expect("buffers sized for nv");
        let mut lam_inv = [[0.0f64; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                lam_inv[i][j] = (0..nv)
                    .map(|k| self.jac[i * nv + k] * self.minv_jt[j * nv + k])
                    .sum();
            }
        }
        let ok = cholesky_factor(&mut lam_inv, c.lambda_damping);
        let mut f = acc;
        if ok {
            cholesky_apply(&lam_inv, &mut f);
        }
        for k in 0..3 {
            f[k] -= c.stiffness_pos * ep[k];
        }
        // Null-space posture torque, projected with the dynamically consistent null space:
        // tau_null = tau0 - J^T Lambda J M^-1 tau0.
        let qpos = data.qpos();
        let qvel = &self.qvel;
        self.tmp_a.iter_mut().for_each(|v| *v = 0.0);
        for k in 0..7 {
            let (qa, da) = (self.ids.arm_qpos[k], self.ids.arm_dof[k]);
            self.tmp_a[da] = c.kp_null * (self.posture[k] - qpos[qa]) - c.kv_null * qvel[da];
        }
        data.solve_m(&mut self.tmp_b, &self.tmp_a, 1)
            .expect("buffers sized for nv");
        let mut g = [0.0; 6];
        for (r, gr) in g.iter_mut().enumerate() {
            *gr = (0..nv).map(|k| self.jac[r * nv + k] * self.tmp_b[k]).sum();
        }
        if ok {
            cholesky_apply(&lam_inv, &mut g);
        } else {
            g = [0.0; 6];
        }
        let bias = data.qfrc_bias();
        let mut tau = [0.0; 7];
        for k in 0..7 {
            let da = self.ids.arm_dof[k];
            let jt_f: f64 = (0..6).map(|r| self.jac[r * nv + da] * (f[r] - g[r])).sum();
            tau[k] = (jt_f + self.tmp_a[da] + bias[da]).clamp(-TAU_LIMITS[k], TAU_LIMITS[k]);
        }
        let ctrl = data.ctrl_mut();
        ctrl[..7].copy_from_slice(&tau);
        self.last_tau = tau;
    }
}

fn clamp_norm(v: V3, max: f64) -> V3 {
    let n = norm(v);
    if n > max && n > 0.0 {
        scale(v, max / n)
    } else {
        v
    }
}
