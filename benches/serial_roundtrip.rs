//! Setpoint → state round trip over a pseudo-terminal, host ([`SerialLink`]) and emulated
//! controller in one process: a joint setpoint is sent, and the time until state feedback
//! acknowledges it (`last_setpoint_seq`) is measured. The baseline, measured in the same run
//! over a pty of the same kind, is a raw echo of a setpoint-sized frame (the transport alone);
//! the summary prints p50/p99 of both, their ratio, and the machine.
//!
//!     cargo bench --bench serial_roundtrip
//!
//! The emulator ticks at 1 kHz and sends feedback every tick, so the protocol's share is
//! decoding, the controller's checks, and waiting for the next tick (≤ 1 ms; sends are
//! spread over the tick's phase).

use std::{
    hint::black_box,
    io::{Read, Write},
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::{Duration, Instant},
};

use criterion::Criterion;
use firmware_bridge::{
    host_to_controller::{HostMessage, Setpoint},
    JointVector, Target,
};
use mowam::robot::{
    emulator::{ControllerEmulator, EmulatorConfig, EmulatorPort},
    serial::{SerialConfig, SerialLink},
};
use serialport::{SerialPort, TTYPort};

/// A JointSetpoint frame with 7 joints is 53 bytes on the wire.
const FRAME_LEN: usize = 53;
/// Round trips per percentile summary (under `cargo test`, which runs benches once as a
/// smoke test, far fewer).
const SUMMARY_TRIPS: usize = 2000;
const SMOKE_TRIPS: usize = 50;

/// The raw echo: a thread copies every byte read on the master back to it.
struct Echo {
    host: Box<dyn SerialPort>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    buf: [u8; FRAME_LEN],
}

impl Echo {
    fn start() -> Self {
        let (mut master, slave) = TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave name");
        let host = serialport::new(path, 115_200)
            .timeout(Duration::from_secs(1))
            .open()
            .expect("open the slave");
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || {
            let _keep = slave;
            let _ = master.set_timeout(Duration::from_millis(50));
            let mut buf = [0u8; 256];
            while !s.load(Ordering::Relaxed) {
                if let Ok(n) = master.read(&mut buf) {
                    let _ = master.write_all(&buf[..n]);
                }
            }
        });
        Self {
            host,
            stop,
            thread: Some(thread),
            buf: [0x5A; FRAME_LEN],
        }
    }

    fn round_trip(&mut self) -> Duration {
        let start = Instant::now();
        self.host.write_all(&self.buf).expect("write");
        let mut got = 0;
        while got < FRAME_LEN {
            got += self.host.read(&mut self.buf[got..]).expect("read");
        }
        start.elapsed()
    }
}

impl Drop for Echo {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Host link and emulated controller over a pty.
struct Protocol {
    _emulator: ControllerEmulator,
    link: SerialLink,
    seq: u32,
    q: JointVector,
    /// Drives the pause before each send, so sends fall at random phases of the controller's
    /// tick (back to back, each would leave just after a tick and wait a whole one).
    phase: u64,
}

impl Protocol {
    fn start() -> Self {
        let emulator = ControllerEmulator::start(
            EmulatorConfig {
                feedback_period: Duration::ZERO,
                // Feedback every tick is ~94 KB/s: a line fast enough that the emulator's
                // reply pacing never suppresses a Nak the measurement waits for.
                pty_baud: 2_000_000,
                ..EmulatorConfig::default()
            },
            EmulatorPort::Pty { link: None },
        )
        .expect("emulator");
        let mut link = SerialLink::open(SerialConfig::new(emulator.path()), None).expect("link");
        let fb = link.latest().expect("feedback after the handshake");
        let q = fb.state.joints.iter().map(|j| j.position).collect();
        Self {
            _emulator: emulator,
            link,
            seq: 0,
            q,
            phase: 0x9E37_79B9,
        }
    }

    /// One round trip; `None` when the controller refused the setpoint (late on a stalled
    /// machine), which is counted apart.
    fn round_trip(&mut self) -> Option<Duration> {
        self.seq += 1;
        let seq = self.seq;
        let now_us = self.link.latest().map_or(0, |f| f.controller_now_us());
        let msg = HostMessage::Setpoint(Setpoint {
            seq,
            target_time_us: now_us + 20_000,
            target: Target::Joint(self.q.clone()),
            gripper: 0.04,
        });
        self.phase = self
            .phase
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1);
        std::thread::sleep(Duration::from_micros((self.phase >> 33) % 1000));
        let start = Instant::now();
        self.link.send(&msg).expect("send");
        loop {
            if let Some(f) = self.link.latest() {
                if f.state.last_setpoint_seq >= seq {
                    return Some(start.elapsed());
                }
            }
            if self.link.refused_seq() >= seq || start.elapsed() > Duration::from_secs(1) {
                return None;
            }
            std::thread::yield_now();
        }
    }
}

/// p50 and p99 (µs) of `trips` round trips, those that completed.
fn percentiles(trips: usize, mut f: impl FnMut() -> Option<Duration>) -> (f64, f64) {
    let mut us: Vec<f64> = (0..trips)
        .filter_map(|_| f().map(|d| d.as_secs_f64() * 1e6))
        .collect();
    if us.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores, {}", std::env::consts::ARCH)
}

fn main() {
    let trips = if std::env::args().any(|a| a == "--bench") {
        SUMMARY_TRIPS
    } else {
        SMOKE_TRIPS
    };
    let mut echo = Echo::start();
    let mut proto = Protocol::start();
    let mut c = Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .sample_size(20)
        .configure_from_args();
    c.bench_function("pty echo (53 B)", |b| {
        b.iter_custom(|n| (0..n).map(|_| black_box(echo.round_trip())).sum())
    });
    c.bench_function("setpoint→state", |b| {
        b.iter_custom(|n| {
            (0..n)
                .map(|_| black_box(proto.round_trip()).unwrap_or_default())
                .sum()
        })
    });
    c.final_summary();

    let (e50, e99) = percentiles(trips, || Some(echo.round_trip()));
    let (p50, p99) = percentiles(trips, || proto.round_trip());
    let stats = proto.link.stats();
    println!(
        "\n== serial round trip over a pty, {trips} trips each ({}) ==",
        machine()
    );
    println!("  raw echo, 53 B (baseline)   p50 {e50:8.1} µs   p99 {e99:8.1} µs");
    println!("  setpoint → state feedback   p50 {p50:8.1} µs   p99 {p99:8.1} µs");
    println!(
        "  ratio to the baseline       p50 {:8.1}x     p99 {:8.1}x",
        p50 / e50,
        p99 / e99
    );
    println!(
        "  link: {} naks ({} late; those round trips are left out), {} rejected",
        stats.naks,
        stats.naks_late,
        stats.rejected.total()
    );
}
