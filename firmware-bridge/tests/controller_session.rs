//! The controller state machine: handshake, modes, replies, watchdog, faults, limits.
//! All deterministic: time is the rig's simulated clock.

mod common;

use common::*;
use firmware_bridge::controller::{ConfigError, ControllerConfig};
use firmware_bridge::controller_to_host::{
    Ack, Capabilities, ControllerHello, ControllerMessage, FaultCode, LimitsReport, Mode, Nak,
    NakReason, StatusFlags,
};
use firmware_bridge::host_to_controller::{Hello, HostMessageType};
use firmware_bridge::limits::{LimitField, LimitsError, LimitsKind, LimitsProblem};
use firmware_bridge::{
    encode_frame, Command, Controller, DecodeError, Decoder, HostMessage, JointState, Measured,
};

#[test]
fn config_is_validated() {
    let mut bad = config(Capabilities::JOINT_SETPOINTS);
    bad.joint_count = 0;
    assert_eq!(Controller::new(bad).err(), Some(ConfigError::JointCount));
    let mut bad = config(Capabilities::JOINT_SETPOINTS);
    bad.joint_count = 3;
    assert_eq!(
        Controller::new(bad).err(),
        Some(ConfigError::Limits(LimitsError {
            problem: LimitsProblem::JointCount,
            field: LimitField::JointCount
        }))
    );
    let bad = config(Capabilities::GRIPPER);
    assert_eq!(Controller::new(bad).err(), Some(ConfigError::Capabilities));
    let mut bad: ControllerConfig = config(Capabilities::JOINT_SETPOINTS);
    bad.hard_limits.joints[0].min = 5.0;
    assert_eq!(
        Controller::new(bad).err(),
        Some(ConfigError::Limits(LimitsError {
            problem: LimitsProblem::EmptyRange,
            field: LimitField::JointMax(0)
        }))
    );
}

#[test]
fn before_hello_everything_is_refused_and_nothing_moves() {
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    assert_eq!(rig.c.mode(), Mode::AwaitingHello);
    for msg in [
        HostMessage::Enable,
        HostMessage::Disable,
        HostMessage::Hold,
        heartbeat(1),
        joint_setpoint(1, 50_000, &[0.0, 0.0]),
        HostMessage::ConfigureLimits(hard_limits()),
    ] {
        assert_eq!(
            nak_reason(rig.send(&msg)),
            Some(NakReason::NoSession),
            "{msg:?}"
        );
    }
    assert_eq!(
        rig.send(&joint_setpoint(5, 50_000, &[0.0, 0.0])),
        Some(ControllerMessage::Nak(Nak {
            of: HostMessageType::JointSetpoint as u8,
            seq: 5,
            reason: NakReason::NoSession
        }))
    );
    rig.run_until(100_000);
    assert_eq!(rig.last.as_ref().unwrap().command, Command::Stop);
    assert!(rig.feedback.is_empty(), "no feedback before a session");
}

#[test]
fn hello_answers_with_capabilities_and_opens_a_disabled_session() {
    let caps = Capabilities::JOINT_SETPOINTS.union(Capabilities::GRIPPER);
    let mut rig = Rig::new(caps);
    assert_eq!(
        rig.send(&HostMessage::Hello(Hello { session: 0xABCD })),
        Some(ControllerMessage::Hello(ControllerHello {
            session: 0xABCD,
            capabilities: caps,
            joint_count: 2,
            setpoint_capacity: 32,
            tick_period_us: 1000,
            feedback_period_us: 10_000,
        }))
    );
    assert_eq!(rig.c.mode(), Mode::Disabled);
    rig.run_until(30_000);
    assert_eq!(rig.last.as_ref().unwrap().command, Command::Stop);
    // Feedback every 10 ms, numbered, with the measured state.
    let times: Vec<_> = rig.feedback.iter().map(|f| f.controller_time_us).collect();
    assert_eq!(times, [1_000, 11_000, 21_000]);
    let seqs: Vec<_> = rig.feedback.iter().map(|f| f.seq).collect();
    assert_eq!(seqs, [1, 2, 3]);
    let fb = rig.last_feedback();
    assert_eq!(fb.mode, Mode::Disabled);
    assert_eq!(fb.joints[1].position, -0.2);
    assert_eq!(fb.fault, FaultCode::NONE);
}

#[test]
fn disabled_controller_refuses_motion() {
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    rig.hello();
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(1, 50_000, &[0.0, 0.0]))),
        Some(NakReason::NotEnabled)
    );
    assert_eq!(
        nak_reason(rig.send(&HostMessage::Hold)),
        Some(NakReason::NotEnabled)
    );
    assert_eq!(rig.send(&heartbeat(3)), None);
    rig.run_until(20_000);
    assert_eq!(rig.last_feedback().last_heartbeat, 3);
    assert_eq!(rig.last.as_ref().unwrap().command, Command::Stop);
}

#[test]
fn enable_holds_the_measured_position_and_disable_stops() {
    let mut rig = Rig::enabled();
    assert_eq!(rig.c.mode(), Mode::Tracking);
    assert_eq!(
        rig.send(&HostMessage::Enable),
        Some(ControllerMessage::Ack(Ack {
            of: HostMessageType::Enable
        }))
    );
    rig.run_until(20_000);
    assert_eq!(rig.command_q(), [0.1, -0.2]);
    assert!(rig.last_feedback().flags.contains(StatusFlags::STARVED));
    assert_eq!(
        rig.send(&HostMessage::Disable),
        Some(ControllerMessage::Ack(Ack {
            of: HostMessageType::Disable
        }))
    );
    assert_eq!(rig.c.mode(), Mode::Disabled);
    assert_eq!(rig.tick().command, Command::Stop);
}

#[test]
fn enable_before_any_measurement_is_not_ready() {
    let mut c = Controller::new(config(Capabilities::JOINT_SETPOINTS)).unwrap();
    c.handle(0, &HostMessage::Hello(Hello { session: 1 }));
    assert_eq!(
        nak_reason(c.handle(0, &HostMessage::Enable)),
        Some(NakReason::NotReady)
    );
}

#[test]
fn watchdog_holds_then_faults_and_the_fault_latches_until_hello_and_enable() {
    let mut rig = Rig::enabled();
    let t0 = rig.now;
    rig.send(&joint_setpoint(1, t0 + 20_000, &[0.11, -0.19]));
    rig.run_until(t0 + HOLD_AFTER_US as u64);
    assert_eq!(rig.c.mode(), Mode::Tracking);
    rig.run_until(t0 + HOLD_AFTER_US as u64 + 2 * TICK_US);
    assert_eq!(rig.c.mode(), Mode::Holding);
    let held = rig.command_q();
    rig.run_until(t0 + 150_000);
    assert_eq!(rig.command_q(), held, "holding does not move");
    assert!(rig
        .last_feedback()
        .flags
        .contains(StatusFlags::WATCHDOG_HOLD));
    assert!(rig.faults.is_empty());

    rig.run_until(t0 + FAULT_AFTER_US as u64 + 2 * TICK_US);
    assert_eq!(rig.c.mode(), Mode::Faulted);
    assert_eq!(rig.faults.len(), 1, "the fault is reported once");
    assert_eq!(rig.faults[0].code, FaultCode::WATCHDOG_TIMEOUT);
    assert!(rig.faults[0].detail > FAULT_AFTER_US);
    assert_eq!(rig.last.as_ref().unwrap().command, Command::Stop);
    rig.run_until(rig.now + 30_000);
    assert_eq!(rig.faults.len(), 1);
    assert_eq!(rig.last_feedback().mode, Mode::Faulted);
    assert_eq!(rig.last_feedback().fault, FaultCode::WATCHDOG_TIMEOUT);

    // Latched: heartbeats, setpoints, enable, hold and limits do not revive it.
    assert_eq!(rig.send(&heartbeat(9)), None);
    let t = rig.now;
    for msg in [
        joint_setpoint(2, t + 10_000, &[0.0, 0.0]),
        HostMessage::Enable,
        HostMessage::Hold,
        HostMessage::ConfigureLimits(hard_limits()),
    ] {
        assert_eq!(
            nak_reason(rig.send(&msg)),
            Some(NakReason::Faulted),
            "{msg:?}"
        );
    }
    assert!(matches!(
        rig.send(&HostMessage::Disable),
        Some(ControllerMessage::Ack(_))
    ));
    assert_eq!(rig.c.mode(), Mode::Faulted);
    rig.tick();
    assert_eq!(rig.last.as_ref().unwrap().command, Command::Stop);

    // A fresh handshake clears it; enable moves again.
    assert!(matches!(rig.hello(), Some(ControllerMessage::Hello(_))));
    assert_eq!(rig.c.mode(), Mode::Disabled);
    assert_eq!(rig.c.fault(), FaultCode::NONE);
    assert!(matches!(
        rig.send(&HostMessage::Enable),
        Some(ControllerMessage::Ack(_))
    ));
    let t = rig.now;
    // Sequence numbers restart with the session.
    assert_eq!(rig.send(&joint_setpoint(1, t + 10_000, &[0.1, -0.2])), None);
    rig.tick();
    assert_eq!(rig.c.mode(), Mode::Tracking);
}

#[test]
fn heartbeats_keep_the_watchdog_fed() {
    let mut rig = Rig::enabled();
    for k in 1..=50 {
        rig.run_until(rig.now + 40_000);
        assert_eq!(rig.send(&heartbeat(k)), None);
    }
    assert_eq!(rig.c.mode(), Mode::Tracking);
    assert!(rig.faults.is_empty());
    rig.run_until(rig.now + 20_000);
    assert_eq!(rig.last_feedback().last_heartbeat, 50);
}

#[test]
fn a_setpoint_ends_a_watchdog_hold() {
    let mut rig = Rig::enabled();
    rig.run_until(rig.now + 60_000);
    assert_eq!(rig.c.mode(), Mode::Holding);
    // A heartbeat restarts the count but does not end the hold.
    rig.send(&heartbeat(1));
    rig.tick();
    assert_eq!(rig.c.mode(), Mode::Holding);
    let t = rig.now;
    assert_eq!(
        rig.send(&joint_setpoint(1, t + 40_000, &[0.12, -0.2])),
        None
    );
    assert_eq!(rig.c.mode(), Mode::Tracking);
    rig.run_until(t + 45_000);
    assert!(close(rig.command_q()[0], 0.12));
    assert!(!rig
        .last_feedback()
        .flags
        .contains(StatusFlags::WATCHDOG_HOLD));
}

#[test]
fn host_hold_freezes_and_drops_the_buffer() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    rig.send(&joint_setpoint(1, t + 100_000, &[0.2, -0.2]));
    rig.send(&joint_setpoint(2, t + 150_000, &[0.3, -0.2]));
    rig.run_until(t + 50_000);
    assert_eq!(
        rig.send(&HostMessage::Hold),
        Some(ControllerMessage::Ack(Ack {
            of: HostMessageType::Hold
        }))
    );
    assert_eq!(rig.c.mode(), Mode::Holding);
    rig.tick();
    let held = rig.command_q();
    for _ in 0..20 {
        rig.send(&heartbeat(1));
        rig.run_until(rig.now + 10_000);
    }
    assert_eq!(rig.command_q(), held);
    assert!(rig.last_feedback().flags.contains(StatusFlags::HOST_HOLD));
    // The dropped setpoints stay dropped; seq 3 resumes from the held position.
    let t = rig.now;
    assert_eq!(
        rig.send(&joint_setpoint(3, t + 10_000, &[held[0], -0.1])),
        None
    );
    rig.tick();
    assert_eq!(rig.c.mode(), Mode::Tracking);
    assert!(close(rig.command_q()[0], held[0]));
}

#[test]
fn limits_can_only_be_tightened_while_disabled_and_reset_with_hello() {
    let mut rig = Rig::enabled();
    let mut tight = hard_limits();
    tight.joints[0].max = 0.15;
    assert_eq!(
        nak_reason(rig.send(&HostMessage::ConfigureLimits(tight.clone()))),
        Some(NakReason::NotDisabled)
    );
    rig.send(&HostMessage::Disable);
    // A refusal says what and where, in the nak's detail.
    let refusal = |reply: Option<ControllerMessage>| match reply {
        Some(ControllerMessage::Nak(Nak {
            of: 0x08,
            seq,
            reason: NakReason::InvalidLimits,
        })) => LimitsError::from_detail(seq),
        other => panic!("expected an InvalidLimits nak, got {other:?}"),
    };
    let mut loose = hard_limits();
    loose.max_linear_speed = 10.0;
    assert_eq!(
        refusal(rig.send(&HostMessage::ConfigureLimits(loose))),
        Some(LimitsError {
            problem: LimitsProblem::ExceedsHardLimits,
            field: LimitField::LinearSpeed
        })
    );
    let mut inconsistent = hard_limits();
    inconsistent.watchdog.hold_after_us = inconsistent.watchdog.fault_after_us;
    assert_eq!(
        refusal(rig.send(&HostMessage::ConfigureLimits(inconsistent))),
        Some(LimitsError {
            problem: LimitsProblem::Watchdog,
            field: LimitField::FaultAfter
        })
    );
    let mut wide = hard_limits();
    wide.joints[1].min -= 1.0;
    assert_eq!(
        refusal(rig.send(&HostMessage::ConfigureLimits(wide))),
        Some(LimitsError {
            problem: LimitsProblem::ExceedsHardLimits,
            field: LimitField::JointMin(1)
        })
    );
    assert_eq!(
        rig.send(&HostMessage::ConfigureLimits(tight.clone())),
        Some(ControllerMessage::Ack(Ack {
            of: HostMessageType::ConfigureLimits
        }))
    );
    assert_eq!(rig.c.limits(), &tight);
    // The host can read back both sets, in any mode of a session.
    let report = |rig: &mut Rig, which| rig.send(&HostMessage::GetLimits(which));
    assert_eq!(
        report(&mut rig, LimitsKind::InForce),
        Some(ControllerMessage::Limits(LimitsReport {
            which: LimitsKind::InForce,
            limits: tight.clone()
        }))
    );
    assert_eq!(
        report(&mut rig, LimitsKind::Hard),
        Some(ControllerMessage::Limits(LimitsReport {
            which: LimitsKind::Hard,
            limits: hard_limits()
        }))
    );
    rig.send(&HostMessage::Enable);
    let t = rig.now;
    rig.send(&joint_setpoint(1, t + 200_000, &[1.0, -0.2]));
    while rig.now < t + 300_000 {
        rig.run_until(rig.now + 40_000);
        rig.send(&heartbeat(1));
    }
    assert!(close(rig.command_q()[0], 0.15), "{:?}", rig.command_q());
    let flags = rig.last_feedback().flags;
    assert!(flags.contains(StatusFlags::HOST_LIMITS));

    rig.hello();
    assert_eq!(rig.c.limits(), &hard_limits());
    assert_eq!(
        rig.send(&HostMessage::GetLimits(LimitsKind::InForce)),
        Some(ControllerMessage::Limits(LimitsReport {
            which: LimitsKind::InForce,
            limits: hard_limits()
        }))
    );
    rig.run_until(rig.now + 20_000);
    assert!(!rig.last_feedback().flags.contains(StatusFlags::HOST_LIMITS));
}

#[test]
fn peers_decode_errors_get_naks_noise_gets_nothing() {
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    assert_eq!(
        rig.c.handle_decode_error(DecodeError::VersionMismatch {
            got: 2,
            msg_type: 0x05
        }),
        Some(ControllerMessage::Nak(Nak {
            of: 0x05,
            seq: 0,
            reason: NakReason::VersionMismatch
        }))
    );
    assert_eq!(
        nak_reason(
            rig.c
                .handle_decode_error(DecodeError::UnknownType { msg_type: 0x42 })
        ),
        Some(NakReason::UnknownType)
    );
    assert_eq!(
        nak_reason(
            rig.c
                .handle_decode_error(DecodeError::BadLength { msg_type: 0x06 })
        ),
        Some(NakReason::Malformed)
    );
    for noise in [
        DecodeError::Crc,
        DecodeError::Cobs,
        DecodeError::TooShort,
        DecodeError::TooLong,
    ] {
        assert_eq!(rig.c.handle_decode_error(noise), None);
    }
}

#[test]
fn invalid_measurements_fault() {
    let mut rig = Rig::enabled();
    let bad = Measured {
        joints: [JointState {
            position: f32::NAN,
            velocity: 0.0,
        }; 2]
            .into_iter()
            .collect(),
        gripper: 0.0,
        pose: None,
    };
    let out = rig.c.tick(rig.now, &bad);
    assert_eq!(out.command, Command::Stop);
    assert_eq!(
        out.fault.map(|f| f.code),
        Some(FaultCode::INVALID_MEASUREMENT)
    );
    let short = Measured {
        joints: heapless::Vec::new(),
        gripper: 0.0,
        pose: None,
    };
    let mut rig = Rig::enabled();
    assert_eq!(
        rig.c.tick(rig.now, &short).fault.map(|f| f.code),
        Some(FaultCode::INVALID_MEASUREMENT)
    );
}

#[test]
fn firmware_faults_latch_the_first_code() {
    let mut rig = Rig::enabled();
    rig.c.raise_fault(rig.now, FaultCode(0x8001), 3);
    rig.c.raise_fault(rig.now, FaultCode(0x8002), 4);
    let out = rig.tick().clone();
    assert_eq!(out.command, Command::Stop);
    assert_eq!(
        out.fault.map(|f| (f.code, f.detail)),
        Some((FaultCode(0x8001), 3))
    );
    assert_eq!(rig.c.fault(), FaultCode(0x8001));
    let msgs: Vec<_> = out.messages().collect();
    assert!(matches!(msgs[0], ControllerMessage::Fault(_)));
}

#[test]
fn a_clock_that_steps_back_does_not_panic_or_move() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    rig.send(&joint_setpoint(1, t + 100_000, &[0.5, -0.2]));
    rig.run_until(t + 50_000);
    let before = rig.command_q();
    rig.now -= 30_000;
    rig.tick();
    assert_eq!(rig.command_q(), before, "dt = 0 allows no motion");
}

/// Host and controller talking through encoded bytes, both decoders in the loop.
#[test]
fn end_to_end_over_the_wire() {
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    let mut ctrl_rx = Decoder::<HostMessage>::new();
    let mut host_rx = Decoder::<ControllerMessage>::new();
    let mut to_host = Vec::new();
    let mut exchange = |rig: &mut Rig, msg: &HostMessage, to_host: &mut Vec<u8>| {
        let mut wire = vec![0x00]; // leading delimiter flushes any partial garbage
        wire.extend_from_slice(&encode_frame(msg));
        for decoded in ctrl_rx.feed(&wire).collect::<Vec<_>>() {
            if let Some(reply) = rig.c.receive(rig.now, decoded) {
                to_host.extend_from_slice(&encode_frame(&reply));
            }
        }
    };
    exchange(
        &mut rig,
        &HostMessage::Hello(Hello { session: 5 }),
        &mut to_host,
    );
    exchange(&mut rig, &HostMessage::Enable, &mut to_host);
    let t = rig.now;
    exchange(
        &mut rig,
        &joint_setpoint(1, t + 30_000, &[0.13, -0.2]),
        &mut to_host,
    );
    exchange(
        &mut rig,
        &joint_setpoint(1, t + 40_000, &[0.13, -0.2]),
        &mut to_host,
    );
    for _ in 0..45 {
        let out = rig.tick().clone();
        for m in out.messages() {
            to_host.extend_from_slice(&encode_frame(&m));
        }
    }
    let got: Vec<_> = host_rx.feed(&to_host).collect::<Result<_, _>>().unwrap();
    assert!(matches!(
        got[0],
        ControllerMessage::Hello(ControllerHello { session: 5, .. })
    ));
    assert_eq!(
        got[1],
        ControllerMessage::Ack(Ack {
            of: HostMessageType::Enable
        })
    );
    assert_eq!(
        got[2],
        ControllerMessage::Nak(Nak {
            of: 0x06,
            seq: 1,
            reason: NakReason::Duplicate
        })
    );
    let ControllerMessage::State(last) = got.last().unwrap() else {
        panic!()
    };
    assert_eq!(last.last_setpoint_seq, 1);
    assert!(close(last.joints[0].position, 0.13));
}

#[test]
fn get_limits_needs_a_session() {
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    assert_eq!(
        nak_reason(rig.send(&HostMessage::GetLimits(LimitsKind::Hard))),
        Some(NakReason::NoSession)
    );
}

#[test]
fn feedback_keeps_its_schedule_when_ticks_jitter() {
    // Ticks every 1 ms but each one late by up to 0.9 ms: feedback (due every 10 ms) must
    // still come 100 times per second on average, not once per 10 ms *after* each late one.
    let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
    rig.hello();
    let mut jitter = 0x2545_F491u32;
    let start = rig.now;
    let mut t = start;
    while t < start + 1_000_000 {
        jitter ^= jitter << 13;
        jitter ^= jitter >> 17;
        jitter ^= jitter << 5;
        t += 1000;
        rig.now = t + u64::from(jitter % 900);
        rig.tick();
    }
    let n = rig.feedback.len();
    assert!((99..=101).contains(&n), "{n} feedbacks in 1 s");
    // A stall longer than a period restarts the schedule instead of sending a burst.
    let before = rig.feedback.len();
    rig.now += 55_000;
    rig.tick();
    rig.now += 1000;
    rig.tick();
    assert_eq!(
        rig.feedback.len(),
        before + 1,
        "one feedback after a stall, not six"
    );
}
