//! The built-in simulated arm: a 7-DoF Franka-like arm with a parallel gripper at a table
//! with coloured objects, rendered in software, with the true structured motion of the
//! MoWAM paper (Sec. III-B) known at every step.
//!
//! ```text
//!  action [7] ─► DLS IK (kinematics) ─► joints within limits ─► gripper, grasp, push (scene)
//!                                             │
//!  state [8] ◄── TCP pose, fingers ◄──────────┤
//!  images [V,H,W,3] ◄── rasteriser (render) ◄─┤ one pinhole camera per view (camera)
//!  keypoints per view ◄── projected fingertips and palm ─► motion() [10] per view and step
//! ```
//!
//! The sim has no clock: the caller steps it once per control tick (`1 / rate_hz`
//! seconds of sim time). Pacing the calls at the control rate runs it in real time;
//! calling back to back runs it as fast as possible, with the same results for the same
//! seed. Frames are the robot base frame, z up, the table top at z = 0.
//!
//! ```
//! use mowam::sim::{SimArm, SimConfig};
//! let mut sim = SimArm::new(SimConfig::default())?;
//! let mut images = vec![0u8; sim.image_len()];
//! let before = sim.keypoints();
//! sim.apply_action(&[0.01, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])?;
//! sim.render(&mut images)?;
//! let m = mowam::sim::motion(&before[0], &sim.keypoints()[0]);
//! assert!(m.iter().all(|v| v.is_finite()));
//! # Ok::<(), mowam::sim::SimError>(())
//! ```

mod arm;
mod bodies;
pub mod camera;
mod config;
mod error;
pub mod hand;
pub mod mesh;
mod motion;
pub mod render;
mod scene;
mod snapshot;

pub use arm::{SimArm, StepReport, ACTION_DIM, STATE_DIM};
pub use config::{
    default_objects, Appearance, CameraConfig, Perturbation, SimConfig, MAX_IMAGE_SIDE,
};
pub use error::SimError;
pub use motion::{motion, ViewKeypoints};
pub use scene::{
    ObjectShape, ObjectSpec, SceneObject, PLACEMENT_X, PLACEMENT_Y, TABLE_CENTRE, TABLE_HALF,
    TABLE_THICKNESS,
};
pub use snapshot::{SimSnapshot, MAX_OBJECTS};

/// View names the sim renders.
pub const KNOWN_VIEWS: &[&str] = &["agentview", "wrist"];

/// A camera view the sim can render.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewKind {
    /// Fixed camera in front of the table, above it, looking back at the arm.
    Agentview,
    /// Camera on the hand looking along the gripper past the fingers.
    Wrist,
}

impl ViewKind {
    /// The view for a bundle view name, if the sim has it.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "agentview" => Some(Self::Agentview),
            "wrist" => Some(Self::Wrist),
            _ => None,
        }
    }

    /// The bundle's name for this view.
    pub fn name(self) -> &'static str {
        match self {
            Self::Agentview => "agentview",
            Self::Wrist => "wrist",
        }
    }
}
