//! Messages the controller sends to the host (type bytes `0x81..=0xFF`).
//!
//! Body layouts (little-endian; see `docs/firmware-protocol.md`):
//!
//! | type | message | body |
//! |---|---|---|
//! | `0x81` | [`ControllerHello`] | `session: u32, capabilities: u16, joint_count: u8, setpoint_capacity: u8, tick_period_us: u32, feedback_period_us: u32` |
//! | `0x82` | [`StateFeedback`] | `seq: u32, controller_time_us: u64, mode: u8, flags: u16, fault: u16, last_setpoint_seq: u32, last_heartbeat: u32, gripper: f32, n: u8, n × (position: f32, velocity: f32)` |
//! | `0x83` | [`Fault`] | `code: u16, controller_time_us: u64, detail: u32` |
//! | `0x84` | [`Ack`] | `of: u8` |
//! | `0x85` | [`Nak`] | `of: u8, seq: u32 (the setpoint's seq, or a detail), reason: u8` |
//! | `0x86` | [`LimitsReport`] | `which: u8`, then the ConfigureLimits body |

use core::fmt;

use crate::error::DecodeError;
use crate::frame::{split_header, Message};
use crate::host_to_controller::HostMessageType;
#[cfg(doc)]
use crate::limits::LimitsError;
use crate::limits::{Limits, LimitsKind};
use crate::types::JointState;
use crate::wire::{limits_len, Reader, Writer};
use crate::{HEADER_LEN, MAX_JOINTS, MAX_PAYLOAD, PROTOCOL_VERSION};

/// Message type bytes, controller → host.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum ControllerMessageType {
    /// [`ControllerMessage::Hello`].
    Hello = 0x81,
    /// [`ControllerMessage::State`].
    State = 0x82,
    /// [`ControllerMessage::Fault`].
    Fault = 0x83,
    /// [`ControllerMessage::Ack`].
    Ack = 0x84,
    /// [`ControllerMessage::Nak`].
    Nak = 0x85,
    /// [`ControllerMessage::Limits`] (protocol version 2).
    Limits = 0x86,
}

impl ControllerMessageType {
    /// The type for a type byte, if it is one of this direction's.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            0x81 => Self::Hello,
            0x82 => Self::State,
            0x83 => Self::Fault,
            0x84 => Self::Ack,
            0x85 => Self::Nak,
            0x86 => Self::Limits,
            _ => return None,
        })
    }
}

/// Defines a `u16` bit set with named bits and a reserved-bits mask.
macro_rules! bit_set {
    ($(#[$meta:meta])* $name:ident { $($(#[$bmeta:meta])* $bit:ident = $val:expr,)* }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
        pub struct $name(u16);

        impl $name {
            $($(#[$bmeta])* pub const $bit: Self = Self($val);)*
            /// No bits set.
            pub const EMPTY: Self = Self(0);
            /// Every defined bit; the others are reserved and must be zero.
            pub const ALL: Self = Self(0 $(| $val)*);

            /// The raw bits.
            pub const fn bits(self) -> u16 {
                self.0
            }

            /// From raw bits; `None` if a reserved bit is set.
            pub const fn from_bits(bits: u16) -> Option<Self> {
                if bits & !Self::ALL.0 == 0 {
                    Some(Self(bits))
                } else {
                    None
                }
            }

            /// Whether every bit of `other` is set in `self`.
            pub const fn contains(self, other: Self) -> bool {
                self.0 & other.0 == other.0
            }

            /// `self` with the bits of `other` added.
            pub const fn union(self, other: Self) -> Self {
                Self(self.0 | other.0)
            }

            /// `self` with the bits of `other` removed.
            pub const fn difference(self, other: Self) -> Self {
                Self(self.0 & !other.0)
            }
        }
    };
}

bit_set! {
    /// What the controller can do, announced in its hello.
    Capabilities {
        /// Accepts joint-space setpoints (always set).
        JOINT_SETPOINTS = 1 << 0,
        /// Accepts Cartesian setpoints (the firmware has a Cartesian controller and
        /// measures the tool pose).
        CARTESIAN_SETPOINTS = 1 << 1,
        /// Has a gripper that follows the setpoints' gripper field.
        GRIPPER = 1 << 2,
    }
}

bit_set! {
    /// Conditions reported in state feedback.
    StatusFlags {
        /// Holding because the watchdog expired (no setpoint or heartbeat for
        /// `hold_after_us`).
        WATCHDOG_HOLD = 1 << 0,
        /// Holding because the host sent Hold.
        HOST_HOLD = 1 << 1,
        /// A setpoint since the previous feedback was outside the position limits and
        /// was clamped into them.
        SETPOINT_CLAMPED = 1 << 2,
        /// The per-tick speed limit cut the commanded motion at least once since the
        /// previous feedback.
        RATE_LIMITED = 1 << 3,
        /// Enabled, but the last buffered setpoint's time has passed: holding it.
        STARVED = 1 << 4,
        /// Host-configured limits are in force (otherwise the firmware's hard limits).
        HOST_LIMITS = 1 << 5,
    }
}

/// The controller's operating mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Mode {
    /// No session: waiting for a host hello. No motion.
    AwaitingHello = 0,
    /// Session open, motion disabled.
    Disabled = 1,
    /// Enabled and following setpoints.
    Tracking = 2,
    /// Enabled, holding position (see the flags for why).
    Holding = 3,
    /// Faulted: no motion until a new hello and enable.
    Faulted = 4,
}

impl Mode {
    /// The mode for a wire byte.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            0 => Self::AwaitingHello,
            1 => Self::Disabled,
            2 => Self::Tracking,
            3 => Self::Holding,
            4 => Self::Faulted,
            _ => return None,
        })
    }
}

/// A fault code. Codes below `0x8000` are defined by this protocol; `0x8000..=0xFFFF`
/// belong to the firmware (motor driver errors and the like).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FaultCode(pub u16);

impl FaultCode {
    /// No fault (in state feedback).
    pub const NONE: Self = Self(0);
    /// No valid setpoint or heartbeat for `fault_after_us` while enabled.
    pub const WATCHDOG_TIMEOUT: Self = Self(1);
    /// The firmware fed the state machine a non-finite or wrongly sized measurement.
    pub const INVALID_MEASUREMENT: Self = Self(2);
    /// First code of the firmware's own range.
    pub const FIRMWARE_BASE: Self = Self(0x8000);

    /// Whether this code is in the firmware's own range.
    pub const fn is_firmware(self) -> bool {
        self.0 >= Self::FIRMWARE_BASE.0
    }
}

/// Why the controller refused a message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
#[non_exhaustive]
pub enum NakReason {
    /// No session: send a hello first.
    NoSession = 1,
    /// Needs the controller enabled (setpoints, hold).
    NotEnabled = 2,
    /// The controller is faulted; send a hello, then enable.
    Faulted = 3,
    /// A setpoint with the sequence number of the last accepted one.
    Duplicate = 4,
    /// A setpoint with a sequence number below the last accepted one (or 0).
    OutOfOrder = 5,
    /// A setpoint whose target time is not in the future.
    Late = 6,
    /// A setpoint whose target time is not after the last buffered setpoint's.
    TimeNotIncreasing = 7,
    /// The setpoint buffer is full.
    BufferFull = 8,
    /// A joint setpoint whose joint count differs from the controller's.
    JointCountMismatch = 9,
    /// The controller lacks the capability (e.g. Cartesian setpoints).
    Unsupported = 10,
    /// A setpoint in the other space than this enable's first setpoint.
    SpaceMismatch = 11,
    /// A non-finite value, or a zero quaternion.
    InvalidValue = 12,
    /// Limits that are inconsistent or looser than the firmware's hard limits.
    InvalidLimits = 13,
    /// Limits may only change while disabled.
    NotDisabled = 14,
    /// The controller has no measurement yet (it has not ticked).
    NotReady = 15,
    /// The frame is of another protocol version.
    VersionMismatch = 16,
    /// The frame's message type is unknown.
    UnknownType = 17,
    /// The frame's body is malformed (wrong length, invalid field).
    Malformed = 18,
}

impl NakReason {
    /// The reason for a wire byte.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            1 => Self::NoSession,
            2 => Self::NotEnabled,
            3 => Self::Faulted,
            4 => Self::Duplicate,
            5 => Self::OutOfOrder,
            6 => Self::Late,
            7 => Self::TimeNotIncreasing,
            8 => Self::BufferFull,
            9 => Self::JointCountMismatch,
            10 => Self::Unsupported,
            11 => Self::SpaceMismatch,
            12 => Self::InvalidValue,
            13 => Self::InvalidLimits,
            14 => Self::NotDisabled,
            15 => Self::NotReady,
            16 => Self::VersionMismatch,
            17 => Self::UnknownType,
            18 => Self::Malformed,
            _ => return None,
        })
    }
}

impl fmt::Display for NakReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::NoSession => "no session: send hello first",
            Self::NotEnabled => "controller not enabled",
            Self::Faulted => "controller faulted: send hello, then enable",
            Self::Duplicate => "duplicate setpoint sequence number",
            Self::OutOfOrder => "setpoint sequence number older than the last accepted",
            Self::Late => "setpoint target time already passed",
            Self::TimeNotIncreasing => "setpoint target time not after the previous one",
            Self::BufferFull => "setpoint buffer full",
            Self::JointCountMismatch => "joint count differs from the controller's",
            Self::Unsupported => "capability not supported by this controller",
            Self::SpaceMismatch => "setpoint space differs from this enable's",
            Self::InvalidValue => "non-finite value or zero quaternion",
            Self::InvalidLimits => "limits inconsistent or looser than hard limits",
            Self::NotDisabled => "limits can only change while disabled",
            Self::NotReady => "controller has no measurement yet",
            Self::VersionMismatch => "protocol version mismatch",
            Self::UnknownType => "unknown message type",
            Self::Malformed => "malformed message body",
        })
    }
}

/// The controller's answer to a host hello.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ControllerHello {
    /// The session number from the host's hello.
    pub session: u32,
    /// What this controller supports.
    pub capabilities: Capabilities,
    /// Number of joints; joint setpoints must carry exactly this many.
    pub joint_count: u8,
    /// How many setpoints the controller buffers.
    pub setpoint_capacity: u8,
    /// The controller's tick period (µs), i.e. its interpolation rate.
    pub tick_period_us: u32,
    /// How often state feedback is sent (µs; a multiple of the tick period), so the host
    /// can size its timeouts (protocol version 2).
    pub feedback_period_us: u32,
}

/// Periodic state report.
#[derive(Clone, Debug, PartialEq)]
pub struct StateFeedback {
    /// Feedback counter (wraps), so the host can count lost reports.
    pub seq: u32,
    /// The controller's clock (µs) when measured; setpoint times are on this clock.
    pub controller_time_us: u64,
    /// Operating mode.
    pub mode: Mode,
    /// Conditions; see [`StatusFlags`].
    pub flags: StatusFlags,
    /// The latched fault, or [`FaultCode::NONE`].
    pub fault: FaultCode,
    /// Sequence number of the last accepted setpoint (0: none this session). This is
    /// the cumulative acknowledgement of setpoints; refused ones get a [`Nak`].
    pub last_setpoint_seq: u32,
    /// The latest heartbeat counter received (0: none this session).
    pub last_heartbeat: u32,
    /// Measured gripper opening.
    pub gripper: f32,
    /// Measured joint positions and velocities.
    pub joints: heapless::Vec<JointState, MAX_JOINTS>,
}

/// A fault report, sent once when the controller faults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    /// What went wrong.
    pub code: FaultCode,
    /// When (controller clock, µs).
    pub controller_time_us: u64,
    /// Code-specific detail (e.g. the silence in µs for a watchdog timeout, or a joint
    /// index for a firmware fault).
    pub detail: u32,
}

/// A host command was carried out. Setpoints are acknowledged cumulatively through
/// [`StateFeedback::last_setpoint_seq`] instead; hellos by a [`ControllerHello`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ack {
    /// The type of the command acknowledged.
    pub of: HostMessageType,
}

/// A host message was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Nak {
    /// Type byte of the refused frame (may be one this controller does not know).
    pub of: u8,
    /// The setpoint's sequence number for refused setpoints; for
    /// [`NakReason::InvalidLimits`] the [`LimitsError::detail`] of the first problem;
    /// else 0.
    pub seq: u32,
    /// Why.
    pub reason: NakReason,
}

/// The controller's limits, in answer to a host's GetLimits.
#[derive(Clone, Debug, PartialEq)]
pub struct LimitsReport {
    /// Which limits these are.
    pub which: LimitsKind,
    /// The limits.
    pub limits: Limits,
}

/// Everything the controller can send to the host.
#[derive(Clone, Debug, PartialEq)]
pub enum ControllerMessage {
    /// Answer to the host's hello.
    Hello(ControllerHello),
    /// Periodic state report.
    State(StateFeedback),
    /// A fault occurred.
    Fault(Fault),
    /// A command was carried out.
    Ack(Ack),
    /// A message was refused.
    Nak(Nak),
    /// The limits the host asked for.
    Limits(LimitsReport),
}

const HELLO_BODY: usize = 4 + 2 + 1 + 1 + 4 + 4;
const fn state_body(n: usize) -> usize {
    4 + 8 + 1 + 2 + 2 + 4 + 4 + 4 + 1 + 8 * n
}
const FAULT_BODY: usize = 2 + 8 + 4;

const fn limits_report_body(n: usize) -> usize {
    1 + limits_len(n)
}

/// The largest controller → host payload (a [`LimitsReport`] for [`MAX_JOINTS`] joints).
pub const MAX_PAYLOAD_LEN: usize = HEADER_LEN + limits_report_body(MAX_JOINTS);
const _: () = assert!(
    limits_report_body(MAX_JOINTS) > state_body(MAX_JOINTS)
        && limits_report_body(MAX_JOINTS) > HELLO_BODY
        && limits_report_body(MAX_JOINTS) > FAULT_BODY
);

impl ControllerMessage {
    /// This message's type.
    pub const fn kind(&self) -> ControllerMessageType {
        match self {
            Self::Hello(_) => ControllerMessageType::Hello,
            Self::State(_) => ControllerMessageType::State,
            Self::Fault(_) => ControllerMessageType::Fault,
            Self::Ack(_) => ControllerMessageType::Ack,
            Self::Nak(_) => ControllerMessageType::Nak,
            Self::Limits(_) => ControllerMessageType::Limits,
        }
    }

    fn write_body(&self, w: &mut Writer<'_>) {
        match self {
            Self::Hello(h) => {
                w.u32(h.session);
                w.u16(h.capabilities.bits());
                w.u8(h.joint_count);
                w.u8(h.setpoint_capacity);
                w.u32(h.tick_period_us);
                w.u32(h.feedback_period_us);
            }
            Self::State(s) => {
                w.u32(s.seq);
                w.u64(s.controller_time_us);
                w.u8(s.mode as u8);
                w.u16(s.flags.bits());
                w.u16(s.fault.0);
                w.u32(s.last_setpoint_seq);
                w.u32(s.last_heartbeat);
                w.f32(s.gripper);
                w.u8(s.joints.len() as u8);
                for j in &s.joints {
                    w.f32(j.position);
                    w.f32(j.velocity);
                }
            }
            Self::Fault(f) => {
                w.u16(f.code.0);
                w.u64(f.controller_time_us);
                w.u32(f.detail);
            }
            Self::Ack(a) => w.u8(a.of as u8),
            Self::Nak(n) => {
                w.u8(n.of);
                w.u32(n.seq);
                w.u8(n.reason as u8);
            }
            Self::Limits(l) => {
                w.u8(l.which as u8);
                w.limits(&l.limits);
            }
        }
    }

    fn read_body(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let ty = r.msg_type();
        let invalid = DecodeError::InvalidField { msg_type: ty };
        let kind =
            ControllerMessageType::from_u8(ty).ok_or(DecodeError::UnknownType { msg_type: ty })?;
        Ok(match kind {
            ControllerMessageType::Hello => Self::Hello(ControllerHello {
                session: r.u32()?,
                capabilities: Capabilities::from_bits(r.u16()?).ok_or(invalid)?,
                // A count, like every joint count: 1..=MAX_JOINTS (a controller has joints).
                joint_count: match r.joint_count()? {
                    0 => return Err(invalid),
                    n => n as u8,
                },
                setpoint_capacity: r.u8()?,
                tick_period_us: r.u32()?,
                feedback_period_us: r.u32()?,
            }),
            ControllerMessageType::State => {
                let seq = r.u32()?;
                let controller_time_us = r.u64()?;
                let mode = Mode::from_u8(r.u8()?).ok_or(invalid)?;
                let flags = StatusFlags::from_bits(r.u16()?).ok_or(invalid)?;
                let fault = FaultCode(r.u16()?);
                let last_setpoint_seq = r.u32()?;
                let last_heartbeat = r.u32()?;
                let gripper = r.f32()?;
                let n = r.joint_count()?;
                let mut joints = heapless::Vec::new();
                for _ in 0..n {
                    let _ = joints.push(JointState {
                        position: r.f32()?,
                        velocity: r.f32()?,
                    });
                }
                Self::State(StateFeedback {
                    seq,
                    controller_time_us,
                    mode,
                    flags,
                    fault,
                    last_setpoint_seq,
                    last_heartbeat,
                    gripper,
                    joints,
                })
            }
            ControllerMessageType::Fault => Self::Fault(Fault {
                code: FaultCode(r.u16()?),
                controller_time_us: r.u64()?,
                detail: r.u32()?,
            }),
            ControllerMessageType::Ack => Self::Ack(Ack {
                of: HostMessageType::from_u8(r.u8()?).ok_or(invalid)?,
            }),
            ControllerMessageType::Nak => Self::Nak(Nak {
                of: r.u8()?,
                seq: r.u32()?,
                reason: NakReason::from_u8(r.u8()?).ok_or(invalid)?,
            }),
            ControllerMessageType::Limits => Self::Limits(LimitsReport {
                which: LimitsKind::from_u8(r.u8()?).ok_or(invalid)?,
                limits: r.limits()?,
            }),
        })
    }
}

impl Message for ControllerMessage {
    fn msg_type(&self) -> u8 {
        self.kind() as u8
    }

    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD]) -> usize {
        let mut w = Writer::new(out);
        w.u8(PROTOCOL_VERSION);
        w.u8(self.msg_type());
        self.write_body(&mut w);
        w.finish().unwrap_or(0)
    }

    fn read_payload(payload: &[u8]) -> Result<Self, DecodeError> {
        let (ty, body) = split_header(payload)?;
        let mut r = Reader::new(ty, body);
        let msg = Self::read_body(&mut r)?;
        r.finish()?;
        Ok(msg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::encode_payload;

    #[test]
    fn enum_bytes_round_trip() {
        for b in 0..=255u8 {
            if let Some(m) = Mode::from_u8(b) {
                assert_eq!(m as u8, b);
            }
            if let Some(r) = NakReason::from_u8(b) {
                assert_eq!(r as u8, b);
            }
            if let Some(t) = ControllerMessageType::from_u8(b) {
                assert_eq!(t as u8, b);
            }
        }
    }

    #[test]
    fn reserved_flag_bits_are_rejected() {
        assert_eq!(StatusFlags::from_bits(1 << 15), None);
        assert_eq!(
            StatusFlags::from_bits(StatusFlags::ALL.bits()),
            Some(StatusFlags::ALL)
        );
        assert_eq!(Capabilities::from_bits(0x0008), None);
    }

    #[test]
    fn state_length_matches_layout() {
        let s = StateFeedback {
            seq: 0,
            controller_time_us: 0,
            mode: Mode::Tracking,
            flags: StatusFlags::EMPTY,
            fault: FaultCode::NONE,
            last_setpoint_seq: 0,
            last_heartbeat: 0,
            gripper: 0.0,
            joints: heapless::Vec::from_slice(&[JointState::default(); MAX_JOINTS]).unwrap(),
        };
        assert_eq!(
            encode_payload(&ControllerMessage::State(s)).len(),
            HEADER_LEN + state_body(MAX_JOINTS)
        );
    }

    #[test]
    fn undefined_enum_values_are_invalid() {
        let nak = [PROTOCOL_VERSION, 0x85, 0x06, 0, 0, 0, 0, 0xEE];
        assert_eq!(
            ControllerMessage::read_payload(&nak),
            Err(DecodeError::InvalidField { msg_type: 0x85 })
        );
        let ack = [PROTOCOL_VERSION, 0x84, 0x7F];
        assert_eq!(
            ControllerMessage::read_payload(&ack),
            Err(DecodeError::InvalidField { msg_type: 0x84 })
        );
    }

    #[test]
    fn fault_code_ranges() {
        assert!(!FaultCode::WATCHDOG_TIMEOUT.is_firmware());
        assert!(FaultCode(0x8001).is_firmware());
    }
}
