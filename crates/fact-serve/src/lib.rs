//! Serving fact policies.
//!
//! - [`server`]: an openpi-compatible websocket policy server (metadata frame, msgpack-numpy
//!   requests and replies, `GET /healthz`, API keys, errors as a text frame and close 1011),
//!   one thread and one F/T history per client.
//! - [`client`]: the matching client, an [`fact_core::Actor`], so simulated rollouts and the
//!   runner drive a remote policy as they drive an in-process one.
//! - [`runner`]: the real-time two-rate loop for a robot: the policy at 15 Hz on its own thread,
//!   the 1 kHz control loop never waiting for it, a watchdog and safety limits.
//! - [`wire`] and [`protocol`]: the encoding and the dictionaries.

pub mod client;
mod error;
pub mod protocol;
pub mod runner;
#[cfg(feature = "server")]
pub mod server;
pub mod wire;

pub use client::{Client, ServerInfo};
pub use error::ServeError;
pub use protocol::{ModelSpec, ObservationKeys, Session, Timing};
#[cfg(feature = "server")]
pub use server::{ServeConfig, ServedPolicy, Server, ServerHandle};
