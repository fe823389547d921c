//! A policy served elsewhere, over openpi's websocket + msgpack protocol
//! (docs/remote-policy.md): `mowam-run serve` puts a bundle behind it ([`server`]), and
//! `--policy remote:ws://…` drives the robot from such a server ([`RemotePolicy`]) — a mowam
//! server, or any server of openpi's protocol (actions only).
//!
//! ```text
//!  robot: pipeline ─► producer ─► RemotePolicy ══ websocket ══► serve: inference thread ─► Policy
//!         (clock, latency compensation, safety, link, recorder stay on the robot)
//! ```

mod client;
mod error;
pub mod protocol;
pub mod server;
pub mod wire;

pub use client::{
    read_api_key, RemoteCounts, RemoteMonitor, RemotePolicy, RemoteSpec, DEFAULT_RECONNECT_MS,
    DEFAULT_TIMEOUT_MS,
};
pub use error::RemoteError;
