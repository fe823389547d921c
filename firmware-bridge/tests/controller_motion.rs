//! The controller state machine: setpoint ordering, interpolation, clamping and rate
//! limiting, in joint and Cartesian space. All deterministic.

mod common;

use common::*;
use firmware_bridge::controller::SETPOINT_CAPACITY;
use firmware_bridge::controller_to_host::{Capabilities, Mode, NakReason, StatusFlags};
use firmware_bridge::host_to_controller::Setpoint;
use firmware_bridge::{Command, HostMessage, Pose, Target};

/// Linear interpolation of the expected trajectory, for comparison.
fn expect(t: u64, (t0, a): (u64, f32), (t1, b): (u64, f32)) -> f32 {
    let s = ((t.saturating_sub(t0)) as f32 / (t1 - t0) as f32).clamp(0.0, 1.0);
    a + (b - a) * s
}

#[test]
fn follows_linear_interpolation_between_bracketing_setpoints_then_holds_the_last() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    assert_eq!(
        rig.send(&joint_setpoint(1, t + 100_000, &[0.15, -0.25])),
        None
    );
    assert_eq!(
        rig.send(&joint_setpoint(2, t + 200_000, &[0.10, -0.20])),
        None
    );
    assert_eq!(
        rig.send(&joint_setpoint(3, t + 250_000, &[0.12, -0.20])),
        None
    );
    while rig.now < t + 300_000 {
        let tick_time = rig.now;
        rig.tick();
        let [q0, q1] = rig.command_q();
        let (e0, e1) = if tick_time <= t + 100_000 {
            (
                expect(tick_time, (t, 0.1), (t + 100_000, 0.15)),
                expect(tick_time, (t, -0.2), (t + 100_000, -0.25)),
            )
        } else if tick_time <= t + 200_000 {
            (
                expect(tick_time, (t + 100_000, 0.15), (t + 200_000, 0.10)),
                expect(tick_time, (t + 100_000, -0.25), (t + 200_000, -0.20)),
            )
        } else {
            (
                expect(tick_time, (t + 200_000, 0.10), (t + 250_000, 0.12)),
                -0.20,
            )
        };
        assert!(
            close(q0, e0) && close(q1, e1),
            "t={tick_time}: {q0},{q1} vs {e0},{e1}"
        );
        // Keep the watchdog fed.
        if tick_time.is_multiple_of(40_000) {
            rig.send(&heartbeat(1));
        }
    }
    assert_eq!(rig.c.mode(), Mode::Tracking);
    let fb = rig.last_feedback();
    assert!(fb.flags.contains(StatusFlags::STARVED));
    assert!(!fb.flags.contains(StatusFlags::RATE_LIMITED));
    assert_eq!(fb.last_setpoint_seq, 3);
}

#[test]
fn the_gripper_is_interpolated_and_clamped() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    let sp = HostMessage::Setpoint(Setpoint {
        seq: 1,
        target_time_us: t + 40_000,
        target: Target::Joint(q(&[0.1, -0.2])),
        gripper: 0.5, // above the 0.1 maximum
    });
    assert_eq!(rig.send(&sp), None);
    rig.run_fed_until(t + 600_000); // 0.08 at 0.2/s: rate limited, 400 ms
    let Command::Joint { gripper, .. } = rig.last.as_ref().unwrap().command else {
        panic!()
    };
    assert!(close(gripper, 0.1), "{gripper}");
    assert!(rig
        .feedback
        .iter()
        .any(|f| f.flags.contains(StatusFlags::SETPOINT_CLAMPED)));
}

#[test]
fn setpoints_outside_the_limits_are_clamped_never_applied() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    rig.send(&joint_setpoint(1, t + 20_000, &[5.0, -9.0]));
    let mut max_seen = f32::MIN;
    while rig.now < t + 4_500_000 {
        rig.tick();
        let [a, b] = rig.command_q();
        max_seen = max_seen.max(a);
        assert!((-2.0..=2.0).contains(&a) && (-2.0..=2.0).contains(&b));
        if rig.now.is_multiple_of(40_000) {
            rig.send(&heartbeat(1));
        }
    }
    assert!(close(max_seen, 2.0));
    assert_eq!(rig.command_q(), [2.0, -2.0]);
    let flags: Vec<_> = rig.feedback.iter().map(|f| f.flags).collect();
    assert!(flags[0].contains(StatusFlags::SETPOINT_CLAMPED));
    assert!(
        !flags
            .last()
            .unwrap()
            .contains(StatusFlags::SETPOINT_CLAMPED),
        "sticky flags clear once reported"
    );
}

#[test]
fn each_tick_moves_at_most_max_velocity_times_dt() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    rig.send(&joint_setpoint(1, t + 10_000, &[1.1, -0.2])); // 1 rad in 10 ms: 100 rad/s
    let mut prev = rig.joints;
    for _ in 0..30 {
        rig.tick();
        let now = rig.command_q();
        assert!((now[0] - prev[0]).abs() <= 1.0 * 0.001 + 1e-6);
        prev = now;
    }
    // The first tick is at the anchor time (no motion yet), then 29 full steps.
    assert!(close(prev[0], 0.1 + 0.029), "{prev:?}");
    assert!(rig
        .feedback
        .iter()
        .any(|f| f.flags.contains(StatusFlags::RATE_LIMITED)));
}

#[test]
fn duplicates_and_out_of_order_setpoints_are_refused_with_reasons() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    assert_eq!(rig.send(&joint_setpoint(5, t + 10_000, &[0.1, -0.2])), None);
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(5, t + 20_000, &[0.1, -0.2]))),
        Some(NakReason::Duplicate)
    );
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(4, t + 30_000, &[0.1, -0.2]))),
        Some(NakReason::OutOfOrder)
    );
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(0, t + 30_000, &[0.1, -0.2]))),
        Some(NakReason::OutOfOrder)
    );
    // Gaps are fine (a lost setpoint is not an error).
    assert_eq!(rig.send(&joint_setpoint(9, t + 30_000, &[0.1, -0.2])), None);
    rig.run_until(t + 15_000);
    assert_eq!(rig.last_feedback().last_setpoint_seq, 9);
}

#[test]
fn setpoint_timing_is_checked() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(1, t, &[0.1, -0.2]))),
        Some(NakReason::Late)
    );
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(1, t - 500, &[0.1, -0.2]))),
        Some(NakReason::Late)
    );
    // A refused setpoint may be resent with the same seq.
    assert_eq!(rig.send(&joint_setpoint(1, t + 20_000, &[0.1, -0.2])), None);
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(2, t + 20_000, &[0.1, -0.2]))),
        Some(NakReason::TimeNotIncreasing)
    );
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(2, t + 10_000, &[0.1, -0.2]))),
        Some(NakReason::TimeNotIncreasing)
    );
}

#[test]
fn the_buffer_holds_its_capacity_and_refuses_more() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    for i in 0..SETPOINT_CAPACITY as u32 {
        let sp = joint_setpoint(i + 1, t + 10_000 * u64::from(i + 1), &[0.1, -0.2]);
        assert_eq!(rig.send(&sp), None, "setpoint {i}");
    }
    let extra = joint_setpoint(100, t + 10_000_000, &[0.1, -0.2]);
    assert_eq!(nak_reason(rig.send(&extra)), Some(NakReason::BufferFull));
    // Once the first ones have passed, there is room again.
    rig.run_until(t + 25_000);
    assert_eq!(rig.send(&extra), None);
}

#[test]
fn malformed_targets_are_refused() {
    let mut rig = Rig::enabled();
    let t = rig.now;
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(1, t + 10_000, &[0.1]))),
        Some(NakReason::JointCountMismatch)
    );
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(1, t + 10_000, &[0.1, f32::NAN]))),
        Some(NakReason::InvalidValue)
    );
    let inf_gripper = HostMessage::Setpoint(Setpoint {
        seq: 1,
        target_time_us: t + 10_000,
        target: Target::Joint(q(&[0.1, 0.1])),
        gripper: f32::INFINITY,
    });
    assert_eq!(
        nak_reason(rig.send(&inf_gripper)),
        Some(NakReason::InvalidValue)
    );
    assert_eq!(
        nak_reason(rig.send(&cartesian_setpoint(1, t + 10_000, Pose::IDENTITY))),
        Some(NakReason::Unsupported)
    );
}

fn cartesian_rig() -> Rig {
    let caps = Capabilities::JOINT_SETPOINTS.union(Capabilities::CARTESIAN_SETPOINTS);
    let mut rig = Rig::new(caps);
    rig.hello();
    rig.send(&HostMessage::Enable);
    rig
}

fn command_pose(rig: &Rig) -> Pose {
    match rig.last.as_ref().unwrap().command {
        Command::Cartesian { pose, .. } => pose,
        ref other => panic!("expected a Cartesian command, got {other:?}"),
    }
}

#[test]
fn cartesian_setpoints_interpolate_position_and_orientation() {
    let mut rig = cartesian_rig();
    let t = rig.now;
    // 90° about z in 200 ms (7.85 rad/s would exceed the limit: use 0.1 rad → 0.5 rad/s).
    let half = 0.05f32; // half-angle of 0.1 rad
    let target = Pose {
        position: [0.15, 0.0, 0.5], // 5 cm in 200 ms: 0.25 m/s, under 0.5 m/s
        orientation: [half.cos(), 0.0, 0.0, half.sin()],
    };
    assert_eq!(rig.send(&cartesian_setpoint(1, t + 200_000, target)), None);
    rig.run_fed_until(t + 100_001);
    let p = command_pose(&rig);
    assert!(close(p.position[0], 0.125), "{p:?}");
    let angle = 2.0 * p.orientation[0].clamp(-1.0, 1.0).acos();
    assert!(close(angle, 0.05), "angle {angle}");
    rig.run_fed_until(t + 250_000);
    let p = command_pose(&rig);
    assert!(close(p.position[0], 0.15) && close(p.orientation[3], half.sin()));
    // The space is fixed until the next enable.
    let t = rig.now;
    assert_eq!(
        nak_reason(rig.send(&joint_setpoint(2, t + 10_000, &[0.0, 0.0]))),
        Some(NakReason::SpaceMismatch)
    );
    rig.send(&HostMessage::Disable);
    rig.send(&HostMessage::Enable);
    assert_eq!(rig.send(&joint_setpoint(2, t + 10_000, &[0.1, -0.2])), None);
}

#[test]
fn cartesian_motion_is_clamped_to_the_workspace_and_rate_limited() {
    let mut rig = cartesian_rig();
    let t = rig.now;
    let far = Pose {
        position: [3.0, 0.0, 0.5],         // outside the ±0.5 m box
        orientation: [0.0, 0.0, 0.0, 2.0], // 180° about z, not normalised
    };
    assert_eq!(rig.send(&cartesian_setpoint(1, t + 2_000, far)), None);
    rig.tick();
    let mut prev = command_pose(&rig);
    for _ in 0..40 {
        rig.tick();
        let p = command_pose(&rig);
        let dx = p.position[0] - prev.position[0];
        assert!(dx <= 0.5 * 0.001 + 1e-6, "linear step {dx}");
        let dot: f32 = (0..4).map(|i| p.orientation[i] * prev.orientation[i]).sum();
        let step = 2.0 * dot.abs().min(1.0).acos();
        assert!(step <= 1.0 * 0.001 + 1e-3, "angular step {step}");
        prev = p;
    }
    let fb = rig.last_feedback();
    assert!(fb.flags.contains(StatusFlags::RATE_LIMITED));
    assert!(rig
        .feedback
        .iter()
        .any(|f| f.flags.contains(StatusFlags::SETPOINT_CLAMPED)));
    // Converges onto the box face, never beyond.
    for k in 0..2000 {
        rig.tick();
        if k % 40 == 0 {
            rig.send(&heartbeat(1));
        }
        assert!(command_pose(&rig).position[0] <= 0.5);
    }
    assert!(close(command_pose(&rig).position[0], 0.5));
}

#[test]
fn a_zero_quaternion_is_invalid_and_a_missing_pose_is_not_ready() {
    let mut rig = cartesian_rig();
    let t = rig.now;
    let bad = Pose {
        position: [0.0; 3],
        orientation: [0.0; 4],
    };
    assert_eq!(
        nak_reason(rig.send(&cartesian_setpoint(1, t + 10_000, bad))),
        Some(NakReason::InvalidValue)
    );
    rig.pose = None;
    rig.tick();
    assert_eq!(
        nak_reason(rig.send(&cartesian_setpoint(1, t + 10_000, Pose::IDENTITY))),
        Some(NakReason::NotReady)
    );
}
