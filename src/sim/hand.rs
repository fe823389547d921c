//! Geometry of the parallel gripper in the hand frame: finger boxes, the fingertip and
//! palm keypoints, and the hand body. The hand frame is [`kinematics::hand_pose`]: fingers
//! open along ±y and point along +z.
//!
//! [`kinematics::hand_pose`]: crate::robot_model::kinematics::hand_pose

use crate::robot_model::kinematics::{PALM_OFFSET, TCP_OFFSET};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};

/// Widest opening between the fingers (m).
pub const MAX_WIDTH: f64 = 0.08;
/// Opening speed, change of width per second (m/s).
pub const WIDTH_SPEED: f64 = 0.1;
/// Half of a finger's thickness along y (m).
pub const FINGER_HALF_THICKNESS: f64 = 0.009;
/// Half of a finger's depth along x (m).
pub const FINGER_HALF_DEPTH: f64 = 0.011;
/// Half extents of the hand body box (m), centred at [`HAND_BODY_CENTRE_Z`] on the z axis.
pub const HAND_BODY_HALF: [f64; 3] = [0.03, 0.1, 0.029];
/// Height of the hand body centre above the flange (m).
pub const HAND_BODY_CENTRE_Z: f64 = 0.029;

/// Which finger.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finger {
    /// On the hand's +y side; state index 6, positive.
    Left,
    /// On the hand's -y side; state index 7, negative.
    Right,
}

impl Finger {
    /// +1 for left, -1 for right.
    pub fn sign(self) -> f64 {
        match self {
            Finger::Left => 1.0,
            Finger::Right => -1.0,
        }
    }
}

/// Keypoints in the hand frame at opening `width`: left fingertip, right fingertip, palm.
/// Fingertips are the inner tips of the pads at the TCP depth; the palm is where the
/// fingers leave the hand, on the axis.
pub fn keypoints_in_hand(width: f64) -> [Point3<f64>; 3] {
    let half = 0.5 * width;
    [
        Point3::new(0.0, half, TCP_OFFSET),
        Point3::new(0.0, -half, TCP_OFFSET),
        Point3::new(0.0, 0.0, PALM_OFFSET),
    ]
}

/// Pose (box centre, hand orientation) and half extents of one finger at opening `width`.
pub fn finger_box(
    hand: &Isometry3<f64>,
    width: f64,
    finger: Finger,
) -> (Isometry3<f64>, Vector3<f64>) {
    let y = finger.sign() * (0.5 * width + FINGER_HALF_THICKNESS);
    let z = 0.5 * (PALM_OFFSET + TCP_OFFSET);
    let half = Vector3::new(
        FINGER_HALF_DEPTH,
        FINGER_HALF_THICKNESS,
        0.5 * (TCP_OFFSET - PALM_OFFSET),
    );
    (hand * Translation3::new(0.0, y, z), half)
}

/// Pose of the hand body box centre.
pub fn hand_body(hand: &Isometry3<f64>) -> Isometry3<f64> {
    hand * Translation3::new(0.0, 0.0, HAND_BODY_CENTRE_Z)
}

/// Where a width command in [-1, 1] (-1 open, +1 closed) sends the fingers: a linear map
/// onto [0, MAX_WIDTH]. Values outside [-1, 1] are clamped.
pub fn width_target(command: f64) -> f64 {
    MAX_WIDTH * 0.5 * (1.0 - command.clamp(-1.0, 1.0))
}
