//! mowam: an on-robot runtime for MoWAM-style World Action Models.
//!
//! ```text
//!  bundle/   mowam.toml + encoder/denoiser/verifier ONNX graphs, validated before anything runs
//!     │
//!  engine/   ONNX Runtime (loaded once), execution provider without silent fallback
//!     │
//!  policy/   observation ─► encoder (once) ─► K/V cache ─► N flow steps × K candidates
//!            ─► verifier ─► first argmax ─► decoded action chunk + pixel motion
//!     │
//!  commands/ infer, inspect, doctor (the `mowam-run` binary is a thin shell over these)
//! ```
//!
//! The bundle contract is documented in `docs/bundle-format.md`.

pub mod bundle;
pub mod commands;
pub mod config;
pub mod engine;
mod error;
pub mod npz;
pub mod pipeline;
pub mod policy;
pub mod profiling;
pub mod record;
pub mod robot;
pub mod sim;
pub mod tasks;

pub use error::Error;
