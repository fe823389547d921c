//! The controller link fails safe, against an emulated controller over a pseudo-terminal: a
//! latched controller fault stops the run with the arm held (unless automatic recovery was
//! asked for, and then only that many times), and state feedback the host cannot use
//! (non-finite values, a wrong joint count) makes it command Hold and, if it persists, stop
//! feeding the watchdog and end the run. Waits are for events (a drive's error, a mode in the
//! emulator's report), with generous deadlines for a loaded machine.

mod serial_harness;

use std::time::{Duration, Instant};

use firmware_bridge::controller_to_host::{FaultCode, Mode};
use mowam::robot::{
    emulator::{Faults, FeedbackFault},
    serial::LinkStatus,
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
