//! Messages the host sends to the controller (type bytes `0x01..=0x7F`).
//!
//! Body layouts (all integers and floats little-endian; `f32` is IEEE-754 binary32;
//! times are microseconds on the controller's clock). See `docs/firmware-protocol.md`.
//!
//! | type | message | body |
//! |---|---|---|
//! | `0x01` | [`Hello`] | `session: u32` |
//! | `0x02` | Enable | empty |
//! | `0x03` | Disable | empty |
//! | `0x04` | Hold | empty |
//! | `0x05` | [`Heartbeat`] | `counter: u32` |
//! | `0x06` | [`Setpoint`] with [`Target::Joint`] | `seq: u32, target_time_us: u64, gripper: f32, n: u8, position: [f32; n]` |
//! | `0x07` | [`Setpoint`] with [`Target::Cartesian`] | `seq: u32, target_time_us: u64, gripper: f32, position: [f32; 3], orientation: [f32; 4]` |
//! | `0x08` | ConfigureLimits ([`Limits`]) | `n: u8, n × (min, max, max_velocity: f32), gripper (min, max, max_velocity: f32), workspace_min: [f32; 3], workspace_max: [f32; 3], max_linear_speed: f32, max_angular_speed: f32, hold_after_us: u32, fault_after_us: u32` |
//! | `0x09` | GetLimits ([`LimitsKind`]) | `which: u8` (0 hard limits, 1 the limits in force) |

use crate::error::DecodeError;
use crate::frame::{split_header, Message};
use crate::limits::{Limits, LimitsKind};
use crate::types::{JointVector, Pose, Target};
use crate::wire::{limits_len, Reader, Writer};
use crate::{HEADER_LEN, MAX_JOINTS, MAX_PAYLOAD, PROTOCOL_VERSION};

/// Message type bytes, host → controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum HostMessageType {
    /// [`HostMessage::Hello`].
    Hello = 0x01,
    /// [`HostMessage::Enable`].
    Enable = 0x02,
    /// [`HostMessage::Disable`].
    Disable = 0x03,
    /// [`HostMessage::Hold`].
    Hold = 0x04,
    /// [`HostMessage::Heartbeat`].
    Heartbeat = 0x05,
    /// [`HostMessage::Setpoint`] in joint space.
    JointSetpoint = 0x06,
    /// [`HostMessage::Setpoint`] in Cartesian space.
    CartesianSetpoint = 0x07,
    /// [`HostMessage::ConfigureLimits`].
    ConfigureLimits = 0x08,
    /// [`HostMessage::GetLimits`] (protocol version 2).
    GetLimits = 0x09,
}

impl HostMessageType {
    /// The type for a type byte, if it is one of this direction's.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            0x01 => Self::Hello,
            0x02 => Self::Enable,
            0x03 => Self::Disable,
            0x04 => Self::Hold,
            0x05 => Self::Heartbeat,
            0x06 => Self::JointSetpoint,
            0x07 => Self::CartesianSetpoint,
            0x08 => Self::ConfigureLimits,
            0x09 => Self::GetLimits,
            _ => return None,
        })
    }
}

/// Opens a session (the handshake). The controller answers with its own hello; the
/// protocol version travels in every frame's first byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hello {
    /// Chosen by the host, echoed in the controller's hello so the host can tell the
    /// answer to this hello from a stale one.
    pub session: u32,
}

/// Keeps the controller's watchdog fed when no setpoints flow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// Host's counter; the controller echoes the latest one in state feedback, which
    /// gives the host the round-trip time.
    pub counter: u32,
}

/// A timestamped target for the controller to reach at `target_time_us`.
#[derive(Clone, Debug, PartialEq)]
pub struct Setpoint {
    /// Sequence number, strictly increasing within a session, starting at 1 (0 is
    /// reserved for "none").
    pub seq: u32,
    /// When the target should be reached, on the controller's clock (µs).
    pub target_time_us: u64,
    /// Joint or Cartesian target.
    pub target: Target,
    /// Gripper opening target.
    pub gripper: f32,
}

/// Everything the host can send to the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum HostMessage {
    /// Open a session; see [`Hello`].
    Hello(Hello),
    /// Start following setpoints (from the measured position).
    Enable,
    /// Stop all motion; setpoints are refused until the next enable.
    Disable,
    /// Stop at the current commanded position and drop buffered setpoints; the next
    /// accepted setpoint resumes motion.
    Hold,
    /// Feed the watchdog; see [`Heartbeat`].
    Heartbeat(Heartbeat),
    /// A timestamped target; see [`Setpoint`].
    Setpoint(Setpoint),
    /// Tighten the limits (only while disabled); see [`Limits`].
    ConfigureLimits(Limits),
    /// Ask for the hard limits or the limits in force; answered by a Limits report.
    GetLimits(LimitsKind),
}

/// Body lengths; each is checked exactly on decode.
const HELLO_BODY: usize = 4;
const HEARTBEAT_BODY: usize = 4;
const SETPOINT_COMMON: usize = 4 + 8 + 4;
const fn joint_setpoint_body(n: usize) -> usize {
    SETPOINT_COMMON + 1 + 4 * n
}
const CARTESIAN_SETPOINT_BODY: usize = SETPOINT_COMMON + 4 * 7;
const fn limits_body(n: usize) -> usize {
    limits_len(n)
}
const GET_LIMITS_BODY: usize = 1;

/// The largest host → controller payload (a full [`Limits`] message).
pub const MAX_PAYLOAD_LEN: usize = HEADER_LEN + {
    let a = limits_body(MAX_JOINTS);
    let b = joint_setpoint_body(MAX_JOINTS);
    let c = CARTESIAN_SETPOINT_BODY;
    let ab = if a > b { a } else { b };
    if ab > c {
        ab
    } else {
        c
    }
};

const _: () = assert!(
    limits_body(MAX_JOINTS) > HELLO_BODY
        && limits_body(MAX_JOINTS) > HEARTBEAT_BODY
        && limits_body(MAX_JOINTS) > GET_LIMITS_BODY
);

impl HostMessage {
    /// This message's type.
    pub fn kind(&self) -> HostMessageType {
        match self {
            Self::Hello(_) => HostMessageType::Hello,
            Self::Enable => HostMessageType::Enable,
            Self::Disable => HostMessageType::Disable,
            Self::Hold => HostMessageType::Hold,
            Self::Heartbeat(_) => HostMessageType::Heartbeat,
            Self::Setpoint(Setpoint {
                target: Target::Joint(_),
                ..
            }) => HostMessageType::JointSetpoint,
            Self::Setpoint(Setpoint {
                target: Target::Cartesian(_),
                ..
            }) => HostMessageType::CartesianSetpoint,
            Self::ConfigureLimits(_) => HostMessageType::ConfigureLimits,
            Self::GetLimits(_) => HostMessageType::GetLimits,
        }
    }

    fn write_body(&self, w: &mut Writer<'_>) {
        match self {
            Self::Hello(h) => w.u32(h.session),
            Self::Enable | Self::Disable | Self::Hold => {}
            Self::Heartbeat(h) => w.u32(h.counter),
            Self::Setpoint(sp) => {
                w.u32(sp.seq);
                w.u64(sp.target_time_us);
                w.f32(sp.gripper);
                match &sp.target {
                    Target::Joint(q) => {
                        w.u8(q.len() as u8);
                        w.f32s(q);
                    }
                    Target::Cartesian(pose) => {
                        w.f32s(&pose.position);
                        w.f32s(&pose.orientation);
                    }
                }
            }
            Self::ConfigureLimits(l) => w.limits(l),
            Self::GetLimits(kind) => w.u8(*kind as u8),
        }
    }

    fn read_body(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let ty = r.msg_type();
        let kind = HostMessageType::from_u8(ty).ok_or(DecodeError::UnknownType { msg_type: ty })?;
        Ok(match kind {
            HostMessageType::Hello => Self::Hello(Hello { session: r.u32()? }),
            HostMessageType::Enable => Self::Enable,
            HostMessageType::Disable => Self::Disable,
            HostMessageType::Hold => Self::Hold,
            HostMessageType::Heartbeat => Self::Heartbeat(Heartbeat { counter: r.u32()? }),
            HostMessageType::JointSetpoint | HostMessageType::CartesianSetpoint => {
                let seq = r.u32()?;
                let target_time_us = r.u64()?;
                let gripper = r.f32()?;
                let target = if kind == HostMessageType::JointSetpoint {
                    let n = r.joint_count()?;
                    let mut q = JointVector::new();
                    for _ in 0..n {
                        let _ = q.push(r.f32()?); // n <= MAX_JOINTS, checked above
                    }
                    Target::Joint(q)
                } else {
                    Target::Cartesian(Pose {
                        position: r.f32x3()?,
                        orientation: r.f32x4()?,
                    })
                };
                Self::Setpoint(Setpoint {
                    seq,
                    target_time_us,
                    target,
                    gripper,
                })
            }
            HostMessageType::ConfigureLimits => Self::ConfigureLimits(r.limits()?),
            HostMessageType::GetLimits => Self::GetLimits(
                LimitsKind::from_u8(r.u8()?).ok_or(DecodeError::InvalidField { msg_type: ty })?,
            ),
        })
    }
}

impl Message for HostMessage {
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
    fn body_lengths_match_layout() {
        let q = JointVector::from_slice(&[0.0; MAX_JOINTS]).unwrap();
        let sp = HostMessage::Setpoint(Setpoint {
            seq: 1,
            target_time_us: 2,
            target: Target::Joint(q),
            gripper: 0.0,
        });
        assert_eq!(
            encode_payload(&sp).len(),
            HEADER_LEN + joint_setpoint_body(MAX_JOINTS)
        );
        let cart = HostMessage::Setpoint(Setpoint {
            seq: 1,
            target_time_us: 2,
            target: Target::Cartesian(Pose::IDENTITY),
            gripper: 0.0,
        });
        assert_eq!(encode_payload(&cart).len(), HEADER_LEN + 44);
        assert_eq!(
            encode_payload(&HostMessage::Hello(Hello { session: 0 })).len(),
            HEADER_LEN + HELLO_BODY
        );
        assert_eq!(
            encode_payload(&HostMessage::Heartbeat(Heartbeat { counter: 0 })).len(),
            HEADER_LEN + HEARTBEAT_BODY
        );
        assert_eq!(encode_payload(&HostMessage::Hold).len(), HEADER_LEN);
    }

    #[test]
    fn every_type_byte_round_trips() {
        for b in 0..=255u8 {
            if let Some(t) = HostMessageType::from_u8(b) {
                assert_eq!(t as u8, b);
            }
        }
    }

    #[test]
    fn truncated_and_padded_bodies_are_bad_length() {
        let hb = encode_payload(&HostMessage::Heartbeat(Heartbeat { counter: 9 }));
        assert_eq!(
            HostMessage::read_payload(&hb[..hb.len() - 1]),
            Err(DecodeError::BadLength { msg_type: 0x05 })
        );
        let mut long = hb.clone();
        long.push(0).unwrap();
        assert_eq!(
            HostMessage::read_payload(&long),
            Err(DecodeError::BadLength { msg_type: 0x05 })
        );
    }

    #[test]
    fn joint_count_above_max_is_invalid() {
        let mut p = [0u8; 2 + 17 + 32];
        p[0] = PROTOCOL_VERSION;
        p[1] = 0x06;
        p[2 + 16] = 8; // n = 8 > MAX_JOINTS
        assert_eq!(
            HostMessage::read_payload(&p),
            Err(DecodeError::InvalidField { msg_type: 0x06 })
        );
    }

    #[test]
    fn controller_types_are_unknown_here() {
        assert_eq!(
            HostMessage::read_payload(&[PROTOCOL_VERSION, 0x84, 0x02]),
            Err(DecodeError::UnknownType { msg_type: 0x84 })
        );
    }
}
