//! What the emulator saw and did: traffic, injected faults, mode changes, and the check of
//! every applied command against the limits in force.

use std::{fmt, time::Duration};

use firmware_bridge::{controller_to_host::Mode, Limits};

use super::faults::Injected;

/// Something that happened to the emulated controller or its line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum EmulatorEvent {
    /// A host hello opened a session.
    Hello,
    /// The line was unplugged.
    Unplugged,
    /// The line was plugged back in.
    Replugged,
    /// The controller went down for a reboot (its state machine is reset).
    RebootStarted,
    /// The controller is up again, awaiting a hello.
    Booted,
}

/// The emulator's account of a run, as of the moment it was taken.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EmulatorReport {
    /// Control ticks run.
    pub ticks: u64,
    /// Ticks skipped because the emulator fell more than 1 s behind its tick grid (a
    /// stopped process); later ticks keep to the grid. 0 on a machine that keeps up, however
    /// loaded: late ticks run late, each with its own time on the controller clock.
    pub ticks_skipped: u64,
    /// Joint commands applied to the simulated arm.
    pub commands_applied: u64,
    /// Applied commands outside the limits in force (or a speed limit), or refused by the arm.
    /// Must stay 0.
    pub limit_violations: u64,
    /// The first such violation, described.
    pub first_violation: Option<String>,
    /// Joint setpoints received.
    pub setpoints_received: u64,
    /// Of those, targets outside the limits in force (the controller clamps them).
    pub setpoints_outside_limits: u64,
    /// Intact frames received.
    pub frames_received: u64,
    /// Received frames that failed their checks.
    pub frames_rejected: u64,
    /// Bytes read from the line, counted once the frames in them are decoded and (unless an
    /// injected delay holds them) handled: when it reaches the bytes a host wrote, every
    /// frame in them is in the other counts.
    pub bytes_received: u64,
    /// Frames written to the line.
    pub frames_sent: u64,
    /// Bytes of those frames.
    pub bytes_sent: u64,
    /// State feedback frames among the frames written.
    pub feedback_sent: u64,
    /// Naks among the frames written.
    pub naks_sent: u64,
    /// Naks the controller did not send because the line had no room for them (the reply
    /// pacing rule; see [`REPLY_BURST_BYTES`](super::REPLY_BURST_BYTES)). Not write failures:
    /// those are [`frames_unsent`](Self::frames_unsent).
    pub naks_suppressed: u64,
    /// Frames that could not be written (unplugged, or nobody reading).
    pub frames_unsent: u64,
    /// Faults injected into what the controller received.
    pub injected_in: Injected,
    /// Faults injected into what the controller sent.
    pub injected_out: Injected,
    /// Host hellos answered (sessions opened).
    pub sessions: u64,
    /// Every change of the controller's mode: time since the emulator started, new mode.
    pub modes: Vec<(Duration, Mode)>,
    /// Line and controller events, with their times.
    pub events: Vec<(Duration, EmulatorEvent)>,
    /// Largest joint change in one tick while the controller was not tracking (rad); holding
    /// means exactly zero.
    pub max_step_while_not_tracking: f64,
    /// Largest measured joint speed reported over that joint's `max_velocity` in the limits
    /// in force at the time: at most 1, but for `f32` rounding (a speed above it is also a
    /// limit violation).
    pub max_velocity_ratio: f64,
}

impl EmulatorReport {
    /// The controller's mode at time `t` (since the emulator started).
    pub fn mode_at(&self, t: Duration) -> Mode {
        self.modes
            .iter()
            .take_while(|(at, _)| *at <= t)
            .last()
            .map_or(Mode::AwaitingHello, |(_, m)| *m)
    }

    /// How long after `t` the controller stopped tracking (held, disabled, faulted, or went
    /// down), or `None` if it was still tracking at the end.
    pub fn time_to_stop_tracking(&self, t: Duration) -> Option<Duration> {
        if self.mode_at(t) != Mode::Tracking {
            return Some(Duration::ZERO);
        }
        self.modes
            .iter()
            .find(|(at, m)| *at > t && *m != Mode::Tracking)
            .map(|(at, _)| *at - t)
    }

    /// When the first `event` happened at or after `t`.
    pub fn event_after(&self, event: EmulatorEvent, t: Duration) -> Option<Duration> {
        self.events
            .iter()
            .find(|(at, e)| *e == event && *at >= t)
            .map(|(at, _)| *at)
    }

    pub(crate) fn violation(&mut self, what: String) {
        self.limit_violations += 1;
        self.first_violation.get_or_insert(what);
    }
}

impl fmt::Display for EmulatorReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "ticks {} ({} skipped), commands applied {}, limit violations {}, largest speed {:.3} of the limit, sessions {}",
            self.ticks,
            self.ticks_skipped,
            self.commands_applied,
            self.limit_violations,
            self.max_velocity_ratio,
            self.sessions
        )?;
        writeln!(
            f,
            "received {} frames ({} rejected), {} setpoints ({} outside the limits, clamped); sent {} frames ({} feedback, {} naks; {} not sent), naks suppressed (rate limit) {}",
            self.frames_received,
            self.frames_rejected,
            self.setpoints_received,
            self.setpoints_outside_limits,
            self.frames_sent,
            self.feedback_sent,
            self.naks_sent,
            self.frames_unsent,
            self.naks_suppressed
        )?;
        let i = |x: &Injected| {
            format!(
                "{} bytes corrupted, {} frames dropped, {} delayed",
                x.bytes_corrupted, x.frames_dropped, x.frames_delayed
            )
        };
        write!(
            f,
            "injected: to the controller {}; from it {}",
            i(&self.injected_in),
            i(&self.injected_out)
        )?;
        if let Some(v) = &self.first_violation {
            write!(f, "\nfirst violation: {v}")?;
        }
        Ok(())
    }
}

/// How far `v` lies outside `[min, max]` (0 inside).
fn outside(v: f32, min: f32, max: f32) -> f32 {
    (min - v).max(v - max).max(0.0)
}

/// Checks one applied joint command against the limits in force, per the protocol (§5.3):
/// every command within the position limits, unless the arm was enabled outside them, in
/// which case no farther out than the previous command; every joint step within its speed
/// limit times `dt` (s). Returns what is wrong, if anything.
pub(crate) fn check_command(
    limits: &Limits,
    positions: &[f32],
    gripper: f32,
    previous: &[f32],
    previous_gripper: f32,
    dt: f32,
) -> Option<String> {
    // Float slack: the controller computes in f32.
    const EPS: f32 = 1e-5;
    if positions.len() != limits.joints.len() {
        return Some(format!(
            "{} joint positions for {} joints",
            positions.len(),
            limits.joints.len()
        ));
    }
    for (i, ((&q, &p), l)) in positions
        .iter()
        .zip(previous)
        .zip(limits.joints.iter())
        .enumerate()
    {
        let out = outside(q, l.min, l.max);
        if out > EPS && out > outside(p, l.min, l.max) + EPS {
            return Some(format!(
                "joint {i} commanded to {q} outside [{}, {}]",
                l.min, l.max
            ));
        }
        if (q - p).abs() > l.max_velocity * dt * 1.001 + EPS {
            return Some(format!(
                "joint {i} stepped {} rad in {dt} s, above {} rad/s",
                (q - p).abs(),
                l.max_velocity
            ));
        }
    }
    let g = &limits.gripper;
    let out = outside(gripper, g.min, g.max);
    if out > EPS && out > outside(previous_gripper, g.min, g.max) + EPS {
        return Some(format!(
            "gripper commanded to {gripper} outside [{}, {}]",
            g.min, g.max
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::emulator::panda_hard_limits;

    #[test]
    fn the_check_catches_position_and_speed_and_allows_recovery_from_outside() {
        let l = panda_hard_limits();
        let home = [0.0, -0.7, 0.0, -2.3, 0.0, 1.5, 0.7];
        assert_eq!(check_command(&l, &home, 0.04, &home, 0.04, 0.001), None);
        let mut far = home;
        far[0] = 3.5;
        let mut near = home;
        near[0] = 2.8972;
        let e = check_command(&l, &far, 0.04, &near, 0.04, 10.0).unwrap();
        assert!(e.contains("joint 0") && e.contains("outside"), "{e}");
        let mut fast = home;
        fast[1] += 0.01;
        let e = check_command(&l, &fast, 0.04, &home, 0.04, 0.001).unwrap();
        assert!(e.contains("stepped"), "{e}");
        // Outside but moving back in: allowed (enabled outside the limits).
        let mut back = far;
        back[0] = 3.499;
        assert_eq!(check_command(&l, &back, 0.04, &far, 0.04, 0.001), None);
        assert!(check_command(&l, &home, 0.5, &home, 0.04, 0.001).is_some());
    }

    #[test]
    fn mode_history_answers_when_tracking_stopped() {
        let s = Duration::from_millis;
        let r = EmulatorReport {
            modes: vec![
                (s(10), Mode::Disabled),
                (s(20), Mode::Tracking),
                (s(500), Mode::Holding),
            ],
            ..Default::default()
        };
        assert_eq!(r.mode_at(s(5)), Mode::AwaitingHello);
        assert_eq!(r.mode_at(s(100)), Mode::Tracking);
        assert_eq!(r.time_to_stop_tracking(s(400)), Some(s(100)));
        assert_eq!(r.time_to_stop_tracking(s(600)), Some(Duration::ZERO));
    }
}
