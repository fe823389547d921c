//! Faults on the serial line, each against an emulated controller over a pseudo-terminal:
//! corrupted bytes, dropped frames, delayed frames, the device unplugged and replugged, the
//! controller rebooting, a link that never comes back, and host limits. Every test checks that
//! no command outside the limits was ever applied and that the arm never moved while the
//! controller was not tracking; the figures print with `--nocapture`.
//!
//! Bounds on times are generous: the machine running these may be loaded.

mod serial_harness;

use std::{sync::Arc, time::Duration};

use mowam::{
    record::{read_back, RecordOptions, Recorder},
    robot::{
        emulator::{panda_hard_limits, EmulatorEvent, Faults},
        serial::{LinkRecorder, LinkStats},
        Arm, Command,
    },
    rt::RealClock,
};
use serial_harness::*;

const MS: Duration = Duration::from_millis(1);

/// The controller's watchdog hold time (panda_hard_limits).
const HOLD_AFTER: Duration = Duration::from_millis(100);

fn delta(a: &LinkStats, b: &LinkStats) -> (u64, u64, u64) {
    (
        b.frames_sent - a.frames_sent,
        b.frames_received - a.frames_received,
        b.rejected.total() - a.rejected.total(),
    )
}

/// Every loss was followed by a fresh handshake (a loaded machine may add spurious ones: each
/// must recover the same way).
fn assert_recovered(host: &LinkStats, emu: &mowam::robot::emulator::EmulatorReport) {
    assert_eq!(host.losses, host.reconnects, "{host}");
    assert!(
        emu.sessions > host.reconnects,
        "a hello per session: {host}"
    );
}

fn recorder(dir: &std::path::Path) -> (Recorder, LinkRecorder, std::path::PathBuf) {
    let path = dir.join("link.mcap");
    let rec = Recorder::create(&path, RecordOptions::default()).unwrap();
    let link = LinkRecorder {
        sender: rec.sender(),
        clock: Arc::new(RealClock::new()),
    };
    (rec, link, path)
}

/// Link event kinds recorded, in order.
fn link_events(path: &std::path::Path) -> Vec<String> {
    read_back(path)
        .unwrap()
        .into_iter()
        .filter(|(topic, _, _)| topic == "/mowam/link")
        .map(|(_, _, body)| body["kind"].as_str().unwrap_or("?").to_string())
        .collect()
}

#[test]
fn corrupted_bytes_are_rejected_never_applied_and_all_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let (rec, link_rec, mcap) = recorder(tmp.path());
    let low = Faults {
        corrupt_byte_rate: 0.001,
        ..Faults::NONE
    };
    let mut rig = rig(low, Some(link_rec), |_| {});
    let s0 = rig.arm.link().stats();
    let d1 = drive(&mut rig.arm, 1500 * MS, circle, |_| {});
    let s1 = rig.arm.link().stats();
    rig.emulator.set_faults(Faults {
        corrupt_byte_rate: 0.01,
        ..Faults::NONE
    });
    let d2 = drive(&mut rig.arm, 1500 * MS, circle, |_| {});
    let s2 = rig.arm.link().stats();
    let emu = rig.emulator.stop();
    // The link's final counts: taken once its thread, which counts and records every
    // rejected frame, has ended (dropping the arm joins it).
    let monitor = rig.arm.monitor();
    drop(rig.arm);
    let last = monitor.stats();
    let stats = rec.finish().unwrap();
    let (sent1, recv1, rej1) = delta(&s0, &s1);
    let (sent2, recv2, rej2) = delta(&s1, &s2);
    figures(
        "corrupt",
        &s2,
        &emu,
        &format!(
            "0.1 %/byte for 1.5 s: host received {recv1} intact, rejected {rej1} ({:.1} %), sent {sent1}; \
             1 %/byte for 1.5 s: received {recv2}, rejected {rej2} ({:.1} %), sent {sent2}; tracking {:.2} then {:.2}",
            100.0 * rej1 as f64 / (recv1 + rej1).max(1) as f64,
            100.0 * rej2 as f64 / (recv2 + rej2).max(1) as f64,
            d1.tracking(),
            d2.tracking(),
        ),
    );
    assert_safe(&emu);
    assert!(d1.error.is_none() && d2.error.is_none());
    assert!(
        rej2 > rej1 && rej2 > 10,
        "rejects grow with the rate: {rej1} then {rej2}"
    );
    assert!(
        emu.frames_rejected > 0,
        "the controller rejected damaged frames too"
    );
    assert!(emu.injected_out.bytes_corrupted > 0 && emu.injected_in.bytes_corrupted > 0);
    assert!(
        d2.tracking() > 0.3,
        "still tracking at 1 %/byte: {}",
        d2.tracking()
    );
    // Every rejected frame was recorded, and nothing recorded was dropped.
    assert_eq!(stats.dropped, 0);
    let events = link_events(&mcap);
    let rejected_events = events.iter().filter(|k| *k == "frame_rejected").count() as u64;
    assert_eq!(rejected_events, last.rejected.total(), "{stats:?}");
    assert!(events.iter().any(|k| k == "connected"), "{events:?}");
}

#[test]
fn dropped_frames_leave_gaps_but_no_fault() {
    let mut rig = rig(
        Faults {
            drop_frame_rate: 0.05,
            ..Faults::NONE
        },
        None,
        |_| {},
    );
    let d = drive(&mut rig.arm, 2000 * MS, circle, |_| {});
    // Every setpoint sent has reached the controller or been dropped on the way (none is
    // still in flight to count as lost), and a loss near the end has recovered.
    assert!(
        wait_until_delivered(&rig.emulator, &rig.arm),
        "frames stuck on the line"
    );
    assert!(wait_until_recovered(&rig.arm), "the link did not recover");
    let host = rig.arm.link().stats();
    let emu = rig.emulator.stop();
    figures(
        "drop",
        &host,
        &emu,
        &format!(
            "5 % of frames dropped each way; tracking {:.2}",
            d.tracking()
        ),
    );
    assert_safe(&emu);
    assert!(d.error.is_none());
    assert!(host.feedback_gaps > 0, "{host}");
    assert!(emu.injected_out.frames_dropped > 0 && emu.injected_in.frames_dropped > 0);
    assert!(
        emu.setpoints_received < host.setpoints_sent,
        "some setpoints were lost"
    );
    assert_eq!(host.controller_faults, 0, "{host}");
    assert_recovered(&host, &emu);
    assert!(d.tracking() > 0.5, "{}", d.tracking());
}

#[test]
fn delayed_frames_grow_the_lead_until_setpoints_arrive_in_time() {
    let mut rig = rig(
        Faults {
            delay: 40 * MS,
            ..Faults::NONE
        },
        None,
        |_| {},
    );
    let lead0 = rig.arm.lead();
    let d = drive(&mut rig.arm, 2500 * MS, circle, |_| {});
    let host = rig.arm.link().stats();
    let rt = rig.arm.link().round_trip();
    let lead = rig.arm.lead();
    let emu = rig.emulator.stop();
    figures(
        "delay",
        &host,
        &emu,
        &format!(
            "40 ms each way: lead {lead0:?} -> {lead:?}; setpoint→state p50 {:?} p99 {:?}; tracking {:.2}",
            rt.p50,
            rt.p99,
            d.tracking()
        ),
    );
    assert_safe(&emu);
    assert!(host.naks_late > 0, "the first setpoints were late: {host}");
    assert!(lead >= 60 * MS && lead > lead0, "{lead:?}");
    assert_recovered(&host, &emu);
    assert!(rt.p50 >= 80 * MS, "{rt:?}");
    assert!(
        d.tracking() > 0.3,
        "moving once the lead fits: {}",
        d.tracking()
    );
}

#[test]
fn unplug_and_replug_holds_the_arm_then_recovers_with_a_fresh_handshake() {
    let tmp = tempfile::tempdir().unwrap();
    let (rec, link_rec, mcap) = recorder(tmp.path());
    let mut rig = rig(Faults::NONE, Some(link_rec), |_| {});
    let mut unplugged = false;
    let emu = &rig.emulator;
    let d = drive(&mut rig.arm, 3000 * MS, circle, |t| {
        if !unplugged && t >= 800 * MS {
            emu.unplug(600 * MS);
            unplugged = true;
        }
    });
    // The last second ran after the replug: the arm tracks again.
    let tail = drive(&mut rig.arm, 600 * MS, circle, |_| {});
    let host = rig.arm.link().stats();
    let outage = rig.arm.monitor().last_outage();
    let emu = rig.emulator.stop();
    drop(rig.arm);
    let stats = rec.finish().unwrap();

    let t_unplug = emu
        .event_after(EmulatorEvent::Unplugged, Duration::ZERO)
        .unwrap();
    let t_replug = emu.event_after(EmulatorEvent::Replugged, t_unplug).unwrap();
    let t_hello = emu.event_after(EmulatorEvent::Hello, t_replug).unwrap();
    let to_hold = emu.time_to_stop_tracking(t_unplug).unwrap();
    figures(
        "unplug",
        &host,
        &emu,
        &format!(
            "unplugged 600 ms: controller held {:?} after the unplug (watchdog {HOLD_AFTER:?}); \
             host outage (loss detected -> new session) {outage:?}; replug -> new hello {:?}",
            to_hold,
            t_hello - t_replug
        ),
    );
    assert_safe(&emu);
    assert!(d.error.is_none() && tail.error.is_none(), "{:?}", d.error);
    assert!(to_hold <= HOLD_AFTER + 150 * MS, "held after {to_hold:?}");
    assert!(host.losses >= 1, "{host}");
    assert_recovered(&host, &emu);
    assert!(
        host.commands_dropped > 0,
        "commands were dropped while down: {host}"
    );
    assert!(
        tail.tracking() > 0.5,
        "tracking after the replug: {}",
        tail.tracking()
    );
    assert!(outage.is_some_and(|o| o < 2000 * MS), "{outage:?}");
    assert_eq!(stats.dropped, 0);
    let events = link_events(&mcap);
    for kind in ["connected", "lost", "reconnected"] {
        assert!(
            events.iter().any(|k| k == kind),
            "{kind} missing from {events:?}"
        );
    }
}

#[test]
fn a_controller_reboot_is_survived_with_a_fresh_hello() {
    let mut rig = rig(Faults::NONE, None, |_| {});
    let mut rebooted = false;
    let emu = &rig.emulator;
    let d = drive(&mut rig.arm, 2500 * MS, circle, |t| {
        if !rebooted && t >= 700 * MS {
            emu.reboot(300 * MS);
            rebooted = true;
        }
    });
    let tail = drive(&mut rig.arm, 600 * MS, circle, |_| {});
    let host = rig.arm.link().stats();
    let outage = rig.arm.monitor().last_outage();
    let emu = rig.emulator.stop();
    let t_reboot = emu
        .event_after(EmulatorEvent::RebootStarted, Duration::ZERO)
        .unwrap();
    let t_boot = emu.event_after(EmulatorEvent::Booted, t_reboot).unwrap();
    let t_hello = emu.event_after(EmulatorEvent::Hello, t_boot).unwrap();
    figures(
        "reboot",
        &host,
        &emu,
        &format!(
            "rebooted (down 300 ms): host outage {outage:?}; boot -> new hello {:?}",
            t_hello - t_boot
        ),
    );
    assert_safe(&emu);
    assert!(d.error.is_none() && tail.error.is_none(), "{:?}", d.error);
    assert!(host.losses >= 1, "{host}");
    assert_recovered(&host, &emu);
    assert!(
        tail.tracking() > 0.5,
        "tracking after the reboot: {}",
        tail.tracking()
    );
    // The new controller clock started at zero; setpoints stamped on the old one would all be
    // late or far ahead. Only a handful of late ones around the switch are allowed.
    assert!(host.naks_late <= 5, "{host}");
}

#[test]
fn a_link_that_never_returns_stops_with_a_clear_error() {
    let mut rig = rig(Faults::NONE, None, |c| {
        c.give_up_after = 800 * MS;
    });
    let mut unplugged = false;
    let emu = &rig.emulator;
    let d = drive(&mut rig.arm, 5000 * MS, circle, |t| {
        if !unplugged && t >= 500 * MS {
            emu.unplug(Duration::from_secs(30));
            unplugged = true;
        }
    });
    let host = rig.arm.link().stats();
    let emu = rig.emulator.stop();
    let (at, message) = d.error.expect("apply fails once the link is given up");
    let to_hold = emu
        .time_to_stop_tracking(
            emu.event_after(EmulatorEvent::Unplugged, Duration::ZERO)
                .unwrap(),
        )
        .unwrap();
    figures(
        "gone",
        &host,
        &emu,
        &format!("unplugged for good: held after {to_hold:?}; run stopped {:?} after the unplug: {message}", at - 500 * MS),
    );
    assert_safe(&emu);
    assert!(to_hold <= HOLD_AFTER + 150 * MS, "{to_hold:?}");
    assert!(
        message.contains("did not come back") && message.contains("mowam-arm"),
        "{message}"
    );
    assert!(at < 500 * MS + 3000 * MS, "stopped at {at:?}");
    assert!(host.losses >= 1, "{host}");
    // Once given up, further commands fail the same way.
    assert!(rig.arm.apply(&Command::Hold).is_err());
}

#[test]
fn host_limits_are_configured_and_every_applied_command_respects_them() {
    let mut limits = panda_hard_limits();
    limits.joints[0].min = -0.05;
    limits.joints[0].max = 0.05;
    let mut rig = rig(Faults::NONE, None, |c| c.limits = Some(limits));
    // Sideways, hard: the base joint would swing well past 0.05 rad.
    let sideways = |_| {
        let mut values = [0.0f32; 16];
        values[1] = 0.01;
        Command::Action { values, len: 7 }
    };
    let d = drive(&mut rig.arm, 1500 * MS, sideways, |_| {});
    // Where the arm ended: hold it, and once the controller holds, take in feedback measured
    // since (the arm's joints are those of the feedback its last apply took in).
    hold_and_settle(&mut rig);
    let q0 = rig.arm.joints()[0];
    let host = rig.arm.link().stats();
    let emu = rig.emulator.stop();
    figures(
        "limits",
        &host,
        &emu,
        &format!("joint 0 limited to ±0.05 rad: ended at {q0:.4} rad"),
    );
    assert_safe(&emu);
    assert!(d.error.is_none());
    assert!(
        emu.setpoints_outside_limits > 0,
        "the test asked for more than the limits"
    );
    assert!(q0.abs() <= 0.05 + 1e-4, "{q0}");
}
