//! Sensors: the wrist F/T sensor at 400 Hz with the one-euro filter, and ray-cast cameras.

pub mod camera;
pub mod ft;
pub mod one_euro;

pub use camera::{Frame, RayCamera, gaussian_blur};
pub use ft::{FtConfig, FtSensor};
pub use one_euro::{OneEuro, OneEuroConfig};
