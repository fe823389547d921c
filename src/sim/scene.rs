//! The tabletop scene: a table whose top is the plane z = 0 of the base frame (the arm is
//! mounted on it), and coloured objects resting on it at seeded random places.
//!
//! Interaction is kinematic, not physical: an object between the finger pads is attached
//! to the hand when the gripper closes on it and dropped back onto the table when it
//! opens, and a finger that overlaps a free object slides it horizontally out of the way.
//! Objects do not collide with each other or with the arm links.

use super::hand::{self, Finger};
use crate::robot_model::kinematics::{PALM_OFFSET, TCP_OFFSET};
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::Rng;

/// Centre (x, y) and half extents (x, y) of the table top (m); its top is at z = 0.
pub const TABLE_CENTRE: [f64; 2] = [0.35, 0.0];
/// Half extents of the table top in x and y (m).
pub const TABLE_HALF: [f64; 2] = [0.6, 0.7];
/// Thickness of the table top (m).
pub const TABLE_THICKNESS: f64 = 0.04;
/// Range of object x positions drawn at reset (m).
pub const PLACEMENT_X: [f64; 2] = [0.4, 0.62];
/// Range of object y positions drawn at reset (m).
pub const PLACEMENT_Y: [f64; 2] = [-0.22, 0.22];
/// Clearance kept between objects placed at reset (m).
const PLACEMENT_GAP: f64 = 0.02;

/// Shape of an object, in its own frame (z up when resting).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObjectShape {
    /// An axis-aligned box with these half extents (m).
    Box {
        /// Half extents along the object's x, y, z (m).
        half_extents: [f64; 3],
    },
    /// A sphere (m).
    Sphere {
        /// Radius (m).
        radius: f64,
    },
}

impl ObjectShape {
    /// Whether every size is positive and finite.
    pub fn is_valid(&self) -> bool {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        match *self {
            ObjectShape::Box { half_extents } => half_extents.iter().all(|&h| ok(h)),
            ObjectShape::Sphere { radius } => ok(radius),
        }
    }

    /// Height of the centre above the table when resting upright (m).
    pub fn rest_height(&self) -> f64 {
        match *self {
            ObjectShape::Box { half_extents } => half_extents[2],
            ObjectShape::Sphere { radius } => radius,
        }
    }

    /// Radius of a circle around the centre that holds the footprint (m).
    pub fn footprint_radius(&self) -> f64 {
        match *self {
            ObjectShape::Box {
                half_extents: [x, y, _],
            } => x.hypot(y),
            ObjectShape::Sphere { radius } => radius,
        }
    }

    /// Half of the object's extent along the unit world direction `dir` when at `rotation`.
    pub fn support(&self, rotation: &UnitQuaternion<f64>, dir: &Vector3<f64>) -> f64 {
        match *self {
            ObjectShape::Box { half_extents } => {
                let local = rotation.inverse() * dir;
                (0..3).map(|i| half_extents[i] * local[i].abs()).sum()
            }
            ObjectShape::Sphere { radius } => radius,
        }
    }
}

/// An object to put in the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    /// Name, as instructions refer to it (e.g. `red cube`).
    pub name: String,
    /// Base colour, linear RGB in 0..=1.
    pub colour: [f32; 3],
    /// Shape and size.
    pub shape: ObjectShape,
}

/// An object in the scene now.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    /// Name, from its [`ObjectSpec`].
    pub name: String,
    /// Colour this episode (the spec's, perturbed if the config asks).
    pub colour: [f32; 3],
    /// Shape and size.
    pub shape: ObjectShape,
    /// Object frame in the base frame (centre of the shape).
    pub pose: Isometry3<f64>,
    /// Whether the gripper holds it.
    pub grasped: bool,
}

/// The objects and who holds what.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    pub(crate) objects: Vec<SceneObject>,
    base_colours: Vec<[f32; 3]>,
    /// The held object and its pose in the hand frame.
    held: Option<(usize, Isometry3<f64>)>,
}

impl Scene {
    pub(crate) fn new(specs: &[ObjectSpec]) -> Self {
        let objects = specs
            .iter()
            .map(|s| SceneObject {
                name: s.name.clone(),
                colour: s.colour,
                shape: s.shape,
                pose: Isometry3::translation(0.5, 0.0, s.shape.rest_height()),
                grasped: false,
            })
            .collect();
        Self {
            objects,
            base_colours: specs.iter().map(|s| s.colour).collect(),
            held: None,
        }
    }

    /// Drops any grasp and places every object at a random free spot with a random yaw,
    /// then draws colour changes (after placement, so a seed places objects the same way
    /// whatever the colour jitter).
    pub(crate) fn reset(&mut self, rng: &mut impl Rng, colour_jitter: f32) {
        self.held = None;
        for i in 0..self.objects.len() {
            let radius = self.objects[i].shape.footprint_radius();
            let mut spot = (0.0, 0.0);
            // Rejection sampling; after many misses accept an overlap rather than loop.
            for _ in 0..200 {
                spot = (
                    rng.random_range(PLACEMENT_X[0]..=PLACEMENT_X[1]),
                    rng.random_range(PLACEMENT_Y[0]..=PLACEMENT_Y[1]),
                );
                let clear = self.objects[..i].iter().all(|o| {
                    let d =
                        Vector2::new(o.pose.translation.x - spot.0, o.pose.translation.y - spot.1)
                            .norm();
                    d >= radius + o.shape.footprint_radius() + PLACEMENT_GAP
                });
                if clear {
                    break;
                }
            }
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let o = &mut self.objects[i];
            o.grasped = false;
            o.pose = rest_pose(&o.shape, spot.0, spot.1, yaw);
        }
        for (o, base) in self.objects.iter_mut().zip(&self.base_colours) {
            o.colour = base.map(|c| {
                let k = if colour_jitter > 0.0 {
                    1.0 + rng.random_range(-colour_jitter..=colour_jitter)
                } else {
                    1.0
                };
                (c * k).clamp(0.0, 1.0)
            });
        }
    }

    /// Moves a free object to rest at (x, y) with `yaw`, releasing it if held.
    pub(crate) fn place(&mut self, index: usize, x: f64, y: f64, yaw: f64) {
        if self.held.is_some_and(|(i, _)| i == index) {
            self.held = None;
        }
        let o = &mut self.objects[index];
        o.grasped = false;
        o.pose = rest_pose(&o.shape, x, y, yaw);
    }

    /// Sets every object's pose and the held object (attached where it is now).
    pub(crate) fn restore(
        &mut self,
        poses: &[Isometry3<f64>],
        held: Option<usize>,
        hand: &Isometry3<f64>,
    ) {
        for (i, (o, pose)) in self.objects.iter_mut().zip(poses).enumerate() {
            o.pose = *pose;
            o.grasped = held == Some(i);
        }
        self.held = held.map(|i| (i, hand.inverse() * self.objects[i].pose));
    }

    /// The held object, if any.
    pub(crate) fn held(&self) -> Option<usize> {
        self.held.map(|(i, _)| i)
    }

    /// The narrowest opening at which closing fingers meet a free object now between the
    /// pads, with that object's index; `None` if no object is between them.
    pub(crate) fn grip_candidate(&self, hand: &Isometry3<f64>, width: f64) -> Option<(usize, f64)> {
        let across = hand.rotation * Vector3::y();
        let along = hand.rotation * Vector3::z();
        let depth = hand.rotation * Vector3::x();
        let mut best: Option<(usize, f64)> = None;
        for (i, o) in self.objects.iter().enumerate() {
            let p = hand.inverse_transform_point(&Point3::from(o.pose.translation.vector));
            let half_y = o.shape.support(&o.pose.rotation, &across);
            let half_z = o.shape.support(&o.pose.rotation, &along);
            let half_x = o.shape.support(&o.pose.rotation, &depth);
            let between = p.y.abs() + half_y <= 0.5 * width + 1e-3;
            // The pads must overlap the object along the finger, and the pads' centre line
            // must pass through it across the hand's depth.
            let overlap_z = p.z - half_z < TCP_OFFSET - 0.005 && p.z + half_z > PALM_OFFSET + 0.005;
            let overlap_x = p.x.abs() < half_x;
            if between && overlap_z && overlap_x {
                // Symmetric fingers: the one on the far side of an off-centre object touches first.
                let contact = 2.0 * (half_y + p.y.abs());
                if best.is_none_or(|(_, w)| contact > w) {
                    best = Some((i, contact));
                }
            }
        }
        best
    }

    /// Attaches object `index` to the hand where it is now.
    pub(crate) fn attach(&mut self, index: usize, hand: &Isometry3<f64>) {
        let o = &mut self.objects[index];
        o.grasped = true;
        self.held = Some((index, hand.inverse() * o.pose));
    }

    /// Lets go of the held object, setting it upright on the table below where it was.
    pub(crate) fn release(&mut self) {
        if let Some((i, _)) = self.held.take() {
            let o = &mut self.objects[i];
            let rot = o.pose.rotation.to_rotation_matrix();
            // Keep the heading about z; drop any tilt the hand gave it.
            let yaw = rot[(1, 0)].atan2(rot[(0, 0)]);
            let (x, y) = (o.pose.translation.x, o.pose.translation.y);
            o.grasped = false;
            o.pose = rest_pose(&o.shape, x, y, yaw);
        }
    }

    /// Carries the held object with the hand.
    pub(crate) fn follow_hand(&mut self, hand: &Isometry3<f64>) {
        if let Some((i, rel)) = self.held {
            self.objects[i].pose = hand * rel;
        }
    }

    /// Slides free objects out of either finger; `motion` is the hand's displacement this
    /// tick, used as the push direction when a finger is right over an object's centre.
    /// Returns whether anything moved.
    pub(crate) fn push_with_fingers(
        &mut self,
        hand: &Isometry3<f64>,
        width: f64,
        motion: &Vector3<f64>,
    ) -> bool {
        let mut moved = false;
        for finger in [Finger::Left, Finger::Right] {
            let (pose, half) = hand::finger_box(hand, width, finger);
            let rot = pose.rotation.to_rotation_matrix();
            let finger_half_z: f64 = (0..3).map(|k| rot[(2, k)].abs() * half[k]).sum();
            for (i, o) in self.objects.iter_mut().enumerate() {
                if self.held.is_some_and(|(h, _)| h == i) {
                    continue;
                }
                moved |= push_one(o, &pose, &rot, &half, finger_half_z, motion);
            }
        }
        moved
    }
}

fn push_one(
    o: &mut SceneObject,
    finger: &Isometry3<f64>,
    rot: &Rotation3<f64>,
    half: &Vector3<f64>,
    finger_half_z: f64,
    motion: &Vector3<f64>,
) -> bool {
    let centre = o.pose.translation.vector;
    let object_half_z = o.shape.support(&o.pose.rotation, &Vector3::z());
    if (finger.translation.z - centre.z).abs() >= finger_half_z + object_half_z {
        return false;
    }
    // Closest point of the finger box to the object's centre, in the horizontal plane.
    let local = rot.inverse() * (centre - finger.translation.vector);
    let clamped = Vector3::new(
        local.x.clamp(-half.x, half.x),
        local.y.clamp(-half.y, half.y),
        local.z.clamp(-half.z, half.z),
    );
    let closest = finger.translation.vector + rot * clamped;
    let mut away = Vector3::new(centre.x - closest.x, centre.y - closest.y, 0.0);
    let dist = away.norm();
    if dist > o.shape.footprint_radius() {
        return false;
    }
    if dist > 1e-9 {
        away /= dist;
    } else {
        match Vector3::new(motion.x, motion.y, 0.0).try_normalize(1e-9) {
            Some(dir) => away = dir,
            None => return false,
        }
    }
    let reach = o.shape.support(&o.pose.rotation, &away);
    if dist >= reach {
        return false;
    }
    o.pose.translation.vector += away * (reach - dist);
    true
}

/// Pose of an object resting upright on the table at (x, y) with heading `yaw`.
fn rest_pose(shape: &ObjectShape, x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, shape.rest_height()),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}
