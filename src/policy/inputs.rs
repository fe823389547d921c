//! What the policy feeds each graph, and the noise it starts from.

use ndarray::{Array1, Array3, Array4};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::PolicyError;
use crate::bundle::{Dims, MOTION_COMPONENTS};

/// One observation in raw units: what the cameras and the robot report.
#[derive(Debug, Clone)]
pub struct Observation {
    /// uint8 `[V, height, width, 3]`, RGB, views in manifest order.
    pub images: Array4<u8>,
    /// float32 `[state_dim]`, raw units (the policy normalises it).
    pub state: Array1<f32>,
}

impl Observation {
    /// Checks the observation against the bundle's sizes.
    pub fn check(&self, dims: &Dims) -> Result<(), PolicyError> {
        let want = [dims.views, dims.height, dims.width, 3];
        if self.images.shape() != want {
            return Err(PolicyError::Input {
                what: "observation images".into(),
                problem: format!(
                    "shape is {:?}, the bundle needs [views={}, height={}, width={}, 3] (uint8 RGB)",
                    self.images.shape(),
                    dims.views,
                    dims.height,
                    dims.width
                ),
            });
        }
        if self.state.len() != dims.state_dim {
            return Err(PolicyError::Input {
                what: "observation state".into(),
                problem: format!(
                    "has {} numbers, the bundle's state_dim is {}",
                    self.state.len(),
                    dims.state_dim
                ),
            });
        }
        if let Some(i) = self.state.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::Input {
                what: "observation state".into(),
                problem: format!("entry {i} is {}, not a finite number", self.state[i]),
            });
        }
        Ok(())
    }
}

/// Where the initial noise comes from.
#[derive(Debug, Clone)]
pub enum Noise {
    /// Standard normal, one ChaCha8 stream per candidate: candidate `k` draws from the
    /// generator seeded with this value on stream `k`, its `H*A` action values and then its
    /// `H*Vm*10` motion values, row-major. Candidate `k` is therefore the same whatever K
    /// is, so runs at different K are paired (K = 1 is candidate 0 of K = 4).
    Seeded(u64),
    /// Given tensors (`--noise`), for cross-checking implementations.
    Given {
        /// float32 `[K, H, A]`.
        action: Array3<f32>,
        /// float32 `[K, H, Vm, 10]`.
        motion: Array4<f32>,
    },
}

impl Noise {
    /// The number of candidates the noise implies, when it fixes one.
    pub fn candidates(&self) -> Option<usize> {
        match self {
            Noise::Seeded(_) => None,
            Noise::Given { action, .. } => Some(action.shape()[0]),
        }
    }

    /// Produces the starting point `(x_action, x_motion)` for `k` candidates.
    pub fn draw(&self, k: usize, dims: &Dims) -> Result<(Array3<f32>, Array4<f32>), PolicyError> {
        let a_shape = (k, dims.horizon, dims.action_dim);
        let m_shape = (k, dims.horizon, dims.motion_views, MOTION_COMPONENTS);
        match self {
            Noise::Seeded(seed) => {
                let mut action = Array3::zeros(a_shape);
                let mut motion = Array4::zeros(m_shape);
                for (c, (mut a, mut m)) in action
                    .outer_iter_mut()
                    .zip(motion.outer_iter_mut())
                    .enumerate()
                {
                    let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                    rng.set_stream(c as u64);
                    // Action before motion within a candidate: a bundle with more motion
                    // views draws the same actions.
                    for v in a.iter_mut().chain(m.iter_mut()) {
                        *v = StandardNormal.sample(&mut rng);
                    }
                }
                Ok((action, motion))
            }
            Noise::Given { action, motion } => {
                let bad = |what: &str, got: &[usize], want: String| PolicyError::Input {
                    what: format!("noise {what}"),
                    problem: format!("shape is {got:?}, expected {want}"),
                };
                if action.dim() != a_shape {
                    return Err(bad(
                        "action",
                        action.shape(),
                        format!("[{}, {}, {}] (K, H, A)", k, dims.horizon, dims.action_dim),
                    ));
                }
                if motion.dim() != m_shape {
                    return Err(bad(
                        "motion",
                        motion.shape(),
                        format!(
                            "[{}, {}, {}, {MOTION_COMPONENTS}] (K, H, Vm, 10)",
                            k, dims.horizon, dims.motion_views
                        ),
                    ));
                }
                for (what, slice) in [
                    ("action", action.as_slice_memory_order()),
                    ("motion", motion.as_slice_memory_order()),
                ] {
                    if let Some(i) = slice.and_then(|s| s.iter().position(|v| !v.is_finite())) {
                        return Err(PolicyError::Input {
                            what: format!("noise {what}"),
                            problem: format!("holds a non-finite value at flat index {i}"),
                        });
                    }
                }
                Ok((
                    action.as_standard_layout().into_owned(),
                    motion.as_standard_layout().into_owned(),
                ))
            }
        }
    }
}
