//! The shifted flow-matching schedule (Wan / Fast-WAM style).

/// `sigma_i = shift * u_i / (1 + (shift - 1) * u_i)` with `u_i = 1 - i / N`, for `i = 0..=N`.
///
/// Computed in f64 so every implementation of the contract agrees to the last f32 bit after
/// rounding; sigma 1 is pure noise and 0 is data.
pub fn sigmas(steps: usize, shift: f64) -> Vec<f64> {
    (0..=steps)
        .map(|i| {
            let u = 1.0 - i as f64 / steps as f64;
            shift * u / (1.0 + (shift - 1.0) * u)
        })
        .collect()
}

/// One Euler step of the sampler: the timestep fed to the denoiser and the step size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// `sigma_i * time_scale`, as fed to the graph's `t`.
    pub t: f32,
    /// `sigma_{i+1} - sigma_i` (negative), applied as `x += dt * v` in f32.
    pub dt: f32,
}

/// The N steps for a sampler configuration.
pub fn steps(steps: usize, shift: f64, time_scale: f64) -> Vec<Step> {
    let s = sigmas(steps, shift);
    s.windows(2)
        .map(|w| Step {
            t: (w[0] * time_scale) as f32,
            dt: (w[1] - w[0]) as f32,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_noise_and_data() {
        let s = sigmas(10, 5.0);
        assert_eq!(s.len(), 11);
        assert_eq!(s[0], 1.0);
        assert_eq!(s[10], 0.0);
        assert!(
            s.windows(2).all(|w| w[1] < w[0]),
            "strictly decreasing: {s:?}"
        );
    }

    #[test]
    fn shift_one_is_linear() {
        let s = sigmas(4, 1.0);
        assert_eq!(s, vec![1.0, 0.75, 0.5, 0.25, 0.0]);
    }

    #[test]
    fn shift_spends_more_steps_at_high_noise() {
        // With shift 5, the midpoint u = 0.5 maps to 5*0.5/(1+4*0.5) = 5/6.
        let s = sigmas(2, 5.0);
        assert!((s[1] - 5.0 / 6.0).abs() < 1e-15);
    }

    #[test]
    fn steps_sum_to_minus_one_and_feed_scaled_time() {
        let st = steps(10, 5.0, 1000.0);
        assert_eq!(st.len(), 10);
        assert_eq!(st[0].t, 1000.0);
        let total: f64 = st.iter().map(|s| s.dt as f64).sum();
        assert!((total + 1.0).abs() < 1e-6, "{total}");
    }
}
