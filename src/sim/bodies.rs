//! What the renderer draws: the table, the arm's links and joint housings as cylinders,
//! the hand and fingers as boxes, and the objects.

use super::hand::{self, Finger};
use super::mesh::MeshKind;
use super::render::Body;
use super::scene::{ObjectShape, SceneObject, TABLE_CENTRE, TABLE_HALF, TABLE_THICKNESS};
use crate::robot_model::kinematics::{self as kin, JOINTS};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

const TABLE_COLOUR: [f32; 3] = [0.55, 0.4, 0.26];
const LINK_COLOUR: [f32; 3] = [0.92, 0.92, 0.9];
const JOINT_COLOUR: [f32; 3] = [0.32, 0.32, 0.35];
const HAND_COLOUR: [f32; 3] = [0.85, 0.85, 0.85];
const FINGER_COLOUR: [f32; 3] = [0.18, 0.18, 0.2];
/// Radius of the arm's link cylinders (m).
const LINK_RADIUS: f64 = 0.05;
/// Radius and half length of the joint housings (m).
const JOINT_RADIUS: f64 = 0.058;
const JOINT_HALF_LENGTH: f64 = 0.055;

/// Link segments drawn between consecutive joint origins (plus the dog-leg corners).
const MAX_SEGMENTS: usize = 8;

/// Scratch storage for [`build`], sized for the scene up front. Its clone keeps the
/// capacity (a derived `Vec` clone would not), so a cloned sim renders without allocating.
#[derive(Debug)]
pub(crate) struct BodyList(pub(crate) Vec<Body>);

impl BodyList {
    /// Room for everything [`build`] makes for a scene with `objects` objects.
    pub(crate) fn with_objects(objects: usize) -> Self {
        Self(Vec::with_capacity(1 + MAX_SEGMENTS + JOINTS + 3 + objects))
    }
}

impl Clone for BodyList {
    fn clone(&self) -> Self {
        let mut bodies = Vec::with_capacity(self.0.capacity());
        bodies.extend_from_slice(&self.0);
        Self(bodies)
    }
}

/// Refills `bodies` for joint positions `q`, gripper opening `width` and `objects`.
/// Reuses the vector's storage, so it allocates only if it was built too small.
pub(crate) fn build(
    bodies: &mut Vec<Body>,
    q: &[f64; JOINTS],
    width: f64,
    objects: &[SceneObject],
) {
    bodies.clear();
    bodies.push(Body {
        mesh: MeshKind::Cube,
        pose: Isometry3::translation(TABLE_CENTRE[0], TABLE_CENTRE[1], -0.5 * TABLE_THICKNESS),
        scale: Vector3::new(TABLE_HALF[0], TABLE_HALF[1], 0.5 * TABLE_THICKNESS),
        colour: TABLE_COLOUR,
    });

    let frames = kin::link_frames(q);
    let origin = |i: usize| Point3::from(frames[i].translation.vector);
    // Joint 5's frame sits at the end of a dog-leg: a_4 along x_4, then d_5 along z_5.
    let elbow_corner = frames[3] * Point3::new(kin::PANDA_DH[4].a, 0.0, 0.0);
    let path = [
        Point3::origin(),
        origin(0),
        origin(2),
        origin(3),
        elbow_corner,
        origin(4),
        origin(6),
        origin(JOINTS),
    ];
    for pair in path.windows(2) {
        if let Some(body) = segment(&pair[0], &pair[1], LINK_RADIUS, LINK_COLOUR) {
            bodies.push(body);
        }
    }
    for frame in frames.iter().take(JOINTS) {
        bodies.push(Body {
            mesh: MeshKind::Cylinder,
            pose: *frame,
            scale: Vector3::new(JOINT_RADIUS, JOINT_RADIUS, JOINT_HALF_LENGTH),
            colour: JOINT_COLOUR,
        });
    }

    let hand_pose = kin::hand_pose(q);
    bodies.push(Body {
        mesh: MeshKind::Cube,
        pose: hand::hand_body(&hand_pose),
        scale: Vector3::from(hand::HAND_BODY_HALF),
        colour: HAND_COLOUR,
    });
    for finger in [Finger::Left, Finger::Right] {
        let (pose, half) = hand::finger_box(&hand_pose, width, finger);
        bodies.push(Body {
            mesh: MeshKind::Cube,
            pose,
            scale: half,
            colour: FINGER_COLOUR,
        });
    }

    for o in objects {
        let (mesh, scale) = match o.shape {
            ObjectShape::Box { half_extents } => (MeshKind::Cube, Vector3::from(half_extents)),
            ObjectShape::Sphere { radius } => (MeshKind::Sphere, Vector3::repeat(radius)),
        };
        bodies.push(Body {
            mesh,
            pose: o.pose,
            scale,
            colour: o.colour,
        });
    }
}

/// A cylinder from `a` to `b`, or `None` if they coincide.
fn segment(a: &Point3<f64>, b: &Point3<f64>, radius: f64, colour: [f32; 3]) -> Option<Body> {
    let d = b - a;
    let length = d.norm();
    if length < 1e-6 {
        return None;
    }
    let dir = d / length;
    // rotation_between is undefined for opposite vectors; a half turn about x covers that.
    let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &dir).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let centre = a + d * 0.5;
    Some(Body {
        mesh: MeshKind::Cylinder,
        pose: Isometry3::from_parts(Translation3::from(centre.coords), rotation),
        scale: Vector3::new(radius, radius, 0.5 * length),
        colour,
    })
}
