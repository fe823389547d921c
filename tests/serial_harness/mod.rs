//! Shared by the serial tests: an emulated controller on a pseudo-terminal (behind a symlink,
//! so it can be unplugged and replugged) with a `SerialArm` connected to it, and a driver that
//! plays actions the way the pipeline's robot thread does.
#![allow(dead_code)]

#[path = "../common/mod.rs"]
mod common;

use std::{
    path::PathBuf,
    time::{Duration, Instant},
};

pub use common::wait_until;

use mowam::{
    robot::{
        emulator::{ControllerEmulator, EmulatorConfig, EmulatorPort, EmulatorReport, Faults},
        serial::{LinkRecorder, LinkStats, SerialArm, SerialConfig},
        Arm, Command,
    },
    sim::SimConfig,
};

/// Control rate the tests drive at.
pub const RATE_HZ: f64 = 50.0;

pub struct Rig {
    pub tmp: tempfile::TempDir,
    pub emulator: ControllerEmulator,
    pub arm: SerialArm,
    pub path: PathBuf,
}

/// A small, fast twin: one 16×16 view.
pub fn twin() -> SimConfig {
    SimConfig {
        views: vec!["agentview".into()],
        height: 16,
        width: 16,
        rate_hz: RATE_HZ,
        ..SimConfig::default()
    }
}

pub fn emulator(faults: Faults) -> (tempfile::TempDir, ControllerEmulator, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mowam-arm");
    let config = EmulatorConfig {
        faults,
        // 500 Hz keeps several emulators in parallel tests light on a 2-core machine.
        tick_hz: 500.0,
        feedback_period: Duration::from_millis(10),
        ..EmulatorConfig::default()
    };
    let emulator = ControllerEmulator::start(
        config,
        EmulatorPort::Pty {
            link: Some(path.clone()),
        },
    )
    .expect("emulator on a pty");
    (tmp, emulator, path)
}

/// Emulator with `faults`, and an arm connected to it with `tweak` applied to its settings.
pub fn rig(
    faults: Faults,
    recorder: Option<LinkRecorder>,
    tweak: impl FnOnce(&mut SerialConfig),
) -> Rig {
    let (tmp, emulator, path) = emulator(faults);
    let mut config = SerialConfig::new(&path);
    // Generous for a loaded 2-core machine.
    config.give_up_after = Duration::from_secs(3);
    tweak(&mut config);
    let arm = SerialArm::open(config, twin(), 1, recorder).expect("connect to the emulator");
    Rig {
        tmp,
        emulator,
        arm,
        path,
    }
}

/// What a drive did.
#[derive(Debug, Default)]
pub struct Drive {
    pub steps: u64,
    /// The first error `apply` returned (the drive stops there).
    pub error: Option<(Duration, String)>,
    /// TCP positions seen in the state, first and last.
    pub first_tcp: [f32; 3],
    pub last_tcp: [f32; 3],
    /// Length of the TCP's path as the state showed it (m).
    pub path: f32,
    pub largest_state_jump: f32,
}

/// The action at step `i`: a small circle in the horizontal plane, the gripper opening and
/// closing every second.
pub fn circle(i: u64) -> Command {
    let t = i as f32 / RATE_HZ as f32;
    let w = std::f32::consts::TAU * 0.5;
    let mut values = [0.0f32; 16];
    values[0] = CIRCLE_STEP * (w * t).cos();
    values[1] = CIRCLE_STEP * (w * t).sin();
    values[6] = if (t as u32).is_multiple_of(2) {
        -1.0
    } else {
        1.0
    };
    Command::Action { values, len: 7 }
}

/// Plays `action(i)` at [`RATE_HZ`] for `for_`, as the pipeline's robot thread would; calls
/// `at(elapsed)` before each step (to inject faults on cue).
pub fn drive(
    arm: &mut SerialArm,
    for_: Duration,
    mut action: impl FnMut(u64) -> Command,
    mut at: impl FnMut(Duration),
) -> Drive {
    let start = Instant::now();
    let period = Duration::from_secs_f64(1.0 / RATE_HZ);
    let mut d = Drive {
        first_tcp: arm.state().ee_position,
        ..Drive::default()
    };
    let mut last = arm.state().ee_position;
    while start.elapsed() < for_ {
        at(start.elapsed());
        if let Err(e) = arm.apply(&action(d.steps)) {
            d.error = Some((start.elapsed(), e.to_string()));
            break;
        }
        let s = arm.state();
        assert!(s.vector().iter().all(|v| v.is_finite()), "{s:?}");
        let jump = dist(&s.ee_position, &last);
        d.largest_state_jump = d.largest_state_jump.max(jump);
        d.path += jump;
        last = s.ee_position;
        d.steps += 1;
        let next = period * d.steps as u32;
        if let Some(wait) = next.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    d.last_tcp = last;
    d
}

/// Step of the circle's TCP, m.
pub const CIRCLE_STEP: f32 = 0.004;

impl Drive {
    /// The TCP path the state showed over the path the actions asked for (1: every action
    /// carried out in full). Meaningful for [`circle`] drives.
    pub fn tracking(&self) -> f32 {
        self.path / (self.steps.max(1) as f32 * CIRCLE_STEP)
    }
}

pub fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// The invariants every fault test checks on the controller's side.
pub fn assert_safe(r: &EmulatorReport) {
    assert!(r.commands_applied > 0, "nothing applied:\n{r}");
    assert_eq!(
        r.limit_violations, 0,
        "a command outside the limits was applied:\n{r}"
    );
    assert_eq!(
        r.max_step_while_not_tracking, 0.0,
        "the arm moved while the controller was not tracking:\n{r}"
    );
}

/// Prints figures for the note (visible with --nocapture).
pub fn figures(name: &str, host: &LinkStats, emu: &EmulatorReport, extra: &str) {
    println!(
        "[{name}] host: {}\n[{name}] controller: {}\n[{name}] {extra}",
        host.to_string().replace('\n', "; "),
        emu.to_string().replace('\n', "; ")
    );
}

/// How long the serial tests wait for an event before calling it missing: generous, for a
/// loaded machine (the events themselves take milliseconds).
pub const EVENT_TIMEOUT: Duration = Duration::from_secs(10);

/// Waits until every byte the host has written so far has reached the emulated controller
/// and the frames in them are counted in its report (dropped or delivered).
pub fn wait_until_delivered(emulator: &ControllerEmulator, arm: &SerialArm) -> bool {
    let written = arm.link().stats().bytes_sent;
    wait_until(EVENT_TIMEOUT, || {
        emulator.report().bytes_received >= written
    })
}

/// Waits until the host holds state feedback that the controller sent after this call. The
/// host counts a feedback just before it fills the latest-state slot, so two more than the
/// controller had written when called means the slot holds a later one; feedback lost on
/// the way only makes the wait longer (the host never counts more than was written). The
/// arm takes it in at its next `apply`.
pub fn wait_for_fresh_feedback(emulator: &ControllerEmulator, arm: &SerialArm) -> bool {
    let written = emulator.report().feedback_sent;
    wait_until(EVENT_TIMEOUT, || {
        arm.link().stats().feedback_received >= written + 2
    })
}

/// Waits until the link is up with every loss recovered (a loaded machine can make a
/// spurious loss near the end of a drive, whose reconnect is still under way).
pub fn wait_until_recovered(arm: &SerialArm) -> bool {
    wait_until(EVENT_TIMEOUT, || {
        let s = arm.link().stats();
        arm.link().status() == mowam::robot::serial::LinkStatus::Up && s.losses == s.reconnects
    })
}

/// The controller's mode now, as the emulator last noted it.
pub fn mode_now(emulator: &ControllerEmulator) -> firmware_bridge::controller_to_host::Mode {
    emulator.report().modes.last().map_or(
        firmware_bridge::controller_to_host::Mode::AwaitingHello,
        |(_, m)| *m,
    )
}

/// Holds the arm where it is and takes in the state measured once it is held: sends Hold,
/// waits until the controller holds and has sent feedback since, and applies another Hold so
/// the arm takes that feedback in. Panics (failing the test) if an event never comes.
pub fn hold_and_settle(rig: &mut Rig) {
    rig.arm.apply(&Command::Hold).unwrap();
    assert!(
        wait_until(EVENT_TIMEOUT, || mode_now(&rig.emulator)
            == firmware_bridge::controller_to_host::Mode::Holding),
        "the controller never held"
    );
    assert!(
        wait_for_fresh_feedback(&rig.emulator, &rig.arm),
        "no feedback since the hold"
    );
    rig.arm.apply(&Command::Hold).unwrap();
}
