//! What the arm's side hides from a policy that does not read the wrist sensor: joint friction
//! that holds part of every push (so the commanded offset times the stiffness is not the contact
//! force), and encoder noise on the measured joints (so the pose does not show sub-0.1 mm events
//! exactly). Without them a force-free agent could reconstruct the contact force as stiffness x
//! (reference - pose) and the F/T sensor would tell it nothing new.
//!
//! Friction: per joint an elastic-plastic (bristle) Coulomb model, the same stick-slip model the
//! fixtures use: the joint sticks to an anchor through a stiff torsional spring whose torque
//! saturates at the Coulomb level; beyond it the anchor slides along. It holds any torque below
//! the level without creeping (MuJoCo's `frictionloss` is a soft constraint that creeps), so a
//! stalled push keeps whatever friction torque the motion before it left: hysteresis, as in a
//! harmonic drive. The levels are a residual share of the Coulomb friction identified on the
//! Panda (Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, "Dynamic identification of the Franka
//! Emika Panda robot with retrieval of feasible parameters using penalty-based optimization",
//! IEEE RA-L 2019, table of friction parameters `phi_1`: 0.546, 0.872, 0.641, 1.279, 0.839,
//! 0.303, 0.565 N m), the rest taken to be compensated by the robot's torque controller. The
//! residual and its per-episode spread (temperature, wear and load change it on a real arm) are
//! [`ArmConfig`] fields.
//!
//! Encoder noise: white Gaussian noise on each observed joint angle, carried into the observed
//! tool pose through the Jacobian, as a pose computed from the measured joints would be.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use fact_mujoco::Data;

use super::SceneIds;
use crate::SimError;
use crate::error::require_non_negative;
use crate::tasks::StickSlip;

/// Coulomb friction identified on the Panda's joints (N m), Gaz et al. 2019.
pub const PANDA_COULOMB: [f64; 7] = [0.546, 0.872, 0.641, 1.279, 0.839, 0.303, 0.565];

/// Stiffness of the friction's stick phase (N m / rad): 0.2 mrad of stick deflection per
/// 0.1 N m, stable at 1 kHz on the wrist joints' inertia.
const STICK_STIFFNESS: f64 = 500.0;
/// Damping of the stick phase (N m s / rad), about half of critical on the wrist joints.
const STICK_DAMPING: f64 = 1.0;

/// The arm's hidden imperfections.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmConfig {
    /// Share of the Panda's identified Coulomb friction left after the torque controller's
    /// compensation (0 turns joint friction off).
    pub friction_residual: f64,
    /// Per-episode scale of the friction, uniform in `[lo, hi]`.
    pub friction_spread: [f64; 2],
    /// Encoder noise per joint (rad, standard deviation), on the observed state only.
    pub encoder_noise: f64,
}

impl Default for ArmConfig {
    /// 5 % of the identified friction left, scaled by 0.6-1.4 per episode (0.01-0.09 N m per
    /// joint), and 2e-5 rad of encoder noise (about 0.02 mm at the tool). Larger residuals were
    /// tried: from 10 % on, commands under a millimetre no longer move the tool at the default
    /// 1.5 kN/m (the demonstrators' approach stalled 1-2 mm short of its target), which a
    /// torque-controlled FR3 with its friction compensation does not do.
    fn default() -> Self {
        Self {
            friction_residual: 0.05,
            friction_spread: [0.6, 1.4],
            encoder_noise: 2e-5,
        }
    }
}

impl ArmConfig {
    /// No friction and no noise: the ideal arm of earlier versions.
    pub fn ideal() -> Self {
        Self {
            friction_residual: 0.0,
            friction_spread: [1.0, 1.0],
            encoder_noise: 0.0,
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        require_non_negative(&[
            ("arm.friction_residual", self.friction_residual),
            ("arm.friction_spread[0]", self.friction_spread[0]),
            ("arm.friction_spread[1]", self.friction_spread[1]),
            ("arm.encoder_noise", self.encoder_noise),
        ])?;
        if self.friction_spread[0] > self.friction_spread[1] {
            return Err(SimError::Config {
                field: "arm.friction_spread",
                value: format!("{:?}", self.friction_spread),
                reason: "lo must not exceed hi".into(),
            });
        }
        Ok(())
    }
}

/// One episode's joint friction and encoder noise.
#[derive(Debug, Clone)]
pub struct ArmModel {
    coulomb: [f64; 7],
    friction: [StickSlip; 7],
    noise: f64,
    rng: ChaCha8Rng,
    jp: Vec<f64>,
    jr: Vec<f64>,
}

impl ArmModel {
    /// The episode's friction levels drawn from `rng`; the encoder noise stream from `noise_rng`.
    pub fn sample(cfg: &ArmConfig, rng: &mut ChaCha8Rng, noise_rng: ChaCha8Rng, nv: usize) -> Self {
        let (lo, hi) = (cfg.friction_spread[0], cfg.friction_spread[1]);
        let scale = if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        };
        let coulomb = PANDA_COULOMB.map(|c| c * cfg.friction_residual * scale);
        Self {
            coulomb,
            friction: coulomb.map(|c| StickSlip::new(c, STICK_STIFFNESS, STICK_DAMPING)),
            noise: cfg.encoder_noise,
            rng: noise_rng,
            jp: vec![0.0; 3 * nv],
            jr: vec![0.0; 3 * nv],
        }
    }

    /// The Coulomb levels of this episode (N m).
    pub fn coulomb(&self) -> [f64; 7] {
        self.coulomb
    }

    /// Starts the friction at rest in the current posture (no torque held).
    pub fn settle(&mut self, data: &Data, ids: &SceneIds) {
        for k in 0..7 {
            self.friction[k].stick_at(data.qpos()[ids.arm_qpos[k]]);
        }
    }

    /// Writes the friction torques for the current state (between `step1` and `step2`).
    pub fn apply(&mut self, data: &mut Data, ids: &SceneIds) {
        for k in 0..7 {
            let (q, qd) = (data.qpos()[ids.arm_qpos[k]], data.qvel()[ids.arm_dof[k]]);
            let c = self.coulomb[k];
            let tau = if c > 0.0 {
                self.friction[k].force(q, qd).clamp(-c, c)
            } else {
                0.0
            };
            data.qfrc_applied_mut()[ids.arm_dof[k]] = tau;
        }
    }

    /// The observed joints and tool position: the true ones plus encoder noise, the position's
    /// error carried through the Jacobian.
    pub fn observe(&mut self, data: &Data, ids: &SceneIds, tcp: &mut [f64; 3], q: &mut [f64; 7]) {
        for k in 0..7 {
            q[k] = data.qpos()[ids.arm_qpos[k]];
        }
        if self.noise <= 0.0 {
            return;
        }
        let nv = data.model().nv();
        let mut dq = [0.0; 7];
        for d in dq.iter_mut() {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            *d = self.noise * z;
        }
        if data.jac_site(ids.tcp, &mut self.jp, &mut self.jr).is_ok() {
            for r in 0..3 {
                tcp[r] += (0..7)
                    .map(|k| self.jp[r * nv + ids.arm_dof[k]] * dq[k])
                    .sum::<f64>();
            }
        }
        for k in 0..7 {
            q[k] += dq[k];
        }
    }
}
