//! The model of the arm: what both the simulator and the real-arm driver need to know about
//! the robot (Franka Panda kinematics, joint limits, tool frame). Depends on nothing else in
//! the crate, so a hardware driver never has to pull in the simulator for it.

pub mod kinematics;

use firmware_bridge::limits::AxisLimit;

/// The Panda's joint ranges (each brought in by `margin` rad at both ends) and speed limits,
/// as a controller's limits: the host asks for these, the emulated firmware enforces them.
pub fn joint_limits(margin: f64) -> impl Iterator<Item = AxisLimit> {
    (0..kinematics::JOINTS).map(move |i| AxisLimit {
        min: (kinematics::JOINT_LOWER[i] + margin) as f32,
        max: (kinematics::JOINT_UPPER[i] - margin) as f32,
        max_velocity: kinematics::JOINT_VELOCITY[i] as f32,
    })
}
