//! The scripted expert: end-effector delta actions from the true scene, in the action layout
//! the pipeline executes (delta TCP xyz in metres, delta axis-angle in radians applied in
//! the base frame, gripper command -1 open .. +1 closed), one per control tick.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{reach_point, Task, TaskError};
use crate::sim::{SimArm, ACTION_DIM};

/// Height (m) of the TCP while travelling to the push start.
const TRAVEL_Z: f64 = 0.12;
/// Height (m) of the TCP while pushing: the closed fingers overlap the block's side.
const PUSH_Z: f64 = 0.02;
/// Gap (m) between the fingers and the block's side at the push start.
const PUSH_GAP: f64 = 0.035;
/// How far (m) the expert pushes past the block's start (more than the success distance).
const PUSH_TARGET: f64 = 0.10;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Reach tasks: go to the reach point and stay there.
    Reach,
    /// Push: above the start point, then down beside the block, then along +y, then up.
    Approach,
    Descend,
    Push,
    Retreat,
}

/// A scripted expert for one episode. Its speed, gain and a little action noise are drawn
/// from the episode seed, so demonstrations differ in more than object placement.
#[derive(Debug, Clone)]
pub struct Expert {
    task: Task,
    object: usize,
    phase: Phase,
    gain: f64,
    max_step: f64,
    noise: f64,
    rng: ChaCha8Rng,
    home_rotation: UnitQuaternion<f64>,
    push_start: [f64; 2],
    start_y: f64,
}

impl Expert {
    /// An expert for `task` on `sim` (just reset), with its randomness drawn from `seed`.
    pub fn new(task: Task, sim: &SimArm, seed: u64) -> Result<Self, TaskError> {
        let object = task.object_index(sim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ede4_be27_u64);
        let o = &sim.objects()[object];
        let c = o.pose.translation.vector;
        let half_y = o.shape.support(&o.pose.rotation, &Vector3::y());
        Ok(Self {
            task,
            object,
            phase: match task {
                Task::PushBlueBlockLeft => Phase::Approach,
                _ => Phase::Reach,
            },
            gain: rng.random_range(0.25..0.4),
            max_step: rng.random_range(0.010..0.016),
            noise: 0.0015,
            rng,
            home_rotation: sim.tcp_pose().rotation,
            push_start: [c.x, c.y - half_y - PUSH_GAP],
            start_y: c.y,
        })
    }

    /// The action for this tick, given the sim as it is now.
    pub fn act(&mut self, sim: &SimArm) -> [f32; ACTION_DIM] {
        let tcp = sim.tcp_pose();
        let p = tcp.translation.vector;
        let (target, gripper) = match self.task {
            Task::ReachRedCube | Task::ReachGreenBall => {
                (Vector3::from(reach_point(sim, self.object)), -1.0)
            }
            Task::PushBlueBlockLeft => (self.push_target(sim, &p), 1.0),
        };
        let mut delta = (target - p) * self.gain;
        let norm = delta.norm();
        if norm > self.max_step {
            delta *= self.max_step / norm;
        }
        if norm > 1e-4 {
            for v in delta.iter_mut() {
                *v += self.rng.random_range(-self.noise..=self.noise);
            }
        }
        // Hold the start orientation: correct drift a fraction at a time.
        let rot = (self.home_rotation * tcp.rotation.inverse()).scaled_axis() * 0.3;
        [delta.x, delta.y, delta.z, rot.x, rot.y, rot.z, gripper].map(|v| v as f32)
    }

    fn push_target(&mut self, sim: &SimArm, p: &Vector3<f64>) -> Vector3<f64> {
        let near = |a: f64, b: f64, tol: f64| (a - b).abs() < tol;
        let [sx, sy] = self.push_start;
        loop {
            let (target, done) = match self.phase {
                Phase::Approach => {
                    let t = Vector3::new(sx, sy, TRAVEL_Z);
                    (t, (t - p).norm() < 0.012)
                }
                Phase::Descend => {
                    let t = Vector3::new(sx, sy, PUSH_Z);
                    (t, near(p.z, PUSH_Z, 0.008))
                }
                Phase::Push => {
                    let y = self.start_y + PUSH_TARGET;
                    let block_y = sim.objects()[self.object].pose.translation.y;
                    let t = Vector3::new(sx, y, PUSH_Z);
                    (
                        t,
                        block_y - self.start_y >= PUSH_TARGET - 0.01 || near(p.y, y, 0.005),
                    )
                }
                Phase::Retreat => (Vector3::new(p.x, p.y, TRAVEL_Z), false),
                Phase::Reach => unreachable!("reach phase in a push task"),
            };
            if !done {
                return target;
            }
            self.phase = match self.phase {
                Phase::Approach => Phase::Descend,
                Phase::Descend => Phase::Push,
                _ => Phase::Retreat,
            };
        }
    }
}
