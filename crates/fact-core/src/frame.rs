//! What a policy command's translation is relative to: shared by the simulator, the
//! benchmarks and the policy server, which tells clients.

use serde::{Deserialize, Serialize};

use crate::CoreError;

/// What the translation of a policy command is relative to.
///
/// - `Measured` (the default, as every dataset before it was recorded): from the tool's
///   measured position, so in contact a command is a push whose force is the stiffness times
///   its `dx`, and holding a push means commanding the same offset again each step. The F/T
///   reading is then the stiffness times the last command, and "push what the sensor reads"
///   fits every demonstration frame (the copycat shortcut of behaviour cloning from observation
///   histories).
/// - `Reference`: from the controller's current reference (where the last command was going),
///   as a delta of the commanded target pose. Holding a push is a zero action and pushing
///   harder a positive one; the force a command makes is not in the command, so a policy must
///   read it. The controller executes the same trajectory either way: only the command's
///   parametrisation differs, and `Controller::from_measured` (fact-sim) converts a measured-frame
///   command (what the scripted demonstrators compute) into this frame exactly.
///
/// Rotations are always relative to the reference orientation (see `Controller::command`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionFrame {
    /// From the measured position.
    #[default]
    Measured,
    /// From the controller's reference position.
    Reference,
}

impl ActionFrame {
    /// Whether this is the measured frame (the default).
    pub fn is_measured(&self) -> bool {
        *self == Self::Measured
    }

    /// The frame's name in configs and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Measured => "measured",
            Self::Reference => "reference",
        }
    }
}

impl std::fmt::Display for ActionFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ActionFrame {
    type Err = CoreError;

    fn from_str(s: &str) -> Result<Self, CoreError> {
        match s {
            "measured" => Ok(Self::Measured),
            "reference" => Ok(Self::Reference),
            _ => Err(CoreError::UnknownActionFrame(s.to_string())),
        }
    }
}
