//! What a simulated arm is built with: views and image size, control rate, seed, scene,
//! cameras, appearance, and the per-reset perturbations used for out-of-distribution runs.

use super::error::SimError;
use super::scene::{ObjectShape, ObjectSpec};

/// Largest image side the sim renders.
pub const MAX_IMAGE_SIDE: usize = 4096;

/// Everything needed to build a [`SimArm`](super::SimArm).
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Camera views to render, in output order (each of [`KNOWN_VIEWS`](super::KNOWN_VIEWS)).
    pub views: Vec<String>,
    /// Image height (pixels).
    pub height: usize,
    /// Image width (pixels).
    pub width: usize,
    /// Control ticks per second; one action or hold per tick, dt = 1 / rate_hz.
    pub rate_hz: f64,
    /// Seed of the first reset.
    pub seed: u64,
    /// Objects on the table.
    pub objects: Vec<ObjectSpec>,
    /// Camera placement and field of view.
    pub cameras: CameraConfig,
    /// Light and background.
    pub appearance: Appearance,
    /// Random changes drawn at every reset (all zero: none).
    pub perturbation: Perturbation,
    /// Position of the robot base in the frame the state vector reports the TCP in (m).
    /// Zero, the default, reports the base frame; set it when a policy was trained with
    /// positions in a world frame whose axes are the base's (actions are deltas, so they
    /// are unaffected).
    pub state_frame_base: [f64; 3],
}

impl Default for SimConfig {
    /// The mowam-tiny bundle's setup: agentview and wrist at 64×64, 20 Hz, the three
    /// objects its instructions name.
    fn default() -> Self {
        Self {
            views: vec!["agentview".into(), "wrist".into()],
            height: 64,
            width: 64,
            rate_hz: 20.0,
            seed: 0,
            objects: default_objects(),
            cameras: CameraConfig::default(),
            appearance: Appearance::default(),
            perturbation: Perturbation::default(),
            state_frame_base: [0.0; 3],
        }
    }
}

/// Red cube, blue block and green ball, the objects of the bundle's instructions.
pub fn default_objects() -> Vec<ObjectSpec> {
    vec![
        ObjectSpec {
            name: "red cube".into(),
            colour: [0.85, 0.12, 0.1],
            shape: ObjectShape::Box {
                half_extents: [0.025; 3],
            },
        },
        ObjectSpec {
            name: "blue block".into(),
            colour: [0.12, 0.25, 0.85],
            shape: ObjectShape::Box {
                half_extents: [0.045, 0.022, 0.022],
            },
        },
        ObjectSpec {
            name: "green ball".into(),
            colour: [0.15, 0.75, 0.2],
            shape: ObjectShape::Sphere { radius: 0.028 },
        },
    ]
}

/// Camera placement (base frame, metres) and vertical fields of view (degrees).
/// Also the `[cameras]` table of the robot config; missing keys keep their defaults.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Agentview camera position.
    pub agentview_eye: [f64; 3],
    /// Point the agentview camera looks at.
    pub agentview_target: [f64; 3],
    /// Agentview vertical field of view.
    pub agentview_fovy_deg: f64,
    /// Wrist camera position in the hand frame.
    pub wrist_eye: [f64; 3],
    /// Point the wrist camera looks at, in the hand frame.
    pub wrist_target: [f64; 3],
    /// Wrist vertical field of view.
    pub wrist_fovy_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            // In front of the table, above it, looking back at the arm.
            agentview_eye: [1.3, 0.3, 0.95],
            agentview_target: [0.35, 0.0, 0.22],
            agentview_fovy_deg: 50.0,
            // Beside the hand's -x face, looking along the gripper past the fingers.
            wrist_eye: [-0.07, 0.0, 0.035],
            wrist_target: [0.0, 0.0, 0.2],
            wrist_fovy_deg: 75.0,
        }
    }
}

/// Light and background.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    /// Direction toward the light (base frame, need not be unit length).
    pub toward_light: [f64; 3],
    /// Brightness of faces turned away from the light, as a fraction of full.
    pub ambient: f32,
    /// Gain on every shaded colour.
    pub brightness: f32,
    /// Background RGB.
    pub background: [u8; 3],
}

impl Default for Appearance {
    fn default() -> Self {
        Self {
            toward_light: [0.4, 0.3, 1.0],
            ambient: 0.45,
            brightness: 1.0,
            background: [150, 170, 190],
        }
    }
}

/// Random changes drawn from the reset seed, for evaluation out of distribution. Each is
/// the largest change; the drawn value is uniform in ±that.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Perturbation {
    /// Offset of the agentview eye and target along each axis (m).
    pub camera_position_m: f64,
    /// Rotation of the light direction about a random axis (rad).
    pub light_angle_rad: f64,
    /// Relative change of brightness.
    pub brightness: f32,
    /// Relative change of each object colour channel.
    pub object_colour: f32,
}

impl SimConfig {
    /// Checks everything a [`SimArm`](super::SimArm) needs.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.views.is_empty() {
            return Err(SimError::NoViews);
        }
        for (i, name) in self.views.iter().enumerate() {
            if super::ViewKind::from_name(name).is_none() {
                return Err(SimError::UnknownView { name: name.clone() });
            }
            if self.views[..i].contains(name) {
                return Err(SimError::DuplicateView { name: name.clone() });
            }
        }
        let side_ok = |s: usize| (1..=MAX_IMAGE_SIDE).contains(&s);
        if !side_ok(self.height) || !side_ok(self.width) {
            return Err(SimError::ImageSize {
                height: self.height,
                width: self.width,
                max: MAX_IMAGE_SIDE,
            });
        }
        check(
            self.rate_hz.is_finite() && self.rate_hz > 0.0,
            "rate_hz",
            self.rate_hz,
            "a positive number of ticks per second",
        )?;
        let c = &self.cameras;
        for (field, fov) in [
            ("cameras.agentview_fovy_deg", c.agentview_fovy_deg),
            ("cameras.wrist_fovy_deg", c.wrist_fovy_deg),
        ] {
            check(
                fov.is_finite() && fov > 1.0 && fov < 170.0,
                field,
                fov,
                "degrees in (1, 170)",
            )?;
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let points = [
            c.agentview_eye,
            c.agentview_target,
            c.wrist_eye,
            c.wrist_target,
            self.appearance.toward_light,
        ];
        check(
            points.iter().all(|p| finite(p)),
            "cameras / appearance.toward_light",
            "non-finite",
            "finite coordinates",
        )?;
        check(
            self.state_frame_base
                .iter()
                .all(|v| v.is_finite() && v.abs() <= 1e6),
            "robot.state_frame_base",
            "non-finite or beyond 1e6 m",
            "finite coordinates in metres",
        )?;
        let a = &self.appearance;
        check(
            a.ambient.is_finite() && (0.0..=1.0).contains(&a.ambient),
            "appearance.ambient",
            a.ambient,
            "0..=1",
        )?;
        check(
            a.brightness.is_finite() && a.brightness >= 0.0,
            "appearance.brightness",
            a.brightness,
            "finite and >= 0",
        )?;
        let p = &self.perturbation;
        let knobs = [
            p.camera_position_m,
            p.light_angle_rad,
            p.brightness as f64,
            p.object_colour as f64,
        ];
        check(
            knobs.iter().all(|k| k.is_finite() && *k >= 0.0),
            "perturbation",
            "negative or non-finite",
            "finite, >= 0",
        )?;
        let count = self.objects.len();
        check(
            count <= super::MAX_OBJECTS,
            "objects",
            count,
            "at most MAX_OBJECTS (16) objects",
        )?;
        for o in &self.objects {
            check(
                o.shape.is_valid() && o.colour.iter().all(|c| c.is_finite()),
                "objects",
                &o.name,
                "positive finite sizes and finite colours",
            )?;
        }
        Ok(())
    }
}

fn check(
    ok: bool,
    field: &'static str,
    value: impl ToString,
    expected: &'static str,
) -> Result<(), SimError> {
    if ok {
        Ok(())
    } else {
        Err(SimError::Config {
            field,
            value: value.to_string(),
            expected,
        })
    }
}
