use burn::tensor::Device;

use crate::NnError;

/// The compute devices fact can run on. `flex` (pure Rust, CPU) is always there; `cuda` only
/// with the `cuda` cargo feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    /// burn's pure-Rust eager CPU backend.
    Flex,
    /// An NVIDIA GPU through CubeCL (feature `cuda`).
    #[cfg(feature = "cuda")]
    Cuda,
}

#[cfg(feature = "cuda")]
const CHOICES: &str = " or cuda";
#[cfg(not(feature = "cuda"))]
const CHOICES: &str = " (build with --features cuda for cuda)";

impl DeviceKind {
    /// Parse `flex` or `cuda`.
    pub fn parse(name: &str) -> Result<Self, NnError> {
        match name {
            "flex" | "cpu" => Ok(Self::Flex),
            #[cfg(feature = "cuda")]
            "cuda" => Ok(Self::Cuda),
            _ => Err(NnError::Device(name.to_string(), CHOICES)),
        }
    }

    /// Every device kind compiled in.
    pub fn compiled() -> Vec<Self> {
        vec![
            Self::Flex,
            #[cfg(feature = "cuda")]
            Self::Cuda,
        ]
    }

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Flex => "flex",
            #[cfg(feature = "cuda")]
            Self::Cuda => "cuda",
        }
    }
}

/// A burn device of the given kind, with autodiff when `train` is set.
pub fn device(kind: DeviceKind, train: bool) -> Device {
    let d = match kind {
        DeviceKind::Flex => Device::flex(),
        #[cfg(feature = "cuda")]
        DeviceKind::Cuda => Device::cuda(0),
    };
    if train { d.autodiff() } else { d }
}
