//! Shared types of fact: the vocabulary every other crate speaks.
//!
//! Units are SI (m, s, N, N*m, rad). Rates: controller 1 kHz, F/T 400 Hz, cameras and policy
//! 15 Hz. An F/T window holds [`WINDOW_LEN`] = ceil(400 / 15) = 27 samples of
//! `[fx, fy, fz, tx, ty, tz]`; the history is the [`HISTORY_LEN`] = 30 previous windows (2 s).

mod actor;
mod error;
mod frame;
mod fs;
mod obs;
mod sample;
mod settings;
mod task;
pub mod work;

pub use actor::{Actor, ActorError, call_seed};
pub use error::CoreError;
pub use frame::ActionFrame;
pub use fs::{
    LockError, PidLock, atomic_write, machine_memory_bytes, process_running, remove_stale_temps,
};
pub use settings::json_differences;

/// The `q` quantile of sorted values, interpolating linearly between ranks (numpy's default);
/// 0 for no values. One definition for the dataset statistics and the policy's normalisation.
pub fn quantile_sorted(sorted: &[f32], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let t = pos - lo as f64;
    sorted[lo] as f64 * (1.0 - t) + sorted[hi] as f64 * t
}
pub use obs::{ActionChunk, ForceWindow, Image, Observation, window_largest_fall, window_mean};
pub use sample::{Batch, Sample, SampleSource};
pub use task::TaskId;

/// Policy and camera rate (Hz).
pub const POLICY_HZ: f64 = 15.0;
/// F/T sensor rate (Hz).
pub const FT_HZ: f64 = 400.0;
/// Controller rate (Hz).
pub const CONTROL_HZ: f64 = 1000.0;
/// F/T samples per policy step: ceil(400 / 15).
pub const WINDOW_LEN: usize = 27;
/// Wrench components per F/T sample: fx fy fz tx ty tz.
pub const WRENCH_DIM: usize = 6;
/// Previous windows kept as force history (2 s at 15 Hz).
pub const HISTORY_LEN: usize = 30;
/// Default action chunk horizon.
pub const DEFAULT_HORIZON: usize = 16;
/// Default action dimension: dx (3), d-alpha (3), gripper (1).
pub const DEFAULT_ACTION_DIM: usize = 7;

/// Feature keys shared by datasets, the server and the policy.
pub mod keys {
    /// Exterior camera image.
    pub const IMAGE_EXTERIOR: &str = "observation.images.exterior";
    /// Wrist camera image.
    pub const IMAGE_WRIST: &str = "observation.images.wrist";
    /// Proprioceptive state.
    pub const STATE: &str = "observation.state";
    /// Current F/T window, shape [27, 6].
    pub const WRENCH: &str = "observation.wrench";
    /// Action.
    pub const ACTION: &str = "action";
}
