//! The controller link fails safe, against an emulated controller over a pseudo-terminal: a
//! latched controller fault stops the run with the arm held (unless automatic recovery was
//! asked for, and then only that many times), and state feedback the host cannot use
//! (non-finite values, a wrong joint count) makes it command Hold and, if it persists, stop
//! feeding the watchdog and end the run. Waits are for events (a drive's error, a mode in the
//! emulator's report), with generous deadlines for a loaded machine.

mod serial_harness;

use std::time::{Duration, Instant};

use firmware_bridge::{
    controller_to_host::{FaultCode, Mode, StatusFlags},
    Limits,
};
use mowam::{
    pipeline::SafetyConfig,
    robot::{
        emulator::{
            panda_hard_limits, ControllerEmulator, EmulatorConfig, EmulatorPort, Faults,
            FeedbackFault,
        },
        serial::{host_limits, LinkStatus, SerialConfig, SerialLink},
    },
};
use serial_harness::*;

const MS: Duration = Duration::from_millis(1);

/// Polls `done` until it holds or `within` passes; whether it held.
fn eventually(within: Duration, mut done: impl FnMut() -> bool) -> bool {
    let until = Instant::now() + within;
    while Instant::now() < until {
        if done() {
            return true;
        }
        std::thread::sleep(5 * MS);
    }
    done()
}

#[test]
fn a_latched_fault_stops_the_run_with_the_arm_held_and_no_hello() {
    let mut rig = rig(Faults::NONE, None, |_| {});
    let emulator = &rig.emulator;
    let mut raised = false;
    let d = drive(&mut rig.arm, 10_000 * MS, circle, |t| {
        if !raised && t > 500 * MS {
            emulator.raise_fault(FaultCode(0x8001), 3);
            raised = true;
        }
    });
    let Some((_, why)) = d.error else {
        panic!(
            "the fault did not end the drive: {}\n{:?}",
            rig.arm.link().stats(),
            rig.emulator.report()
        );
    };
    assert!(
        why.contains("latched")
            && why.contains("firmware fault 0x8001")
            && why.contains("detail 3"),
        "{why}"
    );
    assert!(
        why.contains("recover_faults"),
        "says how to allow recovery: {why}"
    );
    assert_eq!(rig.arm.link().status(), LinkStatus::Failed);
    let stats = rig.arm.link().stats();
    assert!(
        stats.controller_faults >= 1 && stats.faults_recovered == 0,
        "{stats}"
    );
    let report = rig.emulator.stop();
    assert_eq!(report.sessions, 1, "no Hello cleared the latch: {report:?}");
    assert_eq!(
        report.modes.last().map(|(_, m)| *m),
        Some(Mode::Faulted),
        "the controller is still faulted"
    );
    assert_safe(&report);
}

#[test]
fn recover_faults_allows_exactly_that_many_fresh_hellos() {
    let mut rig = rig(Faults::NONE, None, |c| c.recover_faults = 1);
    let emulator = &rig.emulator;
    let link = rig.arm.link().monitor();
    let (mut first, mut second) = (false, false);
    let d = drive(&mut rig.arm, 15_000 * MS, circle, |t| {
        if !first && t > 500 * MS {
            emulator.raise_fault(FaultCode::INVALID_MEASUREMENT, 0);
            first = true;
        }
        // The second fault once the first was recovered from (a new session is up).
        if first && !second && link.stats().reconnects >= 1 && link.status() == LinkStatus::Up {
            emulator.raise_fault(FaultCode::INVALID_MEASUREMENT, 0);
            second = true;
        }
    });
    let (_, why) = d.error.expect("the second fault ends the drive");
    assert!(second, "the first fault was recovered from");
    assert!(
        why.contains("invalid measurement") && why.contains("used up"),
        "{why}"
    );
    let stats = rig.arm.link().stats();
    assert_eq!(stats.faults_recovered, 1, "{stats}");
    let report = rig.emulator.stop();
    assert_eq!(
        report.sessions, 2,
        "one Hello for the recovery, none after: {report:?}"
    );
    assert_safe(&report);
}

fn unusable_feedback(fault: FeedbackFault, counted: fn(&mowam::robot::serial::LinkStats) -> u64) {
    let mut rig = rig(Faults::NONE, None, |c| {
        c.bad_feedback_timeout = 300 * MS;
    });
    let emulator = &rig.emulator;
    let mut damaged = None;
    let d = drive(&mut rig.arm, 10_000 * MS, circle, |t| {
        if damaged.is_none() && t > 500 * MS {
            emulator.set_feedback_fault(fault);
            damaged = Some(Instant::now());
        }
    });
    let (_, why) = d.error.expect("unusable feedback ends the drive");
    assert!(
        why.contains("unusable") && why.contains("stopped feeding"),
        "{why}"
    );
    let stats = rig.arm.link().stats();
    assert!(counted(&stats) > 0, "{fault:?} counted: {stats}");
    assert!(stats.holds_sent >= 1, "the host commanded Hold: {stats}");
    // The host no longer feeds the watchdog: the controller's watchdog faults it.
    let emulator = &rig.emulator;
    assert!(
        eventually(Duration::from_secs(10), || emulator
            .report()
            .modes
            .iter()
            .any(|(_, m)| *m == Mode::Faulted)),
        "the watchdog took over: {:?}",
        emulator.report().modes
    );
    let report = rig.emulator.stop();
    assert!(
        report.modes.iter().any(|(_, m)| *m == Mode::Holding),
        "the arm was held: {:?}",
        report.modes
    );
    assert_eq!(report.sessions, 1);
    assert_safe(&report);
}

#[test]
fn non_finite_feedback_holds_then_stops_feeding_the_watchdog() {
    unusable_feedback(FeedbackFault::NonFinite, |s| s.feedback_non_finite);
}

#[test]
fn feedback_with_a_missing_joint_holds_then_stops_feeding_the_watchdog() {
    unusable_feedback(FeedbackFault::MissingJoint, |s| s.feedback_wrong_joints);
}

/// Unplugged (the device is gone) or silent (a controller that does not answer the
/// handshake): either way the run gives up `give_up_ms` after the loss was declared.
fn gives_up_on_time(silent: bool) {
    let give_up = Duration::from_secs(2);
    let mut rig = rig(Faults::NONE, None, |c| c.give_up_after = give_up);
    let emulator = &rig.emulator;
    let link = rig.arm.link().monitor();
    let mut unplugged = false;
    let mut lost_at: Option<Instant> = None;
    let d = drive(&mut rig.arm, 20_000 * MS, circle, |t| {
        if !unplugged && t > 500 * MS {
            if silent {
                emulator.reboot(Duration::from_secs(60));
            } else {
                emulator.unplug(Duration::from_secs(60));
            }
            unplugged = true;
        }
        if unplugged && lost_at.is_none() && link.status() != LinkStatus::Up {
            lost_at = Some(Instant::now());
        }
    });
    let failed_at = Instant::now();
    let (_, why) = d.error.expect("the link gives up");
    assert!(why.contains("did not come back"), "{why}");
    let waited = failed_at - lost_at.expect("the loss was seen");
    println!("gave up {waited:?} after the loss (give_up_ms {give_up:?})");
    // ±10 % of the documented time, counted from the loss being declared.
    assert!(
        waited >= give_up.mul_f64(0.9) && waited <= give_up.mul_f64(1.1),
        "gave up {waited:?} after the loss, documented {give_up:?}"
    );
}

#[test]
fn an_unplugged_link_gives_up_on_time() {
    gives_up_on_time(false);
}

#[test]
fn a_silent_controller_gives_up_on_time() {
    gives_up_on_time(true);
}

/// An emulator on a pty with these hard limits.
fn emulator_with(hard: Limits) -> (tempfile::TempDir, ControllerEmulator, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mowam-arm");
    let config = EmulatorConfig {
        tick_hz: 500.0,
        feedback_period: 10 * MS,
        hard_limits: hard,
        ..EmulatorConfig::default()
    };
    let port = EmulatorPort::Pty {
        link: Some(path.clone()),
    };
    let emulator = ControllerEmulator::start(config, port).expect("emulator on a pty");
    (tmp, emulator, path)
}

/// Waits for feedback of the link's current session; its flags.
fn session_flags(link: &mut SerialLink) -> Option<StatusFlags> {
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        let session = link.session();
        if let Some(fb) = link.latest().filter(|f| f.session == session) {
            if fb.state.mode == Mode::Tracking || fb.state.mode == Mode::Holding {
                return Some(fb.state.flags);
            }
        }
        std::thread::sleep(5 * MS);
    }
    None
}

#[test]
fn the_configured_limits_are_sent_at_every_handshake_within_the_hard_limits() {
    let mut hard = panda_hard_limits();
    hard.joints[0].max_velocity = 1.0; // the firmware is stricter than the host's model
    let (_tmp, emulator, path) = emulator_with(hard.clone());
    let mut config = SerialConfig::new(&path);
    config.give_up_after = Duration::from_secs(5);
    let mut wanted = host_limits(&SafetyConfig::default(), 10.0);
    wanted.joints[1].max = 1.0; // the host is stricter than the firmware
    config.limits = Some(wanted.clone());
    let mut link = SerialLink::open(config, None).expect("connect");

    let learned = link.limits().expect("limits learned at the handshake");
    assert_eq!(learned.hard, hard, "GetLimits reported the hard limits");
    let sent = &learned.in_force;
    assert_eq!(
        sent.joints[0].max_velocity, 1.0,
        "the hard limit where stricter"
    );
    assert_eq!(sent.joints[1].max, 1.0, "the host's limit where stricter");
    assert_eq!(sent.workspace.min, SafetyConfig::default().workspace_min);
    assert_eq!(
        sent.watchdog, hard.watchdog,
        "the firmware's watchdog times"
    );
    sent.validate_within(&hard).unwrap();
    let flags = session_flags(&mut link).expect("enabled feedback");
    assert!(flags.contains(StatusFlags::HOST_LIMITS), "{flags:?}");

    // A new session (the controller rebooted: its limits are the hard ones again) gets them
    // again before it is enabled.
    let first = link.session();
    emulator.reboot(50 * MS);
    assert!(
        eventually(Duration::from_secs(10), || link.session() != first
            && link.status() == LinkStatus::Up),
        "reconnected: {}",
        link.stats()
    );
    let flags = session_flags(&mut link).expect("enabled feedback after the reconnect");
    assert!(
        flags.contains(StatusFlags::HOST_LIMITS),
        "limits sent again: {flags:?}"
    );
    drop(link);
    let report = emulator.stop();
    assert!(report.sessions >= 2, "{report:?}");
}

#[test]
fn limits_that_leave_nothing_to_move_in_stop_before_enable() {
    let (_tmp, emulator, path) = emulator_with(panda_hard_limits());
    let mut config = SerialConfig::new(&path);
    let mut wanted = host_limits(&SafetyConfig::default(), 10.0);
    // Joint 2 wanted entirely above the firmware's range.
    wanted.joints[2].min = 3.0;
    wanted.joints[2].max = 3.5;
    config.limits = Some(wanted);
    let e = SerialLink::open(config, None).err().expect("refused");
    let text = e.to_string();
    assert!(e.is_robot_side(), "{e:?}");
    assert!(
        text.contains("joint 2 max") && text.contains("empty range"),
        "names the field: {text}"
    );
    let report = emulator.stop();
    assert!(
        report.modes.iter().all(|(_, m)| *m != Mode::Tracking),
        "never enabled: {:?}",
        report.modes
    );
}

/// A controller of another protocol version answers every frame with its own Nak: the host
/// names both versions at once instead of waiting out its give-up time.
#[test]
fn a_controller_of_another_protocol_version_is_named_at_once() {
    use serialport::SerialPort;
    use std::io::{Read, Write};
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty");
    let slave_path = slave.name().expect("pty name");
    let payload = [1u8, 0x85, 0x01, 0, 0, 0, 0, 16]; // a version-1 Nak VersionMismatch
    let mut frame = [0u8; 64];
    let n = firmware_bridge::frame::frame_payload(&payload, &mut frame).unwrap();
    let frame = frame[..n].to_vec();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop_peer = stop.clone();
    master.set_timeout(20 * MS).unwrap();
    let peer = std::thread::spawn(move || {
        let mut buf = [0u8; 256];
        while !stop_peer.load(std::sync::atomic::Ordering::Relaxed) {
            if let Ok(n) = master.read(&mut buf) {
                for _ in buf[..n].iter().filter(|&&b| b == 0) {
                    let _ = master.write_all(&frame);
                }
            }
        }
    });
    let mut config = SerialConfig::new(&slave_path);
    config.give_up_after = Duration::from_secs(30);
    let started = Instant::now();
    let e = SerialLink::open(config, None).err().expect("refused");
    let took = started.elapsed();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    peer.join().unwrap();
    drop(slave);
    let text = e.to_string();
    assert!(
        text.contains("protocol version 1") && text.contains("version 2"),
        "{text}"
    );
    assert!(e.is_robot_side());
    assert!(
        took < Duration::from_secs(10),
        "at once, not at give-up: {took:?}"
    );
}

/// The host's own Disable at the end of a run ends the session it opened; the controller's
/// answer (feedback saying Disabled, arriving while the link thread is still reading) must
/// never count as a lost link. Feedback every millisecond makes that answer as quick as it
/// gets; every one of many closes must be clean and must reach the controller.
#[test]
fn the_hosts_own_disable_at_shutdown_is_never_a_lost_link() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mowam-arm");
    let config = EmulatorConfig {
        tick_hz: 1000.0,
        feedback_period: MS,
        ..EmulatorConfig::default()
    };
    let port = EmulatorPort::Pty {
        link: Some(path.clone()),
    };
    let emulator = ControllerEmulator::start(config, port).expect("emulator on a pty");
    for cycle in 1..=25u32 {
        let mut config = SerialConfig::new(&path);
        config.give_up_after = Duration::from_secs(5);
        let mut link = SerialLink::open(config, None).expect("connect");
        assert!(session_flags(&mut link).is_some(), "cycle {cycle}: enabled");
        let stats = link.close();
        assert_eq!(stats.losses, 0, "cycle {cycle}: {stats}");
        assert_eq!(stats.reconnects, 0, "cycle {cycle}: {stats}");
        assert!(
            eventually(Duration::from_secs(5), || emulator
                .report()
                .modes
                .last()
                .is_some_and(|(_, m)| *m == Mode::Disabled)),
            "cycle {cycle}: the Disable reached the controller: {:?}",
            emulator.report().modes.last()
        );
    }
    let report = emulator.stop();
    assert_eq!(report.sessions, 25, "one Hello per run, none after a close");
    assert_safe(&report);
}

/// Faulted feedback can come before the Fault message, or alone (the message lost on the
/// line): from the first sign of a fault the host sends nothing more — no setpoint, no Hold,
/// no heartbeat — and still stops the run naming the code.
#[test]
fn the_first_sign_of_a_fault_stops_every_frame_even_without_the_fault_message() {
    let mut rig = rig(Faults::NONE, None, |_| {});
    rig.emulator
        .set_feedback_fault(FeedbackFault::FaultMessageLost);
    let emulator = &rig.emulator;
    let mut raised = false;
    let mut at_fault: Option<u64> = None;
    let d = drive(&mut rig.arm, 10_000 * MS, circle, |t| {
        if !raised && t > 500 * MS {
            emulator.raise_fault(FaultCode(0x8001), 0);
            raised = true;
        }
        if raised && at_fault.is_none() {
            let r = emulator.report();
            if r.modes.last().is_some_and(|(_, m)| *m == Mode::Faulted) {
                at_fault = Some(r.frames_received);
            }
        }
    });
    let (_, why) = d.error.expect("the fault ends the drive");
    assert!(why.contains("0x8001"), "{why}");
    let host = rig.arm.link().stats();
    assert!(
        eventually(Duration::from_secs(10), || rig
            .emulator
            .report()
            .bytes_received
            >= host.bytes_sent),
        "every byte the host wrote arrived"
    );
    let report = rig.emulator.stop();
    let at_fault = at_fault.expect("the emulator faulted during the drive");
    let after = report.frames_received - at_fault;
    // Frames already on their way when the controller faulted, and those sent before the
    // host read the first faulted feedback (one feedback period, 10 ms): a few at most, not
    // the setpoints and heartbeats of a whole link timeout.
    assert!(
        after <= 4,
        "{after} frames reached the faulted controller: {host}"
    );
    assert_eq!(report.sessions, 1, "no Hello: {report:?}");
}
