//! The model of the arm: what both the simulator and the real-arm driver need to know about
//! the robot (Franka Panda kinematics, joint limits, tool frame). Depends on nothing else in
//! the crate, so a hardware driver never has to pull in the simulator for it.

pub mod kinematics;
