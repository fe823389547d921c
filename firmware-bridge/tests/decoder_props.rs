//! Property tests ("fuzzing" that runs in CI) of the framing and the decoders.
//!
//! - arbitrary bytes never panic a decoder, and every frame it accepts has a CRC that an
//!   independent reference implementation confirms;
//! - the streaming decoder agrees with a reference decoder written from the spec;
//! - chunking does not matter;
//! - random messages round-trip, and accepted payloads re-encode to the same bytes;
//! - valid frames survive interleaved garbage (resynchronisation), and corrupted frames
//!   are never delivered.

use firmware_bridge::controller_to_host::{
    Ack, Capabilities, ControllerHello, Fault, FaultCode, LimitsReport, Mode, Nak, NakReason,
    StateFeedback, StatusFlags,
};
use firmware_bridge::frame::{encode_payload, frame_payload};
use firmware_bridge::host_to_controller::{Heartbeat, Hello, HostMessageType, Setpoint};
use firmware_bridge::limits::{AxisLimit, LimitsKind, Watchdog, Workspace};
use firmware_bridge::{
    encode_frame, ControllerMessage, DecodeError, Decoder, FrameDecoder, HostMessage, JointState,
    Limits, Message, Pose, Target, CRC_LEN, MAX_FRAME, MAX_JOINTS, MAX_PAYLOAD,
};
use proptest::prelude::*;

// ---------- reference implementation, straight from docs/firmware-protocol.md ----------

fn ref_crc32c(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// COBS-decode one block (no zeros inside); `None` if it ends inside a group.
fn ref_cobs_decode(block: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < block.len() {
        let code = usize::from(block[i]);
        let data = block.get(i + 1..i + code)?;
        out.extend_from_slice(data);
        i += code;
        if code < 0xFF && i < block.len() {
            out.push(0);
        }
    }
    Some(out)
}

/// What a receiver must report for the bytes between two delimiters.
fn ref_frame(block: &[u8]) -> Option<Result<Vec<u8>, DecodeError>> {
    if block.is_empty() {
        return None;
    }
    let raw = match ref_cobs_decode(block) {
        None if block.len() > MAX_PAYLOAD + CRC_LEN + 1 => return Some(Err(DecodeError::TooLong)),
        None => return Some(Err(DecodeError::Cobs)),
        Some(raw) => raw,
    };
    if raw.len() > MAX_PAYLOAD + CRC_LEN {
        return Some(Err(DecodeError::TooLong));
    }
    if raw.len() < 2 + CRC_LEN {
        return Some(Err(DecodeError::TooShort));
    }
    let (payload, crc) = raw.split_at(raw.len() - CRC_LEN);
    if u32::from_le_bytes(crc.try_into().unwrap()) != ref_crc32c(payload) {
        return Some(Err(DecodeError::Crc));
    }
    Some(Ok(payload.to_vec()))
}

fn run_frame_decoder(bytes: &[u8]) -> Vec<Result<Vec<u8>, DecodeError>> {
    let mut rx = FrameDecoder::new();
    bytes
        .iter()
        .filter_map(|&b| rx.push(b).map(|r| r.map(<[u8]>::to_vec)))
        .collect()
}

// ---------- strategies ----------

/// Bytes with plenty of delimiters and small COBS codes, so that random input often
/// forms (bad) frames rather than one long overflow.
fn noisy_bytes(max_len: usize) -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(
        prop_oneof![3 => Just(0u8), 5 => 1u8..8, 8 => any::<u8>()],
        0..max_len,
    )
}

fn finite() -> impl Strategy<Value = f32> {
    -1.0e6f32..1.0e6
}

fn joint_vec() -> impl Strategy<Value = heapless::Vec<f32, MAX_JOINTS>> {
    prop::collection::vec(finite(), 0..=MAX_JOINTS).prop_map(|v| v.into_iter().collect())
}

fn axis() -> impl Strategy<Value = AxisLimit> {
    (finite(), finite(), finite()).prop_map(|(min, max, max_velocity)| AxisLimit {
        min,
        max,
        max_velocity,
    })
}

fn limits() -> impl Strategy<Value = Limits> {
    (
        prop::collection::vec(axis(), 0..=MAX_JOINTS),
        axis(),
        prop::array::uniform3(finite()),
        prop::array::uniform3(finite()),
        finite(),
        finite(),
        any::<(u32, u32)>(),
    )
        .prop_map(|(joints, gripper, min, max, lin, ang, (h, f))| Limits {
            joints: joints.into_iter().collect(),
            gripper,
            workspace: Workspace { min, max },
            max_linear_speed: lin,
            max_angular_speed: ang,
            watchdog: Watchdog {
                hold_after_us: h,
                fault_after_us: f,
            },
        })
}

fn kinds() -> impl Strategy<Value = LimitsKind> {
    prop::sample::select(vec![LimitsKind::Hard, LimitsKind::InForce])
}

fn host_message() -> impl Strategy<Value = HostMessage> {
    let target = prop_oneof![
        joint_vec().prop_map(Target::Joint),
        (
            prop::array::uniform3(finite()),
            prop::array::uniform4(finite())
        )
            .prop_map(|(position, orientation)| Target::Cartesian(Pose {
                position,
                orientation
            })),
    ];
    prop_oneof![
        any::<u32>().prop_map(|session| HostMessage::Hello(Hello { session })),
        Just(HostMessage::Enable),
        Just(HostMessage::Disable),
        Just(HostMessage::Hold),
        any::<u32>().prop_map(|counter| HostMessage::Heartbeat(Heartbeat { counter })),
        (any::<u32>(), any::<u64>(), target, finite()).prop_map(|(seq, t, target, gripper)| {
            HostMessage::Setpoint(Setpoint {
                seq,
                target_time_us: t,
                target,
                gripper,
            })
        }),
        limits().prop_map(HostMessage::ConfigureLimits),
        kinds().prop_map(HostMessage::GetLimits),
    ]
}

fn controller_message() -> impl Strategy<Value = ControllerMessage> {
    let modes = prop::sample::select(vec![
        Mode::AwaitingHello,
        Mode::Disabled,
        Mode::Tracking,
        Mode::Holding,
        Mode::Faulted,
    ]);
    let hosts = prop::sample::select(vec![
        HostMessageType::Hello,
        HostMessageType::Enable,
        HostMessageType::Disable,
        HostMessageType::Hold,
        HostMessageType::Heartbeat,
        HostMessageType::JointSetpoint,
        HostMessageType::CartesianSetpoint,
        HostMessageType::ConfigureLimits,
        HostMessageType::GetLimits,
    ]);
    let reasons = (1u8..=18).prop_map(|r| NakReason::from_u8(r).unwrap());
    let state = (
        any::<(u32, u64, u16, u32, u32)>(),
        modes,
        0u16..=StatusFlags::ALL.bits(),
        finite(),
        prop::collection::vec((finite(), finite()), 0..=MAX_JOINTS),
    )
        .prop_map(|((seq, t, fault, sp, hb), mode, flags, gripper, js)| {
            ControllerMessage::State(StateFeedback {
                seq,
                controller_time_us: t,
                mode,
                flags: StatusFlags::from_bits(flags).unwrap(),
                fault: FaultCode(fault),
                last_setpoint_seq: sp,
                last_heartbeat: hb,
                gripper,
                joints: js
                    .into_iter()
                    .map(|(position, velocity)| JointState { position, velocity })
                    .collect(),
            })
        });
    prop_oneof![
        (any::<(u32, u8, u32, u32)>(), 0u16..8, 1..=MAX_JOINTS as u8).prop_map(
            |((s, c, t, f), caps, n)| {
                ControllerMessage::Hello(ControllerHello {
                    session: s,
                    capabilities: Capabilities::from_bits(caps).unwrap(),
                    joint_count: n,
                    setpoint_capacity: c,
                    tick_period_us: t,
                    feedback_period_us: f,
                })
            }
        ),
        state,
        any::<(u16, u64, u32)>().prop_map(|(c, t, d)| ControllerMessage::Fault(Fault {
            code: FaultCode(c),
            controller_time_us: t,
            detail: d,
        })),
        hosts.prop_map(|of| ControllerMessage::Ack(Ack { of })),
        (any::<u8>(), any::<u32>(), reasons)
            .prop_map(|(of, seq, reason)| ControllerMessage::Nak(Nak { of, seq, reason })),
        (kinds(), limits())
            .prop_map(|(which, limits)| ControllerMessage::Limits(LimitsReport { which, limits })),
    ]
}

/// Every message the decoder accepts came from a frame whose CRC the reference
/// implementation confirms, and its payload re-encodes to exactly the received bytes.
fn check_accepted<M: Message>(bytes: &[u8]) {
    let mut rx = Decoder::<M>::new();
    let mut segment = Vec::new();
    for &b in bytes {
        let result = rx.push(b);
        if b != 0 {
            segment.push(b);
            assert!(result.is_none(), "a result before a delimiter");
            continue;
        }
        let reference = ref_frame(&segment);
        segment.clear();
        match (result, reference) {
            (Some(Ok(msg)), Some(Ok(payload))) => {
                assert_eq!(encode_payload(&msg).as_slice(), payload.as_slice());
            }
            (Some(Ok(_)), other) => {
                panic!("decoder accepted a frame the reference calls {other:?}")
            }
            (Some(Err(e)), Some(Err(r))) => assert_eq!(e, r),
            (Some(Err(_)), Some(Ok(_))) => {} // intact frame, but not a valid message
            (None, None) => {}
            (got, want) => panic!(
                "decoder said {:?}, reference {want:?}",
                got.map(|r| r.err())
            ),
        }
    }
}

proptest! {
    #[test]
    fn frame_decoder_agrees_with_reference(bytes in noisy_bytes(1200)) {
        let got = run_frame_decoder(&bytes);
        let mut segments: Vec<&[u8]> = bytes.split(|&b| b == 0).collect();
        segments.pop(); // after the last delimiter: not a frame yet
        let want: Vec<_> = segments.into_iter().filter_map(ref_frame).collect();
        prop_assert_eq!(got, want);
    }

    #[test]
    fn arbitrary_bytes_never_yield_a_bad_message(bytes in noisy_bytes(1200)) {
        check_accepted::<HostMessage>(&bytes);
        check_accepted::<ControllerMessage>(&bytes);
    }

    #[test]
    fn fully_random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2000)) {
        check_accepted::<HostMessage>(&bytes);
        check_accepted::<ControllerMessage>(&bytes);
    }

    /// Frames whose payload is random but whose CRC and COBS are right: the message
    /// parser sees every kind of header and body.
    #[test]
    fn random_intact_payloads_parse_or_fail_cleanly(
        payload in prop::collection::vec(any::<u8>(), 0..=MAX_PAYLOAD),
        version_ok in any::<bool>(),
    ) {
        let mut payload = payload;
        if version_ok && !payload.is_empty() {
            payload[0] = firmware_bridge::PROTOCOL_VERSION;
        }
        let mut frame = [0u8; MAX_FRAME];
        let n = frame_payload(&payload, &mut frame).unwrap();
        check_accepted::<HostMessage>(&frame[..n]);
        check_accepted::<ControllerMessage>(&frame[..n]);
    }

    #[test]
    fn chunking_does_not_matter(
        msgs in prop::collection::vec(host_message(), 0..8),
        noise in noisy_bytes(200),
        cuts in prop::collection::vec(any::<prop::sample::Index>(), 0..10),
    ) {
        let mut stream = noise;
        for m in &msgs {
            stream.extend_from_slice(&encode_frame(m));
        }
        let mut one = Decoder::<HostMessage>::new();
        let byte_by_byte: Vec<_> = stream.iter().filter_map(|&b| one.push(b)).collect();
        let mut at: Vec<usize> = cuts.iter().map(|c| c.index(stream.len() + 1)).collect();
        at.sort_unstable();
        let mut chunked = Vec::new();
        let mut rx = Decoder::<HostMessage>::new();
        let mut start = 0;
        for end in at.into_iter().chain([stream.len()]) {
            chunked.extend(rx.feed(&stream[start..end]));
            start = end;
        }
        prop_assert_eq!(byte_by_byte, chunked);
    }

    #[test]
    fn host_messages_round_trip(msg in host_message()) {
        let frame = encode_frame(&msg);
        prop_assert!(frame.len() <= MAX_FRAME);
        prop_assert_eq!(frame.iter().filter(|&&b| b == 0).count(), 1);
        prop_assert_eq!(frame.len(), encode_payload(&msg).len() + CRC_LEN + 2);
        let mut rx = Decoder::<HostMessage>::new();
        let got: Vec<_> = rx.feed(&frame).collect();
        prop_assert_eq!(got, vec![Ok(msg)]);
    }

    #[test]
    fn controller_messages_round_trip(msg in controller_message()) {
        let frame = encode_frame(&msg);
        prop_assert!(frame.len() <= MAX_FRAME);
        let mut rx = Decoder::<ControllerMessage>::new();
        let got: Vec<_> = rx.feed(&frame).collect();
        prop_assert_eq!(got, vec![Ok(msg)]);
    }

    #[test]
    fn valid_frames_survive_interleaved_garbage(
        parts in prop::collection::vec((noisy_bytes(300), host_message()), 1..12),
    ) {
        let mut stream = Vec::new();
        for (garbage, msg) in &parts {
            stream.extend_from_slice(garbage);
            stream.push(0x00); // the garbage ends at a delimiter, as line noise does
            stream.extend_from_slice(&encode_frame(msg));
        }
        let mut rx = Decoder::<HostMessage>::new();
        let ok: Vec<_> = rx.feed(&stream).filter_map(Result::ok).collect();
        let sent: Vec<_> = parts.into_iter().map(|(_, m)| m).collect();
        prop_assert_eq!(ok, sent);
    }

    #[test]
    fn corrupted_frames_are_never_delivered(
        msgs in prop::collection::vec(host_message(), 1..10),
        flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..4),
    ) {
        let mut stream = Vec::new();
        let mut spans = Vec::new();
        for m in &msgs {
            let start = stream.len();
            stream.extend_from_slice(&encode_frame(m));
            spans.push(start..stream.len());
        }
        let original = stream.clone();
        for (idx, xor) in &flips {
            let i = idx.index(stream.len());
            stream[i] ^= xor;
        }
        // A frame is hit if one of its bytes changed; a damaged delimiter also merges
        // it with the next frame, which is then lost too.
        let mut hit = vec![false; msgs.len()];
        for (k, span) in spans.iter().enumerate() {
            for i in span.clone() {
                if stream[i] != original[i] {
                    hit[k] = true;
                    if i + 1 == span.end && k + 1 < msgs.len() {
                        hit[k + 1] = true;
                    }
                }
            }
        }
        let mut rx = Decoder::<HostMessage>::new();
        let ok: Vec<_> = rx.feed(&stream).filter_map(Result::ok).collect();
        let intact: Vec<_> = msgs
            .iter()
            .zip(&hit)
            .filter(|(_, h)| !**h)
            .map(|(m, _)| m.clone())
            .collect();
        // Exactly the untouched frames arrive: none lost to resync, none corrupted.
        prop_assert_eq!(ok, intact);
    }
}

#[test]
fn overlong_frame_is_reported_once_then_decoder_recovers() {
    let mut stream = vec![0x55u8; 3 * MAX_FRAME];
    stream.push(0);
    let hb = HostMessage::Heartbeat(Heartbeat { counter: 1 });
    stream.extend_from_slice(&encode_frame(&hb));
    let mut rx = Decoder::<HostMessage>::new();
    let got: Vec<_> = rx.feed(&stream).collect();
    assert_eq!(got, vec![Err(DecodeError::TooLong), Ok(hb)]);
}

/// The length limit is exact and comes before anything else: a frame that decodes to
/// `MAX_PAYLOAD + 4` bytes is examined (here: a CRC-checked heartbeat with a padded body, a
/// bad length a controller answers), one byte more is "too long" (never answered), in the
/// streaming decoder and in the whole-frame decoder alike.
#[test]
fn the_too_long_boundary_is_max_payload_plus_crc() {
    use firmware_bridge::decode_frame;
    let padded = |payload_len: usize| {
        let mut payload = vec![0u8; payload_len];
        payload[0] = firmware_bridge::PROTOCOL_VERSION;
        payload[1] = HostMessageType::Heartbeat as u8;
        let mut frame = [0u8; MAX_FRAME + 8];
        let n = frame_payload(&payload, &mut frame).unwrap();
        frame[..n].to_vec()
    };
    let longest = padded(MAX_PAYLOAD);
    assert_eq!(longest.len(), MAX_FRAME);
    let bad_length = Err(DecodeError::BadLength { msg_type: 0x05 });
    assert_eq!(decode_frame::<HostMessage>(&longest), bad_length);
    let got: Vec<_> = Decoder::<HostMessage>::new().feed(&longest).collect();
    assert_eq!(got, vec![bad_length]);

    // One more payload byte: the raw frame is MAX_PAYLOAD + 5 bytes.
    let mut raw = vec![0u8; MAX_PAYLOAD + 1 + CRC_LEN];
    raw[0] = firmware_bridge::PROTOCOL_VERSION;
    raw[1] = 0x05;
    let crc = firmware_bridge::crc::crc32c(&raw[..MAX_PAYLOAD + 1]);
    raw[MAX_PAYLOAD + 1..].copy_from_slice(&crc.to_le_bytes());
    let mut frame = vec![0u8; MAX_FRAME + 8];
    let n = firmware_bridge::cobs::encode(&raw, &mut frame).unwrap();
    frame.truncate(n);
    frame.push(0);
    assert_eq!(
        decode_frame::<HostMessage>(&frame),
        Err(DecodeError::TooLong)
    );
    let got: Vec<_> = Decoder::<HostMessage>::new().feed(&frame).collect();
    assert_eq!(got, vec![Err(DecodeError::TooLong)]);
}
