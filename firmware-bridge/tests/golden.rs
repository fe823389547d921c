//! Golden wire vectors: `docs/firmware-protocol.md` against the encoder and decoder.
//!
//! The spec's fenced blocks tagged ```` ```hex vector=NAME part=payload|frame ```` hold
//! the exact bytes of each example message. These tests encode each example and compare
//! with the doc, and decode the doc's bytes and compare with the example, so the doc and
//! the code cannot drift apart.
//!
//! **If one of these tests fails, the bytes on the wire changed.** That breaks every
//! firmware built from the spec: either undo the change, or bump
//! `firmware_bridge::PROTOCOL_VERSION`, update the spec, and regenerate the vectors
//! (`FIRMWARE_BRIDGE_PRINT_VECTORS=1 cargo test -p firmware-bridge --test golden --
//! --nocapture` prints them).

use firmware_bridge::controller_to_host::{
    Ack, Capabilities, ControllerHello, Fault, FaultCode, LimitsReport, Mode, Nak, NakReason,
    StateFeedback, StatusFlags,
};
use firmware_bridge::frame::encode_payload;
use firmware_bridge::host_to_controller::{Heartbeat, Hello, HostMessageType, Setpoint};
use firmware_bridge::limits::{
    AxisLimit, LimitField, LimitsError, LimitsKind, LimitsProblem, Watchdog, Workspace,
};
use firmware_bridge::{
    decode_frame, encode_frame, ControllerMessage, DecodeError, Decoder, HostMessage, JointState,
    JointVector, Limits, Message, Pose, Target, MAX_FRAME, PROTOCOL_VERSION,
};

const SPEC: &str = include_str!("../../docs/firmware-protocol.md");

/// The bytes of the fenced block tagged `hex vector={name} part={part}`.
fn spec_hex(name: &str, part: &str) -> Vec<u8> {
    let tag = format!("```hex vector={name} part={part}");
    let mut lines = SPEC.lines();
    let mut found = None;
    while let Some(line) = lines.next() {
        if line.trim_end() == tag {
            assert!(
                found.is_none(),
                "vector {name}/{part} appears twice in the spec"
            );
            let mut bytes = Vec::new();
            for body in lines.by_ref() {
                if body.trim_start().starts_with("```") {
                    break;
                }
                for tok in body.split_whitespace() {
                    let b = u8::from_str_radix(tok, 16)
                        .unwrap_or_else(|_| panic!("bad hex {tok:?} in vector {name}/{part}"));
                    bytes.push(b);
                }
            }
            found = Some(bytes);
        }
    }
    found.unwrap_or_else(|| panic!("vector {name}/{part} missing from the spec"))
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .chunks(16)
        .map(|c| {
            c.iter()
                .map(|b| format!("{b:02x}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn joints(v: &[f32]) -> JointVector {
    JointVector::from_slice(v).unwrap()
}

/// The limits of the configure-limits and limits-report vectors (2 joints).
fn example_limits() -> Limits {
    Limits {
        joints: [
            AxisLimit {
                min: -2.5,
                max: 2.5,
                max_velocity: 1.5,
            },
            AxisLimit {
                min: -1.75,
                max: 1.75,
                max_velocity: 1.0,
            },
        ]
        .into_iter()
        .collect(),
        gripper: AxisLimit {
            min: 0.0,
            max: 0.078125,
            max_velocity: 0.125,
        },
        workspace: Workspace {
            min: [-0.75, -0.75, 0.0],
            max: [0.75, 0.75, 1.0],
        },
        max_linear_speed: 0.5,
        max_angular_speed: 1.0,
        watchdog: Watchdog {
            hold_after_us: 50_000,
            fault_after_us: 250_000,
        },
    }
}

fn host_vectors() -> Vec<(&'static str, HostMessage)> {
    vec![
        (
            "hello-host",
            HostMessage::Hello(Hello {
                session: 0x1234_5678,
            }),
        ),
        ("enable", HostMessage::Enable),
        ("disable", HostMessage::Disable),
        ("hold", HostMessage::Hold),
        (
            "heartbeat",
            HostMessage::Heartbeat(Heartbeat { counter: 42 }),
        ),
        (
            "setpoint-joint",
            HostMessage::Setpoint(Setpoint {
                seq: 7,
                target_time_us: 1_500_000,
                target: Target::Joint(joints(&[0.0, 0.5, -0.5, 1.0, -1.0, 0.25, 1.5])),
                gripper: 0.0625,
            }),
        ),
        (
            "setpoint-cartesian",
            HostMessage::Setpoint(Setpoint {
                seq: 8,
                target_time_us: 1_520_000,
                target: Target::Cartesian(Pose {
                    position: [0.5, -0.25, 0.375],
                    orientation: [0.0, 1.0, 0.0, 0.0],
                }),
                gripper: 0.0,
            }),
        ),
        (
            "configure-limits",
            HostMessage::ConfigureLimits(example_limits()),
        ),
        ("get-limits", HostMessage::GetLimits(LimitsKind::Hard)),
    ]
}

fn controller_vectors() -> Vec<(&'static str, ControllerMessage)> {
    vec![
        (
            "hello-controller",
            ControllerMessage::Hello(ControllerHello {
                session: 0x1234_5678,
                capabilities: Capabilities::JOINT_SETPOINTS
                    .union(Capabilities::CARTESIAN_SETPOINTS)
                    .union(Capabilities::GRIPPER),
                joint_count: 7,
                setpoint_capacity: 32,
                tick_period_us: 1000,
                feedback_period_us: 20_000,
            }),
        ),
        (
            "state-feedback",
            ControllerMessage::State(StateFeedback {
                seq: 1234,
                controller_time_us: 1_499_000,
                mode: Mode::Tracking,
                flags: StatusFlags::SETPOINT_CLAMPED.union(StatusFlags::HOST_LIMITS),
                fault: FaultCode::NONE,
                last_setpoint_seq: 7,
                last_heartbeat: 42,
                gripper: 0.0625,
                joints: [
                    (0.0, 0.0),
                    (0.5, 0.125),
                    (-0.5, -0.125),
                    (1.0, 0.0),
                    (-1.0, 0.0),
                    (0.25, 0.0),
                    (1.5, -0.5),
                ]
                .into_iter()
                .map(|(position, velocity)| JointState { position, velocity })
                .collect(),
            }),
        ),
        (
            "fault",
            ControllerMessage::Fault(Fault {
                code: FaultCode::WATCHDOG_TIMEOUT,
                controller_time_us: 2_000_000,
                detail: 250_500,
            }),
        ),
        (
            "ack",
            ControllerMessage::Ack(Ack {
                of: HostMessageType::Enable,
            }),
        ),
        (
            "nak",
            ControllerMessage::Nak(Nak {
                of: HostMessageType::JointSetpoint as u8,
                seq: 7,
                reason: NakReason::Duplicate,
            }),
        ),
        (
            "nak-limits",
            ControllerMessage::Nak(Nak {
                of: HostMessageType::ConfigureLimits as u8,
                seq: LimitsError {
                    problem: LimitsProblem::ExceedsHardLimits,
                    field: LimitField::JointVelocity(1),
                }
                .detail(),
                reason: NakReason::InvalidLimits,
            }),
        ),
        (
            "limits-report",
            ControllerMessage::Limits(LimitsReport {
                which: LimitsKind::Hard,
                limits: example_limits(),
            }),
        ),
    ]
}

fn check<M: Message + Clone + PartialEq + std::fmt::Debug>(name: &str, msg: &M) {
    let payload = encode_payload(msg);
    let frame = encode_frame(msg);
    if std::env::var_os("FIRMWARE_BRIDGE_PRINT_VECTORS").is_some() {
        println!(
            "--- {name} payload\n{}\n--- {name} frame\n{}",
            hex(&payload),
            hex(&frame)
        );
        return;
    }
    assert_eq!(
        hex(&spec_hex(name, "payload")),
        hex(&payload),
        "payload of {name}: the spec and the encoder disagree (wire format change => version bump)"
    );
    assert_eq!(
        hex(&spec_hex(name, "frame")),
        hex(&frame),
        "frame of {name}: the spec and the encoder disagree (wire format change => version bump)"
    );
    assert_eq!(
        M::read_payload(&spec_hex(name, "payload")).as_ref(),
        Ok(msg)
    );
    assert_eq!(
        decode_frame::<M>(&spec_hex(name, "frame")).as_ref(),
        Ok(msg)
    );
    // And through the streaming decoder, byte by byte.
    let mut rx = Decoder::<M>::new();
    let got: Vec<_> = spec_hex(name, "frame")
        .iter()
        .filter_map(|&b| rx.push(b))
        .collect();
    assert_eq!(got, vec![Ok(msg.clone())]);
}

#[test]
fn host_to_controller_vectors_match_the_spec() {
    for (name, msg) in host_vectors() {
        check(name, &msg);
    }
}

#[test]
fn controller_to_host_vectors_match_the_spec() {
    for (name, msg) in controller_vectors() {
        check(name, &msg);
    }
}

#[test]
fn spec_names_the_version_and_frame_size_in_force() {
    assert!(
        SPEC.contains(&format!("Protocol version: **{PROTOCOL_VERSION}**")),
        "the spec states another protocol version than the code"
    );
    assert!(
        SPEC.contains(&format!("MAX_FRAME = {MAX_FRAME}")),
        "the spec states another MAX_FRAME than the code ({MAX_FRAME})"
    );
}

#[test]
fn error_vectors_from_the_spec() {
    assert_eq!(
        decode_frame::<HostMessage>(&spec_hex("bad-crc", "frame")),
        Err(DecodeError::Crc)
    );
    assert_eq!(
        decode_frame::<HostMessage>(&spec_hex("version-1", "frame")),
        Err(DecodeError::VersionMismatch {
            got: 1,
            msg_type: 0x05
        })
    );
    // A stream: garbage, a delimiter, the heartbeat vector; the decoder resynchronises.
    let mut rx = Decoder::<HostMessage>::new();
    let got: Vec<_> = rx.feed(&spec_hex("resync", "stream")).collect();
    assert_eq!(
        got,
        vec![
            Err(DecodeError::Cobs),
            Ok(HostMessage::Heartbeat(Heartbeat { counter: 42 }))
        ]
    );
}

#[test]
fn every_vector_in_the_spec_is_checked() {
    let mut tags: Vec<String> = SPEC
        .lines()
        .filter_map(|l| l.trim_end().strip_prefix("```hex vector="))
        .map(|rest| rest.split(" part=").next().unwrap_or_default().to_owned())
        .collect();
    tags.sort();
    tags.dedup();
    let mut known: Vec<String> = host_vectors()
        .iter()
        .map(|(n, _)| n.to_string())
        .chain(controller_vectors().iter().map(|(n, _)| n.to_string()))
        .chain(["bad-crc", "version-1", "resync"].map(String::from))
        .collect();
    known.sort();
    assert_eq!(
        tags, known,
        "a vector in the spec is not checked by these tests"
    );
}
