//! Pinhole cameras: intrinsics from a field of view, extrinsics from a look-at or a pose.
//!
//! Camera frame as in OpenCV: x right, y down, z forward (out of the lens). Pixel (u, v)
//! has u growing rightward and v downward; pixel column `i` covers u in [i, i+1), so its
//! centre is at u = i + 0.5.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along u (pixels).
    pub fx: f64,
    /// Focal length along v (pixels).
    pub fy: f64,
    /// Principal point u (pixels).
    pub cx: f64,
    /// Principal point v (pixels).
    pub cy: f64,
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, and the given vertical field of
    /// view (rad), so the same scene fills the same fraction of the image at any size.
    pub fn from_vertical_fov(fovy: f64, width: usize, height: usize) -> Self {
        let fy = 0.5 * height as f64 / (0.5 * fovy).tan();
        Self {
            fx: fy,
            fy,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
            width,
            height,
        }
    }

    /// The 3×3 matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
}

/// A pinhole camera placed in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// World (robot base) frame to camera frame.
    pub world_to_camera: Isometry3<f64>,
}

/// Closest depth (m) at which a point counts as in front of the camera.
pub const NEAR: f64 = 1e-3;

impl PinholeCamera {
    /// A camera at `pose` (camera frame to world) with the given intrinsics.
    pub fn from_pose(camera_to_world: Isometry3<f64>, intrinsics: Intrinsics) -> Self {
        Self {
            intrinsics,
            world_to_camera: camera_to_world.inverse(),
        }
    }

    /// A camera at `eye` looking at `target`, with `up` pointing to the image top.
    /// `None` if `eye == target` or `up` is parallel to the viewing direction.
    pub fn look_at(
        eye: Point3<f64>,
        target: Point3<f64>,
        up: Vector3<f64>,
        intrinsics: Intrinsics,
    ) -> Option<Self> {
        look_at_pose(eye, target, up).map(|pose| Self::from_pose(pose, intrinsics))
    }

    /// Camera position in the world.
    pub fn eye(&self) -> Point3<f64> {
        Point3::from(self.world_to_camera.inverse().translation.vector)
    }

    /// A world point in the camera frame.
    pub fn to_camera(&self, world: &Point3<f64>) -> Point3<f64> {
        self.world_to_camera * world
    }

    /// Pixel coordinates (u, v) of a world point, or `None` if it is behind the camera
    /// (depth below [`NEAR`]). Points outside the image still project (to coordinates
    /// outside [0, width) × [0, height)), so motion stays defined near the edges.
    pub fn project(&self, world: &Point3<f64>) -> Option<[f32; 2]> {
        let p = self.to_camera(world);
        if p.z < NEAR {
            return None;
        }
        let k = &self.intrinsics;
        Some([
            (k.fx * p.x / p.z + k.cx) as f32,
            (k.fy * p.y / p.z + k.cy) as f32,
        ])
    }
}

/// Camera-to-world pose of a camera at `eye` looking at `target` with `up` toward the
/// image top (OpenCV axes). `None` when the direction is undefined.
pub fn look_at_pose(
    eye: Point3<f64>,
    target: Point3<f64>,
    up: Vector3<f64>,
) -> Option<Isometry3<f64>> {
    let forward = (target - eye).try_normalize(1e-12)?;
    // Image x is "right" = forward × up; y completes a right-handed frame and so points down.
    let right = forward.cross(&up).try_normalize(1e-9)?;
    let down = forward.cross(&right);
    let rot = Rotation3::from_basis_unchecked(&[right, down, forward]);
    Some(Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}
