//! Property tests of the controller state machine's safety invariants under arbitrary
//! message sequences and tick timing:
//!
//! - it never panics;
//! - no tick moves a joint (or the gripper) by more than its speed limit times the tick's
//!   `dt`, and no tick takes a joint farther from its allowed range;
//! - nothing moves unless a session is open and enabled, and a watchdog fault stops all
//!   motion until a hello and an enable.

mod common;

use common::*;
use firmware_bridge::controller_to_host::{Capabilities, Mode};
use firmware_bridge::host_to_controller::{Hello, Setpoint};
use firmware_bridge::limits::AxisLimit;
use firmware_bridge::{Command, HostMessage, Pose, Target};
use proptest::prelude::*;

#[derive(Clone, Debug)]
enum Op {
    Tick {
        dt_us: u64,
    },
    Hello,
    Enable,
    Disable,
    Hold,
    Heartbeat,
    Setpoint {
        seq: u32,
        ahead_us: i64,
        q: [f32; 2],
        gripper: f32,
    },
    Limits {
        lo: f32,
        hi: f32,
        vel: f32,
    },
}

fn op() -> impl Strategy<Value = Op> {
    let value = prop_oneof![8 => -3.0f32..3.0, 1 => Just(f32::NAN), 1 => Just(1e30f32)];
    prop_oneof![
        30 => (0u64..5_000).prop_map(|dt_us| Op::Tick { dt_us }),
        2 => Just(Op::Hello),
        3 => Just(Op::Enable),
        1 => Just(Op::Disable),
        1 => Just(Op::Hold),
        4 => Just(Op::Heartbeat),
        12 => (0u32..60, -20_000i64..300_000, [value.clone(), value], -0.5f32..0.5).prop_map(
            |(seq, ahead_us, q, gripper)| Op::Setpoint { seq, ahead_us, q, gripper }
        ),
        1 => (-2.5f32..0.0, 0.0f32..2.5, 0.01f32..1.5)
            .prop_map(|(lo, hi, vel)| Op::Limits { lo, hi, vel }),
    ]
}

fn distance_outside(v: f32, l: &AxisLimit) -> f32 {
    (l.min - v).max(v - l.max).max(0.0)
}

proptest! {
    #[test]
    fn motion_respects_speed_limits_and_never_leaves_the_range(
        ops in prop::collection::vec(op(), 1..400),
    ) {
        let mut rig = Rig::new(Capabilities::JOINT_SETPOINTS);
        let mut seen_fault = false;
        for op in ops {
            let msg = match op {
                Op::Tick { dt_us } => {
                    let before = rig.joints;
                    let gripper_before = rig.gripper;
                    let last_tick = rig.now - TICK_US; // the rig advances TICK_US after each tick
                    rig.now = last_tick + dt_us;
                    let mode = rig.c.mode();
                    let limits = rig.c.limits().clone();
                    let out = rig.c.tick(rig.now, &rig.measured());
                    rig.now += TICK_US;
                    let dt = dt_us as f32 * 1e-6;
                    if out.fault.is_some() {
                        seen_fault = true;
                    }
                    match &out.command {
                        Command::Stop => {}
                        Command::Joint { positions, gripper } => {
                            prop_assert!(matches!(mode, Mode::Tracking | Mode::Holding));
                            prop_assert!(!seen_fault || rig.c.fault().0 == 0);
                            for i in 0..2 {
                                let l = &limits.joints[i];
                                let step = (positions[i] - before[i]).abs();
                                prop_assert!(step <= l.max_velocity * dt * 1.0001 + 1e-6,
                                    "joint {i} step {step} > {} * {dt}", l.max_velocity);
                                prop_assert!(
                                    distance_outside(positions[i], l)
                                        <= distance_outside(before[i], l) + 1e-6
                                );
                            }
                            let gstep = (gripper - gripper_before).abs();
                            prop_assert!(gstep <= limits.gripper.max_velocity * dt * 1.0001 + 1e-6);
                            rig.joints = [positions[0], positions[1]];
                            rig.gripper = *gripper;
                        }
                        other => prop_assert!(false, "unexpected command {other:?}"),
                    }
                    continue;
                }
                Op::Hello => {
                    seen_fault = false;
                    HostMessage::Hello(Hello { session: 1 })
                }
                Op::Enable => HostMessage::Enable,
                Op::Disable => HostMessage::Disable,
                Op::Hold => HostMessage::Hold,
                Op::Heartbeat => heartbeat(1),
                Op::Setpoint { seq, ahead_us, q: target, gripper } => {
                    HostMessage::Setpoint(Setpoint {
                        seq,
                        target_time_us: rig.now.saturating_add_signed(ahead_us),
                        target: Target::Joint(q(&target)),
                        gripper,
                    })
                }
                Op::Limits { lo, hi, vel } => {
                    let mut l = hard_limits();
                    for j in l.joints.iter_mut() {
                        *j = AxisLimit { min: lo, max: hi, max_velocity: vel };
                    }
                    HostMessage::ConfigureLimits(l)
                }
            };
            let _ = rig.send(&msg);
        }
    }
}

fn box_distance(p: [f32; 3], min: [f32; 3], max: [f32; 3]) -> f32 {
    (0..3)
        .map(|i| (min[i] - p[i]).max(p[i] - max[i]).max(0.0))
        .fold(0.0, f32::max)
}

fn pose() -> impl Strategy<Value = Pose> {
    (
        prop::array::uniform3(-1.5f32..1.5),
        prop::array::uniform4(-1.0f32..1.0),
    )
        .prop_map(|(position, orientation)| Pose {
            position,
            orientation,
        })
}

proptest! {
    #[test]
    fn cartesian_motion_respects_speed_limits_and_the_workspace(
        targets in prop::collection::vec((pose(), 1_000u64..200_000, 1u64..20), 1..30),
    ) {
        let caps = Capabilities::JOINT_SETPOINTS.union(Capabilities::CARTESIAN_SETPOINTS);
        let mut rig = Rig::new(caps);
        rig.hello();
        rig.send(&HostMessage::Enable);
        let limits = rig.c.limits().clone();
        let ws = limits.workspace;
        for (seq, (target, ahead_us, ticks)) in targets.into_iter().enumerate() {
            let t = rig.now + ahead_us;
            let _ = rig.send(&cartesian_setpoint(seq as u32 + 1, t, target));
            for _ in 0..ticks {
                let before = rig.pose.unwrap();
                rig.send(&heartbeat(1));
                let out = rig.tick().clone();
                let Command::Cartesian { pose: p, .. } = out.command else { continue };
                let dt = TICK_US as f32 * 1e-6;
                let d: f32 = (0..3).map(|i| (p.position[i] - before.position[i]).powi(2)).sum::<f32>().sqrt();
                prop_assert!(d <= limits.max_linear_speed * dt * 1.001 + 1e-6, "linear step {d}");
                let dot: f32 = (0..4).map(|i| p.orientation[i] * before.orientation[i]).sum();
                let angle = 2.0 * dot.abs().min(1.0).acos();
                // acos near 1 is ill-conditioned in f32: allow its rounding.
                prop_assert!(angle <= limits.max_angular_speed * dt + 2e-3, "angular step {angle}");
                let norm: f32 = p.orientation.iter().map(|c| c * c).sum::<f32>().sqrt();
                prop_assert!((norm - 1.0).abs() < 1e-4);
                prop_assert!(
                    box_distance(p.position, ws.min, ws.max)
                        <= box_distance(before.position, ws.min, ws.max) + 1e-6
                );
            }
        }
    }
}
