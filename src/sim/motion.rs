//! Structured end-effector motion (MoWAM paper, Sec. III-B) from projected keypoints.
//!
//! Per view and step, with left/right fingertip and palm pixels p_l, p_r, p_p:
//! span s = p_r - p_l, centre c = (p_l + p_r) / 2, palm offset r = p_p - c. Motion at step
//! t is the change of c, s, r since step t-1 (the dynamic part) followed by s and r at t
//! (the structural part), the 10-number layout of the bundle's `[motion]` normalisers.

/// Pixel coordinates (u right, v down) of the three end-effector keypoints in one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewKeypoints {
    /// Left fingertip (the finger on the hand's +y side, state index 6).
    pub left: [f32; 2],
    /// Right fingertip (the hand's -y side, state index 7).
    pub right: [f32; 2],
    /// Palm, between the finger roots.
    pub palm: [f32; 2],
    /// False if any keypoint is behind the camera; the coordinates are then NaN.
    pub valid: bool,
}

impl ViewKeypoints {
    /// Keypoints that could not be projected.
    pub const INVALID: Self = Self {
        left: [f32::NAN; 2],
        right: [f32::NAN; 2],
        palm: [f32::NAN; 2],
        valid: false,
    };

    /// Fingertip span s = p_r - p_l.
    pub fn span(&self) -> [f32; 2] {
        sub(self.right, self.left)
    }

    /// Gripper centre c = (p_l + p_r) / 2.
    pub fn centre(&self) -> [f32; 2] {
        [
            0.5 * (self.left[0] + self.right[0]),
            0.5 * (self.left[1] + self.right[1]),
        ]
    }

    /// Palm offset r = p_p - c.
    pub fn palm_offset(&self) -> [f32; 2] {
        sub(self.palm, self.centre())
    }
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

/// Motion for one view and step from the keypoints at t-1 (`prev`) and t (`next`):
/// `[dc_x, dc_y, ds_x, ds_y, dr_x, dr_y, s_x, s_y, r_x, r_y]` in pixels. NaN wherever a
/// keypoint set is invalid.
pub fn motion(prev: &ViewKeypoints, next: &ViewKeypoints) -> [f32; 10] {
    let (c0, s0, r0) = (prev.centre(), prev.span(), prev.palm_offset());
    let (c1, s1, r1) = (next.centre(), next.span(), next.palm_offset());
    [
        c1[0] - c0[0],
        c1[1] - c0[1],
        s1[0] - s0[0],
        s1[1] - s0[1],
        r1[0] - r0[0],
        r1[1] - r0[1],
        s1[0],
        s1[1],
        r1[0],
        r1[1],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kp(left: [f32; 2], right: [f32; 2], palm: [f32; 2]) -> ViewKeypoints {
        ViewKeypoints {
            left,
            right,
            palm,
            valid: true,
        }
    }

    #[test]
    fn hand_computed_example() {
        // t-1: c = (13, 20), s = (6, 0), r = (0, -4).
        let prev = kp([10.0, 20.0], [16.0, 20.0], [13.0, 16.0]);
        // t: c = (15, 21.5), s = (8, 1), r = (15 - 15, 17 - 21.5) = (0, -4.5).
        let next = kp([11.0, 21.0], [19.0, 22.0], [15.0, 17.0]);
        assert_eq!(
            motion(&prev, &next),
            [2.0, 1.5, 2.0, 1.0, 0.0, -0.5, 8.0, 1.0, 0.0, -4.5]
        );
        assert_eq!(motion(&next, &next)[..6], [0.0; 6]);
    }

    #[test]
    fn invalid_keypoints_give_nan() {
        let ok = kp([0.0; 2], [1.0, 0.0], [0.5, -1.0]);
        assert!(motion(&ok, &ViewKeypoints::INVALID)
            .iter()
            .all(|v| v.is_nan()));
    }
}
