//! The paper's evaluation (section 6): closed-loop rollouts of a policy in the simulator
//! ([`rollout`]), their summary ([`summary`]), failure diagnosis from the force trace
//! ([`diagnose`]), and the statistics of the paper's tables ([`stats`]: Wilson intervals and
//! Fisher's exact test), and whether a task needs force at all ([`necessity`]).

pub mod diagnose;
mod error;
pub mod necessity;
pub mod rollout;
pub mod stats;
pub mod summary;

pub use diagnose::{Agreement, DiagnoseConfig, diagnose};
pub use error::EvalError;
pub use rollout::{
    Actor, EVAL_SEED, EvalSpec, ForceInput, ForceTrace, RolloutRecord, STEP_CSV_HEADER, StepRow,
    evaluate, run_episode, run_episode_traced,
};
pub use stats::{
    Counts, Z95, fisher_one_sided, fisher_power, fisher_two_sided, rollouts_for_power, wilson,
};
pub use summary::Summary;
