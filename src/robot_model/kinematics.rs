//! Franka Panda kinematics: forward kinematics from the published modified (Craig) DH
//! parameters, the geometric Jacobian, and damped least-squares (DLS) inverse kinematics.
//!
//! Pure functions of the joint vector; nothing here allocates. Frames follow Franka's
//! documentation: base frame z up, joint `i` rotates about the z axis of frame `i`, the
//! flange sits 0.107 m past frame 7, and the hand is yawed by -π/4 about the flange with its
//! tool centre point (TCP, between the fingertips) 0.1034 m further along z. In the hand
//! frame the fingers open along ±y and point along +z.

use nalgebra::{
    Isometry3, Matrix6, Matrix6x1, Point3, SMatrix, Translation3, UnitQuaternion, Vector3,
};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// Number of arm joints.
pub const JOINTS: usize = 7;

/// One row of the modified DH table: frame `i` = frame `i-1` · Rx(alpha) · Tx(a) · Rz(q) · Tz(d).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhRow {
    /// Link length a_{i-1} (m).
    pub a: f64,
    /// Link offset d_i (m).
    pub d: f64,
    /// Link twist alpha_{i-1} (rad).
    pub alpha: f64,
}

/// The Panda's modified DH parameters, joints 1 to 7 (Franka's published table).
pub const PANDA_DH: [DhRow; JOINTS] = [
    DhRow {
        a: 0.0,
        d: 0.333,
        alpha: 0.0,
    },
    DhRow {
        a: 0.0,
        d: 0.0,
        alpha: -FRAC_PI_2,
    },
    DhRow {
        a: 0.0,
        d: 0.316,
        alpha: FRAC_PI_2,
    },
    DhRow {
        a: 0.0825,
        d: 0.0,
        alpha: FRAC_PI_2,
    },
    DhRow {
        a: -0.0825,
        d: 0.384,
        alpha: -FRAC_PI_2,
    },
    DhRow {
        a: 0.0,
        d: 0.0,
        alpha: FRAC_PI_2,
    },
    DhRow {
        a: 0.088,
        d: 0.0,
        alpha: FRAC_PI_2,
    },
];

/// Distance from frame 7 to the flange along z (m).
pub const FLANGE_OFFSET: f64 = 0.107;
/// Yaw of the hand about the flange z axis (rad).
pub const HAND_YAW: f64 = -FRAC_PI_4;
/// Distance from the flange to the TCP along the hand z axis (m).
pub const TCP_OFFSET: f64 = 0.1034;
/// Distance from the flange to the palm (where the fingers leave the hand) along z (m).
pub const PALM_OFFSET: f64 = 0.0584;

/// Lower joint limits (rad).
pub const JOINT_LOWER: [f64; JOINTS] = [
    -2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973,
];
/// Upper joint limits (rad).
pub const JOINT_UPPER: [f64; JOINTS] = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973];
/// Joint velocity limits (rad/s).
pub const JOINT_VELOCITY: [f64; JOINTS] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];

/// The usual "ready" pose: hand pointing down in front of the base, fingers along base y.
pub const HOME: [f64; JOINTS] = [
    0.0,
    -FRAC_PI_4,
    0.0,
    -3.0 * FRAC_PI_4,
    0.0,
    FRAC_PI_2,
    FRAC_PI_4,
];

/// Transform of one modified DH row at joint angle `q`.
pub fn dh_transform(row: &DhRow, q: f64) -> Isometry3<f64> {
    Isometry3::rotation(Vector3::x() * row.alpha)
        * Isometry3::translation(row.a, 0.0, 0.0)
        * Isometry3::rotation(Vector3::z() * q)
        * Isometry3::translation(0.0, 0.0, row.d)
}

/// Frames 1..=7 of the arm plus the flange (index 7), in the base frame.
pub fn link_frames(q: &[f64; JOINTS]) -> [Isometry3<f64>; JOINTS + 1] {
    let mut frames = [Isometry3::identity(); JOINTS + 1];
    let mut pose = Isometry3::identity();
    for (i, (row, &qi)) in PANDA_DH.iter().zip(q).enumerate() {
        pose *= dh_transform(row, qi);
        frames[i] = pose;
    }
    frames[JOINTS] = pose * Translation3::new(0.0, 0.0, FLANGE_OFFSET);
    frames
}

/// The flange pose in the base frame.
pub fn flange_pose(q: &[f64; JOINTS]) -> Isometry3<f64> {
    link_frames(q)[JOINTS]
}

/// The hand frame (at the flange, yawed by [`HAND_YAW`]) in the base frame.
pub fn hand_pose(q: &[f64; JOINTS]) -> Isometry3<f64> {
    flange_pose(q) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), HAND_YAW)
}

/// The TCP pose (hand orientation, between the fingertips) in the base frame.
pub fn tcp_pose(q: &[f64; JOINTS]) -> Isometry3<f64> {
    hand_pose(q) * Translation3::new(0.0, 0.0, TCP_OFFSET)
}

/// Geometric Jacobian of the TCP: rows are linear (m/rad) then angular (rad/rad) velocity
/// in the base frame, one column per joint.
pub fn jacobian(q: &[f64; JOINTS]) -> SMatrix<f64, 6, JOINTS> {
    let frames = link_frames(q);
    let tcp = frames[JOINTS] * Point3::new(0.0, 0.0, TCP_OFFSET);
    let mut jac = SMatrix::<f64, 6, JOINTS>::zeros();
    for (i, frame) in frames.iter().take(JOINTS).enumerate() {
        let axis = frame.rotation * Vector3::z();
        let lever = tcp - Point3::from(frame.translation.vector);
        let linear = axis.cross(&lever);
        jac.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
        jac.fixed_view_mut::<3, 1>(3, i).copy_from(&axis);
    }
    jac
}

/// Pose error from `current` to `target` in the base frame: position difference (m) then
/// the rotation taking `current` to `target` as an axis-angle vector (rad).
pub fn pose_error(current: &Isometry3<f64>, target: &Isometry3<f64>) -> Matrix6x1<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    Matrix6x1::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// One damped least-squares step: the joint change that best reduces `error` (see
/// [`pose_error`]) given the Jacobian, Δq = Jᵀ(JJᵀ + λ²I)⁻¹ e. Damping keeps the step
/// bounded near singularities at the cost of a slightly shorter step elsewhere.
pub fn dls_step(
    jac: &SMatrix<f64, 6, JOINTS>,
    error: &Matrix6x1<f64>,
    damping: f64,
) -> SMatrix<f64, JOINTS, 1> {
    let jjt = jac * jac.transpose() + Matrix6::identity() * (damping * damping);
    match jjt.cholesky() {
        Some(chol) => jac.transpose() * chol.solve(error),
        // JJᵀ + λ²I is positive definite for λ > 0; only λ = 0 at a singularity lands here.
        None => SMatrix::zeros(),
    }
}

/// The DLS pseudo-inverse's null-space projector I - J⁺J, used to pull redundant joints
/// toward a rest posture without moving the TCP (to first order).
pub fn null_space_projector(
    jac: &SMatrix<f64, 6, JOINTS>,
    damping: f64,
) -> SMatrix<f64, JOINTS, JOINTS> {
    let jjt = jac * jac.transpose() + Matrix6::identity() * (damping * damping);
    match jjt.cholesky() {
        Some(chol) => {
            SMatrix::<f64, JOINTS, JOINTS>::identity() - jac.transpose() * chol.solve(jac)
        }
        None => SMatrix::zeros(),
    }
}

/// Clamps each joint into its limits; returns whether any joint was clamped.
pub fn clamp_to_limits(q: &mut [f64; JOINTS]) -> bool {
    let mut clamped = false;
    for ((qi, lo), hi) in q.iter_mut().zip(JOINT_LOWER).zip(JOINT_UPPER) {
        let c = qi.clamp(lo, hi);
        clamped |= c != *qi;
        *qi = c;
    }
    clamped
}

/// Options for [`solve_ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Most DLS iterations.
    pub max_iterations: usize,
    /// DLS damping λ.
    pub damping: f64,
    /// Stop once the position error is below this (m)...
    pub position_tolerance: f64,
    /// ...and the rotation error below this (rad).
    pub rotation_tolerance: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            damping: 0.05,
            position_tolerance: 1e-4,
            rotation_tolerance: 1e-3,
        }
    }
}

/// Result of [`solve_ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Joint positions reached (always within limits).
    pub q: [f64; JOINTS],
    /// Iterations used.
    pub iterations: usize,
    /// Remaining position error (m).
    pub position_error: f64,
    /// Remaining rotation error (rad).
    pub rotation_error: f64,
    /// Whether both tolerances were met.
    pub converged: bool,
}

/// Iterates DLS steps from `q0` toward the TCP pose `target`, clamping to joint limits
/// after every step.
pub fn solve_ik(q0: &[f64; JOINTS], target: &Isometry3<f64>, options: &IkOptions) -> IkSolution {
    let mut q = *q0;
    clamp_to_limits(&mut q);
    let mut iterations = 0;
    loop {
        let err = pose_error(&tcp_pose(&q), target);
        let (pos, rot) = split_norms(&err);
        let converged = pos <= options.position_tolerance && rot <= options.rotation_tolerance;
        if converged || iterations >= options.max_iterations {
            return IkSolution {
                q,
                iterations,
                position_error: pos,
                rotation_error: rot,
                converged,
            };
        }
        let dq = dls_step(&jacobian(&q), &err, options.damping);
        for (qi, d) in q.iter_mut().zip(dq.iter()) {
            *qi += d;
        }
        clamp_to_limits(&mut q);
        iterations += 1;
    }
}

/// Norms of the position and rotation halves of a pose error.
pub fn split_norms(err: &Matrix6x1<f64>) -> (f64, f64) {
    (err.fixed_rows::<3>(0).norm(), err.fixed_rows::<3>(3).norm())
}

/// Axis-angle vector of a rotation for the state vector. The hemisphere is chosen so the
/// x component is non-negative: that keeps the value continuous around the gripper-down
/// pose (≈ [π, 0, 0]) the bundle's state normalisers are centred on, at the price of a
/// jump for rotations whose axis is perpendicular to x.
pub fn state_axis_angle(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = rotation.quaternion();
    let (w, v) = if q.i < 0.0 || (q.i == 0.0 && q.w < 0.0) {
        (-q.w, -q.vector())
    } else {
        (q.w, q.vector().into_owned())
    };
    let sin_half = v.norm();
    if sin_half < 1e-12 {
        return Vector3::zeros();
    }
    let angle = 2.0 * sin_half.atan2(w);
    v * (angle / sin_half)
}

/// DLS iterations per control tick; deltas of a tick converge in two or three.
const TICK_ITERATIONS: usize = 8;
/// DLS damping used per tick.
const TICK_DAMPING: f64 = 0.05;
/// Fraction of the way back to [`HOME`] the redundant joints move each tick, in the
/// Jacobian's null space; keeps the elbow from drifting toward limits over long episodes.
const POSTURE_GAIN: f64 = 0.02;

/// Joint motion of one control tick, from [`ik_tick`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickMotion {
    /// Joint positions after the tick (within limits).
    pub q: [f64; JOINTS],
    /// Whether a joint was held at a position limit.
    pub joint_limited: bool,
    /// Whether the step was shortened to respect the velocity limits.
    pub velocity_limited: bool,
}

/// One control tick of `dt` seconds from `q` toward the TCP pose `target`: a small
/// null-space pull toward [`HOME`], DLS iterations clamped to the position limits, then
/// the whole step scaled down if any joint would pass its velocity limit.
pub fn ik_tick(q: &[f64; JOINTS], target: &Isometry3<f64>, dt: f64) -> TickMotion {
    let start = *q;
    let mut q = start;
    // Posture pull first, so the IK iterations below undo its (second-order) TCP drift.
    let projector = null_space_projector(&jacobian(&q), TICK_DAMPING);
    let rest = SMatrix::<f64, JOINTS, 1>::from_fn(|i, _| POSTURE_GAIN * (HOME[i] - q[i]));
    for (qi, d) in q.iter_mut().zip((projector * rest).iter()) {
        *qi += d;
    }
    let mut joint_limited = clamp_to_limits(&mut q);
    for _ in 0..TICK_ITERATIONS {
        let err = pose_error(&tcp_pose(&q), target);
        let (pos, rot) = split_norms(&err);
        if pos < 1e-6 && rot < 1e-5 {
            break;
        }
        let dq = dls_step(&jacobian(&q), &err, TICK_DAMPING);
        for (qi, d) in q.iter_mut().zip(dq.iter()) {
            *qi += d;
        }
        joint_limited |= clamp_to_limits(&mut q);
    }
    // Scale the whole step, not each joint, so the TCP keeps its direction.
    let mut scale: f64 = 1.0;
    for i in 0..JOINTS {
        let step = (q[i] - start[i]).abs();
        let limit = JOINT_VELOCITY[i] * dt;
        if step > limit {
            scale = scale.min(limit / step);
        }
    }
    for i in 0..JOINTS {
        q[i] = start[i] + scale * (q[i] - start[i]);
    }
    joint_limited |= clamp_to_limits(&mut q);
    TickMotion {
        q,
        joint_limited,
        velocity_limited: scale < 1.0,
    }
}
