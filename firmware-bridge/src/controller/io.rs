//! What the firmware gives the state machine and gets back: configuration, the measured
//! state, the motor command and the tick's messages.

use core::fmt;

use crate::controller_to_host::{Capabilities, ControllerMessage, Fault, StateFeedback};
use crate::limits::{Limits, LimitsError};
use crate::types::{JointState, JointVector, Pose};
use crate::MAX_JOINTS;

/// Fixed properties of the arm and its firmware.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerConfig {
    /// Number of joints (1..=[`MAX_JOINTS`]).
    pub joint_count: u8,
    /// What the firmware supports; must include [`Capabilities::JOINT_SETPOINTS`].
    pub capabilities: Capabilities,
    /// The firmware's tick period (µs), reported to the host in the hello.
    pub tick_period_us: u32,
    /// How often [`Controller::tick`](super::Controller::tick) emits state feedback (µs; 0: every tick).
    pub feedback_period_us: u32,
    /// The limits the host can tighten but never loosen; in force until it does.
    pub hard_limits: Limits,
}

impl ControllerConfig {
    /// The mean feedback period, as the hello reports it: feedback is due every
    /// `feedback_period_us` on a fixed schedule and goes out at the first tick at or after
    /// each due time, so it is never more frequent than the ticks.
    pub fn effective_feedback_period_us(&self) -> u32 {
        self.feedback_period_us.max(self.tick_period_us).max(1)
    }
}

/// Why a [`ControllerConfig`] was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum ConfigError {
    /// `joint_count` is 0 or above [`MAX_JOINTS`].
    JointCount,
    /// The capabilities lack joint setpoints.
    Capabilities,
    /// The hard limits are invalid or their joint count differs from `joint_count`.
    Limits(LimitsError),
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::JointCount => write!(f, "joint count must be 1..={MAX_JOINTS}"),
            Self::Capabilities => f.write_str("capabilities must include joint setpoints"),
            Self::Limits(e) => write!(f, "hard limits: {e}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for ConfigError {}

/// The arm's state as the firmware measures it, passed to every tick.
#[derive(Clone, Debug, PartialEq)]
pub struct Measured {
    /// Joint positions and velocities, one per configured joint.
    pub joints: heapless::Vec<JointState, MAX_JOINTS>,
    /// Gripper opening.
    pub gripper: f32,
    /// The tool pose (forward kinematics), where the firmware computes it; required
    /// for Cartesian setpoints.
    pub pose: Option<Pose>,
}

impl Measured {
    pub(crate) fn is_valid(&self, joint_count: usize) -> bool {
        self.joints.len() == joint_count
            && self.gripper.is_finite()
            && self
                .joints
                .iter()
                .all(|j| j.position.is_finite() && j.velocity.is_finite())
            && self.pose.is_none_or(|p| pose_is_finite(&p))
    }

    pub(crate) fn positions(&self) -> JointVector {
        self.joints.iter().map(|j| j.position).collect()
    }
}

/// What the firmware should do with the motors this tick.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    /// Command no motion: the firmware applies its safe stop (brakes, or holding the
    /// measured position with its own servo loop). Output while disabled or faulted.
    Stop,
    /// Track these joint positions.
    Joint {
        /// Joint position targets.
        positions: JointVector,
        /// Gripper opening target.
        gripper: f32,
    },
    /// Track this tool pose.
    Cartesian {
        /// Tool pose target.
        pose: Pose,
        /// Gripper opening target.
        gripper: f32,
    },
}

/// Everything one tick produces.
#[derive(Clone, Debug, PartialEq)]
pub struct TickOutput {
    /// The motor command for this tick.
    pub command: Command,
    /// A fault raised since the previous tick, to send to the host.
    pub fault: Option<Fault>,
    /// State feedback, when its period has come round.
    pub feedback: Option<StateFeedback>,
}

impl TickOutput {
    /// The messages to send, fault first.
    pub fn messages(&self) -> impl Iterator<Item = ControllerMessage> + '_ {
        let fault = self.fault.map(ControllerMessage::Fault);
        let state = self.feedback.clone().map(ControllerMessage::State);
        fault.into_iter().chain(state)
    }
}

pub(crate) fn pose_is_finite(p: &Pose) -> bool {
    p.position
        .iter()
        .chain(p.orientation.iter())
        .all(|v| v.is_finite())
}
