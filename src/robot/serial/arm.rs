//! [`SerialArm`]: the pipeline's [`Arm`] on a serial controller, and [`TwinCameras`], the
//! simulator rendered at the measured joints.

use std::{
    sync::Arc,
    time::{Duration, Instant},
};

use crossbeam_queue::ArrayQueue;
use firmware_bridge::{
    host_to_controller::{HostMessage, Setpoint},
    limits::{AxisLimit, Watchdog, Workspace},
    JointVector, Limits, Target,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::{
    config::SerialConfig,
    link::{LinkMonitor, LinkRecorder, LinkStatus, SerialLink},
    SerialError,
};
use crate::{
    pipeline::SafetyConfig,
    robot::{Arm, ArmState, Command, RobotError},
    robot_model::kinematics::{self as kin, JOINTS},
    sim::{hand, SimArm, SimConfig, SimSnapshot, ACTION_DIM},
};

/// The arm behind a serial controller, driven in joint space.
///
/// Each action (an end-effector delta, as the simulator takes it) becomes a joint setpoint:
/// the TCP pose of the previous target (or, after any break — a hold, a refused setpoint, a
/// new session, a gap, the arm lagging far behind — of the last measured joints) moved by the
/// delta, reached by the same damped-least-squares IK step the simulator uses, due one control
/// period (plus a lead) after the controller's present time. [`Command::Hold`] sends Hold. The state is computed from the
/// measured joints with the simulator's own forward kinematics and layout, so a policy sees the
/// same 8 numbers it would see in simulation.
pub struct SerialArm {
    link: SerialLink,
    /// The simulator as a kinematic model: holds the measured joints, computes the state, and
    /// supplies snapshots for [`TwinCameras`].
    twin: SimArm,
    snapshots: Arc<ArrayQueue<SimSnapshot>>,
    state: ArmState,
    q: [f64; JOINTS],
    period: Duration,
    lead: Duration,
    max_lead: Duration,
    /// The newest seq when the lead last changed: late naks up to it were already answered.
    lead_seq: u32,
    seq: u32,
    /// The chain of setpoints the next one builds on, if it is still good.
    chain: Option<Chain>,
    /// Session and target time of the last setpoint: times must increase within a session.
    last_target: (u32, u64),
}

/// Consecutive setpoints, each the previous target moved by one action. Integrating on the
/// commanded target (not the measured joints, which lag by the line's latency and the
/// interpolation) makes every action count in full, as in the simulator.
#[derive(Debug, Clone, Copy)]
struct Chain {
    /// The first seq of the chain (built on measured joints).
    first_seq: u32,
    session: u32,
    /// The last target sent.
    q: [f64; JOINTS],
    sent_at: Instant,
}

/// The commanded target may run this far (rad, any joint) ahead of the measured joints before
/// the chain is restarted from them: more means the controller is clamping or rate limiting.
const MAX_DIVERGENCE: f64 = 0.25;

/// The limits this host asks the controller to enforce on top of its hard limits: the arm
/// model's joint ranges and speeds (what the IK assumes), the hand's opening range and speed,
/// the `[safety]` workspace box, and `[safety]` max_step_translation / max_step_rotation as
/// speeds at the control rate. Watchdog times are left to the firmware (the intersection
/// with the hard limits keeps its). The link sends these intersected with the hard limits
/// the controller reports, at every handshake.
pub fn host_limits(safety: &SafetyConfig, rate_hz: f64) -> Limits {
    let rate = rate_hz.max(1e-3) as f32;
    Limits {
        joints: crate::robot_model::joint_limits(0.0).collect(),
        gripper: AxisLimit {
            min: 0.0,
            max: hand::MAX_WIDTH as f32,
            max_velocity: hand::WIDTH_SPEED as f32,
        },
        workspace: Workspace {
            min: safety.workspace_min,
            max: safety.workspace_max,
        },
        max_linear_speed: safety.max_step_translation * rate,
        max_angular_speed: safety.max_step_rotation * rate,
        watchdog: Watchdog {
            hold_after_us: u32::MAX - 1,
            fault_after_us: u32::MAX,
        },
    }
}

/// Opens the arm (see [`SerialArm::open`]) and its camera stand-in.
pub fn serial_pair(
    config: SerialConfig,
    twin: SimConfig,
    seed: u64,
    recorder: Option<LinkRecorder>,
) -> Result<(SerialArm, TwinCameras), SerialError> {
    let arm = SerialArm::open(config, twin, seed, recorder)?;
    let cameras = arm.cameras();
    Ok((arm, cameras))
}

impl SerialArm {
    /// Opens the link (the first handshake included) to a 7-joint controller. `twin` is the
    /// simulator setup (views, image size, control rate, state frame) whose kinematics and
    /// renderer stand in for the real arm's; its `rate_hz` is the control rate.
    pub fn open(
        mut config: SerialConfig,
        twin: SimConfig,
        seed: u64,
        recorder: Option<LinkRecorder>,
    ) -> Result<Self, SerialError> {
        config.expected_joints = Some(JOINTS as u8);
        let period = Duration::from_secs_f64(1.0 / twin.rate_hz.max(1e-3));
        let mut sim = SimArm::new(twin).map_err(SerialError::Sim)?;
        sim.reset(seed);
        let (lead, max_lead) = (config.lead, config.max_lead);
        let link = SerialLink::open(config, recorder)?;
        let mut arm = Self {
            link,
            state: crate::robot::sim::arm_state(&sim),
            q: sim.joints(),
            twin: sim,
            snapshots: Arc::new(ArrayQueue::new(1)),
            period,
            lead,
            max_lead,
            lead_seq: 0,
            seq: 0,
            chain: None,
            last_target: (0, 0),
        };
        arm.refresh();
        Ok(arm)
    }

    /// A camera stand-in that renders this arm's twin at the measured joints.
    pub fn cameras(&self) -> TwinCameras {
        TwinCameras::new(self.twin.clone(), self.snapshots.clone(), true)
    }

    /// The link (status, counters, the controller's hello).
    pub fn link(&self) -> &SerialLink {
        &self.link
    }

    /// A handle on the link's status and counters that outlives moving the arm into the
    /// pipeline.
    pub fn monitor(&self) -> LinkMonitor {
        self.link.monitor()
    }

    /// The measured joints last taken from feedback (rad).
    pub fn joints(&self) -> [f64; JOINTS] {
        self.q
    }

    /// The lead setpoints are sent with now (it grows after `Late` naks).
    pub fn lead(&self) -> Duration {
        self.lead
    }

    /// Takes the newest feedback of the current session into the twin and the state.
    /// Returns the controller's present time when there is such feedback.
    fn refresh(&mut self) -> Option<u64> {
        let session = self.link.session();
        let clock = self.link.controller_now_us();
        let fb = self.link.latest().filter(|f| f.session == session)?;
        let now_us = clock.unwrap_or_else(|| fb.controller_now_us());
        let joints = &fb.state.joints;
        let finite = joints.iter().all(|j| j.position.is_finite()) && fb.state.gripper.is_finite();
        if joints.len() != JOINTS || !finite {
            // The handshake checked the joint count; a bad message is the controller's fault.
            return None;
        }
        let q: [f64; JOINTS] = std::array::from_fn(|i| f64::from(joints[i].position));
        let width = f64::from(fb.state.gripper);
        if q != self.q || width != self.twin.gripper_width() {
            self.q = q;
            let mut s = self.twin.snapshot();
            s.q = q;
            s.width = width;
            // Same sim, same object count: cannot fail.
            let _ = self.twin.restore(&s);
            self.state = crate::robot::sim::arm_state(&self.twin);
            self.snapshots.force_push(self.twin.snapshot());
        }
        Some(now_us)
    }

    /// Where the next action starts from: the chain's last target while the chain holds
    /// (same session, no refused setpoint in it, no gap in the commands, not too far ahead of
    /// the measured joints), else the measured joints.
    fn base(&self) -> Option<Chain> {
        let c = self.chain?;
        let diverged =
            c.q.iter()
                .zip(&self.q)
                .any(|(a, b)| (a - b).abs() > MAX_DIVERGENCE);
        let fresh = c.sent_at.elapsed() < self.period * 3;
        let ok = c.session == self.link.session()
            && self.link.refused_seq() < c.first_seq
            && fresh
            && !diverged;
        ok.then_some(c)
    }

    /// The joint target for one action from `from`, as the simulator would step: TCP moved by
    /// the delta (rotation applied in the base frame), one IK tick of a control period, within
    /// the joint limits.
    fn joint_target(&self, from: &[f64; JOINTS], a: &[f32]) -> [f64; JOINTS] {
        let d: [f64; ACTION_DIM] = std::array::from_fn(|i| f64::from(a[i]));
        let before = kin::tcp_pose(from);
        let target = Isometry3::from_parts(
            Translation3::from(before.translation.vector + Vector3::new(d[0], d[1], d[2])),
            UnitQuaternion::from_scaled_axis(Vector3::new(d[3], d[4], d[5])) * before.rotation,
        );
        kin::ik_tick(from, &target, self.period.as_secs_f64()).q
    }

    /// Grows the lead once per round trip while the controller says setpoints come late.
    fn adapt_lead(&mut self) {
        if self.link.late_seq() > self.lead_seq {
            // Setpoints already sent with the old lead will be late too: count them once.
            self.lead_seq = self.seq;
            self.lead = (self.lead + self.period / 2).min(self.max_lead);
            tracing::debug!(
                "setpoints arrive late; lead now {} ms",
                self.lead.as_millis()
            );
        }
    }
}

impl Arm for SerialArm {
    fn apply(&mut self, command: &Command) -> Result<(), RobotError> {
        match self.link.status() {
            LinkStatus::Up => {}
            LinkStatus::Failed | LinkStatus::Closed => {
                let why = self
                    .link
                    .failure()
                    .unwrap_or_else(|| "the serial link is closed".into());
                return Err(RobotError(why));
            }
            LinkStatus::Connecting | LinkStatus::Lost => {
                // Nothing reaches the controller, whose watchdog holds the arm.
                self.link.count_dropped_command();
                return Ok(());
            }
        }
        let Some(now_us) = self.refresh() else {
            self.link.count_dropped_command();
            return Ok(());
        };
        self.adapt_lead();
        let base = self.base();
        self.chain = None;
        let msg = match command {
            Command::Hold => HostMessage::Hold,
            Command::Action { values, len } => {
                let a = values.get(..*len).unwrap_or(values);
                if a.len() < ACTION_DIM {
                    return Err(RobotError(format!(
                        "the serial arm takes {ACTION_DIM} action values (delta xyz, delta axis-angle, gripper), got {}",
                        a.len()
                    )));
                }
                if a.iter().any(|v| !v.is_finite()) {
                    HostMessage::Hold
                } else {
                    let from = base.map_or(self.q, |c| c.q);
                    let q = self.joint_target(&from, a);
                    let Some(seq) = self.seq.checked_add(1) else {
                        return Err(RobotError(
                            "setpoint sequence numbers are used up; restart the run".into(),
                        ));
                    };
                    self.seq = seq;
                    self.chain = Some(Chain {
                        first_seq: base.map_or(seq, |c| c.first_seq),
                        session: self.link.session(),
                        q,
                        sent_at: Instant::now(),
                    });
                    let ahead = (self.period + self.lead).as_micros() as u64;
                    let session = self.link.session();
                    let mut target_time_us = now_us.saturating_add(ahead);
                    if self.last_target.0 == session {
                        // A jittery estimate must not reorder setpoints (TimeNotIncreasing).
                        target_time_us = target_time_us.max(self.last_target.1.saturating_add(1));
                    }
                    self.last_target = (session, target_time_us);
                    HostMessage::Setpoint(Setpoint {
                        seq,
                        target_time_us,
                        target: Target::Joint(q.iter().map(|&v| v as f32).collect::<JointVector>()),
                        gripper: hand::width_target(f64::from(a[6])) as f32,
                    })
                }
            }
        };
        // A failed write is the link's business: it is counted, and supervision notices a
        // device that stays broken.
        let _ = self.link.send(&msg);
        Ok(())
    }

    fn state(&self) -> ArmState {
        ArmState {
            delivering: self.link.status() == LinkStatus::Up,
            ..self.state
        }
    }
}

/// Camera stand-in for a serial robot: the simulator's scene rendered with the arm at the
/// measured joints. Objects are the simulator's, not the real ones; configure real cameras
/// (`[cameras.<view>]`) for a real robot.
pub type TwinCameras = crate::camera::sim::SimCameras;
