//! Gradient-free inpainting of the action prefix, for smooth chunk transitions.
//!
//! While the next chunk is denoised, the arm keeps executing the current one. The actions it
//! will still execute before the new chunk arrives are *committed*: the new chunk must agree
//! with them. At every flow step the committed rows of `x_action` are overwritten with the
//! committed actions noised to that step's level, `(1 − σ)·a + σ·ε` (ε is the chunk's own
//! initial noise, so the path is the one the flow would take to `a`); the rest of the overlap
//! is blended in with a decaying weight, and rows past the overlap are left to the model. At
//! σ = 0 the frozen rows equal the committed actions exactly.
//!
//! The committed motion rows (the executing chunk's predicted motion for the same future
//! steps) are held the same way, with the same weights, so the motion the verifier scores
//! describes the actions that will actually run, not a motion the frozen rows contradict.

use ndarray::{Array1, Array2, Array3, Array4, Axis};

/// Committed actions and how strongly each row of the new chunk is held to them.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    /// Committed actions in model units (normalised), `[H, A]`; rows past the overlap unused.
    pub actions: Array2<f32>,
    /// Per-row weight in `[0, 1]`, `[H]`: 1 frozen, 0 free.
    pub weights: Array1<f32>,
    /// Committed motion in model units, `[H, Vm, 10]`, held with the same weights; `None`
    /// when there is none to hold (an action-only bundle, or a chunk without motion).
    pub motion: Option<Array3<f32>>,
}

impl Guidance {
    /// Frozen prefix of `frozen` rows, then an exponential ramp down over the rest of the
    /// `overlap` rows that have committed actions, then free rows.
    pub fn ramp(actions: Array2<f32>, frozen: usize, overlap: usize) -> Self {
        let h = actions.nrows();
        let overlap = overlap.min(h);
        let frozen = frozen.min(overlap);
        let span = (overlap - frozen + 1) as f32;
        let weights = (0..h)
            .map(|j| {
                if j < frozen {
                    1.0
                } else if j < overlap {
                    (-3.0 * (j - frozen + 1) as f32 / span).exp()
                } else {
                    0.0
                }
            })
            .collect();
        Self {
            actions,
            weights,
            motion: None,
        }
    }

    /// The same guidance also holding the motion rows to `motion` (model units, `[H, Vm, 10]`).
    pub fn with_motion(mut self, motion: Array3<f32>) -> Self {
        self.motion = Some(motion);
        self
    }

    /// Pulls the motion `x` `[K, H, Vm, 10]` towards the committed motion at noise level
    /// `sigma`, row by row with the action rows' weights; nothing without committed motion.
    pub(crate) fn apply_motion(&self, x: &mut Array4<f32>, noise: &Array4<f32>, sigma: f32) {
        let Some(motion) = &self.motion else { return };
        for (mut cand, eps) in x.outer_iter_mut().zip(noise.outer_iter()) {
            for (j, (&w, m)) in self.weights.iter().zip(motion.outer_iter()).enumerate() {
                if w == 0.0 {
                    continue;
                }
                let mut row = cand.index_axis_mut(Axis(0), j);
                for ((x, &m), &e) in row.iter_mut().zip(m).zip(eps.index_axis(Axis(0), j)) {
                    let target = (1.0 - sigma) * m + sigma * e;
                    *x = w * target + (1.0 - w) * *x;
                }
            }
        }
    }

    /// Pulls `x` `[K, H, A]` towards the committed actions at noise level `sigma`.
    pub(crate) fn apply(&self, x: &mut Array3<f32>, noise: &Array3<f32>, sigma: f32) {
        for (mut cand, eps) in x.outer_iter_mut().zip(noise.outer_iter()) {
            for (j, (&w, a)) in self
                .weights
                .iter()
                .zip(self.actions.outer_iter())
                .enumerate()
            {
                if w == 0.0 {
                    continue;
                }
                let mut row = cand.index_axis_mut(Axis(0), j);
                for ((x, &a), &e) in row.iter_mut().zip(a).zip(eps.index_axis(Axis(0), j)) {
                    let target = (1.0 - sigma) * a + sigma * e;
                    *x = w * target + (1.0 - w) * *x;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_freezes_then_decays_then_frees() {
        let g = Guidance::ramp(Array2::zeros((8, 2)), 2, 5);
        let w = g.weights.to_vec();
        assert_eq!(&w[..2], &[1.0, 1.0]);
        assert!(
            w[2] < 1.0 && w[2] > w[3] && w[3] > w[4] && w[4] > 0.0,
            "{w:?}"
        );
        assert_eq!(&w[5..], &[0.0, 0.0, 0.0]);
    }

    #[test]
    fn frozen_rows_land_exactly_on_the_committed_actions_at_sigma_zero() {
        let committed = Array2::from_shape_fn((4, 2), |(j, a)| (j * 2 + a) as f32);
        let g = Guidance::ramp(committed.clone(), 2, 3);
        let noise = Array3::from_elem((3, 4, 2), 0.5);
        let mut x = Array3::from_elem((3, 4, 2), 9.0);
        g.apply(&mut x, &noise, 0.0);
        for k in 0..3 {
            assert_eq!(
                x.index_axis(Axis(0), k).slice(ndarray::s![..2, ..]),
                committed.slice(ndarray::s![..2, ..])
            );
            assert_eq!(x[[k, 3, 0]], 9.0, "free rows untouched");
        }
        // At sigma = 1 the frozen rows are the initial noise, as the flow starts.
        let mut x = Array3::from_elem((3, 4, 2), 9.0);
        g.apply(&mut x, &noise, 1.0);
        assert_eq!(x[[1, 0, 1]], 0.5);
    }

    #[test]
    fn committed_motion_rows_are_held_like_the_actions() {
        let committed = Array3::from_shape_fn((4, 1, 10), |(j, _, c)| (j * 10 + c) as f32);
        let g = Guidance::ramp(Array2::zeros((4, 2)), 2, 3);
        let noise = Array4::from_elem((3, 4, 1, 10), 0.5);
        let mut x = Array4::from_elem((3, 4, 1, 10), 9.0);
        // Without committed motion nothing moves.
        g.apply_motion(&mut x, &noise, 0.0);
        assert!(x.iter().all(|&v| v == 9.0));
        let g = g.with_motion(committed.clone());
        g.apply_motion(&mut x, &noise, 0.0);
        for k in 0..3 {
            let cand = x.index_axis(Axis(0), k);
            assert_eq!(
                cand.slice(ndarray::s![..2, .., ..]),
                committed.slice(ndarray::s![..2, .., ..])
            );
            let w = g.weights[2];
            let blended = w * committed[[2, 0, 3]] + (1.0 - w) * 9.0;
            assert_eq!(cand[[2, 0, 3]], blended, "the ramp row is blended");
            assert_eq!(cand[[3, 0, 0]], 9.0, "free rows untouched");
        }
    }
}
