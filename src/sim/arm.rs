//! [`SimArm`]: the arm, gripper, scene and cameras stepped one control tick at a time.

use super::bodies::BodyList;
use super::camera::{look_at_pose, Intrinsics, PinholeCamera};
use super::config::SimConfig;
use super::error::SimError;
use super::hand;
use super::mesh::Meshes;
use super::motion::ViewKeypoints;
use super::render::{Lighting, Rasteriser};
use super::scene::{Scene, SceneObject};
use super::ViewKind;
use crate::robot_model::kinematics::{self as kin, JOINTS};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Length of the state vector: TCP xyz (m), TCP axis-angle (rad), left and right finger (m).
pub const STATE_DIM: usize = 8;
/// Length of the action vector: delta xyz (m), delta axis-angle (rad), gripper command.
pub const ACTION_DIM: usize = 7;

/// What one tick did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Ticks since the last reset, this one included.
    pub tick: u64,
    /// Distance between the commanded and the reached TCP position (m).
    pub position_error: f64,
    /// Angle between the commanded and the reached TCP orientation (rad).
    pub rotation_error: f64,
    /// Whether a joint was held at a position limit.
    pub joint_limited: bool,
    /// Whether the joint step was shortened to respect the velocity limits.
    pub velocity_limited: bool,
    /// Opening between the fingers after the tick (m).
    pub gripper_width: f64,
    /// Index of the object held after the tick, if any.
    pub held: Option<usize>,
    /// Whether a finger pushed an object this tick.
    pub pushed: bool,
}

/// One configured view.
#[derive(Debug, Clone, Copy)]
struct ViewSlot {
    kind: ViewKind,
    intrinsics: Intrinsics,
}

/// A simulated 7-DoF Franka-like arm with a parallel gripper at a table with objects.
///
/// The sim has no clock of its own: each [`apply_action`](Self::apply_action) or
/// [`hold`](Self::hold) advances it by one control tick of `1 / rate_hz` seconds. Calling
/// it at the control rate gives real time; calling it back to back runs as fast as
/// possible (for evaluation) with identical results.
#[derive(Debug, Clone)]
pub struct SimArm {
    config: SimConfig,
    dt: f64,
    q: [f64; JOINTS],
    width: f64,
    scene: Scene,
    views: Vec<ViewSlot>,
    agentview: Isometry3<f64>,
    wrist_in_hand: Isometry3<f64>,
    lighting: Lighting,
    meshes: Meshes,
    raster: Rasteriser,
    bodies: BodyList,
    tick: u64,
    seed: u64,
}

impl SimArm {
    /// Builds the sim and resets it with `config.seed`.
    pub fn new(config: SimConfig) -> Result<Self, SimError> {
        config.validate()?;
        let c = &config.cameras;
        let bad_camera = |field| SimError::Config {
            field,
            value: "eye, target and up".into(),
            expected: "distinct eye and target, not looking straight along up",
        };
        let agentview = look_at_pose(
            c.agentview_eye.into(),
            c.agentview_target.into(),
            Vector3::z(),
        )
        .ok_or_else(|| bad_camera("cameras.agentview_eye"))?;
        // Up is the hand's -x so that the left finger appears on the image's left.
        let wrist_in_hand = look_at_pose(c.wrist_eye.into(), c.wrist_target.into(), -Vector3::x())
            .ok_or_else(|| bad_camera("cameras.wrist_eye"))?;
        let views = config
            .views
            .iter()
            .filter_map(|name| ViewKind::from_name(name))
            .map(|kind| {
                let fovy = match kind {
                    ViewKind::Agentview => c.agentview_fovy_deg,
                    ViewKind::Wrist => c.wrist_fovy_deg,
                };
                ViewSlot {
                    kind,
                    intrinsics: Intrinsics::from_vertical_fov(
                        fovy.to_radians(),
                        config.width,
                        config.height,
                    ),
                }
            })
            .collect();
        let mut arm = Self {
            dt: 1.0 / config.rate_hz,
            q: kin::HOME,
            width: hand::MAX_WIDTH,
            scene: Scene::new(&config.objects),
            views,
            agentview,
            wrist_in_hand,
            lighting: lighting(&config, Vector3::from(config.appearance.toward_light), 1.0),
            meshes: Meshes::new(),
            raster: Rasteriser::new(config.height, config.width),
            bodies: BodyList::with_objects(config.objects.len()),
            tick: 0,
            seed: config.seed,
            config,
        };
        arm.reset(arm.config.seed);
        Ok(arm)
    }

    /// Home pose, gripper open, objects at random places drawn from `seed`, and the
    /// configured perturbations drawn from the same seed.
    pub fn reset(&mut self, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.q = kin::HOME;
        self.width = hand::MAX_WIDTH;
        self.tick = 0;
        self.seed = seed;
        let p = self.config.perturbation;
        self.scene.reset(&mut rng, p.object_colour);

        let c = &self.config.cameras;
        let mut shift = || Vector3::from_fn(|_, _| symmetric(&mut rng, p.camera_position_m));
        let eye = Point3::from(c.agentview_eye) + shift();
        let target = Point3::from(c.agentview_target) + shift();
        let nominal = look_at_pose(
            c.agentview_eye.into(),
            c.agentview_target.into(),
            Vector3::z(),
        );
        self.agentview = look_at_pose(eye, target, Vector3::z())
            .or(nominal)
            .unwrap_or(self.agentview);

        let axis = Vector3::from_fn(|_, _| rng.random_range(-1.0..=1.0));
        let angle = symmetric(&mut rng, p.light_angle_rad);
        let tilt = UnitQuaternion::from_scaled_axis(
            axis.try_normalize(1e-9).unwrap_or_else(Vector3::x) * angle,
        );
        let gain = 1.0 + symmetric(&mut rng, p.brightness as f64);
        self.lighting = lighting(
            &self.config,
            tilt * Vector3::from(self.config.appearance.toward_light),
            gain as f32,
        );
    }

    /// The state vector: TCP position (m, base frame, shifted by
    /// [`SimConfig::state_frame_base`]), TCP orientation as axis-angle (rad; see
    /// [`kin::state_axis_angle`]), left finger +width/2, right finger -width/2 (m).
    pub fn state(&self) -> [f32; STATE_DIM] {
        let tcp = kin::tcp_pose(&self.q);
        let p = tcp.translation.vector + Vector3::from(self.config.state_frame_base);
        let r = kin::state_axis_angle(&tcp.rotation);
        let h = 0.5 * self.width;
        [p.x, p.y, p.z, r.x, r.y, r.z, h, -h].map(|v| v as f32)
    }

    /// Joint positions (rad).
    pub fn joints(&self) -> [f64; JOINTS] {
        self.q
    }

    /// Puts the arm at `q` (rad) without moving the gripper or objects (held objects follow).
    pub fn set_joints(&mut self, q: [f64; JOINTS]) -> Result<(), SimError> {
        if let Some(index) = q.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFinite {
                what: "joint positions",
                index,
            });
        }
        for (joint, &value) in q.iter().enumerate() {
            let (lower, upper) = (kin::JOINT_LOWER[joint], kin::JOINT_UPPER[joint]);
            if !(lower..=upper).contains(&value) {
                return Err(SimError::JointLimit {
                    joint,
                    value,
                    lower,
                    upper,
                });
            }
        }
        self.q = q;
        self.scene.follow_hand(&kin::hand_pose(&self.q));
        Ok(())
    }

    /// Opening between the fingers (m).
    pub fn gripper_width(&self) -> f64 {
        self.width
    }

    /// The TCP pose in the base frame.
    pub fn tcp_pose(&self) -> Isometry3<f64> {
        kin::tcp_pose(&self.q)
    }

    /// Ticks since the last reset.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Seed of the last reset.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Index of the object the gripper holds, if any.
    pub fn held(&self) -> Option<usize> {
        self.scene.held()
    }

    /// Takes a snapshot's moving parts; the caller has checked it fits.
    pub(crate) fn restore_parts(&mut self, s: &super::SimSnapshot) {
        self.tick = s.tick;
        self.q = s.q;
        self.width = s.width;
        let hand_pose = kin::hand_pose(&self.q);
        self.scene
            .restore(&s.objects[..s.count], s.held, &hand_pose);
    }

    /// Length of one tick (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The configuration the sim was built with.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Applies one action for one tick: the TCP target is the current pose moved by the
    /// delta (orientation delta applied in the base frame), reached by damped
    /// least-squares IK within joint position and velocity limits; the gripper moves
    /// toward the commanded opening (clamped to [-1, 1]) at a finite speed. A wrong length
    /// or a non-finite value is refused and the sim is left as it was.
    pub fn apply_action(&mut self, action: &[f32]) -> Result<StepReport, SimError> {
        if action.len() != ACTION_DIM {
            return Err(SimError::ActionLength {
                got: action.len(),
                expected: ACTION_DIM,
            });
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFinite {
                what: "action",
                index,
            });
        }
        let a: [f64; ACTION_DIM] = std::array::from_fn(|i| f64::from(action[i]));
        let before = kin::tcp_pose(&self.q);
        let target = Isometry3::from_parts(
            Translation3::from(before.translation.vector + Vector3::new(a[0], a[1], a[2])),
            UnitQuaternion::from_scaled_axis(Vector3::new(a[3], a[4], a[5])) * before.rotation,
        );
        let motion = kin::ik_tick(&self.q, &target, self.dt);
        self.q = motion.q;
        let (joint_limited, velocity_limited) = (motion.joint_limited, motion.velocity_limited);
        let reached = kin::tcp_pose(&self.q);
        let (position_error, rotation_error) =
            kin::split_norms(&kin::pose_error(&reached, &target));
        let pushed = self.step_gripper(
            hand::width_target(a[6]),
            &(reached.translation.vector - before.translation.vector),
        );
        self.tick += 1;
        Ok(StepReport {
            tick: self.tick,
            position_error,
            rotation_error,
            joint_limited,
            velocity_limited,
            gripper_width: self.width,
            held: self.scene.held(),
            pushed,
        })
    }

    /// One tick in which nothing moves: joints and gripper stay where they are.
    pub fn hold(&mut self) {
        self.tick += 1;
    }

    /// Moves the fingers toward `target_width`, grasping or releasing, carries a held
    /// object and lets the fingers push free ones. Returns whether anything was pushed.
    fn step_gripper(&mut self, target_width: f64, tcp_motion: &Vector3<f64>) -> bool {
        let hand_pose = kin::hand_pose(&self.q);
        if self.scene.held().is_some() && target_width > self.width + 1e-4 {
            self.scene.release();
        }
        let max_step = hand::WIDTH_SPEED * self.dt;
        let mut width = self.width + (target_width - self.width).clamp(-max_step, max_step);
        if width < self.width {
            if self.scene.held().is_some() {
                // Closed on an object: the fingers stay on its faces.
                width = self.width;
            } else if let Some((index, contact)) = self.scene.grip_candidate(&hand_pose, self.width)
            {
                if width <= contact {
                    width = contact.min(self.width);
                    self.scene.attach(index, &hand_pose);
                }
            }
        }
        self.width = width;
        self.scene.follow_hand(&hand_pose);
        self.scene
            .push_with_fingers(&hand_pose, self.width, tcp_motion)
    }

    /// Bytes [`render`](Self::render) writes: views × height × width × 3.
    pub fn image_len(&self) -> usize {
        self.views.len() * self.frame_len()
    }

    fn frame_len(&self) -> usize {
        self.config.height * self.config.width * 3
    }

    /// Renders every view, in config order, into `out` as `[views, height, width, 3]`
    /// RGB bytes. Allocation-free.
    pub fn render(&mut self, out: &mut [u8]) -> Result<(), SimError> {
        if out.len() != self.image_len() {
            return Err(SimError::BufferSize {
                what: "image",
                got: out.len(),
                expected: self.image_len(),
            });
        }
        super::bodies::build(&mut self.bodies.0, &self.q, self.width, &self.scene.objects);
        let frame = self.frame_len();
        for (i, view) in self.views.iter().enumerate() {
            let camera = self.view_camera(view);
            self.raster.render(
                &camera,
                &self.meshes,
                &self.bodies.0,
                &self.lighting,
                &mut out[i * frame..(i + 1) * frame],
            );
        }
        Ok(())
    }

    /// The camera of configured view `index` now (the wrist camera moves with the hand);
    /// `None` past the last view.
    pub fn camera(&self, index: usize) -> Option<PinholeCamera> {
        self.views.get(index).map(|v| self.view_camera(v))
    }

    fn view_camera(&self, view: &ViewSlot) -> PinholeCamera {
        let pose = match view.kind {
            ViewKind::Agentview => self.agentview,
            ViewKind::Wrist => kin::hand_pose(&self.q) * self.wrist_in_hand,
        };
        PinholeCamera::from_pose(pose, view.intrinsics)
    }

    /// Fingertip and palm pixels in every view, in config order.
    pub fn keypoints(&self) -> Vec<ViewKeypoints> {
        let mut out = vec![ViewKeypoints::INVALID; self.views.len()];
        self.keypoints_into(&mut out)
            .map(|()| out)
            .unwrap_or_default()
    }

    /// Allocation-free [`keypoints`](Self::keypoints): `out` holds one entry per view.
    pub fn keypoints_into(&self, out: &mut [ViewKeypoints]) -> Result<(), SimError> {
        if out.len() != self.views.len() {
            return Err(SimError::BufferSize {
                what: "keypoints",
                got: out.len(),
                expected: self.views.len(),
            });
        }
        let hand_pose = kin::hand_pose(&self.q);
        let world = hand::keypoints_in_hand(self.width).map(|p| hand_pose * p);
        for (slot, view) in out.iter_mut().zip(&self.views) {
            let camera = self.view_camera(view);
            *slot = match world.map(|p| camera.project(&p)) {
                [Some(left), Some(right), Some(palm)] => ViewKeypoints {
                    left,
                    right,
                    palm,
                    valid: true,
                },
                _ => ViewKeypoints::INVALID,
            };
        }
        Ok(())
    }

    /// The objects on the table, in config order.
    pub fn objects(&self) -> &[SceneObject] {
        &self.scene.objects
    }

    /// Puts object `index` upright on the table at (x, y) with heading `yaw` (rad),
    /// releasing it if held.
    pub fn place_object(&mut self, index: usize, x: f64, y: f64, yaw: f64) -> Result<(), SimError> {
        let count = self.scene.objects.len();
        if index >= count {
            return Err(SimError::ObjectIndex { index, count });
        }
        if let Some(index) = [x, y, yaw].iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFinite {
                what: "object placement",
                index,
            });
        }
        self.scene.place(index, x, y, yaw);
        Ok(())
    }
}

/// Uniform in ±`max`; zero without drawing when `max` is zero.
fn symmetric(rng: &mut impl Rng, max: f64) -> f64 {
    if max > 0.0 {
        rng.random_range(-max..=max)
    } else {
        0.0
    }
}

/// The renderer's lighting from the config, with a light direction and brightness gain.
fn lighting(config: &SimConfig, toward_light: Vector3<f64>, gain: f32) -> Lighting {
    let a = &config.appearance;
    Lighting {
        toward_light: toward_light.try_normalize(1e-12).unwrap_or_else(Vector3::z),
        ambient: a.ambient,
        brightness: (a.brightness * gain).max(0.0),
        background: a.background,
    }
}
