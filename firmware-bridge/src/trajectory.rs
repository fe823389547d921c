//! The setpoint buffer and the piecewise-linear trajectory through it.
//!
//! The trajectory starts at an *anchor* (a time and a target: where the arm was told to
//! be when the buffer last ran empty) and runs through the buffered setpoints in order.
//! Sampling at time `t` interpolates linearly between the two points that bracket `t`
//! (positions component-wise, orientations by slerp); points whose time has passed
//! become the new anchor and leave the buffer; past the last point the trajectory holds
//! it.

use heapless::Deque;

use crate::limits::Limits;
use crate::math::{angle_between, lerp, norm3, slerp, step_toward};
use crate::types::{JointVector, Pose, Target};

/// How many setpoints the controller buffers (announced in its hello).
pub const SETPOINT_CAPACITY: usize = 32;
const _: () = assert!(SETPOINT_CAPACITY <= u8::MAX as usize);

/// A target with the time it should be reached.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Waypoint {
    pub(crate) time_us: u64,
    pub(crate) target: Target,
    pub(crate) gripper: f32,
}

/// Why a waypoint was not buffered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PushError {
    /// Its time is not after the last buffered (or anchor) time.
    TimeNotIncreasing,
    /// The buffer is full.
    Full,
}

/// A sample of the trajectory.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Sample {
    pub(crate) target: Target,
    pub(crate) gripper: f32,
    /// No buffered point lies ahead: the sample is the last point, held.
    pub(crate) exhausted: bool,
}

#[derive(Clone, Debug)]
pub(crate) struct Trajectory {
    anchor: Waypoint,
    queue: Deque<Waypoint, SETPOINT_CAPACITY>,
}

impl Trajectory {
    /// A trajectory resting at `target` from `now_us` on.
    pub(crate) fn resting(now_us: u64, target: Target, gripper: f32) -> Self {
        Self {
            anchor: Waypoint {
                time_us: now_us,
                target,
                gripper,
            },
            queue: Deque::new(),
        }
    }

    /// Replace the anchor's target (keeping its time and the buffer): used when a fresher
    /// measurement of where the arm is arrives after the anchor was set.
    pub(crate) fn rebase(&mut self, target: Target, gripper: f32) {
        self.anchor.target = target;
        self.anchor.gripper = gripper;
    }

    /// Whether no buffered point lies ahead.
    #[cfg(test)]
    pub(crate) fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// Append a waypoint. When the buffer is empty, the trajectory is first re-anchored
    /// at (`now_us`, `current`), so that motion starts from where the arm is commanded
    /// to be now rather than from a stale anchor in the past.
    pub(crate) fn push(
        &mut self,
        now_us: u64,
        current: (&Target, f32),
        waypoint: Waypoint,
    ) -> Result<(), PushError> {
        let last_time = match self.queue.back() {
            Some(back) => back.time_us,
            None => now_us,
        };
        if waypoint.time_us <= last_time {
            return Err(PushError::TimeNotIncreasing);
        }
        if self.queue.is_full() {
            return Err(PushError::Full);
        }
        if self.queue.is_empty() {
            self.anchor = Waypoint {
                time_us: now_us,
                target: current.0.clone(),
                gripper: current.1,
            };
        }
        // Cannot fail: fullness checked above.
        let _ = self.queue.push_back(waypoint);
        Ok(())
    }

    /// The trajectory at `now_us`; drops the points it has passed.
    pub(crate) fn sample(&mut self, now_us: u64) -> Sample {
        while self.queue.front().is_some_and(|p| p.time_us <= now_us) {
            if let Some(passed) = self.queue.pop_front() {
                self.anchor = passed;
            }
        }
        let Some(next) = self.queue.front() else {
            return Sample {
                target: self.anchor.target.clone(),
                gripper: self.anchor.gripper,
                exhausted: true,
            };
        };
        let a = &self.anchor;
        // a.time_us <= now_us < next.time_us here, and a.time_us < next.time_us.
        let span = next.time_us.saturating_sub(a.time_us).max(1) as f32;
        let t = (now_us.saturating_sub(a.time_us) as f32 / span).clamp(0.0, 1.0);
        Sample {
            target: interpolate(&a.target, &next.target, t),
            gripper: lerp(a.gripper, next.gripper, t),
            exhausted: false,
        }
    }
}

/// Interpolate between two targets of the same space (the controller never buffers
/// mixed spaces; should it happen, the later target wins).
fn interpolate(a: &Target, b: &Target, t: f32) -> Target {
    match (a, b) {
        (Target::Joint(qa), Target::Joint(qb)) if qa.len() == qb.len() => {
            let q: JointVector = qa.iter().zip(qb).map(|(&x, &y)| lerp(x, y, t)).collect();
            Target::Joint(q)
        }
        (Target::Cartesian(pa), Target::Cartesian(pb)) => Target::Cartesian(Pose {
            position: core::array::from_fn(|i| lerp(pa.position[i], pb.position[i], t)),
            orientation: slerp(pa.orientation, pb.orientation, t),
        }),
        _ => b.clone(),
    }
}

/// Move the command `prev` toward `want` by at most the speed limits over `dt` seconds:
/// per joint `max_velocity · dt`; the tool position along the straight line by
/// `max_linear_speed · dt`; the orientation by `max_angular_speed · dt` of rotation.
/// Returns the new command and whether a limit cut the step. Targets of different
/// spaces (never produced by the controller) leave `prev` unchanged.
pub(crate) fn rate_limit(prev: &Target, want: &Target, limits: &Limits, dt: f32) -> (Target, bool) {
    let mut limited = false;
    let target = match (prev, want) {
        (Target::Joint(prev), Target::Joint(want)) => {
            let q = prev
                .iter()
                .zip(want.iter())
                .zip(limits.joints.iter())
                .map(|((&p, &w), l)| {
                    let (v, cut) = step_toward(p, w, l.max_velocity * dt);
                    limited |= cut;
                    v
                })
                .collect();
            Target::Joint(q)
        }
        (Target::Cartesian(prev), Target::Cartesian(want)) => {
            let delta: [f32; 3] = core::array::from_fn(|i| want.position[i] - prev.position[i]);
            let dist = norm3(delta);
            let max_dist = limits.max_linear_speed * dt;
            let position = if dist > max_dist {
                limited = true;
                let s = max_dist / dist;
                core::array::from_fn(|i| prev.position[i] + delta[i] * s)
            } else {
                want.position
            };
            let angle = angle_between(prev.orientation, want.orientation);
            let max_angle = limits.max_angular_speed * dt;
            let orientation = if angle > max_angle {
                limited = true;
                slerp(prev.orientation, want.orientation, max_angle / angle)
            } else {
                want.orientation
            };
            Target::Cartesian(Pose {
                position,
                orientation,
            })
        }
        _ => prev.clone(),
    };
    (target, limited)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joint(v: f32) -> Target {
        Target::Joint(JointVector::from_slice(&[v]).unwrap())
    }

    fn value(s: &Sample) -> f32 {
        match &s.target {
            Target::Joint(q) => q[0],
            Target::Cartesian(_) => f32::NAN,
        }
    }

    fn wp(time_us: u64, v: f32) -> Waypoint {
        Waypoint {
            time_us,
            target: joint(v),
            gripper: v,
        }
    }

    #[test]
    fn interpolates_between_bracketing_points_and_holds_the_last() {
        let mut tr = Trajectory::resting(0, joint(0.0), 0.0);
        tr.push(0, (&joint(0.0), 0.0), wp(100, 1.0)).unwrap();
        tr.push(0, (&joint(0.0), 0.0), wp(200, 3.0)).unwrap();
        assert_eq!(value(&tr.sample(0)), 0.0);
        assert_eq!(value(&tr.sample(50)), 0.5);
        assert_eq!(value(&tr.sample(100)), 1.0);
        let s = tr.sample(150);
        assert_eq!((value(&s), s.gripper, s.exhausted), (2.0, 2.0, false));
        let s = tr.sample(250);
        assert_eq!((value(&s), s.exhausted), (3.0, true));
        assert!(tr.is_empty());
    }

    #[test]
    fn push_into_empty_buffer_reanchors_at_now() {
        let mut tr = Trajectory::resting(0, joint(0.0), 0.0);
        tr.push(0, (&joint(0.0), 0.0), wp(100, 1.0)).unwrap();
        assert_eq!(value(&tr.sample(500)), 1.0); // exhausted, holding 1.0
                                                 // A new point long after: motion starts at 500 from the current 1.0, no jump.
        tr.push(500, (&joint(1.0), 1.0), wp(600, 2.0)).unwrap();
        assert_eq!(value(&tr.sample(500)), 1.0);
        assert_eq!(value(&tr.sample(550)), 1.5);
    }

    #[test]
    fn rejects_non_increasing_times_and_overflow() {
        let mut tr = Trajectory::resting(0, joint(0.0), 0.0);
        let cur = joint(0.0);
        assert_eq!(
            tr.push(10, (&cur, 0.0), wp(10, 1.0)),
            Err(PushError::TimeNotIncreasing)
        );
        for i in 0..SETPOINT_CAPACITY as u64 {
            tr.push(10, (&cur, 0.0), wp(20 + i, 1.0)).unwrap();
        }
        assert_eq!(
            tr.push(10, (&cur, 0.0), wp(1000, 1.0)),
            Err(PushError::Full)
        );
        assert_eq!(
            tr.push(10, (&cur, 0.0), wp(20, 1.0)),
            Err(PushError::TimeNotIncreasing)
        );
    }
}
