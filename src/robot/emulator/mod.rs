//! A controller emulator: the `firmware-bridge` controller state machine, run on the host at
//! its own tick rate against the simulated arm, talking over a serial line (a pseudo-terminal
//! pair it creates, or a device), with faults injected on demand. It lets the whole serial
//! path — [`SerialArm`](super::serial::SerialArm), the wire, the controller — run in CI and
//! in one test process.
//!
//! ```text
//!  host (SerialLink) ◄──pty / device──► Line ─► faults in ─► Decoder<HostMessage> ─► Controller
//!                                         ▲                                          │ tick
//!                                         └── faults out ◄─ frames ◄── feedback ◄────┤ (1 kHz)
//!                                                                                     ▼
//!                            SimArm ◄── set_joints(command) ── every command checked against
//!                                  └──► measured joints          the limits in force
//! ```
//!
//! Unplugging closes the pseudo-terminal (the host sees a hang-up; a symlink given with
//! [`EmulatorPort::Pty`] disappears) and replugging makes a new pair behind the same symlink.
//! Rebooting replaces the state machine by a new one (the host needs a fresh hello) after a
//! silent pause, and restarts the controller clock. The simulated arm never moves except by
//! a command the controller output.
//!
//! Fidelity on a loaded machine: the controller's ticks keep to a fixed grid on its clock
//! (each is handed its scheduled time, however late it runs), so feedback comes at exactly
//! the configured period and the rate limit's steps are exact; the measured velocities are
//! each tick's motion over that tick's time on the controller clock, within the limits in
//! force; and replies are paced to the line, so a flood of bad frames gets a bounded trickle
//! of Naks, the rest counted in [`EmulatorReport::naks_suppressed`] (the rule is documented
//! at [`REPLY_BURST_BYTES`]).
//!
//! ```
//! use mowam::robot::{emulator::*, serial::{SerialArm, SerialConfig}, Arm, Command};
//!
//! let emulator = ControllerEmulator::start(EmulatorConfig::default(), EmulatorPort::Pty { link: None })?;
//! let mut arm = SerialArm::open(SerialConfig::new(emulator.path()), mowam::sim::SimConfig::default(), 0, None)?;
//! let mut values = [0.0; 16];
//! values[0] = 0.01; // 1 cm along x
//! arm.apply(&Command::Action { values, len: 7 })?;
//! assert_eq!(arm.link().stats().setpoints_sent, 1);
//! drop(arm);
//! assert_eq!(emulator.stop().limit_violations, 0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

mod faults;
mod line;
mod pacing;
mod report;
mod runner;

use std::{
    path::{Path, PathBuf},
    sync::{Arc, Mutex, PoisonError},
    thread::JoinHandle,
    time::Duration,
};

use crossbeam_channel::Sender;
use firmware_bridge::{
    controller::ConfigError,
    controller_to_host::Capabilities,
    limits::{AxisLimit, Watchdog, Workspace},
    ControllerConfig, Limits,
};

pub use faults::{Faults, Injected};
pub use line::EmulatorPort;
pub use pacing::REPLY_BURST_BYTES;
pub use report::{EmulatorEvent, EmulatorReport};

use firmware_bridge::controller_to_host::FaultCode;

use crate::sim::{hand, SimConfig, SimError};

/// How the emulated controller runs.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    /// Control ticks per second (the firmware's servo loop).
    pub tick_hz: f64,
    /// How often state feedback is sent (0: every tick). Mind the line: 7-joint feedback is
    /// 94 bytes on the wire, so 50 Hz uses 41 % of 115200 baud. Feedback goes out on ticks:
    /// a period of whole ticks comes exactly, any other on average.
    pub feedback_period: Duration,
    /// The line rate a pseudo-terminal stands for (it has none of its own), to which the
    /// controller's replies are paced (see [`REPLY_BURST_BYTES`]). A device's own baud rate
    /// is used instead.
    pub pty_baud: u32,
    /// The firmware's hard limits (also fixes the joint count: 7 for the simulated Panda).
    pub hard_limits: Limits,
    /// Faults to inject from the start.
    pub faults: Faults,
    /// The simulated arm (its `rate_hz` is replaced by `tick_hz`).
    pub sim: SimConfig,
    /// Seed of the scene and of the fault draws.
    pub seed: u64,
}

impl Default for EmulatorConfig {
    /// 1 kHz ticks, feedback at 50 Hz, a pseudo-terminal paced as 115200 baud, the Panda's
    /// limits, no faults.
    fn default() -> Self {
        Self {
            tick_hz: 1000.0,
            feedback_period: Duration::from_millis(20),
            pty_baud: crate::robot::serial::DEFAULT_BAUD,
            hard_limits: panda_hard_limits(),
            faults: Faults::NONE,
            sim: SimConfig::default(),
            seed: 0,
        }
    }
}

/// The simulated Panda's limits as firmware hard limits: joint ranges (a hair inside the
/// simulator's, so that `f32` rounding never lands outside them), joint speeds, the gripper's
/// opening and speed, and a watchdog that holds after 100 ms of silence and faults after 1 s.
pub fn panda_hard_limits() -> Limits {
    // Keeps f32 limits inside the f64 ones the simulated arm enforces.
    const MARGIN: f64 = 1e-4;
    let joints = crate::robot_model::joint_limits(MARGIN).collect();
    Limits {
        joints,
        gripper: AxisLimit {
            min: 0.0,
            max: hand::MAX_WIDTH as f32,
            max_velocity: hand::WIDTH_SPEED as f32,
        },
        // Joint-space firmware: the box only bounds Cartesian setpoints, which it refuses.
        workspace: Workspace {
            min: [-1.0, -1.0, -0.5],
            max: [1.0, 1.0, 1.5],
        },
        max_linear_speed: 1.0,
        max_angular_speed: 2.0,
        watchdog: Watchdog {
            hold_after_us: 100_000,
            fault_after_us: 1_000_000,
        },
    }
}

/// The state machine's configuration for `config`.
fn controller_config(config: &EmulatorConfig) -> ControllerConfig {
    ControllerConfig {
        joint_count: config.hard_limits.joints.len() as u8,
        capabilities: Capabilities::JOINT_SETPOINTS.union(Capabilities::GRIPPER),
        tick_period_us: (1e6 / config.tick_hz).round() as u32,
        feedback_period_us: feedback_period_us(config.feedback_period),
        hard_limits: config.hard_limits.clone(),
    }
}

/// The feedback period in µs, to the nearest µs (a rate given in Hz comes through `f64`, and
/// truncating could turn 20 ms into 19 999 µs), at most `u32::MAX` (71 min).
fn feedback_period_us(period: Duration) -> u32 {
    let us = period.as_nanos().saturating_add(500) / 1000;
    u32::try_from(us).unwrap_or(u32::MAX)
}

/// Why the emulator could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EmulatorError {
    /// No pseudo-terminal pair could be made.
    #[error("cannot create a pseudo-terminal pair: {0}")]
    Pty(serialport::Error),
    /// The device could not be opened.
    #[error("cannot open {}: {error}", path.display())]
    Open {
        /// The device.
        path: PathBuf,
        /// The error.
        error: serialport::Error,
    },
    /// The symlink to the pseudo-terminal could not be made.
    #[error("cannot point {} at the pseudo-terminal: {error}", link.display())]
    Link {
        /// The symlink.
        link: PathBuf,
        /// The error.
        error: std::io::Error,
    },
    /// The controller configuration was refused.
    #[error("controller configuration: {0}")]
    Controller(ConfigError),
    /// The simulated arm could not be built.
    #[error("simulated arm: {0}")]
    Sim(SimError),
    /// A setting that cannot work.
    #[error("{0}")]
    Config(String),
    /// The emulator thread could not be started.
    #[error("cannot start the emulator thread: {0}")]
    Thread(std::io::Error),
}

/// Requests to the emulator thread.
#[derive(Debug, Clone, Copy)]
enum Control {
    Unplug(Duration),
    Reboot(Duration),
    Faults(Faults),
    RaiseFault(FaultCode, u32),
    Feedback(FeedbackFault),
    Stop,
}

/// Damage the emulator does to its own state feedback (a failing sensor or firmware), to
/// test what the host does with feedback it cannot use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FeedbackFault {
    /// Feedback as measured.
    #[default]
    None,
    /// The first joint's position is NaN.
    NonFinite,
    /// One joint fewer than the handshake said.
    MissingJoint,
    /// Feedback as measured, but the Fault message of a fault is lost on the line: the host
    /// learns of the fault from faulted feedback alone.
    FaultMessageLost,
}

/// A running emulated controller. Stops when dropped.
pub struct ControllerEmulator {
    control: Sender<Control>,
    report: Arc<Mutex<EmulatorReport>>,
    thread: Option<JoinHandle<()>>,
    host_path: PathBuf,
    slave_path: PathBuf,
}

impl ControllerEmulator {
    /// Attaches to `port` and starts ticking.
    pub fn start(config: EmulatorConfig, port: EmulatorPort) -> Result<Self, EmulatorError> {
        if !(config.tick_hz.is_finite() && config.tick_hz >= 1.0) {
            return Err(EmulatorError::Config(format!(
                "tick rate {} Hz must be at least 1",
                config.tick_hz
            )));
        }
        config.faults.validate().map_err(EmulatorError::Config)?;
        if config.pty_baud == 0 {
            return Err(EmulatorError::Config("pty_baud must be positive".into()));
        }
        let controller_config = controller_config(&config);
        let line = line::Line::attach(port)?;
        let host_path = line.host_path();
        let slave_path = line.slave_path().to_path_buf();
        let report = Arc::new(Mutex::new(EmulatorReport::default()));
        let (tx, rx) = crossbeam_channel::unbounded();
        let runner = runner::Runner::new(config, controller_config, line, report.clone(), rx)?;
        let thread = std::thread::Builder::new()
            .name("mowam-emulator".into())
            .spawn(move || runner.run())
            .map_err(EmulatorError::Thread)?;
        Ok(Self {
            control: tx,
            report,
            thread: Some(thread),
            host_path,
            slave_path,
        })
    }

    /// The path a host opens: the symlink if one was asked for, else the device or slave.
    pub fn path(&self) -> &Path {
        &self.host_path
    }

    /// The pseudo-terminal slave at start (empty for a device).
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// Unplugs the line now and plugs it back in after `for_`.
    pub fn unplug(&self, for_: Duration) {
        let _ = self.control.send(Control::Unplug(for_));
    }

    /// Reboots the controller now: silent for `down_for`, then a fresh state machine.
    pub fn reboot(&self, down_for: Duration) {
        let _ = self.control.send(Control::Reboot(down_for));
    }

    /// Changes the injected faults from now on.
    pub fn set_faults(&self, faults: Faults) {
        let _ = self.control.send(Control::Faults(faults));
    }

    /// Raises a fault in the controller's state machine now, as its firmware would (it
    /// latches until the next Hello).
    pub fn raise_fault(&self, code: FaultCode, detail: u32) {
        let _ = self.control.send(Control::RaiseFault(code, detail));
    }

    /// Damages every state feedback from now on (or stops doing so).
    pub fn set_feedback_fault(&self, fault: FeedbackFault) {
        let _ = self.control.send(Control::Feedback(fault));
    }

    /// The report so far.
    pub fn report(&self) -> EmulatorReport {
        self.report
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// Stops the emulator and returns its final report.
    pub fn stop(mut self) -> EmulatorReport {
        self.shutdown();
        self.report()
    }

    fn shutdown(&mut self) {
        if let Some(t) = self.thread.take() {
            let _ = self.control.send(Control::Stop);
            let _ = t.join();
        }
    }
}

impl Drop for ControllerEmulator {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_feedback_period_is_taken_to_the_nearest_microsecond() {
        assert_eq!(feedback_period_us(Duration::from_millis(20)), 20_000);
        assert_eq!(feedback_period_us(Duration::ZERO), 0);
        assert_eq!(feedback_period_us(Duration::from_nanos(19_999_999)), 20_000);
        assert_eq!(
            feedback_period_us(Duration::from_secs_f64(1.0 / 60.0)),
            16_667
        );
        assert_eq!(feedback_period_us(Duration::from_secs(5000)), u32::MAX);
    }
}
