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

/// `--tick-hz` range: the emulator needs at least one tick a second, and its tick period is
/// kept in whole µs, so 10 kHz (100 µs) is the fastest that stays accurate.
pub const TICK_HZ: std::ops::RangeInclusive<f64> = 1.0..=10_000.0;
/// `--feedback-hz` range: slower than 0.1 Hz trips any host's link timeout; the upper end
/// is also bounded by `--tick-hz` (feedback goes out on ticks).
pub const FEEDBACK_HZ: std::ops::RangeInclusive<f64> = 0.1..=10_000.0;
/// `--delay-ms` range: 10 s is far beyond any watchdog, enough to emulate a dead line.
pub const DELAY_MS: std::ops::RangeInclusive<f64> = 0.0..=10_000.0;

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
    /// Fault: probability that a byte has a bit flipped (`--corrupt`).
    pub corrupt: f64,
    /// Fault: probability that a frame is lost (`--drop`).
    pub drop: f64,
    /// Fault: extra latency of every frame, ms (`--delay-ms`).
    pub delay_ms: f64,
    /// Seed of the scene and the faults.
    pub seed: u64,
    /// Stop after this many seconds (default: until interrupted).
    pub duration_s: Option<f64>,
}

fn bad(message: String) -> crate::Error {
    EmulatorError::Config(message).into()
}

impl EmulateRequest {
    /// The emulator's configuration, every option checked; the message names the flag and
    /// the range it accepts.
    pub fn config(&self) -> Result<EmulatorConfig, crate::Error> {
        use crate::rt::{duration_from_millis, period_of_rate};
        period_of_rate("--tick-hz", self.tick_hz, TICK_HZ).map_err(bad)?;
        let feedback_period =
            period_of_rate("--feedback-hz", self.feedback_hz, FEEDBACK_HZ).map_err(bad)?;
        if self.feedback_hz > self.tick_hz {
            return Err(bad(format!(
                "--feedback-hz {:?} is faster than --tick-hz {:?}; feedback goes out on controller ticks, so give at most the tick rate",
                self.feedback_hz, self.tick_hz
            )));
        }
        for (flag, p) in [("--corrupt", self.corrupt), ("--drop", self.drop)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(bad(format!(
                    "{flag} is {p:?}; give a probability from 0 to 1"
                )));
            }
        }
        let delay = duration_from_millis("--delay-ms", self.delay_ms, DELAY_MS).map_err(bad)?;
        if self.port.is_some() && self.baud == 0 {
            return Err(bad(
                "--baud is 0; give the line rate of --port, e.g. 1000000".into(),
            ));
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(bad(format!(
                    "--duration is {d:?} s; give a positive number of seconds, or leave it out to run until Ctrl-C"
                )));
            }
        }
        Ok(EmulatorConfig {
            tick_hz: self.tick_hz,
            feedback_period,
            faults: Faults {
                corrupt_byte_rate: self.corrupt,
                drop_frame_rate: self.drop,
                delay,
            },
            seed: self.seed,
            ..EmulatorConfig::default()
        })
    }
}

/// Runs the emulator until `stop` is set (or the duration is over). `announce` gets the line
/// saying where to connect as soon as the line exists, then one line per session the host
/// opens; when it cannot write (standard output closed or full) the emulator stops and that
/// is the error. Returns the final report.
pub fn run(
    req: &EmulateRequest,
    stop: &AtomicBool,
    mut announce: impl FnMut(&str) -> std::io::Result<()>,
) -> Result<String, crate::Error> {
    let config = req.config()?;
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
    // Dropping the emulator stops it, so an early return here leaves nothing running.
    let mut announce = |line: &str| announce(line).map_err(crate::Error::Output);
    announce(&format!(
        "emulated controller (7 joints, {} Hz ticks, feedback {} Hz) on {path}{}",
        req.tick_hz,
        req.feedback_hz,
        if is_device { "" } else { " (pseudo-terminal)" }
    ))?;
    announce(&format!(
        "connect with: mowam-run run --robot serial:{path}"
    ))?;
    let load = FEEDBACK_FRAME_BYTES * req.feedback_hz / (f64::from(req.baud) / 10.0);
    if is_device && load > 0.8 {
        announce(&format!(
            "warning: state feedback alone needs {:.0} % of {} baud; lower --feedback-hz or raise the baud rate",
            load * 100.0,
            req.baud
        ))?;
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
            announce(&format!("session {sessions} opened by the host"))?;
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
