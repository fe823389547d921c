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

    fn validate(&self) -> Result<(), LimitsError> {
        if !(self.min.is_finite() && self.max.is_finite() && self.max_velocity.is_finite()) {
            return Err(LimitsError::NonFinite);
        }
        if self.min > self.max {
            return Err(LimitsError::EmptyRange);
        }
        if self.max_velocity <= 0.0 {
            return Err(LimitsError::NonPositiveSpeed);
        }
        Ok(())
    }

    fn is_within(&self, hard: &Self) -> bool {
        self.min >= hard.min && self.max <= hard.max && self.max_velocity <= hard.max_velocity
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

/// Why a set of limits was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum LimitsError {
    /// A value is NaN or infinite.
    NonFinite,
    /// A range has `min > max`.
    EmptyRange,
    /// A speed limit is zero or negative.
    NonPositiveSpeed,
    /// `hold_after_us` is zero, or `fault_after_us` is not greater than it.
    Watchdog,
    /// The number of joint limits differs from the controller's joint count.
    JointCount,
    /// A limit is looser than the firmware's hard limit.
    ExceedsHardLimits,
}

impl fmt::Display for LimitsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::NonFinite => "a limit is NaN or infinite",
            Self::EmptyRange => "a limit range has min > max",
            Self::NonPositiveSpeed => "a speed limit is not positive",
            Self::Watchdog => "watchdog needs 0 < hold_after_us < fault_after_us",
            Self::JointCount => "joint limit count differs from the controller's joint count",
            Self::ExceedsHardLimits => "a limit is looser than the firmware's hard limit",
        })
    }
}

#[cfg(feature = "std")]
impl std::error::Error for LimitsError {}

impl Limits {
    /// Check internal consistency: finite values, `min <= max`, positive speeds, and
    /// `0 < hold_after_us < fault_after_us`.
    pub fn validate(&self) -> Result<(), LimitsError> {
        for axis in self.joints.iter().chain(core::iter::once(&self.gripper)) {
            axis.validate()?;
        }
        let ws = &self.workspace;
        if !ws.min.iter().chain(ws.max.iter()).all(|v| v.is_finite())
            || !self.max_linear_speed.is_finite()
            || !self.max_angular_speed.is_finite()
        {
            return Err(LimitsError::NonFinite);
        }
        if (0..3).any(|i| ws.min[i] > ws.max[i]) {
            return Err(LimitsError::EmptyRange);
        }
        if self.max_linear_speed <= 0.0 || self.max_angular_speed <= 0.0 {
            return Err(LimitsError::NonPositiveSpeed);
        }
        let wd = self.watchdog;
        if wd.hold_after_us == 0 || wd.fault_after_us <= wd.hold_after_us {
            return Err(LimitsError::Watchdog);
        }
        Ok(())
    }

    /// Check that `self` is valid and no looser than `hard` anywhere (same joint count,
    /// ranges inside, speeds no higher, watchdog times no longer).
    pub fn validate_within(&self, hard: &Limits) -> Result<(), LimitsError> {
        self.validate()?;
        if self.joints.len() != hard.joints.len() {
            return Err(LimitsError::JointCount);
        }
        let axes_ok = self
            .joints
            .iter()
            .zip(hard.joints.iter())
            .all(|(l, h)| l.is_within(h))
            && self.gripper.is_within(&hard.gripper);
        let ws_ok = (0..3).all(|i| {
            self.workspace.min[i] >= hard.workspace.min[i]
                && self.workspace.max[i] <= hard.workspace.max[i]
        });
        let speeds_ok = self.max_linear_speed <= hard.max_linear_speed
            && self.max_angular_speed <= hard.max_angular_speed;
        let wd_ok = self.watchdog.hold_after_us <= hard.watchdog.hold_after_us
            && self.watchdog.fault_after_us <= hard.watchdog.fault_after_us;
        if axes_ok && ws_ok && speeds_ok && wd_ok {
            Ok(())
        } else {
            Err(LimitsError::ExceedsHardLimits)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert_eq!(l.validate(), Err(LimitsError::NonFinite));
        let mut l = limits();
        l.gripper.min = 1.0;
        assert_eq!(l.validate(), Err(LimitsError::EmptyRange));
        let mut l = limits();
        l.workspace.min[2] = 1.0;
        assert_eq!(l.validate(), Err(LimitsError::EmptyRange));
        let mut l = limits();
        l.max_angular_speed = 0.0;
        assert_eq!(l.validate(), Err(LimitsError::NonPositiveSpeed));
        let mut l = limits();
        l.joints[0].max_velocity = -1.0;
        assert_eq!(l.validate(), Err(LimitsError::NonPositiveSpeed));
        let mut l = limits();
        l.watchdog.fault_after_us = l.watchdog.hold_after_us;
        assert_eq!(l.validate(), Err(LimitsError::Watchdog));
        let mut l = limits();
        l.watchdog.hold_after_us = 0;
        assert_eq!(l.validate(), Err(LimitsError::Watchdog));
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
            Err(LimitsError::ExceedsHardLimits)
        );
        let mut loose = limits();
        loose.workspace.max[0] = 0.6;
        assert_eq!(
            loose.validate_within(&hard),
            Err(LimitsError::ExceedsHardLimits)
        );
        let mut loose = limits();
        loose.watchdog.fault_after_us = 300_000;
        assert_eq!(
            loose.validate_within(&hard),
            Err(LimitsError::ExceedsHardLimits)
        );
        let mut fewer = limits();
        fewer.joints.pop();
        assert_eq!(fewer.validate_within(&hard), Err(LimitsError::JointCount));
    }
}
