//! Arguments shared by several commands.

use clap::Args;
use fact_nn::DeviceKind;

/// The compute device of a command that trains or runs a policy.
#[derive(Debug, Clone, Copy, Args)]
pub struct DeviceArgs {
    /// Compute device: flex (CPU) or cuda (with the cuda feature).
    #[arg(long, default_value = "flex")]
    pub device: DeviceKind,
}
