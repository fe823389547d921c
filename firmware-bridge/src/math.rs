//! Small vector and quaternion helpers for interpolation and rate limiting.
//!
//! Quaternions are `[w, x, y, z]`. Functions are total: degenerate inputs give a
//! defined result, never a panic or NaN from finite input.

/// Linear interpolation `a + (b - a) t`.
pub(crate) fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// Move `from` toward `to` by at most `max_step` (≥ 0). Returns the new value and
/// whether the step was cut.
pub(crate) fn step_toward(from: f32, to: f32, max_step: f32) -> (f32, bool) {
    let delta = to - from;
    if delta > max_step {
        (from + max_step, true)
    } else if delta < -max_step {
        (from - max_step, true)
    } else {
        (to, false)
    }
}

pub(crate) fn dot4(a: [f32; 4], b: [f32; 4]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
}

/// Normalise a quaternion; `None` if its norm is (nearly) zero or not finite.
pub(crate) fn normalize(q: [f32; 4]) -> Option<[f32; 4]> {
    let norm = libm::sqrtf(dot4(q, q));
    if !norm.is_finite() || norm < 1e-6 {
        return None;
    }
    Some(q.map(|c| c / norm))
}

/// The rotation angle (rad, in `[0, π]`) between two unit quaternions.
pub(crate) fn angle_between(a: [f32; 4], b: [f32; 4]) -> f32 {
    let d = libm::fabsf(dot4(a, b)).min(1.0);
    2.0 * libm::acosf(d)
}

/// Spherical linear interpolation between unit quaternions along the shorter arc.
pub(crate) fn slerp(a: [f32; 4], b: [f32; 4], t: f32) -> [f32; 4] {
    let mut d = dot4(a, b);
    let b = if d < 0.0 {
        d = -d;
        b.map(|c| -c)
    } else {
        b
    };
    let (wa, wb) = if d > 0.9995 {
        // Nearly parallel: linear interpolation is exact enough, and stable.
        (1.0 - t, t)
    } else {
        let theta = libm::acosf(d);
        let s = libm::sinf(theta);
        (libm::sinf((1.0 - t) * theta) / s, libm::sinf(t * theta) / s)
    };
    let q = core::array::from_fn(|i| wa * a[i] + wb * b[i]);
    normalize(q).unwrap_or(a)
}

/// Euclidean length of a 3-vector.
pub(crate) fn norm3(v: [f32; 3]) -> f32 {
    libm::sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 4], b: [f32; 4]) -> bool {
        // q and -q are the same rotation.
        let d = dot4(a, b).abs();
        (d - 1.0).abs() < 1e-5
    }

    #[test]
    fn slerp_endpoints_and_midpoint() {
        let id = [1.0, 0.0, 0.0, 0.0];
        let half = core::f32::consts::FRAC_PI_4; // 90° about z: half-angle 45°
        let rz = [libm::cosf(half), 0.0, 0.0, libm::sinf(half)];
        assert!(close(slerp(id, rz, 0.0), id));
        assert!(close(slerp(id, rz, 1.0), rz));
        let mid = slerp(id, rz, 0.5);
        assert!((angle_between(id, mid) - core::f32::consts::FRAC_PI_4).abs() < 1e-5);
        // Shorter arc even when the target is given with the opposite sign.
        let neg = rz.map(|c| -c);
        let mid2 = slerp(id, neg, 0.5);
        assert!(close(mid, mid2));
    }

    #[test]
    fn degenerate_inputs() {
        assert_eq!(normalize([0.0; 4]), None);
        assert_eq!(normalize([f32::NAN, 0.0, 0.0, 1.0]), None);
        let id = [1.0, 0.0, 0.0, 0.0];
        assert!(close(slerp(id, id, 0.3), id));
        assert_eq!(angle_between(id, id), 0.0);
    }

    #[test]
    fn step_limits() {
        assert_eq!(step_toward(0.0, 1.0, 0.25), (0.25, true));
        assert_eq!(step_toward(0.0, -1.0, 0.25), (-0.25, true));
        assert_eq!(step_toward(0.0, 0.1, 0.25), (0.1, false));
        assert_eq!(step_toward(0.0, 1.0, 0.0), (0.0, true));
    }
}
