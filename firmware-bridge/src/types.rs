//! Value types shared by both directions and by the controller state machine.

use crate::MAX_JOINTS;

/// Per-joint values (positions, targets), one per configured joint, at most
/// [`MAX_JOINTS`]. On the wire: a count byte, then that many little-endian `f32`.
pub type JointVector = heapless::Vec<f32, MAX_JOINTS>;

/// A Cartesian pose of the tool frame in the robot base frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Position `[x, y, z]` in metres.
    pub position: [f32; 3],
    /// Orientation as a unit quaternion `[w, x, y, z]`.
    pub orientation: [f32; 4],
}

impl Pose {
    /// The pose at the base origin with identity orientation.
    pub const IDENTITY: Self = Self {
        position: [0.0; 3],
        orientation: [1.0, 0.0, 0.0, 0.0],
    };
}

/// A setpoint target: joint space or Cartesian space.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    /// Joint positions (radians for revolute joints, metres for prismatic ones).
    Joint(JointVector),
    /// A tool pose; the firmware's own Cartesian controller / IK tracks it.
    Cartesian(Pose),
}

impl Target {
    /// Which space this target is in.
    pub const fn space(&self) -> Space {
        match self {
            Self::Joint(_) => Space::Joint,
            Self::Cartesian(_) => Space::Cartesian,
        }
    }
}

/// The space a target lives in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Space {
    /// Joint space.
    Joint,
    /// Cartesian (tool pose) space.
    Cartesian,
}

/// One joint's measured state, as reported in state feedback.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointState {
    /// Position (rad or m).
    pub position: f32,
    /// Velocity (rad/s or m/s).
    pub velocity: f32,
}
