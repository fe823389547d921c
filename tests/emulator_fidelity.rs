//! The emulated controller keeps its promises on a loaded machine: state feedback at the
//! configured rate, measured speeds within the limits in force, and replies paced to the
//! line — a flood of bad frames gets a bounded trickle of Naks, the rest counted as
//! suppressed, while feedback keeps coming and the next Hello is answered.
//!
//! Each test talks to the emulator as a bare host over its pseudo-terminal (the protocol's
//! frames, no `SerialLink` in between) with busy threads on every core. Rates are measured
//! on the controller's clock (the `seq` and `controller_time_us` of the feedback): facts of
//! the emulated controller, not of when a starved test thread got round to reading them.
//! Every wait is for an event, with a generous deadline; the figures print with
//! `--nocapture`.

mod common;
#[path = "../benches/support/hog.rs"]
mod hog;

use std::{
    io::{Read, Write},
    path::Path,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    thread::JoinHandle,
    time::{Duration, Instant},
};

use firmware_bridge::{
    controller_to_host::{ControllerMessage, Mode, NakReason, StateFeedback},
    encode_frame,
    frame::frame_payload,
    host_to_controller::{Hello, HostMessage, HostMessageType, Setpoint},
    JointVector, Target, MAX_FRAME, PROTOCOL_VERSION,
};
use mowam::robot::emulator::{
    panda_hard_limits, ControllerEmulator, EmulatorConfig, EmulatorPort, EmulatorReport,
    REPLY_BURST_BYTES,
};

/// Deadline for any one event (the events themselves take milliseconds).
const EVENT_TIMEOUT: Duration = Duration::from_secs(30);

/// The emulator's defaults: 1 kHz ticks, feedback every 20 ms.
const TICK_US: u64 = 1000;
const FEEDBACK_US: u64 = 20_000;

/// How much controller time the rates are measured over.
const SPAN_US: u64 = 2_000_000;

/// A host that speaks raw frames: a reader thread decodes everything the controller sends
/// into a channel.
struct RawHost {
    writer: Box<dyn serialport::SerialPort>,
    messages: crossbeam_channel::Receiver<ControllerMessage>,
    /// Everything received so far, in order.
    log: Vec<ControllerMessage>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<u64>>,
}

impl RawHost {
    fn open(path: &Path) -> Self {
        let writer = serialport::new(path.to_string_lossy(), 115_200)
            // Long enough to sit out a full pty while a starved emulator catches up.
            .timeout(EVENT_TIMEOUT)
            .open()
            .expect("open the emulator's pty");
        let mut port = writer.try_clone().expect("a reading handle");
        port.set_timeout(Duration::from_millis(5)).unwrap();
        let (tx, messages) = crossbeam_channel::unbounded();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let reader = std::thread::spawn(move || {
            let mut decoder = firmware_bridge::Decoder::<ControllerMessage>::new();
            let mut buf = [0u8; 4096];
            let mut rejected = 0u64;
            while !s.load(Ordering::Relaxed) {
                match port.read(&mut buf) {
                    Ok(n) => {
                        for m in decoder.feed(&buf[..n]) {
                            match m {
                                Ok(m) => {
                                    let _ = tx.send(m);
                                }
                                Err(_) => rejected += 1,
                            }
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    // The emulator is gone.
                    Err(_) => break,
                }
            }
            rejected
        });
        Self {
            writer,
            messages,
            log: Vec::new(),
            stop,
            reader: Some(reader),
        }
    }

    fn send(&mut self, msg: &HostMessage) {
        self.writer.write_all(&encode_frame(msg)).expect("write");
    }

    /// Takes in messages until `f` picks one (each goes into the log first).
    fn wait_for<T>(&mut self, what: &str, mut f: impl FnMut(&ControllerMessage) -> Option<T>) -> T {
        let deadline = Instant::now() + EVENT_TIMEOUT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let m = self
                .messages
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("no {what} within {EVENT_TIMEOUT:?}"));
            self.log.push(m.clone());
            if let Some(t) = f(&m) {
                return t;
            }
        }
    }

    fn hello(&mut self, session: u32) {
        self.send(&HostMessage::Hello(Hello { session }));
        self.wait_for("controller hello", |m| match m {
            ControllerMessage::Hello(h) if h.session == session => Some(()),
            _ => None,
        });
    }

    fn expect_ack(&mut self, of: HostMessageType) {
        self.wait_for("ack", |m| match m {
            ControllerMessage::Ack(a) if a.of == of => Some(()),
            ControllerMessage::Nak(n) if n.of == of as u8 => panic!("refused: {n:?}"),
            _ => None,
        });
    }

    fn next_feedback(&mut self) -> StateFeedback {
        self.wait_for("state feedback", |m| match m {
            ControllerMessage::State(fb) => Some(fb.clone()),
            _ => None,
        })
    }

    /// Stops reading; returns the frames the reader could not decode.
    fn close(&mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        let rejected = self.reader.take().map_or(0, |r| r.join().unwrap());
        self.log.extend(self.messages.try_iter());
        rejected
    }

    fn feedback(&self) -> Vec<&StateFeedback> {
        self.log
            .iter()
            .filter_map(|m| match m {
                ControllerMessage::State(fb) => Some(fb),
                _ => None,
            })
            .collect()
    }
}

impl Drop for RawHost {
    fn drop(&mut self) {
        self.close();
    }
}

fn emulator() -> ControllerEmulator {
    let config = EmulatorConfig::default();
    assert_eq!(
        config.feedback_period,
        Duration::from_micros(FEEDBACK_US),
        "the test's constants follow the defaults"
    );
    ControllerEmulator::start(config, EmulatorPort::Pty { link: None }).expect("emulator")
}

/// Feedback per second on the controller's clock, first to last of `fb`; and whether every
/// one in between arrived (no gap in `seq`).
fn rate(fb: &[&StateFeedback]) -> (f64, bool) {
    let (first, last) = (fb[0], fb[fb.len() - 1]);
    let n = f64::from(last.seq - first.seq);
    let span_s = (last.controller_time_us - first.controller_time_us) as f64 * 1e-6;
    let contiguous = fb.windows(2).all(|w| w[1].seq == w[0].seq + 1);
    (n / span_s, contiguous)
}

/// The spread of the intervals between feedback, on the controller's clock (µs).
fn intervals(fb: &[&StateFeedback]) -> (u64, u64) {
    let d = fb
        .windows(2)
        .map(|w| w[1].controller_time_us - w[0].controller_time_us);
    (d.clone().min().unwrap_or(0), d.max().unwrap_or(0))
}

fn print_report(name: &str, emu: &EmulatorReport) {
    println!(
        "[{name}] controller: {}",
        emu.to_string().replace('\n', "; ")
    );
}

#[test]
fn under_load_feedback_keeps_its_rate_and_speeds_stay_within_the_limits_in_force() {
    let _hog = hog::Hog::start(None);
    let emulator = emulator();
    let mut host = RawHost::open(emulator.path());
    host.hello(1);
    // Limits the host tightened: every joint at 0.5 rad/s, well under the Panda's own.
    const MAX_SPEED: f32 = 0.5;
    let mut limits = panda_hard_limits();
    for j in limits.joints.iter_mut() {
        j.max_velocity = MAX_SPEED;
    }
    host.send(&HostMessage::ConfigureLimits(limits.clone()));
    host.expect_ack(HostMessageType::ConfigureLimits);
    host.send(&HostMessage::Enable);
    host.expect_ack(HostMessageType::Enable);

    // Swing every joint 0.3 rad either way of where it started, every half second, each
    // target due 100 ms after the feedback that prompts it: far faster than the limit, so
    // the controller moves at its limit nearly all the time. One setpoint per feedback.
    let start = host.next_feedback();
    let home: Vec<f32> = start.joints.iter().map(|j| j.position).collect();
    let mut seq = 0;
    loop {
        let fb = host.next_feedback();
        let t = fb.controller_time_us;
        if t >= start.controller_time_us + SPAN_US {
            break;
        }
        let side = if (t / 500_000).is_multiple_of(2) {
            0.3
        } else {
            -0.3
        };
        seq += 1;
        host.send(&HostMessage::Setpoint(Setpoint {
            seq,
            target_time_us: t + 100_000,
            target: Target::Joint(home.iter().map(|q| q + side).collect::<JointVector>()),
            gripper: 0.04,
        }));
    }
    host.close();
    let emu = emulator.stop();
    let fb = host.feedback();
    let tracking: Vec<&StateFeedback> = fb
        .iter()
        .copied()
        .filter(|f| f.controller_time_us >= start.controller_time_us)
        .collect();
    let (hz, contiguous) = rate(&tracking);
    let (shortest, longest) = intervals(&tracking);
    // Two f32 units in the last place of a position (|q| < 4 rad), over one tick.
    let slack = 2.0 * f32::EPSILON * 4.0 / (TICK_US as f32 * 1e-6);
    let mut fastest = 0.0f32;
    for f in &fb {
        for (i, j) in f.joints.iter().enumerate() {
            assert!(
                j.velocity.abs() <= MAX_SPEED + slack,
                "feedback {} reports joint {i} at {} rad/s, above the {MAX_SPEED} rad/s in force",
                f.seq,
                j.velocity
            );
            fastest = fastest.max(j.velocity.abs());
        }
    }
    let moving = tracking.iter().filter(|f| f.mode == Mode::Tracking).count();
    println!(
        "[load] {} feedback over {:.3} s of controller time: {hz:.3} Hz (configured {:.1} Hz), \
         intervals {shortest}..{longest} µs, contiguous {contiguous}; fastest joint {fastest:.4} rad/s \
         of {MAX_SPEED} ({:.4}); {moving} while tracking",
        tracking.len(),
        (tracking[tracking.len() - 1].controller_time_us - tracking[0].controller_time_us) as f64
            * 1e-6,
        1e6 / FEEDBACK_US as f64,
        fastest / MAX_SPEED
    );
    print_report("load", &emu);
    let configured = 1e6 / FEEDBACK_US as f64;
    assert!(
        (hz / configured - 1.0).abs() <= 0.02,
        "feedback at {hz:.3} Hz, configured {configured} Hz"
    );
    assert!(contiguous, "feedback lost on a clean line");
    if emu.ticks_skipped == 0 {
        // Every tick ran at its own time on the grid: feedback exactly every period.
        assert_eq!(
            (shortest, longest),
            (FEEDBACK_US, FEEDBACK_US),
            "feedback intervals on the controller clock"
        );
    }
    assert_eq!(emu.frames_unsent, 0, "{emu}");
    assert_eq!(emu.limit_violations, 0, "{emu}");
    assert!(
        emu.max_velocity_ratio <= 1.0 + f64::from(slack / MAX_SPEED),
        "{emu}"
    );
    // The test must have driven the arm at its limit, or it proves nothing.
    assert!(moving > 50, "tracking in only {moving} feedback");
    assert!(
        fastest >= MAX_SPEED * 0.99,
        "the arm never reached its limit: {fastest} rad/s"
    );
}

/// A CRC-valid frame the controller must refuse with a Nak: the next protocol version (even
/// `i`) or a type byte no host message has (odd `i`).
fn garbage(i: usize, out: &mut Vec<u8>) {
    let payload: &[u8] = if i.is_multiple_of(2) {
        &[PROTOCOL_VERSION.wrapping_add(1), 0x01, 0, 0, 0, 0]
    } else {
        &[PROTOCOL_VERSION, 0x7E]
    };
    let mut frame = [0u8; MAX_FRAME];
    let n = frame_payload(payload, &mut frame).expect("fits");
    out.extend_from_slice(&frame[..n]);
}

#[test]
fn a_flood_of_bad_frames_gets_paced_naks_while_feedback_and_the_handshake_carry_on() {
    const FLOOD: usize = 20_000;
    let _hog = hog::Hog::start(None);
    let emulator = emulator();
    let baud = EmulatorConfig::default().pty_baud;
    let mut host = RawHost::open(emulator.path());
    host.hello(1);
    for _ in 0..5 {
        host.next_feedback();
    }
    let mut flood = Vec::new();
    for i in 0..FLOOD {
        garbage(i, &mut flood);
    }
    // Unpaced: as fast as the pty takes it.
    let before = emulator.report();
    host.writer.write_all(&flood).expect("write the flood");
    assert!(
        common::wait_until(EVENT_TIMEOUT, || {
            emulator.report().frames_rejected >= before.frames_rejected + FLOOD as u64
        }),
        "the controller did not take in the whole flood: {}",
        emulator.report()
    );
    // Then a fresh session: the controller still answers.
    host.hello(2);
    for _ in 0..5 {
        host.next_feedback();
    }
    let undecoded = host.close();
    let emu = emulator.stop();

    let log = &host.log;
    let naks: Vec<_> = log
        .iter()
        .filter_map(|m| match m {
            ControllerMessage::Nak(n) => Some(n),
            _ => None,
        })
        .collect();
    // Session 1's feedback: up to the answer to the second hello.
    let hello2 = log
        .iter()
        .position(|m| matches!(m, ControllerMessage::Hello(h) if h.session == 2))
        .unwrap();
    let session1: Vec<&StateFeedback> = log[..hello2]
        .iter()
        .filter_map(|m| match m {
            ControllerMessage::State(fb) => Some(fb),
            _ => None,
        })
        .collect();
    let (hz, contiguous) = rate(&session1);
    let (shortest, longest) = intervals(&session1);
    let last_fb = host
        .feedback()
        .last()
        .map(|f| f.controller_time_us)
        .unwrap();
    // Bytes on the wire up to the last feedback (frames re-encode to the same bytes), and
    // what the pacing rule allows by then: the burst, plus the line's rate since boot.
    let last_fb_at = log
        .iter()
        .rposition(|m| matches!(m, ControllerMessage::State(_)))
        .unwrap();
    let wire: usize = log[..=last_fb_at]
        .iter()
        .map(|m| encode_frame(m).len())
        .sum();
    let allowed = f64::from(REPLY_BURST_BYTES) + f64::from(baud) / 10.0 * last_fb as f64 * 1e-6;
    let first_nak = log
        .iter()
        .position(|m| matches!(m, ControllerMessage::Nak(_)))
        .unwrap_or(0);
    let last_nak = log
        .iter()
        .rposition(|m| matches!(m, ControllerMessage::Nak(_)))
        .unwrap_or(0);
    let feedback_amid_naks = log[first_nak..=last_nak]
        .iter()
        .filter(|m| matches!(m, ControllerMessage::State(_)))
        .count();
    println!(
        "[flood] {FLOOD} bad frames: {} naks sent ({} received), {} suppressed (rate limit), \
         {} not sent; {} bytes on the wire by {:.3} s, the rule allows {allowed:.0}; \
         session 1 feedback {hz:.3} Hz, intervals {shortest}..{longest} µs, contiguous {contiguous}, \
         {feedback_amid_naks} amid the naks",
        emu.naks_sent,
        naks.len(),
        emu.naks_suppressed,
        emu.frames_unsent,
        wire,
        last_fb as f64 * 1e-6,
    );
    print_report("flood", &emu);
    assert_eq!(undecoded, 0, "the host could not decode what it got");
    assert_eq!(
        emu.frames_rejected, FLOOD as u64,
        "every bad frame, and nothing else, refused: {emu}"
    );
    assert_eq!(
        emu.naks_sent + emu.naks_suppressed,
        FLOOD as u64,
        "one Nak, sent or suppressed, per bad frame: {emu}"
    );
    assert!(emu.naks_suppressed > 0, "the flood fitted the line? {emu}");
    assert!(
        emu.naks_sent >= 30,
        "Naks get the burst and the line's spare rate: {emu}"
    );
    assert_eq!(naks.len() as u64, emu.naks_sent, "every Nak sent arrived");
    assert!(naks.iter().all(|n| matches!(
        n.reason,
        NakReason::VersionMismatch | NakReason::UnknownType
    )));
    assert_eq!(emu.frames_unsent, 0, "nothing failed to go out: {emu}");
    assert!(
        wire as f64 <= allowed,
        "{wire} bytes by {last_fb} µs, the line carries {allowed:.0}"
    );
    assert!(contiguous, "feedback lost through the flood");
    if emu.ticks_skipped == 0 {
        assert_eq!(
            (shortest, longest),
            (FEEDBACK_US, FEEDBACK_US),
            "feedback intervals on the controller clock through the flood"
        );
    }
    let configured = 1e6 / FEEDBACK_US as f64;
    assert!(
        (hz / configured - 1.0).abs() <= 0.02,
        "feedback at {hz:.3} Hz through the flood, configured {configured} Hz"
    );
    assert_eq!(emu.sessions, 2, "{emu}");
}
