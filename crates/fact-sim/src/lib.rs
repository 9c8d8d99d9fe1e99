//! The simulator of fact: a MuJoCo scene of the Franka FR3 with a wrist F/T sensor and two
//! ray-cast cameras, the paper's two-rate operational-space impedance controller, the five
//! contact-rich tasks with ground-truth success and failure labels, and scripted demonstrators.
//!
//! Rates: physics and control at 1 kHz, F/T at 400 Hz, cameras and policy at 15 Hz.

// Index loops over small fixed-size matrices read like the formulas they implement.
#![allow(clippy::needless_range_loop)]

pub mod agents;
pub mod control;
pub mod demonstrators;
mod env;
mod error;
pub mod math;
pub mod robot;
pub mod sensors;
pub mod tasks;

pub use control::{ActionFrame, ControlConfig};
pub use demonstrators::{
    Demonstrator, FarAim, SLIP_SHARE, Slip, Truth, demonstrator_aiming, demonstrator_for,
    far_share, plain_demonstrator_for, relabeller_for,
};
pub use env::{ACTION_DIM, Env, EnvConfig, EpisodeInfo, STATE_DIM};
pub use error::SimError;
pub use tasks::{FailureMode, Goal, Status, Task, Workspace};
