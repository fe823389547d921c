//! The controller side of the protocol as a pure state machine.
//!
//! The firmware owns the clock, the serial port and the motors; this type owns the
//! protocol logic. Per received message call [`Controller::receive`] (or
//! [`Controller::handle`]) and send back the reply it returns; per control tick call
//! [`Controller::tick`] with the time and the measured state, apply the returned
//! [`Command`] and send the returned messages. Time is always an argument (`now_us`,
//! monotonic microseconds on the controller's clock), so the behaviour is deterministic
//! and testable without hardware.
//!
//! ```text
//!              Hello                    Enable                 (setpoint accepted)
//! AwaitingHello ────▶ Disabled ◀──────▶ Tracking ◀───────────▶ Holding
//!                       ▲   Disable        │    Hold / watchdog      │
//!                       │ Hello            └──── watchdog fault ─────┴──▶ Faulted
//!                       └──────────────────────────────────────────────────┘
//! ```
//!
//! - **Setpoints** are buffered ([`SETPOINT_CAPACITY`]) and followed by linear
//!   interpolation at the tick time; past the last one the controller holds it.
//!   Targets outside the position limits are clamped before they are buffered, and the
//!   command is rate-limited per tick; both are reported in [`StatusFlags`].
//! - **Order**: a sequence number equal to the last accepted one is a
//!   [`NakReason::Duplicate`], a lower one [`NakReason::OutOfOrder`]; times must
//!   increase and lie in the future.
//! - **Watchdog** (while enabled): no accepted setpoint or heartbeat for
//!   `hold_after_us` → hold; for `fault_after_us` → [`FaultCode::WATCHDOG_TIMEOUT`].
//!   A fault latches: only a new hello, then an enable, move the arm again.

mod io;

use crate::controller_to_host::{
    Ack, Capabilities, ControllerHello, ControllerMessage, Fault, FaultCode, LimitsReport, Mode,
    Nak, NakReason, StateFeedback, StatusFlags,
};
use crate::error::DecodeError;
use crate::host_to_controller::{HostMessage, Setpoint};
use crate::limits::{LimitField, Limits, LimitsError, LimitsKind, LimitsProblem};
use crate::math::{normalize, step_toward};
use crate::trajectory::{rate_limit, PushError, Trajectory, Waypoint};
use crate::types::{JointVector, Pose, Space, Target};
use crate::MAX_JOINTS;
use io::pose_is_finite;

pub use crate::trajectory::SETPOINT_CAPACITY;
pub use io::{Command, ConfigError, ControllerConfig, Measured, TickOutput};

/// Motion state while enabled.
#[derive(Clone, Debug)]
struct Motion {
    trajectory: Trajectory,
    /// The last command output (after clamping and rate limiting).
    commanded: Target,
    commanded_gripper: f32,
    /// Set by the first setpoint after enable: later ones must be in the same space.
    space_locked: bool,
    /// The start (anchor and command) came from the previous tick's measurement; the
    /// next tick replaces it with its own, fresher one before moving.
    rebase_pending: bool,
}

/// The controller-side protocol state machine. See the [module docs](self).
#[derive(Clone, Debug)]
pub struct Controller {
    config: ControllerConfig,
    limits: Limits,
    host_limits: bool,
    mode: Mode,
    motion: Option<Motion>,
    /// WATCHDOG_HOLD / HOST_HOLD while holding, STARVED while tracking nothing.
    state_flags: StatusFlags,
    /// SETPOINT_CLAMPED / RATE_LIMITED since the last feedback.
    sticky_flags: StatusFlags,
    fault: FaultCode,
    pending_fault: Option<Fault>,
    /// A hello has been received (feedback flows from then on).
    session_open: bool,
    last_setpoint_seq: u32,
    last_heartbeat: u32,
    last_contact_us: u64,
    measured: Option<Measured>,
    last_tick_us: Option<u64>,
    /// When the next state feedback is due (a fixed schedule from the session's first
    /// tick, so tick jitter does not stretch the mean period).
    next_feedback_us: Option<u64>,
    feedback_seq: u32,
}

impl Controller {
    /// A controller awaiting the host's hello, with the hard limits in force.
    pub fn new(config: ControllerConfig) -> Result<Self, ConfigError> {
        let n = usize::from(config.joint_count);
        if n == 0 || n > MAX_JOINTS {
            return Err(ConfigError::JointCount);
        }
        if !config.capabilities.contains(Capabilities::JOINT_SETPOINTS) {
            return Err(ConfigError::Capabilities);
        }
        config.hard_limits.validate().map_err(ConfigError::Limits)?;
        if config.hard_limits.joints.len() != n {
            return Err(ConfigError::Limits(LimitsError {
                problem: LimitsProblem::JointCount,
                field: LimitField::JointCount,
            }));
        }
        Ok(Self {
            limits: config.hard_limits.clone(),
            config,
            host_limits: false,
            mode: Mode::AwaitingHello,
            motion: None,
            state_flags: StatusFlags::EMPTY,
            sticky_flags: StatusFlags::EMPTY,
            fault: FaultCode::NONE,
            pending_fault: None,
            session_open: false,
            last_setpoint_seq: 0,
            last_heartbeat: 0,
            last_contact_us: 0,
            measured: None,
            last_tick_us: None,
            next_feedback_us: None,
            feedback_seq: 0,
        })
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The limits in force (the hard limits, or tighter ones from the host).
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The latched fault, or [`FaultCode::NONE`].
    pub fn fault(&self) -> FaultCode {
        self.fault
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Handle the decoder's output for one frame: a message, or a decode error (peers'
    /// errors get a nak; line noise gets nothing).
    pub fn receive(
        &mut self,
        now_us: u64,
        frame: Result<HostMessage, DecodeError>,
    ) -> Option<ControllerMessage> {
        match frame {
            Ok(msg) => self.handle(now_us, &msg),
            Err(e) => self.handle_decode_error(e),
        }
    }

    /// The nak for a frame that failed to decode, if it came from a peer (its CRC
    /// checked); `None` for damaged frames, which are dropped silently.
    pub fn handle_decode_error(&mut self, error: DecodeError) -> Option<ControllerMessage> {
        let reason = match error {
            DecodeError::VersionMismatch { .. } => NakReason::VersionMismatch,
            DecodeError::UnknownType { .. } => NakReason::UnknownType,
            _ if error.is_from_peer() => NakReason::Malformed,
            _ => return None,
        };
        Some(nak(error.msg_type().unwrap_or(0), 0, reason))
    }

    /// Handle one message from the host; returns the reply to send, if any.
    pub fn handle(&mut self, now_us: u64, msg: &HostMessage) -> Option<ControllerMessage> {
        let kind = msg.kind();
        let refuse = |reason| Some(nak(kind as u8, 0, reason));
        let ack = Some(ControllerMessage::Ack(Ack { of: kind }));
        if let HostMessage::Hello(hello) = msg {
            self.open_session();
            return Some(ControllerMessage::Hello(ControllerHello {
                session: hello.session,
                capabilities: self.config.capabilities,
                joint_count: self.config.joint_count,
                setpoint_capacity: SETPOINT_CAPACITY as u8,
                tick_period_us: self.config.tick_period_us,
                feedback_period_us: self.config.effective_feedback_period_us(),
            }));
        }
        if !self.session_open {
            let seq = match msg {
                HostMessage::Setpoint(sp) => sp.seq,
                _ => 0,
            };
            return Some(nak(kind as u8, seq, NakReason::NoSession));
        }
        match msg {
            HostMessage::Hello(_) => None, // handled above
            HostMessage::Heartbeat(hb) => {
                self.last_heartbeat = hb.counter;
                self.last_contact_us = now_us;
                None
            }
            HostMessage::Enable => match self.mode {
                Mode::Faulted => refuse(NakReason::Faulted),
                Mode::Tracking | Mode::Holding => ack,
                _ => match self.measured.as_ref() {
                    None => refuse(NakReason::NotReady),
                    Some(m) => {
                        let q = m.positions();
                        let gripper = m.gripper;
                        self.motion = Some(Motion {
                            trajectory: Trajectory::resting(
                                now_us,
                                Target::Joint(q.clone()),
                                gripper,
                            ),
                            commanded: Target::Joint(q),
                            commanded_gripper: gripper,
                            space_locked: false,
                            rebase_pending: true,
                        });
                        self.mode = Mode::Tracking;
                        self.state_flags = StatusFlags::EMPTY;
                        self.last_contact_us = now_us;
                        ack
                    }
                },
            },
            HostMessage::Disable => {
                self.motion = None;
                self.state_flags = StatusFlags::EMPTY;
                if self.mode != Mode::Faulted {
                    self.mode = Mode::Disabled;
                }
                ack
            }
            HostMessage::Hold => match self.mode {
                Mode::Tracking | Mode::Holding => {
                    self.hold(now_us, StatusFlags::HOST_HOLD);
                    ack
                }
                Mode::Faulted => refuse(NakReason::Faulted),
                _ => refuse(NakReason::NotEnabled),
            },
            HostMessage::ConfigureLimits(limits) => match self.mode {
                Mode::Disabled => match limits.validate_within(&self.config.hard_limits) {
                    Ok(()) => {
                        self.limits = limits.clone();
                        self.host_limits = true;
                        ack
                    }
                    Err(e) => Some(nak(kind as u8, e.detail(), NakReason::InvalidLimits)),
                },
                Mode::Faulted => refuse(NakReason::Faulted),
                _ => refuse(NakReason::NotDisabled),
            },
            HostMessage::GetLimits(which) => Some(ControllerMessage::Limits(LimitsReport {
                which: *which,
                limits: match which {
                    LimitsKind::Hard => self.config.hard_limits.clone(),
                    LimitsKind::InForce => self.limits.clone(),
                },
            })),
            HostMessage::Setpoint(sp) => match self.accept_setpoint(now_us, sp) {
                Ok(()) => None,
                Err(reason) => Some(nak(kind as u8, sp.seq, reason)),
            },
        }
    }

    /// Latch a fault raised by the firmware itself (e.g. a motor driver error): motion
    /// stops, and the fault is reported by the next tick. Ignored while already faulted
    /// (the first fault stays latched).
    pub fn raise_fault(&mut self, now_us: u64, code: FaultCode, detail: u32) {
        if self.mode == Mode::Faulted {
            return;
        }
        self.motion = None;
        self.state_flags = StatusFlags::EMPTY;
        self.mode = Mode::Faulted;
        self.fault = code;
        self.pending_fault = Some(Fault {
            code,
            controller_time_us: now_us,
            detail,
        });
    }

    /// Run one control tick at `now_us` with the measured state: watchdog, trajectory
    /// sample, clamping; returns the command and the messages due.
    pub fn tick(&mut self, now_us: u64, measured: &Measured) -> TickOutput {
        if measured.is_valid(usize::from(self.config.joint_count)) {
            self.measured = Some(measured.clone());
        } else {
            self.raise_fault(now_us, FaultCode::INVALID_MEASUREMENT, 0);
        }
        let dt_us = now_us.saturating_sub(self.last_tick_us.unwrap_or(now_us));
        self.last_tick_us = Some(now_us);

        if self.motion.is_some() {
            let silence = now_us.saturating_sub(self.last_contact_us);
            let wd = self.limits.watchdog;
            if silence > u64::from(wd.fault_after_us) {
                let detail = u32::try_from(silence).unwrap_or(u32::MAX);
                self.raise_fault(now_us, FaultCode::WATCHDOG_TIMEOUT, detail);
            } else if silence > u64::from(wd.hold_after_us)
                && !self.state_flags.contains(StatusFlags::WATCHDOG_HOLD)
            {
                self.hold(now_us, StatusFlags::WATCHDOG_HOLD);
            }
        }

        let command = self.next_command(now_us, dt_us);
        TickOutput {
            command,
            fault: self.pending_fault.take(),
            feedback: self.feedback_if_due(now_us),
        }
    }

    fn open_session(&mut self) {
        self.session_open = true;
        self.mode = Mode::Disabled;
        self.motion = None;
        self.limits = self.config.hard_limits.clone();
        self.host_limits = false;
        self.state_flags = StatusFlags::EMPTY;
        self.sticky_flags = StatusFlags::EMPTY;
        self.fault = FaultCode::NONE;
        self.pending_fault = None;
        self.last_setpoint_seq = 0;
        self.last_heartbeat = 0;
        self.next_feedback_us = None;
    }

    fn hold(&mut self, now_us: u64, reason: StatusFlags) {
        if let Some(m) = self.motion.as_mut() {
            m.trajectory = Trajectory::resting(now_us, m.commanded.clone(), m.commanded_gripper);
            self.mode = Mode::Holding;
            self.state_flags = self.state_flags.union(reason);
        }
    }

    fn accept_setpoint(&mut self, now_us: u64, sp: &Setpoint) -> Result<(), NakReason> {
        match self.mode {
            Mode::Tracking | Mode::Holding => {}
            Mode::Faulted => return Err(NakReason::Faulted),
            _ => return Err(NakReason::NotEnabled),
        }
        if sp.seq == 0 || sp.seq < self.last_setpoint_seq {
            return Err(NakReason::OutOfOrder);
        }
        if sp.seq == self.last_setpoint_seq {
            return Err(NakReason::Duplicate);
        }
        let space = sp.target.space();
        match &sp.target {
            Target::Joint(q) if q.len() != usize::from(self.config.joint_count) => {
                return Err(NakReason::JointCountMismatch)
            }
            Target::Cartesian(_)
                if !self
                    .config
                    .capabilities
                    .contains(Capabilities::CARTESIAN_SETPOINTS) =>
            {
                return Err(NakReason::Unsupported)
            }
            _ => {}
        }
        let (target, clamped) = self.clamp_target(&sp.target)?;
        if !sp.gripper.is_finite() {
            return Err(NakReason::InvalidValue);
        }
        let gripper = self.limits.gripper.clamp(sp.gripper);
        if sp.target_time_us <= now_us {
            return Err(NakReason::Late);
        }
        let measured_pose = self.measured.as_ref().and_then(|m| m.pose);
        let Some(motion) = self.motion.as_mut() else {
            return Err(NakReason::NotEnabled);
        };
        if motion.space_locked && motion.trajectory_space() != space {
            return Err(NakReason::SpaceMismatch);
        }
        if motion.commanded.space() != space {
            // First setpoint after enable, in Cartesian space: start from the measured pose.
            let pose = measured_pose.ok_or(NakReason::NotReady)?;
            motion.trajectory =
                Trajectory::resting(now_us, Target::Cartesian(pose), motion.commanded_gripper);
            motion.commanded = Target::Cartesian(pose);
            motion.rebase_pending = true;
        }
        let waypoint = Waypoint {
            time_us: sp.target_time_us,
            target,
            gripper,
        };
        motion
            .trajectory
            .push(
                now_us,
                (&motion.commanded, motion.commanded_gripper),
                waypoint,
            )
            .map_err(|e| match e {
                PushError::TimeNotIncreasing => NakReason::TimeNotIncreasing,
                PushError::Full => NakReason::BufferFull,
            })?;
        motion.space_locked = true;
        self.last_setpoint_seq = sp.seq;
        self.last_contact_us = now_us;
        self.mode = Mode::Tracking;
        self.state_flags = StatusFlags::EMPTY;
        if clamped || gripper != sp.gripper {
            self.sticky_flags = self.sticky_flags.union(StatusFlags::SETPOINT_CLAMPED);
        }
        Ok(())
    }

    /// Validate a target and clamp it into the position limits; returns it and whether
    /// clamping changed it.
    fn clamp_target(&self, target: &Target) -> Result<(Target, bool), NakReason> {
        match target {
            Target::Joint(q) => {
                if !q.iter().all(|v| v.is_finite()) {
                    return Err(NakReason::InvalidValue);
                }
                let c = self.clamp_joints(q);
                let changed = c != *q;
                Ok((Target::Joint(c), changed))
            }
            Target::Cartesian(p) => {
                if !pose_is_finite(p) {
                    return Err(NakReason::InvalidValue);
                }
                let orientation = normalize(p.orientation).ok_or(NakReason::InvalidValue)?;
                let position = self.limits.workspace.clamp(p.position);
                let changed = position != p.position;
                Ok((
                    Target::Cartesian(Pose {
                        position,
                        orientation,
                    }),
                    changed,
                ))
            }
        }
    }

    fn clamp_joints(&self, q: &JointVector) -> JointVector {
        q.iter()
            .zip(self.limits.joints.iter())
            .map(|(&v, l)| l.clamp(v))
            .collect()
    }

    fn next_command(&mut self, now_us: u64, dt_us: u64) -> Command {
        let limits = &self.limits;
        let Some(motion) = self.motion.as_mut() else {
            return Command::Stop;
        };
        if motion.rebase_pending {
            motion.rebase_pending = false;
            if let Some(m) = &self.measured {
                let start = match motion.commanded.space() {
                    Space::Joint => Some(Target::Joint(m.positions())),
                    Space::Cartesian => m.pose.map(Target::Cartesian),
                };
                if let Some(start) = start {
                    motion.trajectory.rebase(start.clone(), m.gripper);
                    motion.commanded = start;
                    motion.commanded_gripper = m.gripper;
                }
            }
        }
        let sample = motion.trajectory.sample(now_us);
        let dt = dt_us as f32 * 1e-6;
        let (target, mut limited) = rate_limit(&motion.commanded, &sample.target, limits, dt);
        let (gripper, cut) = step_toward(
            motion.commanded_gripper,
            sample.gripper,
            limits.gripper.max_velocity * dt,
        );
        limited |= cut;
        if limited {
            self.sticky_flags = self.sticky_flags.union(StatusFlags::RATE_LIMITED);
        }
        if sample.exhausted && self.mode == Mode::Tracking {
            self.state_flags = self.state_flags.union(StatusFlags::STARVED);
        } else {
            self.state_flags = self.state_flags.difference(StatusFlags::STARVED);
        }
        motion.commanded = target.clone();
        motion.commanded_gripper = gripper;
        match target {
            Target::Joint(positions) => Command::Joint { positions, gripper },
            Target::Cartesian(pose) => Command::Cartesian { pose, gripper },
        }
    }

    fn feedback_if_due(&mut self, now_us: u64) -> Option<StateFeedback> {
        if !self.session_open {
            return None;
        }
        let period = u64::from(self.config.effective_feedback_period_us());
        let due = *self.next_feedback_us.get_or_insert(now_us);
        if now_us < due {
            return None;
        }
        // Next due one period after this one's due time; after a stall of more than a
        // period, restart the schedule from now rather than send a burst.
        let next = due + period;
        self.next_feedback_us = Some(if next <= now_us {
            now_us + period
        } else {
            next
        });
        self.feedback_seq = self.feedback_seq.wrapping_add(1);
        let mut flags = self.state_flags.union(self.sticky_flags);
        if self.host_limits {
            flags = flags.union(StatusFlags::HOST_LIMITS);
        }
        self.sticky_flags = StatusFlags::EMPTY;
        let (joints, gripper) = match &self.measured {
            Some(m) => (m.joints.clone(), m.gripper),
            None => (heapless::Vec::new(), 0.0),
        };
        Some(StateFeedback {
            seq: self.feedback_seq,
            controller_time_us: now_us,
            mode: self.mode,
            flags,
            fault: self.fault,
            last_setpoint_seq: self.last_setpoint_seq,
            last_heartbeat: self.last_heartbeat,
            gripper,
            joints,
        })
    }
}

impl Motion {
    fn trajectory_space(&self) -> Space {
        self.commanded.space()
    }
}

fn nak(of: u8, seq: u32, reason: NakReason) -> ControllerMessage {
    ControllerMessage::Nak(Nak { of, seq, reason })
}
