//! The scripted expert: end-effector delta actions from the true scene, in the action layout
//! the pipeline executes (delta TCP xyz in metres, delta axis-angle in radians applied in
//! the base frame, gripper command -1 open .. +1 closed), one per control tick.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{reach_point, Task, TaskError};
use crate::sim::{hand::MAX_WIDTH, SimArm, ACTION_DIM};

/// Height (m) of the TCP while travelling to the push start.
const TRAVEL_Z: f64 = 0.12;
/// Height (m) of the TCP while pushing: the closed fingers overlap the block's side.
const PUSH_Z: f64 = 0.02;
/// Gap (m) between the fingers and the block's side at the push start.
const PUSH_GAP: f64 = 0.035;
/// How far (m) the expert pushes past the block's start (more than the success distance).
const PUSH_TARGET: f64 = 0.10;
/// Height (m) of the TCP above the table while hovering over the cube before descending:
/// the fingertips clear its top by 5 cm.
const HOVER_Z: f64 = 0.10;
/// Height (m) of the TCP (the fingertips) when closing on the cube: the pads cover its
/// lower three quarters or so, well inside the grasp test's overlap.
const GRASP_Z: f64 = 0.015;
/// How far (m) the expert lifts the TCP above where it grasped (more than the success
/// height, so a policy copying it has margin).
const LIFT_TARGET: f64 = 0.09;
/// Largest orientation correction per tick while picking (rad): aligning with the cube
/// turns the hand by up to 45°, which taken at once would hit the joint speed limits.
const PICK_MAX_TURN: f64 = 0.08;
/// Ticks the fingers must stay still without a grasp before the expert opens and retries.
const STALL_TICKS: u32 = 2;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Reach tasks: go to the reach point and stay there.
    Reach,
    /// Push: above the start point, then down beside the block, then along +y, then up.
    Approach,
    Descend,
    Push,
    Retreat,
    /// Pick: gripper open, above the cube with the fingers turned to its faces.
    Hover,
    /// Pick: straight down until the fingers straddle the cube.
    Lower,
    /// Pick: hold still and close until the scene reports the grasp.
    Close,
    /// Pick: straight up with the gripper closed...
    Lift,
    /// ...then stay there.
    Hold,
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
    /// Pick: the orientation whose finger axis is square to the cube's faces.
    pick_rotation: UnitQuaternion<f64>,
    /// Pick: where the TCP stood when closing began (the lift goes straight up from it).
    grasp_at: Vector3<f64>,
    /// Pick: finger opening at the last tick, and for how many ticks it has not changed.
    last_width: f64,
    still_ticks: u32,
}

impl Expert {
    /// An expert for `task` on `sim` (just reset), with its randomness drawn from `seed`.
    pub fn new(task: Task, sim: &SimArm, seed: u64) -> Result<Self, TaskError> {
        let object = task.object_index(sim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ede4_be27_u64);
        let o = &sim.objects()[object];
        let c = o.pose.translation.vector;
        let half_y = o.shape.support(&o.pose.rotation, &Vector3::y());
        let home_rotation = sim.tcp_pose().rotation;
        let pick_rotation = square_to_faces(&home_rotation, &o.pose.rotation);
        Ok(Self {
            task,
            object,
            phase: match task {
                Task::PushBlueBlockLeft => Phase::Approach,
                Task::PickUpRedCube => Phase::Hover,
                Task::ReachRedCube | Task::ReachGreenBall => Phase::Reach,
            },
            gain: rng.random_range(0.25..0.4),
            max_step: rng.random_range(0.010..0.016),
            noise: 0.0015,
            rng,
            home_rotation,
            push_start: [c.x, c.y - half_y - PUSH_GAP],
            start_y: c.y,
            pick_rotation,
            grasp_at: c,
            last_width: sim.gripper_width(),
            still_ticks: 0,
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
            Task::PickUpRedCube => self.pick_target(sim, &tcp),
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
        // Hold the start orientation (pick: the one square to the cube) by correcting a
        // fraction at a time.
        let rot = match self.task {
            Task::PickUpRedCube => {
                let r = (self.pick_rotation * tcp.rotation.inverse()).scaled_axis() * 0.3;
                let n = r.norm();
                if n > PICK_MAX_TURN {
                    r * (PICK_MAX_TURN / n)
                } else {
                    r
                }
            }
            _ => (self.home_rotation * tcp.rotation.inverse()).scaled_axis() * 0.3,
        };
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
                _ => unreachable!("{:?} phase in a push task", self.phase),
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

    /// The pick task's TCP target and gripper command for this tick, moving through the
    /// phases as each is done. A grasp that fails (the fingers stop without holding the
    /// cube, or it is no longer held while lifting) starts over from the hover.
    fn pick_target(&mut self, sim: &SimArm, tcp: &Isometry3<f64>) -> (Vector3<f64>, f64) {
        let p = tcp.translation.vector;
        let cube = &sim.objects()[self.object];
        let c = cube.pose.translation.vector;
        let held = cube.grasped;
        let width = sim.gripper_width();
        self.still_ticks = if (width - self.last_width).abs() < 1e-6 {
            self.still_ticks + 1
        } else {
            0
        };
        self.last_width = width;
        let turned = tcp.rotation.angle_to(&self.pick_rotation) < 0.05;
        let flat = |t: &Vector3<f64>| Vector3::new(t.x - p.x, t.y - p.y, 0.0).norm();
        loop {
            let (target, gripper, next) = match self.phase {
                Phase::Hover => {
                    // Follow the cube: a finger may nudge it.
                    let t = Vector3::new(c.x, c.y, HOVER_Z);
                    let open = width > MAX_WIDTH - 0.005;
                    let next = ((t - p).norm() < 0.012 && turned && open).then_some(Phase::Lower);
                    (t, -1.0, next)
                }
                Phase::Lower => {
                    let t = Vector3::new(c.x, c.y, GRASP_Z);
                    let next =
                        ((p.z - GRASP_Z).abs() < 0.006 && flat(&t) < 0.006).then_some(Phase::Close);
                    (t, -1.0, next)
                }
                Phase::Close => {
                    let t = self.grasp_at;
                    let next = if held {
                        Some(Phase::Lift)
                    } else if self.still_ticks >= STALL_TICKS {
                        Some(Phase::Hover)
                    } else {
                        None
                    };
                    (t, 1.0, next)
                }
                Phase::Lift | Phase::Hold => {
                    let g = self.grasp_at;
                    let t = Vector3::new(g.x, g.y, g.z + LIFT_TARGET);
                    let next = if !held {
                        Some(Phase::Hover)
                    } else if self.phase == Phase::Lift && (t - p).norm() < 0.01 {
                        Some(Phase::Hold)
                    } else {
                        None
                    };
                    (t, 1.0, next)
                }
                _ => unreachable!("{:?} phase in a pick task", self.phase),
            };
            match next {
                Some(n) => {
                    if n == Phase::Close {
                        self.grasp_at = p;
                        self.still_ticks = 0;
                    }
                    self.phase = n;
                }
                None => return (target, gripper),
            }
        }
    }
}

/// `home` turned about the base z axis by the least angle that puts the fingers' closing
/// axis (hand y) square to the faces of a cube at `cube` (which rests upright; its faces
/// repeat every quarter turn, so the turn is at most 45°).
fn square_to_faces(home: &UnitQuaternion<f64>, cube: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let yaw = |v: Vector3<f64>| v.y.atan2(v.x);
    let across = yaw(home * Vector3::y());
    let face = yaw(cube * Vector3::x());
    let quarter = std::f64::consts::FRAC_PI_2;
    let d = face - across;
    let turn = d - quarter * (d / quarter).round();
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn) * home
}
