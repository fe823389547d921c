//! Robots the pipeline can drive: an arm that takes one command per control step.
//!
//! The arm side runs on the robot I/O thread; the cameras that observe it are the camera
//! stage's ([`crate::camera`]). For the built-in simulator they render snapshots the arm side
//! publishes.

#[cfg(unix)]
pub mod emulator;
#[cfg(unix)]
pub mod serial;
pub mod sim;

/// Longest action vector a command carries (bundle validation refuses longer ones).
pub const MAX_ACTION_DIM: usize = 16;
/// Longest state vector an [`ArmState`] carries (bundle validation refuses longer ones).
pub const MAX_STATE_DIM: usize = 16;

/// What the arm reports after each step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// The bundle's state vector, raw units (up to 16 numbers; `len` used).
    pub vector: [f32; MAX_STATE_DIM],
    /// Used length of `vector`.
    pub len: usize,
    /// End-effector position in the robot's base frame (metres), for the safety layer. Not
    /// the state vector's position, which may be shifted into the policy's frame
    /// (`[robot] state_frame_base`).
    pub ee_position: [f32; 3],
    /// Commands reach the arm and this state is current. False while a link to the
    /// controller is down (the controller holds the arm on its own watchdog): the tracking
    /// check pauses then, because nothing that is commanded can be followed.
    pub delivering: bool,
}

impl ArmState {
    /// The used part of the state vector.
    pub fn vector(&self) -> &[f32] {
        &self.vector[..self.len]
    }
}

/// One command for one control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// An action the safety layer passed (raw units; `len` used).
    Action {
        /// The action.
        values: [f32; MAX_ACTION_DIM],
        /// Used length.
        len: usize,
    },
    /// Stay where you are.
    Hold,
}

/// A robot-side failure.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RobotError(pub String);

/// The arm: commands in, state out. Owned by the robot I/O thread.
pub trait Arm: Send {
    /// Applies one command.
    fn apply(&mut self, command: &Command) -> Result<(), RobotError>;
    /// The latest state.
    fn state(&self) -> ArmState;
}
