/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// MuJoCo refused the scene or a lookup failed.
    #[error(transparent)]
    Mujoco(#[from] fact_mujoco::MjError),
    /// The generated scene is inconsistent.
    #[error("scene: {0}")]
    Scene(String),
    /// A configuration value is out of range.
    #[error("config field `{field}` = {value}: {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value, printed.
        value: String,
        /// What is wrong.
        reason: String,
    },
    /// An action had the wrong length or a non-finite value.
    #[error("action: {0}")]
    Action(String),
    /// The physics diverged (a bad number in the state).
    #[error("the simulation became unstable at t = {time:.3} s (episode seed {seed})")]
    Unstable {
        /// Simulation time (s).
        time: f64,
        /// Episode seed.
        seed: u64,
    },
    /// No home posture reaches the requested pose.
    #[error("inverse kinematics did not converge for the home pose {0:?}")]
    Ik([f64; 3]),
    /// `step` before `reset`, or after the episode ended.
    #[error("{0}")]
    State(&'static str),
}

/// Checks that every `(field, value)` is finite and positive.
pub(crate) fn require_positive(fields: &[(&'static str, f64)]) -> Result<(), SimError> {
    require(fields, |v| v > 0.0, "must be positive and finite")
}

/// Checks that every `(field, value)` is finite and not negative.
pub(crate) fn require_non_negative(fields: &[(&'static str, f64)]) -> Result<(), SimError> {
    require(fields, |v| v >= 0.0, "must be non-negative and finite")
}

fn require(
    fields: &[(&'static str, f64)],
    ok: impl Fn(f64) -> bool,
    reason: &str,
) -> Result<(), SimError> {
    match fields.iter().find(|(_, v)| !(v.is_finite() && ok(*v))) {
        Some(&(field, v)) => Err(SimError::Config {
            field,
            value: v.to_string(),
            reason: reason.into(),
        }),
        None => Ok(()),
    }
}
