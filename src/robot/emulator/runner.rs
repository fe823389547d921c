//! The emulator thread: read (until the next tick is due), deliver, tick, send.

use std::{
    collections::VecDeque,
    sync::{Arc, Mutex, MutexGuard, PoisonError},
    time::{Duration, Instant},
};

use crossbeam_channel::Receiver;
use firmware_bridge::{
    controller_to_host::{ControllerMessage, Mode},
    encode_frame,
    host_to_controller::HostMessage,
    Command, Controller, ControllerConfig, DecodeError, Decoder, JointState, Measured, Target,
};

use super::{
    faults::Injector,
    line::Line,
    report::{check_command, EmulatorEvent, EmulatorReport},
    Control, EmulatorConfig, EmulatorError, FeedbackFault,
};
use crate::{
    robot_model::kinematics::JOINTS,
    sim::{hand, SimArm},
};

type Frame = Vec<u8>;

pub(super) struct Runner {
    period: Duration,
    controller_config: ControllerConfig,
    controller: Controller,
    line: Line,
    sim: SimArm,
    decoder: Decoder<HostMessage>,
    faults_in: Injector,
    faults_out: Injector,
    report: Arc<Mutex<EmulatorReport>>,
    control: Receiver<Control>,
    start: Instant,
    /// Origin of the controller's clock (moves on reboot).
    boot: Instant,
    inbox: VecDeque<(Instant, Result<HostMessage, DecodeError>)>,
    outbox: VecDeque<(Instant, Frame)>,
    unplugged_until: Option<Instant>,
    rebooting_until: Option<Instant>,
    last_tick_us: Option<u64>,
    /// Joints at the previous tick, for the measured velocities.
    previous_q: [f64; JOINTS],
    mode: Mode,
    /// Damage done to outgoing state feedback (tests of the host).
    feedback_fault: FeedbackFault,
}

fn lock(m: &Mutex<EmulatorReport>) -> MutexGuard<'_, EmulatorReport> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Runner {
    pub(super) fn new(
        config: EmulatorConfig,
        controller_config: ControllerConfig,
        line: Line,
        report: Arc<Mutex<EmulatorReport>>,
        control: Receiver<Control>,
    ) -> Result<Self, EmulatorError> {
        let controller =
            Controller::new(controller_config.clone()).map_err(EmulatorError::Controller)?;
        if controller_config.joint_count as usize != JOINTS {
            return Err(EmulatorError::Config(format!(
                "the simulated arm has {JOINTS} joints; the hard limits list {}",
                controller_config.joint_count
            )));
        }
        let mut sim_config = config.sim.clone();
        sim_config.rate_hz = config.tick_hz;
        let mut sim = SimArm::new(sim_config).map_err(EmulatorError::Sim)?;
        sim.reset(config.seed);
        let previous_q = sim.joints();
        let now = Instant::now();
        Ok(Self {
            period: Duration::from_secs_f64(1.0 / config.tick_hz),
            controller_config,
            controller,
            line,
            sim,
            decoder: Decoder::new(),
            faults_in: Injector::new(config.faults, config.seed ^ 0x1_5eed),
            faults_out: Injector::new(config.faults, config.seed ^ 0x2_5eed),
            report,
            control,
            start: now,
            boot: now,
            inbox: VecDeque::new(),
            outbox: VecDeque::new(),
            unplugged_until: None,
            rebooting_until: None,
            last_tick_us: None,
            previous_q,
            mode: Mode::AwaitingHello,
            feedback_fault: FeedbackFault::None,
        })
    }

    fn event(&self, e: EmulatorEvent) {
        lock(&self.report).events.push((self.start.elapsed(), e));
    }

    fn now_us(&self) -> u64 {
        u64::try_from(self.boot.elapsed().as_micros()).unwrap_or(u64::MAX)
    }

    pub(super) fn run(mut self) {
        let mut next_tick = Instant::now();
        let mut buf = [0u8; 1024];
        loop {
            while let Ok(c) = self.control.try_recv() {
                match c {
                    Control::Stop => return,
                    Control::Unplug(d) => {
                        self.line.unplug();
                        self.inbox.clear();
                        self.outbox.clear();
                        self.decoder.reset();
                        self.unplugged_until = Some(Instant::now() + d);
                        self.event(EmulatorEvent::Unplugged);
                    }
                    Control::Reboot(d) => {
                        if let Ok(c) = Controller::new(self.controller_config.clone()) {
                            self.controller = c;
                        }
                        self.inbox.clear();
                        self.outbox.clear();
                        self.decoder.reset();
                        self.last_tick_us = None;
                        self.rebooting_until = Some(Instant::now() + d);
                        self.event(EmulatorEvent::RebootStarted);
                        // Powered off: no motion from now (the new machine awaits a hello).
                        self.note_mode();
                    }
                    Control::Faults(f) => {
                        self.faults_in.faults = f;
                        self.faults_out.faults = f;
                    }
                    Control::RaiseFault(code, detail) => {
                        let now_us = self.now_us();
                        self.controller.raise_fault(now_us, code, detail);
                    }
                    Control::Feedback(f) => self.feedback_fault = f,
                }
            }
            let now = Instant::now();
            if self.unplugged_until.is_some_and(|t| now >= t) && self.line.plug().is_ok() {
                self.unplugged_until = None;
                self.event(EmulatorEvent::Replugged);
            }
            if self.rebooting_until.is_some_and(|t| now >= t) {
                self.rebooting_until = None;
                // A fresh controller clock, as after a power cycle.
                self.boot = now;
                self.event(EmulatorEvent::Booted);
            }

            let wait = next_tick.saturating_duration_since(now);
            let n = self.line.read(&mut buf, wait);
            if n > 0 && self.rebooting_until.is_none() {
                self.receive_bytes(&mut buf[..n]);
            }
            self.deliver_due();
            let now = Instant::now();
            if now >= next_tick {
                if self.rebooting_until.is_none() {
                    self.tick();
                }
                next_tick += self.period;
                // Fell far behind (a stalled machine): skip the missed ticks rather than race.
                if next_tick + self.period * 10 < now {
                    next_tick = now + self.period;
                }
            }
            self.flush_due();
        }
    }

    fn receive_bytes(&mut self, bytes: &mut [u8]) {
        self.faults_in.corrupt(bytes);
        let results: Vec<Result<HostMessage, DecodeError>> = self.decoder.feed(bytes).collect();
        let now = Instant::now();
        for r in results {
            if self.faults_in.drop_frame() {
                continue;
            }
            let due = now + self.faults_in.delay();
            self.inbox.push_back((due, r));
        }
        lock(&self.report).injected_in = self.faults_in.done;
    }

    fn deliver_due(&mut self) {
        let now = Instant::now();
        while self.inbox.front().is_some_and(|(due, _)| *due <= now) {
            let Some((_, frame)) = self.inbox.pop_front() else {
                break;
            };
            {
                let mut r = lock(&self.report);
                match &frame {
                    Ok(HostMessage::Setpoint(sp)) => {
                        r.frames_received += 1;
                        r.setpoints_received += 1;
                        if let Target::Joint(q) = &sp.target {
                            let limits = self.controller.limits();
                            let out = q
                                .iter()
                                .zip(limits.joints.iter())
                                .any(|(&v, l)| v < l.min || v > l.max);
                            r.setpoints_outside_limits += u64::from(out);
                        }
                    }
                    Ok(HostMessage::Hello(_)) => {
                        r.frames_received += 1;
                        r.sessions += 1;
                        r.events.push((self.start.elapsed(), EmulatorEvent::Hello));
                    }
                    Ok(_) => r.frames_received += 1,
                    Err(_) => r.frames_rejected += 1,
                }
            }
            let now_us = self.now_us();
            if let Some(reply) = self.controller.receive(now_us, frame) {
                self.send(&reply);
            }
            self.note_mode();
        }
    }

    fn tick(&mut self) {
        let now_us = self.now_us();
        let dt = self
            .last_tick_us
            .map_or(0.0, |t| now_us.saturating_sub(t) as f64 * 1e-6);
        self.last_tick_us = Some(now_us);
        let q = self.sim.joints();
        let velocity = |i: usize| {
            if dt > 0.0 {
                ((q[i] - self.previous_q[i]) / dt) as f32
            } else {
                0.0
            }
        };
        let measured = Measured {
            joints: (0..JOINTS)
                .map(|i| JointState {
                    position: q[i] as f32,
                    velocity: velocity(i),
                })
                .collect(),
            gripper: self.sim.gripper_width() as f32,
            pose: None,
        };
        let out = self.controller.tick(now_us, &measured);
        self.previous_q = q;
        let before = q;
        if let Command::Joint { positions, gripper } = &out.command {
            let previous: [f32; JOINTS] = std::array::from_fn(|i| before[i] as f32);
            let verdict = check_command(
                self.controller.limits(),
                positions,
                *gripper,
                &previous,
                self.sim.gripper_width() as f32,
                dt as f32,
            );
            self.apply(positions, *gripper);
            let mut r = lock(&self.report);
            r.commands_applied += 1;
            if let Some(v) = verdict {
                r.violation(v);
            }
        }
        self.note_mode();
        let after = self.sim.joints();
        {
            let mut r = lock(&self.report);
            r.ticks += 1;
            if self.mode != Mode::Tracking {
                let step = before
                    .iter()
                    .zip(after.iter())
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                r.max_step_while_not_tracking = r.max_step_while_not_tracking.max(step);
            }
        }
        for msg in out.messages() {
            self.send(&msg);
        }
    }

    /// Puts the simulated arm where the controller commanded.
    fn apply(&mut self, positions: &[f32], gripper: f32) {
        let q: [f64; JOINTS] = std::array::from_fn(|i| f64::from(positions[i]));
        if let Err(e) = self.sim.set_joints(q) {
            lock(&self.report).violation(format!("the arm refused the command: {e}"));
            return;
        }
        let width = f64::from(gripper).clamp(0.0, hand::MAX_WIDTH);
        if width != self.sim.gripper_width() {
            // The sim's fingers move only through an action (an IK step per tick); the
            // controller already rate-limits the opening, so set it as the joints are set.
            let mut s = self.sim.snapshot();
            s.width = width;
            let _ = self.sim.restore(&s);
        }
    }

    fn note_mode(&mut self) {
        let mode = self.controller.mode();
        if mode != self.mode {
            self.mode = mode;
            lock(&self.report).modes.push((self.start.elapsed(), mode));
        }
    }

    fn send(&mut self, msg: &ControllerMessage) {
        if !self.line.is_plugged() {
            return;
        }
        let damaged;
        let msg = match (msg, self.feedback_fault) {
            (ControllerMessage::State(fb), f) if f != FeedbackFault::None => {
                let mut fb = fb.clone();
                match f {
                    FeedbackFault::NonFinite => {
                        if let Some(j) = fb.joints.first_mut() {
                            j.position = f32::NAN;
                        }
                    }
                    FeedbackFault::MissingJoint => {
                        fb.joints.pop();
                    }
                    FeedbackFault::None => {}
                }
                damaged = ControllerMessage::State(fb);
                &damaged
            }
            _ => msg,
        };
        if self.faults_out.drop_frame() {
            lock(&self.report).injected_out = self.faults_out.done;
            return;
        }
        let mut frame: Frame = encode_frame(msg).to_vec();
        self.faults_out.corrupt(&mut frame);
        let due = Instant::now() + self.faults_out.delay();
        self.outbox.push_back((due, frame));
        lock(&self.report).injected_out = self.faults_out.done;
    }

    fn flush_due(&mut self) {
        let now = Instant::now();
        while self.outbox.front().is_some_and(|(due, _)| *due <= now) {
            let Some((_, frame)) = self.outbox.pop_front() else {
                break;
            };
            let ok = self.line.write(&frame);
            let mut r = lock(&self.report);
            if ok {
                r.frames_sent += 1;
            } else {
                r.frames_unsent += 1;
            }
        }
    }
}
