use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::CoreError;

/// The five contact-rich tasks of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskId {
    /// Two-pin plug into a socket (precision-critical).
    Plug,
    /// USB-A plug into a port (precision-critical).
    Usb,
    /// Spring button that latches past a hidden force threshold (force-critical).
    Button,
    /// Erase a mark on a board while keeping the contact force in a band (force-critical).
    Erase,
    /// Key of hidden length into an occluded lock with a hard stop (force-critical).
    Key,
}

impl TaskId {
    /// Every task, in the paper's table order.
    pub const ALL: [TaskId; 5] = [
        TaskId::Plug,
        TaskId::Usb,
        TaskId::Button,
        TaskId::Erase,
        TaskId::Key,
    ];

    /// Short name used on the command line and in file names.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::Plug => "plug",
            TaskId::Usb => "usb",
            TaskId::Button => "button",
            TaskId::Erase => "erase",
            TaskId::Key => "key",
        }
    }

    /// The task whose [`TaskId::instruction`] this is (how a dataset names its task).
    pub fn from_instruction(instruction: &str) -> Option<TaskId> {
        TaskId::ALL
            .into_iter()
            .find(|t| t.instruction() == instruction)
    }

    /// The language instruction given to the policy.
    pub fn instruction(self) -> &'static str {
        match self {
            TaskId::Plug => "insert the plug into the socket",
            TaskId::Usb => "insert the usb plug into the port",
            TaskId::Button => "push the button until it latches",
            TaskId::Erase => "erase the mark on the board",
            TaskId::Key => "insert the key into the lock",
        }
    }
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskId {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TaskId::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| CoreError::UnknownTask(s.to_string()))
    }
}
