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
//!     │
//!  plan/     a run decided once: timing, pipeline spec, safety, robot, mode, cores, start-up
//!     │
//!  pipeline/ control thread (real time, absolute deadlines) ◄─ chunks ─ inference worker
//!            observation thread ─► latest observation; robot I/O thread ◄─ commands
//!     │
//!  robot/    the simulated arm, or a controller on a serial line (firmware-bridge protocol)
//!
//!  rt/       leaf: injected clock, histograms, thread roles and core plan (used by all)
//!  commands/ run, infer, inspect, doctor, eval, profile (the `mowam-run` binary is a thin
//!            shell over these)
//!  dataset/  LeRobot v3.0 export of collect directories and recordings (docs/lerobot.md)
//! ```
//!
//! The bundle contract is documented in `docs/bundle-format.md`.

#![warn(missing_docs, unreachable_pub, clippy::undocumented_unsafe_blocks)]

pub mod bundle;
pub mod camera;
pub mod commands;
pub mod config;
pub mod dataset;
pub mod engine;
mod error;
pub mod npz;
pub mod output;
pub mod pipeline;
pub mod plan;
pub mod policy;
pub mod profiling;
pub mod record;
pub mod remote;
pub mod robot;
pub mod robot_model;
pub mod rt;
pub mod sim;
pub mod tasks;

pub use error::Error;
