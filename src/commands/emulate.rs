//! `mowam-run emulate-controller`: the arm's controller emulated on this machine (the
//! `firmware-bridge` state machine against the simulated arm) on a serial device or a new
//! pseudo-terminal, so `mowam-run run --robot serial:PATH` runs without hardware.
#![warn(missing_docs)]

use std::{
    fmt::Write,
    path::PathBuf,
    sync::atomic::{AtomicBool, Ordering},
    time::{Duration, Instant},
};

use crate::robot::emulator::{
    ControllerEmulator, EmulatorConfig, EmulatorError, EmulatorPort, EmulatorReport, Faults,
};

/// Bytes of one 7-joint state feedback frame on the wire (payload 88, CRC 4, COBS 1, 0x00).
const FEEDBACK_FRAME_BYTES: f64 = 94.0;

/// What `emulate-controller` was asked to do.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulateRequest {
    /// A serial device to attach to; `None` creates a pseudo-terminal pair.
    pub port: Option<PathBuf>,
    /// With a pseudo-terminal: a symlink kept pointing at its slave.
    pub link: Option<PathBuf>,
    /// Line rate of `port`.
    pub baud: u32,
    /// Controller ticks per second.
    pub tick_hz: f64,
    /// State feedback messages per second.
    pub feedback_hz: f64,
    /// Faults to inject.
    pub faults: Faults,
    /// Seed of the scene and the faults.
    pub seed: u64,
    /// Stop after this many seconds (default: until interrupted).
    pub duration_s: Option<f64>,
}

/// Runs the emulator until `stop` is set (or the duration is over). `announce` gets the line
/// saying where to connect as soon as the line exists, then one line per session the host
/// opens. Returns the final report.
pub fn run(
    req: &EmulateRequest,
    stop: &AtomicBool,
    mut announce: impl FnMut(&str),
) -> Result<String, EmulatorError> {
    if !(req.feedback_hz.is_finite() && req.feedback_hz > 0.0) {
        return Err(EmulatorError::Config(format!(
            "--feedback-hz {} must be positive",
            req.feedback_hz
        )));
    }
    if let Some(d) = req.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(EmulatorError::Config(format!(
                "--duration {d} must be positive"
            )));
        }
    }
    let config = EmulatorConfig {
        tick_hz: req.tick_hz,
        feedback_period: Duration::from_secs_f64(1.0 / req.feedback_hz),
        faults: req.faults,
        seed: req.seed,
        ..EmulatorConfig::default()
    };
    let port = match &req.port {
        Some(path) => EmulatorPort::Device {
            path: path.clone(),
            baud: req.baud,
        },
        None => EmulatorPort::Pty {
            link: req.link.clone(),
        },
    };
    let is_device = req.port.is_some();
    let emulator = ControllerEmulator::start(config, port)?;
    let path = emulator.path().display().to_string();
    announce(&format!(
        "emulated controller (7 joints, {} Hz ticks, feedback {} Hz) on {path}{}",
        req.tick_hz,
        req.feedback_hz,
        if is_device { "" } else { " (pseudo-terminal)" }
    ));
    announce(&format!(
        "connect with: mowam-run run --robot serial:{path}"
    ));
    let load = FEEDBACK_FRAME_BYTES * req.feedback_hz / (f64::from(req.baud) / 10.0);
    if is_device && load > 0.8 {
        announce(&format!(
            "warning: state feedback alone needs {:.0} % of {} baud; lower --feedback-hz or raise the baud rate",
            load * 100.0,
            req.baud
        ));
    }
    let started = Instant::now();
    let mut sessions = 0;
    while !stop.load(Ordering::Relaxed)
        && req
            .duration_s
            .is_none_or(|d| started.elapsed().as_secs_f64() < d)
    {
        std::thread::sleep(Duration::from_millis(50));
        let r = emulator.report();
        if r.sessions > sessions {
            sessions = r.sessions;
            announce(&format!("session {sessions} opened by the host"));
        }
    }
    Ok(render(&path, &emulator.stop(), started.elapsed()))
}

fn render(path: &str, r: &EmulatorReport, ran: Duration) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "emulated   {path} for {:.1} s", ran.as_secs_f64());
    for line in r.to_string().lines() {
        let _ = writeln!(out, "  {line}");
    }
    out
}
