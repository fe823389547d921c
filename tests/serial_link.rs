//! The serial link on a clean line: handshake, tracking, counters, round trips, and clear
//! errors when there is no controller to talk to.

mod serial_harness;

use std::time::{Duration, Instant};

use mowam::robot::{
    emulator::Faults,
    serial::{LinkStatus, SerialArm, SerialConfig, SerialError},
    Arm, Command,
};
use serial_harness::*;

#[test]
fn a_clean_link_tracks_actions_and_counts_every_frame() {
    let mut rig = rig(Faults::NONE, None, |_| {});
    assert_eq!(rig.arm.link().status(), LinkStatus::Up);
    let hello = rig.arm.link().controller().expect("hello");
    assert_eq!(hello.joint_count, 7);
    let d = drive(&mut rig.arm, Duration::from_millis(1500), circle, |_| {});
    assert!(d.error.is_none(), "{:?}", d.error);
    let tracking = d.tracking();
    // Every frame the host sent has landed before the two sides' counts are compared.
    assert!(
        wait_until_delivered(&rig.emulator, &rig.arm),
        "frames stuck on the line"
    );
    let host = rig.arm.link().stats();
    let rt = rig.arm.link().round_trip();
    // The arm's state is the emulated arm's joints through the sim's kinematics.
    let q_host = rig.arm.joints();
    let emu = rig.emulator.stop();
    figures(
        "clean",
        &host,
        &emu,
        &format!(
            "tracking {:.2} (state path / commanded path); setpoint→state p50 {:?} p99 {:?} over {} round trips",
            tracking, rt.p50, rt.p99, rt.count
        ),
    );
    assert_safe(&emu);
    // Nothing on a clean line is damaged or refused but for lateness; a loaded machine can
    // make a few setpoints late (the lead then grows) or, starving the threads, even stall
    // the link into a loss, which must then recover.
    assert_eq!(
        host.rejected.total() + host.send_errors + host.controller_faults,
        0,
        "{host}"
    );
    assert_eq!(host.naks, host.naks_late, "{host}");
    assert!(host.naks_late <= 5, "{host}");
    assert_eq!(host.losses, host.reconnects, "{host}");
    assert!(host.setpoints_sent >= d.steps * 9 / 10, "{host}");
    assert_eq!(
        emu.setpoints_received, host.setpoints_sent,
        "every setpoint arrived"
    );
    assert_eq!(emu.frames_rejected, 0);
    assert!(emu.sessions > host.reconnects, "{host}");
    assert!(host.feedback_received > 50, "{host}");
    assert!(
        tracking > 0.8,
        "every action carried out: tracking {tracking}"
    );
    assert!(
        rt.count > 10 && rt.p50 < Duration::from_millis(100),
        "{rt:?}"
    );
    assert!(q_host.iter().all(|q| q.is_finite()));
}

#[test]
fn hold_is_sent_as_hold_and_stops_motion() {
    let mut rig = rig(Faults::NONE, None, |_| {});
    drive(&mut rig.arm, Duration::from_millis(400), circle, |_| {});
    let before = rig.arm.link().stats().holds_sent;
    let d = drive(
        &mut rig.arm,
        Duration::from_millis(400),
        |_| Command::Hold,
        |_| {},
    );
    let s = rig.arm.link().stats();
    assert!(s.holds_sent - before >= d.steps * 9 / 10, "{s}");
    // Holding: once the holds are in, the state no longer moves. The controller holds, and
    // the arm takes in feedback measured since.
    hold_and_settle(&mut rig);
    let a = rig.arm.state().ee_position;
    drive(
        &mut rig.arm,
        Duration::from_millis(300),
        |_| Command::Hold,
        |_| {},
    );
    let b = rig.arm.state().ee_position;
    assert!(dist(&a, &b) < 1e-6, "{a:?} -> {b:?}");
    assert_safe(&rig.emulator.stop());
}

#[test]
fn a_missing_device_is_a_clear_error_after_give_up() {
    let tmp = tempfile::tempdir().unwrap();
    let mut c = SerialConfig::new(tmp.path().join("ttyNOPE"));
    c.give_up_after = Duration::from_millis(300);
    let t = Instant::now();
    let e = SerialArm::open(c, twin(), 0, None)
        .err()
        .expect("no device");
    let text = e.to_string();
    assert!(matches!(e, SerialError::NotConnected { .. }), "{e:?}");
    assert!(
        text.contains("ttyNOPE") && text.contains("cannot open"),
        "{text}"
    );
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
}

#[test]
fn a_silent_device_fails_the_handshake_clearly() {
    // A pty nobody answers on: bytes go in, nothing comes back.
    let (_master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let mut c = SerialConfig::new(&path);
    c.give_up_after = Duration::from_millis(900);
    let e = SerialArm::open(c, twin(), 0, None)
        .err()
        .expect("no controller");
    let text = e.to_string();
    assert!(text.contains("no answer to Hello"), "{text}");
}

#[test]
fn a_controller_with_the_wrong_joint_count_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let link = tmp.path().join("arm");
    let mut config = mowam::robot::emulator::EmulatorConfig::default();
    config.hard_limits.joints.pop();
    // The emulator drives the 7-joint sim, so it refuses a 6-joint controller itself.
    let e = mowam::robot::emulator::ControllerEmulator::start(
        config,
        mowam::robot::emulator::EmulatorPort::Pty { link: Some(link) },
    )
    .err()
    .expect("refused");
    assert!(e.to_string().contains("7 joints"), "{e}");
}

#[test]
fn garbage_from_the_device_is_rejected_and_never_fatal() {
    use std::io::Write;
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let (stop, stopped) = std::sync::mpsc::channel::<()>();
    // Deterministic noise, with delimiters now and then so the decoder keeps resynchronising:
    // 64 bytes every 2 ms (about 32 kB/s, a fast line's worth) until told to stop. The pause
    // is the noise's pace, and a wait for the stop: nothing waits on it.
    let noise = std::thread::spawn(move || {
        let mut x: u32 = 0x2545_F491;
        while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
            stopped.recv_timeout(Duration::from_millis(2))
        {
            let chunk: Vec<u8> = (0..64)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    x as u8
                })
                .collect();
            let _ = master.write_all(&chunk);
        }
    });
    let mut c = SerialConfig::new(&path);
    c.give_up_after = Duration::from_millis(900);
    let e = SerialArm::open(c, twin(), 0, None)
        .err()
        .expect("noise is no controller");
    drop(stop);
    noise.join().unwrap();
    assert!(e.to_string().contains("no answer to Hello"), "{e}");
}
