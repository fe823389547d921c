//! The built-in simulated arm as a pipeline [`Arm`], with its cameras.
//!
//! The arm side steps the simulator once per command and publishes a snapshot of it; the
//! camera side ([`SimCameras`], in the camera stage) renders the latest snapshot, so images
//! show the arm as it is, from its own thread, without sharing a lock with the control path.

use std::sync::Arc;

use crossbeam_queue::ArrayQueue;

use super::{Arm, ArmState, Command, RobotError};
pub use crate::camera::sim::SimCameras;
use crate::sim::{SimArm, SimConfig, SimError, SimSnapshot};

/// Arm side of the simulator.
pub struct SimArmIo {
    arm: SimArm,
    snapshots: Arc<ArrayQueue<SimSnapshot>>,
}

/// Builds both halves of a simulator reset with `seed`.
pub fn sim_pair(config: SimConfig, seed: u64) -> Result<(SimArmIo, SimCameras), SimError> {
    let mut arm = SimArm::new(config)?;
    arm.reset(seed);
    let snapshots = Arc::new(ArrayQueue::new(1));
    Ok((
        SimArmIo {
            arm: arm.clone(),
            snapshots: snapshots.clone(),
        },
        SimCameras::new(arm, snapshots, false),
    ))
}

impl SimArmIo {
    /// The simulator (for evaluation code that inspects the scene).
    pub fn sim(&self) -> &SimArm {
        &self.arm
    }
}

/// The state a simulated arm (or a twin following real joints) reports: the policy's state
/// vector, and the TCP position in the base frame for the safety layer.
pub fn arm_state(arm: &SimArm) -> ArmState {
    let v = arm.state();
    let mut vector = [0.0f32; super::MAX_STATE_DIM];
    vector[..v.len()].copy_from_slice(&v);
    let tcp = arm.tcp_pose().translation.vector;
    ArmState {
        vector,
        len: v.len(),
        ee_position: [tcp.x as f32, tcp.y as f32, tcp.z as f32],
        delivering: true,
    }
}

impl Arm for SimArmIo {
    fn apply(&mut self, command: &Command) -> Result<(), RobotError> {
        match command {
            Command::Action { values, len } => {
                self.arm
                    .apply_action(&values[..*len])
                    .map_err(|e| RobotError(format!("simulator: {e}")))?;
            }
            Command::Hold => self.arm.hold(),
        }
        // A fixed-size copy of the moving state: no allocation per step.
        self.snapshots.force_push(self.arm.snapshot());
        Ok(())
    }

    fn state(&self) -> ArmState {
        arm_state(&self.arm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_safety_layer_sees_the_base_frame_whatever_the_state_frame() {
        let shifted = SimConfig {
            state_frame_base: [1.0, -2.0, 0.5],
            ..SimConfig::default()
        };
        let (plain, _) = sim_pair(SimConfig::default(), 4).unwrap();
        let (moved, _) = sim_pair(shifted, 4).unwrap();
        let (a, b) = (plain.state(), moved.state());
        // The policy's state is shifted into its frame...
        for (i, d) in [1.0f32, -2.0, 0.5].iter().enumerate() {
            assert!((b.vector[i] - a.vector[i] - d).abs() < 1e-5, "{a:?} {b:?}");
        }
        // ...the position the workspace box is checked against is not.
        assert_eq!(a.ee_position, b.ee_position);
        let tcp = plain.sim().tcp_pose().translation.vector;
        assert!((f64::from(a.ee_position[0]) - tcp.x).abs() < 1e-6);
    }
}
