//! [`SimSnapshot`]: the sim's moving parts in a fixed-size `Copy` value, so the control
//! side can hand the current pose to a render thread every tick without allocating
//! (cloning a whole [`SimArm`] copies meshes, buffers and names).

use super::arm::SimArm;
use super::error::SimError;
use crate::robot_model::kinematics::JOINTS;
use nalgebra::Isometry3;

/// Most objects a scene may have (so a snapshot has a fixed size).
pub const MAX_OBJECTS: usize = 16;

/// Everything that changes while an episode runs: the reset seed (from which object
/// colours and camera and light perturbations follow), tick, joints, gripper opening,
/// object poses and which object is held.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSnapshot {
    pub(crate) seed: u64,
    pub(crate) tick: u64,
    pub(crate) q: [f64; JOINTS],
    pub(crate) width: f64,
    pub(crate) objects: [Isometry3<f64>; MAX_OBJECTS],
    pub(crate) count: usize,
    pub(crate) held: Option<usize>,
}

impl SimSnapshot {
    /// The seed of the episode's reset.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Ticks since that reset.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Joint positions (rad).
    pub fn joints(&self) -> [f64; JOINTS] {
        self.q
    }

    /// Object poses, in scene order.
    pub fn object_poses(&self) -> &[Isometry3<f64>] {
        &self.objects[..self.count]
    }
}

impl SimArm {
    /// The current moving parts; see [`SimSnapshot`]. Allocation-free.
    pub fn snapshot(&self) -> SimSnapshot {
        let mut objects = [Isometry3::identity(); MAX_OBJECTS];
        let scene = self.objects();
        for (slot, o) in objects.iter_mut().zip(scene) {
            *slot = o.pose;
        }
        SimSnapshot {
            seed: self.seed(),
            tick: self.tick(),
            q: self.joints(),
            width: self.gripper_width(),
            objects,
            count: scene.len(),
            held: self.held(),
        }
    }

    /// Makes this sim show `snapshot`: resets to its seed first if that differs (which
    /// does not allocate), then takes its joints, gripper, objects and tick. The snapshot
    /// must come from a sim with the same config (checked only by object count).
    pub fn restore(&mut self, snapshot: &SimSnapshot) -> Result<(), SimError> {
        let count = self.objects().len();
        if snapshot.count != count || snapshot.held.is_some_and(|h| h >= count) {
            return Err(SimError::Snapshot {
                got: snapshot.count,
                expected: count,
            });
        }
        if snapshot.seed != self.seed() {
            self.reset(snapshot.seed);
        }
        self.restore_parts(snapshot);
        Ok(())
    }
}
