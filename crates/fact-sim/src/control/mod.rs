//! The paper's controller (appendix "Controller Design"): a trajectory generator turns each
//! 15 Hz command `(dx, d-alpha)` into a 1 kHz reference; a Cartesian impedance PD gives the
//! task-space acceleration `a_u = a_des - kp (x - x_des) - kv (v - v_des)`; the operational-space
//! inertia maps it to a force `f = Lambda(q) a_u`; the torques are `tau = J^T f + c(q, qdot)` plus
//! a null-space posture term, clipped to the FR3's torque limits.

mod osc;
mod trajectory;

pub use fact_core::ActionFrame;
pub use osc::{ControlConfig, Controller};
pub use trajectory::{Reference, Segment};
