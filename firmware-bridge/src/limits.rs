//! Motion limits and watchdog timing, and their validation.
//!
//! The firmware fixes *hard* limits at build or start-up time
//! ([`crate::controller::ControllerConfig::hard_limits`]); the host may send tighter
//! limits with `ConfigureLimits`, never looser ones.

use core::fmt;

use crate::MAX_JOINTS;

/// Range and speed limit of one axis (a joint, or the gripper).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AxisLimit {
    /// Lowest allowed position.
    pub min: f32,
    /// Highest allowed position.
    pub max: f32,
    /// Largest allowed speed (units per second, > 0).
    pub max_velocity: f32,
}

impl AxisLimit {
    /// Clamp a position into `[min, max]`.
    pub fn clamp(&self, v: f32) -> f32 {
        v.clamp(self.min, self.max)
    }
}

/// An axis-aligned box the tool position must stay in (Cartesian setpoints).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Workspace {
    /// Lowest `[x, y, z]` (m).
    pub min: [f32; 3],
    /// Highest `[x, y, z]` (m).
    pub max: [f32; 3],
}

impl Workspace {
    /// Clamp a position into the box.
    pub fn clamp(&self, p: [f32; 3]) -> [f32; 3] {
        core::array::from_fn(|i| p[i].clamp(self.min[i], self.max[i]))
    }
}

/// Watchdog timing: how long the controller waits for a valid setpoint or heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Watchdog {
    /// Silence (µs) after which the controller holds position.
    pub hold_after_us: u32,
    /// Silence (µs) after which it faults; greater than `hold_after_us`.
    pub fault_after_us: u32,
}

/// All limits the controller enforces.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// One entry per joint, in joint order.
    pub joints: heapless::Vec<AxisLimit, MAX_JOINTS>,
    /// Gripper opening range and speed.
    pub gripper: AxisLimit,
    /// Tool position box for Cartesian setpoints.
    pub workspace: Workspace,
    /// Largest tool translation speed (m/s, > 0).
    pub max_linear_speed: f32,
    /// Largest tool rotation speed (rad/s, > 0).
    pub max_angular_speed: f32,
    /// Watchdog timing.
    pub watchdog: Watchdog,
}

/// What is wrong with a set of limits (the first problem found; see [`LimitsError`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
#[non_exhaustive]
pub enum LimitsProblem {
    /// A value is NaN or infinite.
    NonFinite = 1,
    /// A range has `min > max` (or, for an intersection, the two ranges do not overlap).
    EmptyRange = 2,
    /// A speed limit is zero or negative.
    NonPositiveSpeed = 3,
    /// `hold_after_us` is zero, or `fault_after_us` is not greater than it.
    Watchdog = 4,
    /// The number of joint limits differs from the controller's joint count.
    JointCount = 5,
    /// A limit is looser than the firmware's hard limit.
    ExceedsHardLimits = 6,
}

impl LimitsProblem {
    /// The problem for a wire byte.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            1 => Self::NonFinite,
            2 => Self::EmptyRange,
            3 => Self::NonPositiveSpeed,
            4 => Self::Watchdog,
            5 => Self::JointCount,
            6 => Self::ExceedsHardLimits,
            _ => return None,
        })
    }
}

/// Which limit a [`LimitsError`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LimitField {
    /// Joint `i`'s minimum position.
    JointMin(u8),
    /// Joint `i`'s maximum position.
    JointMax(u8),
    /// Joint `i`'s speed limit.
    JointVelocity(u8),
    /// The gripper's minimum opening.
    GripperMin,
    /// The gripper's maximum opening.
    GripperMax,
    /// The gripper's speed limit.
    GripperVelocity,
    /// The workspace box's lower corner, axis `i` (0 = x, 1 = y, 2 = z).
    WorkspaceMin(u8),
    /// The workspace box's upper corner, axis `i`.
    WorkspaceMax(u8),
    /// `max_linear_speed`.
    LinearSpeed,
    /// `max_angular_speed`.
    AngularSpeed,
    /// The watchdog's `hold_after_us`.
    HoldAfter,
    /// The watchdog's `fault_after_us`.
    FaultAfter,
    /// The joint count `n`.
    JointCount,
}

impl LimitField {
    /// `(field code, index)` as carried in a nak's detail (docs/firmware-protocol.md §4.2).
    pub const fn code(self) -> (u8, u8) {
        match self {
            Self::JointMin(i) => (1, i),
            Self::JointMax(i) => (2, i),
            Self::JointVelocity(i) => (3, i),
            Self::GripperMin => (4, 0),
            Self::GripperMax => (5, 0),
            Self::GripperVelocity => (6, 0),
            Self::WorkspaceMin(i) => (7, i),
            Self::WorkspaceMax(i) => (8, i),
            Self::LinearSpeed => (9, 0),
            Self::AngularSpeed => (10, 0),
            Self::HoldAfter => (11, 0),
            Self::FaultAfter => (12, 0),
            Self::JointCount => (13, 0),
        }
    }

    /// The field for a code and index; `None` for an undefined code or an index out of
    /// range.
    pub const fn from_code(code: u8, index: u8) -> Option<Self> {
        let joint = (index as usize) < MAX_JOINTS;
        let axis = index < 3;
        Some(match (code, joint, axis, index) {
            (1, true, _, i) => Self::JointMin(i),
            (2, true, _, i) => Self::JointMax(i),
            (3, true, _, i) => Self::JointVelocity(i),
            (4, _, _, 0) => Self::GripperMin,
            (5, _, _, 0) => Self::GripperMax,
            (6, _, _, 0) => Self::GripperVelocity,
            (7, _, true, i) => Self::WorkspaceMin(i),
            (8, _, true, i) => Self::WorkspaceMax(i),
            (9, _, _, 0) => Self::LinearSpeed,
            (10, _, _, 0) => Self::AngularSpeed,
            (11, _, _, 0) => Self::HoldAfter,
            (12, _, _, 0) => Self::FaultAfter,
            (13, _, _, 0) => Self::JointCount,
            _ => return None,
        })
    }
}

impl fmt::Display for LimitField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const AXES: [&str; 3] = ["x", "y", "z"];
        let axis = |i: u8| AXES.get(usize::from(i)).copied().unwrap_or("?");
        match *self {
            Self::JointMin(i) => write!(f, "joint {i} min"),
            Self::JointMax(i) => write!(f, "joint {i} max"),
            Self::JointVelocity(i) => write!(f, "joint {i} max_velocity"),
            Self::GripperMin => f.write_str("gripper min"),
            Self::GripperMax => f.write_str("gripper max"),
            Self::GripperVelocity => f.write_str("gripper max_velocity"),
            Self::WorkspaceMin(i) => write!(f, "workspace min {}", axis(i)),
            Self::WorkspaceMax(i) => write!(f, "workspace max {}", axis(i)),
            Self::LinearSpeed => f.write_str("max_linear_speed"),
            Self::AngularSpeed => f.write_str("max_angular_speed"),
            Self::HoldAfter => f.write_str("watchdog hold_after_us"),
            Self::FaultAfter => f.write_str("watchdog fault_after_us"),
            Self::JointCount => f.write_str("joint count"),
        }
    }
}

/// Why a set of limits was refused: the first problem found, and where.
///
/// Checks run in a fixed order, so every implementation names the same field: first the
/// consistency of each field in wire order (per axis: finite, `min <= max`, speed `> 0`;
/// then the workspace per axis, the two speeds, the watchdog), then the joint count, then
/// the comparison with the hard limits, again in wire order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct LimitsError {
    /// What is wrong.
    pub problem: LimitsProblem,
    /// Where.
    pub field: LimitField,
}

impl LimitsError {
    const fn new(problem: LimitsProblem, field: LimitField) -> Self {
        Self { problem, field }
    }

    /// The error packed into a nak's 32-bit detail: byte 0 the problem, byte 1 the field
    /// code, byte 2 its index, byte 3 zero.
    pub const fn detail(self) -> u32 {
        let (code, index) = self.field.code();
        u32::from_le_bytes([self.problem as u8, code, index, 0])
    }

    /// The error a nak's detail describes, if it is a valid detail.
    pub const fn from_detail(detail: u32) -> Option<Self> {
        let [problem, code, index, zero] = detail.to_le_bytes();
        if zero != 0 {
            return None;
        }
        match (
            LimitsProblem::from_u8(problem),
            LimitField::from_code(code, index),
        ) {
            (Some(problem), Some(field)) => Some(Self { problem, field }),
            _ => None,
        }
    }
}

impl fmt::Display for LimitsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match self.problem {
            LimitsProblem::NonFinite => "is NaN or infinite",
            LimitsProblem::EmptyRange => "leaves an empty range (min > max)",
            LimitsProblem::NonPositiveSpeed => "is not positive",
            LimitsProblem::Watchdog => "breaks 0 < hold_after_us < fault_after_us",
            LimitsProblem::JointCount => "differs from the controller's joint count",
            LimitsProblem::ExceedsHardLimits => "is looser than the firmware's hard limit",
        };
        write!(f, "{} {what}", self.field)
    }
}

#[cfg(feature = "std")]
impl std::error::Error for LimitsError {}

/// Which limits a `GetLimits` request asks for and a `Limits` report carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum LimitsKind {
    /// The firmware's hard limits (in force after every Hello).
    Hard = 0,
    /// The limits in force now (the hard ones, or the host's from ConfigureLimits).
    InForce = 1,
}

impl LimitsKind {
    /// The kind for a wire byte.
    pub const fn from_u8(byte: u8) -> Option<Self> {
        Some(match byte {
            0 => Self::Hard,
            1 => Self::InForce,
            _ => return None,
        })
    }
}

type Check = Result<(), LimitsError>;

fn fail(problem: LimitsProblem, field: LimitField) -> Check {
    Err(LimitsError::new(problem, field))
}

/// One axis's consistency: finite values, then `min <= max`, then a positive speed.
fn check_axis(a: &AxisLimit, min: LimitField, max: LimitField, vel: LimitField) -> Check {
    for (v, field) in [(a.min, min), (a.max, max), (a.max_velocity, vel)] {
        if !v.is_finite() {
            return fail(LimitsProblem::NonFinite, field);
        }
    }
    if a.min > a.max {
        return fail(LimitsProblem::EmptyRange, max);
    }
    if a.max_velocity <= 0.0 {
        return fail(LimitsProblem::NonPositiveSpeed, vel);
    }
    Ok(())
}

fn check_within(
    a: &AxisLimit,
    hard: &AxisLimit,
    min: LimitField,
    max: LimitField,
    vel: LimitField,
) -> Check {
    if a.min < hard.min {
        return fail(LimitsProblem::ExceedsHardLimits, min);
    }
    if a.max > hard.max {
        return fail(LimitsProblem::ExceedsHardLimits, max);
    }
    if a.max_velocity > hard.max_velocity {
        return fail(LimitsProblem::ExceedsHardLimits, vel);
    }
    Ok(())
}

fn joint_fields(i: usize) -> (LimitField, LimitField, LimitField) {
    // i < MAX_JOINTS <= u8::MAX
    let i = i as u8;
    (
        LimitField::JointMin(i),
        LimitField::JointMax(i),
        LimitField::JointVelocity(i),
    )
}

const GRIPPER_FIELDS: (LimitField, LimitField, LimitField) = (
    LimitField::GripperMin,
    LimitField::GripperMax,
    LimitField::GripperVelocity,
);

impl Limits {
    /// Check internal consistency: finite values, `min <= max`, positive speeds, and
    /// `0 < hold_after_us < fault_after_us`; the error names the first bad field.
    pub fn validate(&self) -> Result<(), LimitsError> {
        for (i, axis) in self.joints.iter().enumerate() {
            let (min, max, vel) = joint_fields(i);
            check_axis(axis, min, max, vel)?;
        }
        let (min, max, vel) = GRIPPER_FIELDS;
        check_axis(&self.gripper, min, max, vel)?;
        let ws = &self.workspace;
        for i in 0..3u8 {
            let k = usize::from(i);
            if !ws.min[k].is_finite() {
                return fail(LimitsProblem::NonFinite, LimitField::WorkspaceMin(i));
            }
            if !ws.max[k].is_finite() {
                return fail(LimitsProblem::NonFinite, LimitField::WorkspaceMax(i));
            }
            if ws.min[k] > ws.max[k] {
                return fail(LimitsProblem::EmptyRange, LimitField::WorkspaceMax(i));
            }
        }
        for (v, field) in [
            (self.max_linear_speed, LimitField::LinearSpeed),
            (self.max_angular_speed, LimitField::AngularSpeed),
        ] {
            if !v.is_finite() {
                return fail(LimitsProblem::NonFinite, field);
            }
            if v <= 0.0 {
                return fail(LimitsProblem::NonPositiveSpeed, field);
            }
        }
        let wd = self.watchdog;
        if wd.hold_after_us == 0 {
            return fail(LimitsProblem::Watchdog, LimitField::HoldAfter);
        }
        if wd.fault_after_us <= wd.hold_after_us {
            return fail(LimitsProblem::Watchdog, LimitField::FaultAfter);
        }
        Ok(())
    }

    /// Check that `self` is valid and no looser than `hard` anywhere (same joint count,
    /// ranges inside, speeds no higher, watchdog times no longer).
    pub fn validate_within(&self, hard: &Limits) -> Result<(), LimitsError> {
        self.validate()?;
        if self.joints.len() != hard.joints.len() {
            return fail(LimitsProblem::JointCount, LimitField::JointCount);
        }
        for (i, (l, h)) in self.joints.iter().zip(hard.joints.iter()).enumerate() {
            let (min, max, vel) = joint_fields(i);
            check_within(l, h, min, max, vel)?;
        }
        let (min, max, vel) = GRIPPER_FIELDS;
        check_within(&self.gripper, &hard.gripper, min, max, vel)?;
        let (ws, hws) = (&self.workspace, &hard.workspace);
        for i in 0..3u8 {
            let k = usize::from(i);
            if ws.min[k] < hws.min[k] {
                return fail(
                    LimitsProblem::ExceedsHardLimits,
                    LimitField::WorkspaceMin(i),
                );
            }
            if ws.max[k] > hws.max[k] {
                return fail(
                    LimitsProblem::ExceedsHardLimits,
                    LimitField::WorkspaceMax(i),
                );
            }
        }
        for (v, h, field) in [
            (
                self.max_linear_speed,
                hard.max_linear_speed,
                LimitField::LinearSpeed,
            ),
            (
                self.max_angular_speed,
                hard.max_angular_speed,
                LimitField::AngularSpeed,
            ),
        ] {
            if v > h {
                return fail(LimitsProblem::ExceedsHardLimits, field);
            }
        }
        if self.watchdog.hold_after_us > hard.watchdog.hold_after_us {
            return fail(LimitsProblem::ExceedsHardLimits, LimitField::HoldAfter);
        }
        if self.watchdog.fault_after_us > hard.watchdog.fault_after_us {
            return fail(LimitsProblem::ExceedsHardLimits, LimitField::FaultAfter);
        }
        Ok(())
    }

    /// Every value with its field, in wire order (the limits block's, and the checks'):
    /// each joint's and the gripper's `min`, `max`, `max_velocity`; the workspace minimum
    /// and maximum per axis; the two speeds; the watchdog times. For comparing two sets of
    /// limits field by field.
    pub fn fields(&self) -> impl Iterator<Item = (LimitField, f64)> + '_ {
        let axis = |a: &AxisLimit, f: [LimitField; 3]| {
            [
                (f[0], f64::from(a.min)),
                (f[1], f64::from(a.max)),
                (f[2], f64::from(a.max_velocity)),
            ]
        };
        let joints = self.joints.iter().enumerate().flat_map(move |(i, a)| {
            let (min, max, vel) = joint_fields(i);
            axis(a, [min, max, vel])
        });
        let (gmin, gmax, gvel) = GRIPPER_FIELDS;
        let ws = &self.workspace;
        let box_min = (0..3u8).map(|i| {
            (
                LimitField::WorkspaceMin(i),
                f64::from(ws.min[usize::from(i)]),
            )
        });
        let box_max = (0..3u8).map(|i| {
            (
                LimitField::WorkspaceMax(i),
                f64::from(ws.max[usize::from(i)]),
            )
        });
        joints
            .chain(axis(&self.gripper, [gmin, gmax, gvel]))
            .chain(box_min)
            .chain(box_max)
            .chain([
                (LimitField::LinearSpeed, f64::from(self.max_linear_speed)),
                (LimitField::AngularSpeed, f64::from(self.max_angular_speed)),
                (
                    LimitField::HoldAfter,
                    f64::from(self.watchdog.hold_after_us),
                ),
                (
                    LimitField::FaultAfter,
                    f64::from(self.watchdog.fault_after_us),
                ),
            ])
    }

    /// The tightest limits both `self` and `other` allow: ranges intersected, speeds and
    /// watchdog times the smaller. The result is within both (a host sends its wanted
    /// limits intersected with the controller's hard ones, so the controller cannot refuse
    /// them as looser). Fails if either is inconsistent, the joint counts differ, or two
    /// ranges do not overlap (the error names the field).
    pub fn intersect(&self, other: &Limits) -> Result<Limits, LimitsError> {
        self.validate()?;
        other.validate()?;
        if self.joints.len() != other.joints.len() {
            return Err(LimitsError::new(
                LimitsProblem::JointCount,
                LimitField::JointCount,
            ));
        }
        let axis = |a: &AxisLimit, b: &AxisLimit| AxisLimit {
            min: a.min.max(b.min),
            max: a.max.min(b.max),
            max_velocity: a.max_velocity.min(b.max_velocity),
        };
        let out = Limits {
            joints: self
                .joints
                .iter()
                .zip(other.joints.iter())
                .map(|(a, b)| axis(a, b))
                .collect(),
            gripper: axis(&self.gripper, &other.gripper),
            workspace: Workspace {
                min: core::array::from_fn(|i| self.workspace.min[i].max(other.workspace.min[i])),
                max: core::array::from_fn(|i| self.workspace.max[i].min(other.workspace.max[i])),
            },
            max_linear_speed: self.max_linear_speed.min(other.max_linear_speed),
            max_angular_speed: self.max_angular_speed.min(other.max_angular_speed),
            watchdog: Watchdog {
                hold_after_us: self
                    .watchdog
                    .hold_after_us
                    .min(other.watchdog.hold_after_us),
                fault_after_us: self
                    .watchdog
                    .fault_after_us
                    .min(other.watchdog.fault_after_us),
            },
        };
        out.validate()?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(problem: LimitsProblem, field: LimitField) -> Result<(), LimitsError> {
        Err(LimitsError { problem, field })
    }

    fn limits() -> Limits {
        let axis = AxisLimit {
            min: -1.0,
            max: 1.0,
            max_velocity: 2.0,
        };
        Limits {
            joints: heapless::Vec::from_slice(&[axis; 3]).unwrap(),
            gripper: AxisLimit {
                min: 0.0,
                max: 0.08,
                max_velocity: 0.1,
            },
            workspace: Workspace {
                min: [-0.5, -0.5, 0.0],
                max: [0.5, 0.5, 0.8],
            },
            max_linear_speed: 0.5,
            max_angular_speed: 1.0,
            watchdog: Watchdog {
                hold_after_us: 50_000,
                fault_after_us: 200_000,
            },
        }
    }

    #[test]
    fn valid_limits_pass() {
        limits().validate().unwrap();
        limits().validate_within(&limits()).unwrap();
    }

    #[test]
    fn each_defect_is_named() {
        let mut l = limits();
        l.joints[1].min = f32::NAN;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::NonFinite, LimitField::JointMin(1))
        );
        let mut l = limits();
        l.gripper.min = 1.0;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::EmptyRange, LimitField::GripperMax)
        );
        let mut l = limits();
        l.workspace.min[2] = 1.0;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::EmptyRange, LimitField::WorkspaceMax(2))
        );
        let mut l = limits();
        l.max_angular_speed = 0.0;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::NonPositiveSpeed, LimitField::AngularSpeed)
        );
        let mut l = limits();
        l.joints[0].max_velocity = -1.0;
        assert_eq!(
            l.validate(),
            err(
                LimitsProblem::NonPositiveSpeed,
                LimitField::JointVelocity(0)
            )
        );
        let mut l = limits();
        l.watchdog.fault_after_us = l.watchdog.hold_after_us;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::Watchdog, LimitField::FaultAfter)
        );
        let mut l = limits();
        l.watchdog.hold_after_us = 0;
        assert_eq!(
            l.validate(),
            err(LimitsProblem::Watchdog, LimitField::HoldAfter)
        );
    }

    #[test]
    fn host_limits_may_only_tighten() {
        let hard = limits();
        let mut tight = limits();
        tight.joints[2].max = 0.5;
        tight.max_linear_speed = 0.1;
        tight.watchdog.hold_after_us = 10_000;
        tight.validate_within(&hard).unwrap();

        let mut loose = limits();
        loose.joints[0].max_velocity = 3.0;
        assert_eq!(
            loose.validate_within(&hard),
            err(
                LimitsProblem::ExceedsHardLimits,
                LimitField::JointVelocity(0)
            )
        );
        let mut loose = limits();
        loose.workspace.max[0] = 0.6;
        assert_eq!(
            loose.validate_within(&hard),
            err(
                LimitsProblem::ExceedsHardLimits,
                LimitField::WorkspaceMax(0)
            )
        );
        let mut loose = limits();
        loose.watchdog.fault_after_us = 300_000;
        assert_eq!(
            loose.validate_within(&hard),
            err(LimitsProblem::ExceedsHardLimits, LimitField::FaultAfter)
        );
        let mut fewer = limits();
        fewer.joints.pop();
        assert_eq!(
            fewer.validate_within(&hard),
            err(LimitsProblem::JointCount, LimitField::JointCount)
        );
    }

    #[test]
    fn fields_come_in_wire_order() {
        let l = limits();
        let fields: Vec<_> = l.fields().collect();
        assert_eq!(fields.len(), 3 * 3 + 3 + 6 + 4);
        assert_eq!(fields[0], (LimitField::JointMin(0), -1.0));
        assert_eq!(fields[5].0, LimitField::JointVelocity(1));
        assert_eq!(fields[9], (LimitField::GripperMin, 0.0));
        assert_eq!(fields[12].0, LimitField::WorkspaceMin(0));
        assert_eq!(fields[15].0, LimitField::WorkspaceMax(0));
        assert_eq!(fields[21], (LimitField::FaultAfter, 200_000.0));
    }

    #[test]
    fn details_round_trip_and_name_the_field() {
        let e = LimitsError {
            problem: LimitsProblem::ExceedsHardLimits,
            field: LimitField::JointVelocity(3),
        };
        assert_eq!(e.detail(), 0x0003_0306);
        assert_eq!(LimitsError::from_detail(e.detail()), Some(e));
        assert_eq!(
            e.to_string(),
            "joint 3 max_velocity is looser than the firmware's hard limit"
        );
        assert_eq!(LimitsError::from_detail(0), None);
        assert_eq!(LimitsError::from_detail(0x0007_0106), None); // joint index 7
        assert_eq!(LimitsError::from_detail(0x0100_0106), None); // byte 3 set
    }

    #[test]
    fn intersection_is_within_both_and_names_a_gap() {
        let hard = limits();
        let mut wanted = limits();
        wanted.joints[0].max = 5.0; // looser: the hard limit wins
        wanted.joints[1].max_velocity = 0.5; // tighter: kept
        wanted.workspace.min[0] = -0.2;
        wanted.watchdog.hold_after_us = 1_000_000; // looser
        wanted.watchdog.fault_after_us = 2_000_000;
        let both = hard.intersect(&wanted).unwrap();
        both.validate_within(&hard).unwrap();
        assert_eq!(both.joints[0].max, 1.0);
        assert_eq!(both.joints[1].max_velocity, 0.5);
        assert_eq!(both.workspace.min[0], -0.2);
        assert_eq!(both.watchdog, hard.watchdog);
        let mut apart = limits();
        apart.joints[2].min = 2.0;
        apart.joints[2].max = 3.0;
        assert_eq!(
            hard.intersect(&apart).map(|_| ()),
            err(LimitsProblem::EmptyRange, LimitField::JointMax(2))
        );
    }
}
