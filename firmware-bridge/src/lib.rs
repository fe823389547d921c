//! Wire protocol between the mowam host and the arm's low-level controller.
//!
//! `no_std`, no allocation: every buffer is a fixed-size array or a `heapless` vector,
//! sized at compile time by [`MAX_FRAME`]. The byte-level specification, with golden
//! test vectors that the tests check against this code, is `docs/firmware-protocol.md`.
//!
//! ```text
//!  payload  = version:u8 ‖ type:u8 ‖ body            (little-endian fields)
//!  raw      = payload ‖ crc32c(payload):u32 LE        (CRC-32C / Castagnoli)
//!  frame    = COBS(raw) ‖ 0x00                        (≤ MAX_FRAME bytes)
//!
//!   host ── Hello, Enable, Disable, Hold, Heartbeat, Setpoint, ConfigureLimits, GetLimits ──▶ controller
//!   host ◀── Hello, StateFeedback, Fault, Ack, Nak, Limits ─────────────────────────────────  controller
//! ```
//!
//! Layers, bottom up: [`crc`] and [`cobs`]; [`frame`] (framing, and the streaming
//! [`Decoder`] that resynchronises after garbage); the messages of each direction,
//! [`host_to_controller`] and [`controller_to_host`]; and [`controller`], the
//! controller side as a pure state machine (handshake, setpoint buffer, interpolation,
//! limit clamping, watchdog) that a firmware drives with its own clock and I/O.
#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod cobs;
pub mod controller;
pub mod controller_to_host;
pub mod crc;
mod error;
pub mod frame;
pub mod host_to_controller;
pub mod limits;
mod math;
mod trajectory;
mod types;
mod wire;

pub use controller::{Command, Controller, ControllerConfig, Measured, TickOutput};
pub use controller_to_host::ControllerMessage;
pub use error::DecodeError;
pub use frame::{decode_frame, encode_frame, encode_frame_into, Decoder, FrameDecoder, Message};
pub use host_to_controller::HostMessage;
pub use limits::{Limits, LimitsError, LimitsKind};
pub use types::{JointState, JointVector, Pose, Space, Target};

/// The protocol version, sent as the first payload byte of every frame. Any change to
/// the bytes on the wire (layouts, type numbers, enum values, flags, CRC) needs a new
/// version; frames of another version are refused with
/// [`DecodeError::VersionMismatch`].
pub const PROTOCOL_VERSION: u8 = 2;

/// The most joints a message can carry. The actual count is in each message that has
/// joints and must equal the controller's count from its hello.
pub const MAX_JOINTS: usize = 7;

/// Payload header: version byte and type byte.
pub const HEADER_LEN: usize = 2;

/// Length of the CRC-32C trailer.
pub const CRC_LEN: usize = 4;

/// The largest payload of either direction (header and body, no CRC).
pub const MAX_PAYLOAD: usize = max(
    host_to_controller::MAX_PAYLOAD_LEN,
    controller_to_host::MAX_PAYLOAD_LEN,
);

/// The largest frame on the wire, delimiter included. Receive buffers of this size never
/// overflow on a valid frame.
pub const MAX_FRAME: usize = cobs::max_encoded_len(MAX_PAYLOAD + CRC_LEN) + 1;

// A payload plus CRC fits in one COBS group, so every frame has exactly one byte of
// COBS overhead: the spec and a C implementation can rely on it.
const _: () = assert!(MAX_PAYLOAD + CRC_LEN <= 254);
const _: () = assert!(MAX_FRAME == MAX_PAYLOAD + CRC_LEN + 2);
// Joint counts travel in a u8.
const _: () = assert!(MAX_JOINTS <= u8::MAX as usize);

const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}
