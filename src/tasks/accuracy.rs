//! Motion accuracy as in the paper's table (Sec. IV, "Accuracy of Future Motion
//! Prediction"): average displacement error (ADE, pixels) between a keypoint trajectory and
//! the one the arm actually executed, for the model's predicted motion and for the motion
//! obtained by projecting the action chunk itself through the camera model (Action-Proj.).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::{
    robot_model::kinematics::TCP_OFFSET,
    sim::{camera::PinholeCamera, hand, ViewKeypoints},
};

/// Keypoints `[left, right, palm]` per future step rebuilt from predicted motion
/// `[H][10]` (pixels) and the keypoints now: the centre is integrated from its per-step
/// change, span and palm offset are read from the structural part.
pub fn keypoints_from_motion(now: &ViewKeypoints, motion: &[[f32; 10]]) -> Vec<[[f32; 2]; 3]> {
    let mut c = now.centre();
    motion
        .iter()
        .map(|m| {
            c = [c[0] + m[0], c[1] + m[1]];
            let (s, r) = ([m[6], m[7]], [m[8], m[9]]);
            [
                [c[0] - 0.5 * s[0], c[1] - 0.5 * s[1]],
                [c[0] + 0.5 * s[0], c[1] + 0.5 * s[1]],
                [c[0] + r[0], c[1] + r[1]],
            ]
        })
        .collect()
}

/// Keypoints per step from rolling the actions out as ideal increments of the TCP pose
/// (translation added, rotation applied in the base frame, the gripper moving toward its
/// command at its finite speed), projected by `camera` (a fixed camera). No IK, joint
/// limits or contact: what the commands say, not what the arm does.
pub fn keypoints_from_actions(
    tcp: &Isometry3<f64>,
    width: f64,
    actions: &[[f32; 7]],
    dt: f64,
    camera: &PinholeCamera,
) -> Vec<[[f32; 2]; 3]> {
    let mut pose = *tcp;
    let mut w = width;
    actions
        .iter()
        .map(|a| {
            let a = a.map(f64::from);
            pose = Isometry3::from_parts(
                Translation3::from(pose.translation.vector + Vector3::new(a[0], a[1], a[2])),
                UnitQuaternion::from_scaled_axis(Vector3::new(a[3], a[4], a[5])) * pose.rotation,
            );
            let step = hand::WIDTH_SPEED * dt;
            w += (hand::width_target(a[6]) - w).clamp(-step, step);
            let hand_pose = pose * Translation3::new(0.0, 0.0, -TCP_OFFSET);
            hand::keypoints_in_hand(w)
                .map(|p: Point3<f64>| camera.project(&(hand_pose * p)).unwrap_or([f32::NAN; 2]))
        })
        .collect()
}

/// Keypoints of a [`ViewKeypoints`] as `[left, right, palm]`.
pub fn as_triple(k: &ViewKeypoints) -> [[f32; 2]; 3] {
    [k.left, k.right, k.palm]
}

/// Mean Euclidean distance (pixels) over steps and the three keypoints; NaN if the
/// trajectories are empty or of different lengths.
pub fn ade(a: &[[[f32; 2]; 3]], b: &[[[f32; 2]; 3]]) -> f64 {
    if a.is_empty() || a.len() != b.len() {
        return f64::NAN;
    }
    let mut sum = 0.0;
    for (x, y) in a.iter().zip(b) {
        for k in 0..3 {
            sum += f64::from((x[k][0] - y[k][0]).hypot(x[k][1] - y[k][1]));
        }
    }
    sum / (3 * a.len()) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::motion;

    fn kp(left: [f32; 2], right: [f32; 2], palm: [f32; 2]) -> ViewKeypoints {
        ViewKeypoints {
            left,
            right,
            palm,
            valid: true,
        }
    }

    #[test]
    fn motion_round_trips_to_keypoints() {
        let path = [
            kp([10.0, 20.0], [16.0, 20.0], [13.0, 16.0]),
            kp([11.0, 21.0], [19.0, 22.0], [15.0, 17.0]),
            kp([12.5, 21.0], [18.0, 23.0], [15.0, 18.0]),
        ];
        let m: Vec<[f32; 10]> = path.windows(2).map(|w| motion(&w[0], &w[1])).collect();
        let rebuilt = keypoints_from_motion(&path[0], &m);
        let truth: Vec<_> = path[1..].iter().map(as_triple).collect();
        assert!(ade(&rebuilt, &truth) < 1e-5, "{rebuilt:?}");
        // A 3-4-5 shift of every keypoint is 5 pixels of ADE.
        let shifted: Vec<_> = truth
            .iter()
            .map(|t| t.map(|p| [p[0] + 3.0, p[1] + 4.0]))
            .collect();
        assert!((ade(&rebuilt, &shifted) - 5.0).abs() < 1e-5);
        assert!(ade(&rebuilt, &truth[..1]).is_nan());
    }
}
