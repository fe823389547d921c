//! The emulator thread: read (until the next tick is due), deliver, tick, send.
//!
//! **The controller clock.** Ticks lie on a fixed grid: tick `k` after a boot is at
//! controller time `k · tick_period_us`, and the controller is handed exactly that time,
//! however late the thread gets round to running it — so everything the state machine
//! derives from tick times (feedback every `feedback_period_us`, the rate limit's step
//! `max_velocity · dt`, the watchdog) is exact on a loaded machine. A tick that comes late
//! runs late with its own time, the ones behind it back to back (the line is read between
//! them), as long as the thread is at most [`CATCH_UP`] behind; further behind (a stalled
//! machine), the missed ticks are skipped and counted
//! ([`EmulatorReport::ticks_skipped`](super::EmulatorReport::ticks_skipped)) and the grid
//! resumes at the tick due now. Between ticks, a received message is handled at the wall
//! clock's time since boot, kept within `[previous tick, next tick]`, so the clock the
//! controller sees never runs backwards.
//!
//! **Measured velocities** are the motion the arm made at the previous tick (the command
//! applied there, minus where it was) over that tick's `dt` on the controller clock — the
//! `dt` the controller's rate limit allowed the step for — so they stay within the limits in
//! force, and each is checked against them
//! ([`EmulatorReport::max_velocity_ratio`](super::EmulatorReport::max_velocity_ratio)).
//!
//! **Replies** are paced to the line as [`pacing`](super::pacing) describes.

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
    pacing::ReplyBudget,
    report::{check_command, EmulatorEvent, EmulatorReport},
    Control, EmulatorConfig, EmulatorError, FeedbackFault,
};
use crate::{
    robot_model::kinematics::JOINTS,
    sim::{hand, SimArm},
};

/// How far behind its tick grid the emulator may fall and still run every tick (late, with
/// its own time); further behind, the missed ticks are skipped. Far above the scheduling
/// delays of even a heavily loaded machine (a few ms, a few hundred at worst), so that only
/// a stopped process skips: a skip makes the controller see a silence the host did not
/// cause (its messages wait unread on the line), while catching up loses nothing.
pub(crate) const CATCH_UP: Duration = Duration::from_secs(1);

type Frame = Vec<u8>;

/// What a queued frame is, for the counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Feedback,
    Nak,
    Other,
}

pub(super) struct Runner {
    /// Tick period on the controller clock (µs), as the hello reports it.
    tick_us: u64,
    /// How far behind the grid ticks still all run.
    catch_up: Duration,
    controller_config: ControllerConfig,
    controller: Controller,
    line: Line,
    sim: SimArm,
    decoder: Decoder<HostMessage>,
    faults_in: Injector,
    faults_out: Injector,
    budget: ReplyBudget,
    report: Arc<Mutex<EmulatorReport>>,
    control: Receiver<Control>,
    start: Instant,
    /// Origin of the controller's clock (moves on reboot).
    boot: Instant,
    inbox: VecDeque<(Instant, Result<HostMessage, DecodeError>)>,
    outbox: VecDeque<(Instant, Frame, Kind)>,
    unplugged_until: Option<Instant>,
    rebooting_until: Option<Instant>,
    /// Controller time of the next tick on the grid (µs since boot).
    next_tick_us: u64,
    /// Controller time of the previous tick.
    last_tick_us: Option<u64>,
    /// The latest time handed to the controller (its clock never runs backwards).
    clock_us: u64,
    /// Bytes read from the line, published with the frames in them handled.
    bytes_received: u64,
    /// Measured joint velocities for the next tick: the previous tick's motion over its dt.
    velocity: [f32; JOINTS],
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
        let tick_us = u64::from(controller_config.tick_period_us.max(1));
        let baud = line.baud().unwrap_or(config.pty_baud);
        let now = Instant::now();
        Ok(Self {
            tick_us,
            catch_up: CATCH_UP.max(Duration::from_micros(tick_us)),
            controller_config,
            controller,
            line,
            sim,
            decoder: Decoder::new(),
            faults_in: Injector::new(config.faults, config.seed ^ 0x1_5eed),
            faults_out: Injector::new(config.faults, config.seed ^ 0x2_5eed),
            budget: ReplyBudget::new(baud),
            report,
            control,
            start: now,
            boot: now,
            inbox: VecDeque::new(),
            outbox: VecDeque::new(),
            unplugged_until: None,
            rebooting_until: None,
            next_tick_us: 0,
            last_tick_us: None,
            clock_us: 0,
            bytes_received: 0,
            velocity: [0.0; JOINTS],
            mode: Mode::AwaitingHello,
            feedback_fault: FeedbackFault::None,
        })
    }

    fn event(&self, e: EmulatorEvent) {
        lock(&self.report).events.push((self.start.elapsed(), e));
    }

    /// When the tick at controller time `t_us` is due.
    fn deadline(&self, t_us: u64) -> Instant {
        self.boot + Duration::from_micros(t_us)
    }

    /// The controller's clock for a message handled now: the wall clock since boot, within
    /// `[previous time handed out, next tick]`.
    fn clock_now_us(&mut self) -> u64 {
        let wall = u64::try_from(self.boot.elapsed().as_micros()).unwrap_or(u64::MAX);
        let t = wall.clamp(self.clock_us, self.next_tick_us.max(self.clock_us));
        self.clock_us = t;
        t
    }

    pub(super) fn run(mut self) {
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
                        let now_us = self.clock_now_us();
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
                self.boot_clock(now);
                self.event(EmulatorEvent::Booted);
            }

            let tick_period = Duration::from_micros(self.tick_us);
            let wait = match self.rebooting_until {
                // Down: no ticks; stay responsive to control requests.
                Some(up) => up.saturating_duration_since(now).min(tick_period),
                None => self
                    .deadline(self.next_tick_us)
                    .saturating_duration_since(now),
            };
            let n = self.line.read(&mut buf, wait);
            self.bytes_received += n as u64;
            if n > 0 && self.rebooting_until.is_none() {
                self.receive_bytes(&mut buf[..n]);
            }
            self.deliver_due();
            lock(&self.report).bytes_received = self.bytes_received;
            if self.rebooting_until.is_none() {
                self.tick_if_due();
            }
            self.flush_due();
        }
    }

    /// A fresh controller clock, as after a power cycle: tick 0 is due now.
    fn boot_clock(&mut self, now: Instant) {
        self.boot = now;
        self.next_tick_us = 0;
        self.last_tick_us = None;
        self.clock_us = 0;
        self.velocity = [0.0; JOINTS];
        self.budget.reset();
    }

    /// Runs the next tick on the grid if it is due (one per call: the line is read between
    /// ticks that are run back to back to catch up).
    fn tick_if_due(&mut self) {
        let now = Instant::now();
        let due = self.deadline(self.next_tick_us);
        if now < due {
            return;
        }
        if now - due > self.catch_up {
            // A stalled machine: skip to the latest tick due now, on the grid.
            let since_boot = u64::try_from((now - self.boot).as_micros()).unwrap_or(u64::MAX);
            let latest = since_boot / self.tick_us * self.tick_us;
            if latest > self.next_tick_us {
                lock(&self.report).ticks_skipped += (latest - self.next_tick_us) / self.tick_us;
                self.next_tick_us = latest;
            }
        }
        let t = self.next_tick_us;
        self.tick(t);
        self.next_tick_us = t + self.tick_us;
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
            let now_us = self.clock_now_us();
            if let Some(reply) = self.controller.receive(now_us, frame) {
                self.send(&reply);
            }
            self.note_mode();
        }
    }

    /// One control tick at controller time `now_us` (a point of the grid).
    fn tick(&mut self, now_us: u64) {
        let dt_us = self.last_tick_us.map_or(0, |t| now_us.saturating_sub(t));
        self.last_tick_us = Some(now_us);
        self.clock_us = self.clock_us.max(now_us);
        self.budget.refill(dt_us);
        let dt = dt_us as f64 * 1e-6;
        let q = self.sim.joints();
        let measured = Measured {
            joints: (0..JOINTS)
                .map(|i| JointState {
                    position: q[i] as f32,
                    velocity: self.velocity[i],
                })
                .collect(),
            gripper: self.sim.gripper_width() as f32,
            pose: None,
        };
        let out = self.controller.tick(now_us, &measured);
        let before = q;
        // No command, no motion: the next tick measures the arm at rest.
        self.velocity = [0.0; JOINTS];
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
            let after = self.sim.joints();
            let speed = self.measure_velocity(&before, &after, dt);
            let mut r = lock(&self.report);
            r.commands_applied += 1;
            if let Some(v) = verdict {
                r.violation(v);
            }
            if let Err(v) = speed {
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

    /// Sets the velocities the next tick measures: this tick's motion, `before` to `after`,
    /// over its `dt` (s), which is what the controller limited the step for. Checks them
    /// against the limits in force; the largest ratio goes into the report.
    fn measure_velocity(
        &mut self,
        before: &[f64; JOINTS],
        after: &[f64; JOINTS],
        dt: f64,
    ) -> Result<(), String> {
        let limits = self.controller.limits();
        let mut worst = 0.0f64;
        let mut problem = None;
        for i in 0..JOINTS {
            let step = after[i] - before[i];
            let v = if step == 0.0 {
                0.0
            } else if dt > 0.0 {
                step / dt
            } else {
                // A step without time (never from the controller, whose rate limit allows
                // none): report it as infinitely fast.
                f64::INFINITY.copysign(step)
            };
            self.velocity[i] = v as f32;
            let Some(l) = limits.joints.get(i) else {
                continue;
            };
            let max = f64::from(l.max_velocity);
            if max > 0.0 {
                worst = worst.max(v.abs() / max);
            }
            // The controller steps in f32: allow two units in the last place of the
            // positions, over dt.
            let ulp = 2.0 * f64::from(f32::EPSILON) * before[i].abs().max(after[i].abs()).max(1.0);
            let slack = if dt > 0.0 { ulp / dt } else { 0.0 };
            if v.abs() > max + slack && problem.is_none() {
                problem = Some(format!(
                    "joint {i} measured at {v} rad/s, above its limit {max} rad/s"
                ));
            }
        }
        let mut r = lock(&self.report);
        r.max_velocity_ratio = r.max_velocity_ratio.max(worst);
        problem.map_or(Ok(()), Err)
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

    /// Queues one message for the line: Naks only within the reply budget (else counted as
    /// suppressed), everything else always.
    fn send(&mut self, msg: &ControllerMessage) {
        if !self.line.is_plugged() {
            return;
        }
        if matches!(msg, ControllerMessage::Fault(_))
            && self.feedback_fault == FeedbackFault::FaultMessageLost
        {
            return;
        }
        let kind = match msg {
            ControllerMessage::State(_) => Kind::Feedback,
            ControllerMessage::Nak(_) => Kind::Nak,
            _ => Kind::Other,
        };
        let damaged;
        let msg = match (msg, self.feedback_fault) {
            (ControllerMessage::State(fb), f)
                if matches!(f, FeedbackFault::NonFinite | FeedbackFault::MissingJoint) =>
            {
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
                    FeedbackFault::None | FeedbackFault::FaultMessageLost => {}
                }
                damaged = ControllerMessage::State(fb);
                &damaged
            }
            _ => msg,
        };
        let mut frame: Frame = encode_frame(msg).to_vec();
        if !self.budget.admit(frame.len(), kind == Kind::Nak) {
            lock(&self.report).naks_suppressed += 1;
            return;
        }
        if self.faults_out.drop_frame() {
            lock(&self.report).injected_out = self.faults_out.done;
            return;
        }
        self.faults_out.corrupt(&mut frame);
        let due = Instant::now() + self.faults_out.delay();
        self.outbox.push_back((due, frame, kind));
        lock(&self.report).injected_out = self.faults_out.done;
    }

    fn flush_due(&mut self) {
        let now = Instant::now();
        while self.outbox.front().is_some_and(|(due, _, _)| *due <= now) {
            let Some((_, frame, kind)) = self.outbox.pop_front() else {
                break;
            };
            let ok = self.line.write(&frame);
            let mut r = lock(&self.report);
            if ok {
                r.frames_sent += 1;
                r.bytes_sent += frame.len() as u64;
                match kind {
                    Kind::Feedback => r.feedback_sent += 1,
                    Kind::Nak => r.naks_sent += 1,
                    Kind::Other => {}
                }
            } else {
                r.frames_unsent += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use firmware_bridge::{
        host_to_controller::{Hello, Setpoint},
        JointVector,
    };

    use super::*;
    use crate::robot::emulator::{controller_config, line::EmulatorPort, panda_hard_limits};

    /// A runner on a fresh pty, its controller in a session, and the feedback it queues.
    fn runner(config: EmulatorConfig) -> Runner {
        let line = Line::attach(EmulatorPort::Pty { link: None }).unwrap();
        let (_tx, rx) = crossbeam_channel::unbounded();
        let cc = controller_config(&config);
        let mut r = Runner::new(config, cc, line, Arc::default(), rx).unwrap();
        r.controller
            .handle(0, &HostMessage::Hello(Hello { session: 1 }));
        r
    }

    /// Pretends the thread was away for `d` since its next tick fell due: exactly the ticks
    /// of `d` are overdue now, however long the test took to get here (on a loaded machine
    /// that alone can pass the catch-up limit).
    fn stall(r: &mut Runner, d: Duration) {
        let boot = Instant::now() - Duration::from_micros(r.next_tick_us) - d;
        if boot < r.boot {
            let back = r.boot - boot;
            r.boot -= back;
            r.start -= back;
        } else {
            let ahead = boot - r.boot;
            r.boot += ahead;
            r.start += ahead;
        }
    }

    /// Runs every tick due now, one per call as the loop does; returns their times.
    fn run_due(r: &mut Runner) -> Vec<u64> {
        let mut times = Vec::new();
        loop {
            let before = r.last_tick_us;
            r.tick_if_due();
            if r.last_tick_us == before {
                return times;
            }
            times.extend(r.last_tick_us);
        }
    }

    fn feedback_times(r: &Runner) -> Vec<u64> {
        r.outbox
            .iter()
            .filter(|(_, _, k)| *k == Kind::Feedback)
            .filter_map(|(_, f, _)| {
                let end = f.iter().position(|&b| b == 0)?;
                match firmware_bridge::decode_frame::<ControllerMessage>(&f[..end]) {
                    Ok(ControllerMessage::State(fb)) => Some(fb.controller_time_us),
                    _ => None,
                }
            })
            .collect()
    }

    #[test]
    fn late_ticks_run_late_on_the_grid_and_only_a_stopped_process_skips() {
        let mut r = runner(EmulatorConfig::default());
        // 300 ms away: every tick since runs, back to back, each with its own time.
        stall(&mut r, Duration::from_millis(300));
        let times = run_due(&mut r);
        assert!(times.len() >= 300, "{}", times.len());
        assert!(times.iter().enumerate().all(|(k, &t)| t == k as u64 * 1000));
        let fb = feedback_times(&r);
        assert!(fb.len() >= 15, "{fb:?}");
        assert!(
            fb.windows(2).all(|w| w[1] - w[0] == 20_000),
            "feedback every 20 ms of controller time: {fb:?}"
        );
        assert_eq!(lock(&r.report).ticks_skipped, 0);
        // Stopped for longer than the catch-up: the missed ticks are skipped and counted,
        // and the grid resumes at the tick due now.
        let last = *times.last().unwrap();
        stall(&mut r, CATCH_UP + Duration::from_millis(500));
        let after = run_due(&mut r);
        let skipped = lock(&r.report).ticks_skipped;
        // The tick after the last one run was already on the schedule: 1.5 s, less one.
        assert!(skipped >= 1499, "{skipped}");
        assert_eq!(after[0], last + 1000 * (skipped + 1));
        assert!(after.windows(2).all(|w| w[1] - w[0] == 1000));
    }

    #[test]
    fn measured_speeds_are_each_ticks_motion_over_its_time_within_the_limits_in_force() {
        let mut r = runner(EmulatorConfig::default());
        let mut limits = panda_hard_limits();
        for j in limits.joints.iter_mut() {
            j.max_velocity = 0.5;
        }
        assert!(matches!(
            r.controller
                .handle(0, &HostMessage::ConfigureLimits(limits.clone())),
            Some(ControllerMessage::Ack(_))
        ));
        // Tick 0 (due at once): the controller has a measurement to enable from.
        r.tick_if_due();
        assert_eq!(r.last_tick_us, Some(0));
        assert!(matches!(
            r.controller.handle(0, &HostMessage::Enable),
            Some(ControllerMessage::Ack(_))
        ));
        // A target far away, soon: the controller moves at its limit.
        let q: JointVector = r.sim.joints().iter().map(|&v| v as f32 + 0.5).collect();
        let sp = Setpoint {
            seq: 1,
            target_time_us: 20_000,
            target: Target::Joint(q),
            gripper: 0.04,
        };
        assert_eq!(r.controller.handle(0, &HostMessage::Setpoint(sp)), None);
        // The ticks of a stall (shorter than the watchdog's hold), run back to back: what
        // the wall clock sees as no time at all between them. Catch-up skipping is off: a
        // loaded machine (qemu under a CPU hog) can add tens of ms before the first of them,
        // and skipped ticks are not what this test measures.
        r.catch_up = Duration::from_secs(3600);
        stall(&mut r, Duration::from_millis(90));
        let mut fastest = 0.0f32;
        let mut ticks = 0;
        loop {
            let before = r.last_tick_us;
            r.tick_if_due();
            if r.last_tick_us == before {
                break;
            }
            ticks += 1;
            for (v, l) in r.velocity.iter().zip(limits.joints.iter()) {
                assert!(v.abs() <= l.max_velocity * (1.0 + 1e-3), "{v}");
                fastest = fastest.max(v.abs());
            }
        }
        assert!(ticks >= 90, "{ticks}");
        assert!(fastest >= 0.4995, "moved at the limit: {fastest}");
        let report = lock(&r.report).clone();
        assert_eq!(report.limit_violations, 0, "{report}");
        assert!(report.max_velocity_ratio > 0.999 && report.max_velocity_ratio < 1.001);
    }
}
