//! A deterministic test rig for the controller state machine: a simulated clock and a
//! simulated arm whose measured position follows the command exactly.
#![allow(dead_code)]

use firmware_bridge::controller::ControllerConfig;
use firmware_bridge::controller_to_host::{
    Capabilities, ControllerMessage, Fault, Nak, NakReason, StateFeedback,
};
use firmware_bridge::host_to_controller::{Heartbeat, Hello, Setpoint};
use firmware_bridge::limits::{AxisLimit, Watchdog, Workspace};
use firmware_bridge::{
    Command, Controller, HostMessage, JointState, JointVector, Limits, Measured, Pose, Target,
    TickOutput,
};

pub const TICK_US: u64 = 1_000;
pub const HOLD_AFTER_US: u32 = 50_000;
pub const FAULT_AFTER_US: u32 = 200_000;

pub fn hard_limits() -> Limits {
    let joint = AxisLimit {
        min: -2.0,
        max: 2.0,
        max_velocity: 1.0,
    };
    Limits {
        joints: [joint; 2].into_iter().collect(),
        gripper: AxisLimit {
            min: 0.0,
            max: 0.1,
            max_velocity: 0.2,
        },
        workspace: Workspace {
            min: [-0.5, -0.5, 0.0],
            max: [0.5, 0.5, 1.0],
        },
        max_linear_speed: 0.5,
        max_angular_speed: 1.0,
        watchdog: Watchdog {
            hold_after_us: HOLD_AFTER_US,
            fault_after_us: FAULT_AFTER_US,
        },
    }
}

pub fn config(capabilities: Capabilities) -> ControllerConfig {
    ControllerConfig {
        joint_count: 2,
        capabilities,
        tick_period_us: TICK_US as u32,
        feedback_period_us: 10_000,
        hard_limits: hard_limits(),
    }
}

pub fn q(values: &[f32]) -> JointVector {
    JointVector::from_slice(values).unwrap()
}

pub fn joint_setpoint(seq: u32, target_time_us: u64, values: &[f32]) -> HostMessage {
    HostMessage::Setpoint(Setpoint {
        seq,
        target_time_us,
        target: Target::Joint(q(values)),
        gripper: 0.05,
    })
}

pub fn cartesian_setpoint(seq: u32, target_time_us: u64, pose: Pose) -> HostMessage {
    HostMessage::Setpoint(Setpoint {
        seq,
        target_time_us,
        target: Target::Cartesian(pose),
        gripper: 0.05,
    })
}

pub fn heartbeat(counter: u32) -> HostMessage {
    HostMessage::Heartbeat(Heartbeat { counter })
}

pub fn nak_reason(reply: Option<ControllerMessage>) -> Option<NakReason> {
    match reply {
        Some(ControllerMessage::Nak(Nak { reason, .. })) => Some(reason),
        _ => None,
    }
}

/// Controller plus simulated clock and arm.
pub struct Rig {
    pub c: Controller,
    pub now: u64,
    /// Measured joint positions; follow the joint command each tick.
    pub joints: [f32; 2],
    pub gripper: f32,
    /// Measured tool pose (only with the Cartesian capability); follows the command.
    pub pose: Option<Pose>,
    pub last: Option<TickOutput>,
    /// Every feedback and fault the controller emitted, in order.
    pub feedback: Vec<StateFeedback>,
    pub faults: Vec<Fault>,
}

impl Rig {
    pub fn new(capabilities: Capabilities) -> Self {
        let cartesian = capabilities.contains(Capabilities::CARTESIAN_SETPOINTS);
        let mut rig = Self {
            c: Controller::new(config(capabilities)).unwrap(),
            now: 0,
            joints: [0.1, -0.2],
            gripper: 0.02,
            pose: cartesian.then_some(Pose {
                position: [0.1, 0.0, 0.5],
                orientation: [1.0, 0.0, 0.0, 0.0],
            }),
            last: None,
            feedback: Vec::new(),
            faults: Vec::new(),
        };
        rig.tick(); // the firmware ticks from boot: the controller has a measurement
        rig
    }

    /// Joint-only controller, session open and enabled.
    pub fn enabled() -> Self {
        let mut rig = Self::new(Capabilities::JOINT_SETPOINTS);
        rig.hello();
        assert!(matches!(
            rig.send(&HostMessage::Enable),
            Some(ControllerMessage::Ack(_))
        ));
        rig
    }

    pub fn measured(&self) -> Measured {
        Measured {
            joints: self
                .joints
                .iter()
                .map(|&position| JointState {
                    position,
                    velocity: 0.0,
                })
                .collect(),
            gripper: self.gripper,
            pose: self.pose,
        }
    }

    pub fn hello(&mut self) -> Option<ControllerMessage> {
        self.send(&HostMessage::Hello(Hello { session: 99 }))
    }

    pub fn send(&mut self, msg: &HostMessage) -> Option<ControllerMessage> {
        self.c.handle(self.now, msg)
    }

    /// Advance the clock by one tick period and tick.
    pub fn tick(&mut self) -> &TickOutput {
        let m = self.measured();
        let out = self.c.tick(self.now, &m);
        match &out.command {
            Command::Joint { positions, gripper } => {
                self.joints = [positions[0], positions[1]];
                self.gripper = *gripper;
            }
            Command::Cartesian { pose, gripper } => {
                self.pose = Some(*pose);
                self.gripper = *gripper;
            }
            Command::Stop => {}
        }
        self.feedback.extend(out.feedback.clone());
        self.faults.extend(out.fault);
        self.last = Some(out);
        self.now += TICK_US;
        self.last.as_ref().unwrap()
    }

    /// Tick until the clock reaches `t` (exclusive), returning the last output.
    pub fn run_until(&mut self, t: u64) -> &TickOutput {
        while self.now < t {
            self.tick();
        }
        self.last.as_ref().unwrap()
    }

    /// Like [`Self::run_until`], with a heartbeat every 20 ms to keep the watchdog fed.
    pub fn run_fed_until(&mut self, t: u64) -> &TickOutput {
        let mut counter = 0;
        while self.now < t {
            if self.now.is_multiple_of(20_000) {
                counter += 1;
                self.send(&heartbeat(counter));
            }
            self.tick();
        }
        self.last.as_ref().unwrap()
    }

    /// The joint command of the last tick.
    pub fn command_q(&self) -> [f32; 2] {
        match &self.last.as_ref().unwrap().command {
            Command::Joint { positions, .. } => [positions[0], positions[1]],
            other => panic!("expected a joint command, got {other:?}"),
        }
    }

    pub fn last_feedback(&self) -> &StateFeedback {
        self.feedback.last().expect("no feedback yet")
    }
}

pub fn close(a: f32, b: f32) -> bool {
    (a - b).abs() < 1e-4
}
