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
