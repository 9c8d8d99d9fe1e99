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

/// `flex` (also `cpu`) or, with the `cuda` feature, `cuda`.
impl std::str::FromStr for DeviceKind {
    type Err = NnError;
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "flex" | "cpu" => Ok(Self::Flex),
            #[cfg(feature = "cuda")]
            "cuda" => Ok(Self::Cuda),
            _ => Err(NnError::Device(name.to_string(), CHOICES)),
        }
    }
}

/// The short name [`FromStr`](std::str::FromStr) reads back.
impl std::fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl DeviceKind {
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

/// Whether `device` is the CPU backend's (with or without autodiff): where the fused kernels of
/// [`crate::fused`] run.
pub fn is_flex(device: &Device) -> bool {
    #[cfg(feature = "cuda")]
    {
        *device == Device::flex() || *device == Device::flex().autodiff()
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = device;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_read_back_and_unknown_ones_are_refused() {
        for k in DeviceKind::compiled() {
            assert_eq!(k.to_string().parse::<DeviceKind>().unwrap(), k);
        }
        assert_eq!("cpu".parse::<DeviceKind>().unwrap(), DeviceKind::Flex);
        let err = "tpu".parse::<DeviceKind>().unwrap_err().to_string();
        assert!(err.contains("tpu"), "{err}");
    }
}
