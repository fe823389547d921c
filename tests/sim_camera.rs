//! Pinhole camera model: projection against a hand-built K [R | t], look-at axes, and
//! points behind the camera.

use mowam::sim::camera::{look_at_pose, Intrinsics, PinholeCamera};
use mowam::sim::{SimArm, SimConfig};
use nalgebra::{Matrix3, Point3, Vector3};

#[test]
fn intrinsics_from_field_of_view() {
    let k = Intrinsics::from_vertical_fov(90f64.to_radians(), 64, 48);
    // tan(45°) = 1: the top edge of the image is one focal length above the axis.
    assert!((k.fy - 24.0).abs() < 1e-9 && k.fx == k.fy);
    assert_eq!((k.cx, k.cy), (32.0, 24.0));
    assert!(
        (k.matrix() - Matrix3::new(24.0, 0.0, 32.0, 0.0, 24.0, 24.0, 0.0, 0.0, 1.0))
            .abs()
            .max()
            < 1e-12
    );
}

#[test]
fn look_at_axes_follow_opencv() {
    // Looking along +x with z up: image right is world -y, image down is world -z.
    let pose = look_at_pose(Point3::origin(), Point3::new(2.0, 0.0, 0.0), Vector3::z()).unwrap();
    let r = pose.rotation.to_rotation_matrix();
    let cols = [
        r.matrix().column(0).into_owned(),
        r.matrix().column(1).into_owned(),
        r.matrix().column(2).into_owned(),
    ];
    assert!((cols[0] - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    assert!((cols[1] - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    assert!((cols[2] - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    assert!(look_at_pose(Point3::origin(), Point3::origin(), Vector3::z()).is_none());
    assert!(look_at_pose(Point3::origin(), Point3::new(0.0, 0.0, 1.0), Vector3::z()).is_none());
}

#[test]
fn projection_matches_hand_computed_k_r_t() {
    let k = Intrinsics::from_vertical_fov(50f64.to_radians(), 80, 60);
    let eye = Point3::new(1.2, -0.3, 0.8);
    let target = Point3::new(0.4, 0.1, 0.1);
    let camera = PinholeCamera::look_at(eye, target, Vector3::z(), k).unwrap();

    // By hand: camera axes from the look-at definition, then x_c = R^T (p - eye), then K.
    let f = (target - eye).normalize();
    let right = f.cross(&Vector3::z()).normalize();
    let down = f.cross(&right);
    for p in [
        Point3::new(0.5, 0.0, 0.2),
        Point3::new(0.3, 0.2, 0.0),
        target,
        Point3::new(0.7, -0.25, 0.4),
    ] {
        let d = p - eye;
        let (x, y, z) = (right.dot(&d), down.dot(&d), f.dot(&d));
        let uvw = k.matrix() * Vector3::new(x, y, z);
        let expected = [uvw.x / uvw.z, uvw.y / uvw.z];
        let got = camera.project(&p).unwrap();
        assert!(
            (got[0] as f64 - expected[0]).abs() < 1e-3
                && (got[1] as f64 - expected[1]).abs() < 1e-3,
            "{got:?} vs {expected:?}"
        );
    }
    // The look-at target lands on the principal point.
    let c = camera.project(&target).unwrap();
    assert!((c[0] - 40.0).abs() < 1e-4 && (c[1] - 30.0).abs() < 1e-4);
    // Behind the camera: no pixel.
    assert!(camera.project(&(eye - f)).is_none());
    assert!((camera.eye() - eye).norm() < 1e-12);
}

#[test]
fn sim_keypoints_are_the_camera_projection_of_the_hand_keypoints() {
    let sim = SimArm::new(SimConfig::default()).unwrap();
    let hand = sim.tcp_pose();
    let half = 0.5 * sim.gripper_width();
    // TCP frame: fingertips at ±width/2 along y, palm 0.045 m back along z.
    let world = [
        hand * Point3::new(0.0, half, 0.0),
        hand * Point3::new(0.0, -half, 0.0),
        hand * Point3::new(0.0, 0.0, 0.0584 - 0.1034),
    ];
    for (i, kp) in sim.keypoints().iter().enumerate() {
        let camera = sim.camera(i).unwrap();
        assert!(kp.valid);
        for (got, p) in [kp.left, kp.right, kp.palm].iter().zip(&world) {
            let expected = camera.project(p).unwrap();
            assert!((got[0] - expected[0]).abs() < 1e-3 && (got[1] - expected[1]).abs() < 1e-3);
        }
    }
}
