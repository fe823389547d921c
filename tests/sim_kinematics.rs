//! Kinematics of the simulated arm: FK against hand-built DH matrices and known values,
//! the Jacobian against finite differences, and IK round trips.

use mowam::robot_model::kinematics::{self as kin, IkOptions, JOINTS};
use nalgebra::{Isometry3, Matrix4, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Craig's modified DH matrix written out element by element, independent of the
/// crate's composition of rotations and translations.
fn craig(a: f64, d: f64, alpha: f64, theta: f64) -> Matrix4<f64> {
    let (sa, ca, st, ct) = (alpha.sin(), alpha.cos(), theta.sin(), theta.cos());
    #[rustfmt::skip]
    let m = Matrix4::new(
        ct,      -st,      0.0,  a,
        st * ca, ct * ca, -sa,  -sa * d,
        st * sa, ct * sa,  ca,   ca * d,
        0.0,     0.0,      0.0,  1.0,
    );
    m
}

/// Flange by hand: Franka's table typed in again, not read from the crate.
fn flange_by_hand(q: &[f64; 7]) -> Matrix4<f64> {
    let table = [
        (0.0, 0.333, 0.0),
        (0.0, 0.0, -PI / 2.0),
        (0.0, 0.316, PI / 2.0),
        (0.0825, 0.0, PI / 2.0),
        (-0.0825, 0.384, -PI / 2.0),
        (0.0, 0.0, PI / 2.0),
        (0.088, 0.0, PI / 2.0),
    ];
    let mut m = Matrix4::<f64>::identity();
    for ((a, d, alpha), &theta) in table.iter().zip(q) {
        m *= craig(*a, *d, *alpha, theta);
    }
    m * craig(0.0, 0.107, 0.0, 0.0)
}

fn random_q(rng: &mut ChaCha8Rng) -> [f64; JOINTS] {
    std::array::from_fn(|i| rng.random_range(kin::JOINT_LOWER[i]..kin::JOINT_UPPER[i]))
}

#[test]
fn home_pose_matches_published_numbers() {
    let flange = kin::flange_pose(&kin::HOME);
    let p = flange.translation.vector;
    // The Panda "ready" pose: flange about 0.307 m in front of the base and 0.590 m up.
    assert!(
        (p.x - 0.306891).abs() < 1e-5 && p.y.abs() < 1e-9 && (p.z - 0.590282).abs() < 1e-5,
        "{p}"
    );
    let tcp = kin::tcp_pose(&kin::HOME);
    let t = tcp.translation.vector;
    assert!(
        (t.x - 0.306891).abs() < 1e-5 && (t.z - (0.590282 - 0.1034)).abs() < 1e-5,
        "{t}"
    );
    // Hand pointing straight down with the fingers along base y: Rx(pi).
    let r = tcp.rotation.to_rotation_matrix();
    let expected = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    assert!((r.matrix() - expected).abs().max() < 1e-9, "{r}");
}

#[test]
fn fk_matches_hand_built_dh_matrices() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..200 {
        let q = random_q(&mut rng);
        let by_hand = flange_by_hand(&q);
        let ours = kin::flange_pose(&q).to_homogeneous();
        assert!((by_hand - ours).abs().max() < 1e-12, "q = {q:?}");
    }
}

#[test]
fn jacobian_matches_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let h = 1e-6;
    for _ in 0..50 {
        let q = random_q(&mut rng);
        let jac = kin::jacobian(&q);
        let base = kin::tcp_pose(&q);
        for j in 0..JOINTS {
            let mut qh = q;
            qh[j] += h;
            let moved = kin::tcp_pose(&qh);
            let dp = (moved.translation.vector - base.translation.vector) / h;
            let dw = (moved.rotation * base.rotation.inverse()).scaled_axis() / h;
            for k in 0..3 {
                assert!((jac[(k, j)] - dp[k]).abs() < 1e-5, "linear {k},{j}");
                assert!((jac[(k + 3, j)] - dw[k]).abs() < 1e-5, "angular {k},{j}");
            }
        }
    }
}

#[test]
fn ik_reaches_random_targets_near_the_workspace() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let options = IkOptions {
        max_iterations: 300,
        ..IkOptions::default()
    };
    let mut converged = 0;
    let trials = 100;
    for _ in 0..trials {
        // Reachable by construction: the pose of a random configuration near home.
        let mut q_goal: [f64; JOINTS] =
            std::array::from_fn(|i| kin::HOME[i] + rng.random_range(-0.6..0.6));
        kin::clamp_to_limits(&mut q_goal);
        let target = kin::tcp_pose(&q_goal);
        let solution = kin::solve_ik(&kin::HOME, &target, &options);
        // Whatever happens, joints stay within limits.
        for i in 0..JOINTS {
            assert!(solution.q[i] >= kin::JOINT_LOWER[i] && solution.q[i] <= kin::JOINT_UPPER[i]);
        }
        if solution.converged {
            converged += 1;
            let reached = kin::tcp_pose(&solution.q);
            assert!((reached.translation.vector - target.translation.vector).norm() < 1e-4);
            assert!(reached.rotation.angle_to(&target.rotation) < 1e-3);
        }
    }
    // DLS is local; near home it should essentially always get there.
    assert!(converged >= 97, "{converged}/{trials} converged");
}

#[test]
fn ik_round_trips_a_pose_from_its_own_configuration() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..50 {
        let q = random_q(&mut rng);
        let target = kin::tcp_pose(&q);
        let solution = kin::solve_ik(&q, &target, &IkOptions::default());
        assert!(solution.converged && solution.iterations == 0);
    }
}

#[test]
fn pose_error_is_zero_at_target_and_signed_in_base_frame() {
    let a = kin::tcp_pose(&kin::HOME);
    let (p0, r0) = kin::split_norms(&kin::pose_error(&a, &a));
    assert!(p0 < 1e-12 && r0 < 1e-12);
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1);
    let b = Isometry3::from_parts(
        (a.translation.vector + Vector3::new(0.01, 0.0, 0.0)).into(),
        turn * a.rotation,
    );
    let e = kin::pose_error(&a, &b);
    assert!(
        (e[0] - 0.01).abs() < 1e-12 && (e[5] - 0.1).abs() < 1e-12,
        "{e}"
    );
}

#[test]
fn state_axis_angle_is_near_pi_x_at_home_and_continuous_around_it() {
    let home = kin::tcp_pose(&kin::HOME).rotation;
    let aa = kin::state_axis_angle(&home);
    assert!((aa - Vector3::new(PI, 0.0, 0.0)).norm() < 1e-9, "{aa}");
    for tilt in [-0.05, 0.05] {
        for axis in [Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis()] {
            let r = UnitQuaternion::from_axis_angle(&axis, tilt) * home;
            let v = kin::state_axis_angle(&r);
            // Near a half turn the map stretches yaw by up to pi/2, but never flips sign.
            assert!((v - aa).norm() < 0.1 && v.x > 3.0, "{v} vs {aa}");
            // Round trip: the vector still encodes the same rotation.
            assert!(UnitQuaternion::from_scaled_axis(v).angle_to(&r) < 1e-9);
        }
    }
}

#[test]
fn clamp_to_limits_reports_clamping() {
    let mut q = kin::HOME;
    assert!(!kin::clamp_to_limits(&mut q));
    q[3] = 0.5;
    assert!(kin::clamp_to_limits(&mut q));
    assert_eq!(q[3], kin::JOINT_UPPER[3]);
}
