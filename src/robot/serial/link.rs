//! [`SerialLink`]: the device, the reader thread that decodes and supervises it, handshakes
//! and reconnection. See the [module docs](super) for the picture.

use std::{
    io::{self, Read, Write},
    sync::{
        atomic::{AtomicBool, AtomicI64, AtomicU32, AtomicU64, AtomicU8, Ordering},
        mpsc, Arc, Mutex, MutexGuard, PoisonError,
    },
    thread::{self, JoinHandle},
    time::{Duration, Instant},
};

use crossbeam_queue::ArrayQueue;
use firmware_bridge::{
    controller_to_host::{
        Capabilities, ControllerHello, ControllerMessage, FaultCode, Mode, NakReason, StateFeedback,
    },
    encode_frame,
    host_to_controller::{Heartbeat, Hello, HostMessage, HostMessageType},
    limits::{LimitField, LimitsError, LimitsKind},
    DecodeError, Decoder, Limits, PROTOCOL_VERSION,
};
use serialport::{ClearBuffer, SerialPort};

use super::{
    config::SerialConfig,
    counters::{LinkCounters, LinkStats, RoundTrip},
    latency::latency_timer_warning,
    supervisor::{Supervisor, Timeouts},
    SerialError,
};
use crate::{
    record::{LinkEvent, Record, RecordSender},
    rt::{Clock, DurationHistogram},
};

/// Longest one read waits, so heartbeats and supervision run on time.
const READ_POLL: Duration = Duration::from_millis(5);
/// How often each handshake message is sent before the attempt counts as failed.
const HANDSHAKE_TRIES: u32 = 3;
/// Setpoints whose round trip can be measured at once (a round trip of up to this many
/// control periods).
const RTT_SLOTS: usize = 16;
/// How fast the clock offset estimate relaxes (µs per s), so that it follows the drift between
/// the two crystals (tens of ppm) and recovers from one unusually quick sample.
const CLOCK_RELAX_US_PER_S: i64 = 200;
/// "No offset known yet".
const NO_OFFSET: i64 = i64::MIN;

/// Where link events go: the run's recorder, stamped with the run's clock.
#[derive(Clone)]
pub struct LinkRecorder {
    /// The recorder's sending side.
    pub sender: RecordSender,
    /// The run clock the other records use.
    pub clock: Arc<dyn Clock>,
}

impl LinkRecorder {
    fn event(&self, kind: LinkEvent, counter: u64) {
        let time_ns = self.clock.now().as_nanos() as u64;
        // A full channel counts the drop in the recorder's own stats.
        let _ = self.sender.try_record(Record::Link {
            time_ns,
            kind,
            counter,
        });
    }
}

/// One state feedback message and when and in which session it arrived.
#[derive(Debug, Clone)]
pub struct LinkFeedback {
    /// The message.
    pub state: StateFeedback,
    /// When the reader decoded it.
    pub received_at: Instant,
    /// The handshake's session it belongs to (see [`SerialLink::session`]).
    pub session: u32,
}

impl LinkFeedback {
    /// The controller's clock now, estimated from this message's time and its age (µs).
    pub fn controller_now_us(&self) -> u64 {
        let age = self.received_at.elapsed().as_micros();
        self.state
            .controller_time_us
            .saturating_add(u64::try_from(age).unwrap_or(u64::MAX))
    }
}

/// Where a link stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LinkStatus {
    /// Opening the device and shaking hands for the first time.
    Connecting = 0,
    /// Enabled session, state feedback flowing.
    Up = 1,
    /// Lost; reopening and shaking hands again.
    Lost = 2,
    /// Down for longer than `give_up_after`, or the controller cannot be used: for good.
    Failed = 3,
    /// Closed by the host.
    Closed = 4,
}

impl LinkStatus {
    fn from_u8(v: u8) -> Self {
        match v {
            0 => Self::Connecting,
            1 => Self::Up,
            2 => Self::Lost,
            3 => Self::Failed,
            _ => Self::Closed,
        }
    }
}

/// Why a frame was not sent.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SendError {
    /// The link is not up (nothing was written).
    #[error("the serial link is down")]
    Down,
    /// The write failed or timed out.
    #[error("writing to the serial device failed: {0}")]
    Io(io::Error),
    /// The controller reported a latched fault: the host sends it nothing more (nothing was
    /// written) until a recovery handshake, if one is allowed.
    #[error("the controller is faulted; the host sends it nothing more")]
    Faulted,
}

/// The controller's limits, as learned at a handshake.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerLimits {
    /// The firmware's hard limits (its answer to GetLimits).
    pub hard: Limits,
    /// The limits in force for the session: the hard ones, or the host's configured limits
    /// intersected with them and sent with ConfigureLimits.
    pub in_force: Limits,
}

/// Everything the link thread and the link's users share.
struct Shared {
    config: SerialConfig,
    path: String,
    epoch: Instant,
    /// Taken for each frame written, so frames never interleave; swapped on reconnect.
    writer: Mutex<Option<Box<dyn SerialPort>>>,
    latest: ArrayQueue<LinkFeedback>,
    /// Setpoints sent and not yet acknowledged, slot `seq % RTT_SLOTS`:
    /// `seq << 32 | sent_us as u32` (0: empty). Several, as a round trip can outlast a period.
    pending_rtt: [AtomicU64; RTT_SLOTS],
    /// Highest setpoint seq the controller refused as late.
    late_seq: AtomicU32,
    /// Highest setpoint seq the controller refused for any reason.
    refused_seq: AtomicU32,
    status: AtomicU8,
    session: AtomicU32,
    failure: Mutex<Option<String>>,
    hello: Mutex<Option<ControllerHello>>,
    /// The controller's limits, learned at the latest handshake.
    limits: Mutex<Option<ControllerLimits>>,
    /// A protocol version other than ours seen in an intact frame (0: none).
    peer_version: AtomicU8,
    counters: LinkCounters,
    rtt: Mutex<DurationHistogram>,
    stop: AtomicBool,
    /// The host is ending the session itself (Disable on its way): what follows is not a loss.
    closing: AtomicBool,
    /// The controller showed a latched fault (Fault, faulted feedback or a Nak Faulted) in
    /// this session: nothing more is sent.
    fault_seen: AtomicBool,
    /// The controller acknowledged the shutdown Disable.
    disable_acked: AtomicBool,
    recorder: Option<LinkRecorder>,
    warnings: Vec<String>,
    /// Loss to recovery of the latest outage (µs; 0 before any).
    last_outage_us: AtomicU64,
    /// Controller clock minus host clock (µs since `epoch`), from the least delayed feedback
    /// of this session; written by the link thread only.
    clock_offset_us: AtomicI64,
    /// Host time of the last offset update (µs since `epoch`).
    clock_updated_us: AtomicU64,
    /// When the link thread gives up (µs on `epoch`; `u64::MAX` while the link is up), so a
    /// handshake in progress never runs past it.
    give_up_at_us: AtomicU64,
    /// When the last frame went out while the link was up (µs on `epoch`; 0: none yet in
    /// this session), for the largest gap between frames sent.
    last_sent_us: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere while holding the lock leaves plain data behind; keep going.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn status(&self) -> LinkStatus {
        LinkStatus::from_u8(self.status.load(Ordering::SeqCst))
    }

    /// Changes the status under the writer lock, so no frame that checked "up" is written
    /// after the link was declared down; optionally closes the writer.
    fn set_status(&self, status: LinkStatus, close_writer: bool) {
        let mut w = lock(&self.writer);
        self.status.store(status as u8, Ordering::SeqCst);
        if close_writer {
            *w = None;
        }
    }

    fn event(&self, kind: LinkEvent, counter: u64) {
        if let Some(r) = &self.recorder {
            r.event(kind, counter);
        }
    }

    fn fail(&self, why: String) {
        lock(&self.failure).get_or_insert(why);
        self.set_status(LinkStatus::Failed, true);
    }

    /// Whether the give-up time has passed (a handshake must stop trying).
    fn past_give_up(&self) -> bool {
        self.now_us() >= self.give_up_at_us.load(Ordering::Relaxed)
    }

    fn now_us(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_micros()).unwrap_or(u64::MAX)
    }

    fn send(&self, msg: &HostMessage, require_up: bool) -> Result<(), SendError> {
        if self.fault_seen.load(Ordering::SeqCst) {
            // A latched fault asks for a person: no setpoint, Hold, heartbeat or Disable
            // from the first sign of it (a recovery handshake clears this first).
            return Err(SendError::Faulted);
        }
        let frame = encode_frame(msg);
        let mut guard = lock(&self.writer);
        if require_up && self.status() != LinkStatus::Up {
            return Err(SendError::Down);
        }
        let port = guard.as_mut().ok_or(SendError::Down)?;
        if let HostMessage::Setpoint(sp) = msg {
            // Before the write, so the reader cannot see the acknowledgement first.
            let stamp = (u64::from(sp.seq) << 32) | (self.now_us() & 0xFFFF_FFFF);
            self.pending_rtt[sp.seq as usize % RTT_SLOTS].store(stamp, Ordering::Release);
        }
        if let Err(e) = port.write_all(&frame) {
            LinkCounters::bump(&self.counters.send_errors);
            return Err(SendError::Io(e));
        }
        let c = &self.counters;
        if self.status() == LinkStatus::Up {
            // The controller's watchdog sees the gaps between frames: keep the largest.
            let now = self.now_us();
            let last = self.last_sent_us.swap(now, Ordering::Relaxed);
            if last != 0 {
                c.max_send_gap_us
                    .fetch_max(now.saturating_sub(last), Ordering::Relaxed);
            }
        }
        LinkCounters::bump(&c.frames_sent);
        c.bytes_sent
            .fetch_add(frame.len() as u64, Ordering::Relaxed);
        match msg {
            HostMessage::Setpoint(_) => LinkCounters::bump(&c.setpoints_sent),
            HostMessage::Hold => LinkCounters::bump(&c.holds_sent),
            HostMessage::Heartbeat(_) => LinkCounters::bump(&c.heartbeats_sent),
            _ => 0,
        };
        Ok(())
    }

    /// Records the round trip when `acked` is the pending setpoint.
    fn note_ack(&self, acked: u32) {
        if acked == 0 {
            return;
        }
        let slot = &self.pending_rtt[acked as usize % RTT_SLOTS];
        let p = slot.load(Ordering::Acquire);
        if (p >> 32) as u32 == acked
            && slot
                .compare_exchange(p, 0, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
        {
            let us = (self.now_us() as u32).wrapping_sub(p as u32);
            lock(&self.rtt).record(Duration::from_micros(u64::from(us)));
        }
    }

    fn stats(&self) -> LinkStats {
        self.counters.snapshot()
    }

    /// Takes one feedback timestamp into the clock offset: every sample is the true offset
    /// minus that message's delay, so the largest (relaxed for drift) is the best estimate.
    fn note_clock(&self, controller_us: u64, received_us: u64) {
        let sample = controller_us as i64 - received_us as i64;
        let prev = self.clock_offset_us.load(Ordering::Relaxed);
        let since = received_us.saturating_sub(self.clock_updated_us.load(Ordering::Relaxed));
        self.clock_offset_us
            .store(next_offset(prev, sample, since), Ordering::Relaxed);
        self.clock_updated_us.store(received_us, Ordering::Relaxed);
    }

    fn controller_now_us(&self) -> Option<u64> {
        match self.clock_offset_us.load(Ordering::Relaxed) {
            NO_OFFSET => None,
            offset => u64::try_from(self.now_us() as i64 + offset).ok(),
        }
    }

    fn round_trip(&self) -> RoundTrip {
        let h = lock(&self.rtt);
        RoundTrip {
            count: h.count(),
            p50: h.quantile(0.5),
            p99: h.quantile(0.99),
            max: h.max(),
        }
    }
}

/// The offset estimate after one more sample, `since_us` after the previous one.
fn next_offset(prev: i64, sample: i64, since_us: u64) -> i64 {
    if prev == NO_OFFSET {
        return sample;
    }
    let relax = i64::try_from(since_us).unwrap_or(i64::MAX / 2) * CLOCK_RELAX_US_PER_S / 1_000_000;
    prev.saturating_sub(relax).max(sample)
}

/// A read-only handle on a link, for reporting from another thread (the arm itself moves
/// into the pipeline).
#[derive(Clone)]
pub struct LinkMonitor(Arc<Shared>);

impl LinkMonitor {
    /// Where the link stands.
    pub fn status(&self) -> LinkStatus {
        self.0.status()
    }
    /// The counters so far.
    pub fn stats(&self) -> LinkStats {
        self.0.stats()
    }
    /// Setpoint → state round trips so far.
    pub fn round_trip(&self) -> RoundTrip {
        self.0.round_trip()
    }
    /// Why the link failed for good, if it did.
    pub fn failure(&self) -> Option<String> {
        lock(&self.0.failure).clone()
    }
    /// Warnings found when opening (e.g. a slow USB-serial latency timer).
    pub fn warnings(&self) -> &[String] {
        &self.0.warnings
    }
    /// How long the latest outage lasted, from the loss to the new session.
    pub fn last_outage(&self) -> Option<Duration> {
        match self.0.last_outage_us.load(Ordering::Relaxed) {
            0 => None,
            us => Some(Duration::from_micros(us)),
        }
    }
    /// The device path.
    pub fn path(&self) -> &str {
        &self.0.path
    }
}

/// A supervised link to a controller: opened, shaken hands with and enabled by
/// [`open`](Self::open); kept alive, and brought back after a loss, by its thread.
pub struct SerialLink {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    last: Option<LinkFeedback>,
}

impl SerialLink {
    /// Opens the device and completes the first handshake (Hello, ConfigureLimits when
    /// configured, Enable, first feedback), retrying for up to `give_up_after`.
    pub fn open(config: SerialConfig, recorder: Option<LinkRecorder>) -> Result<Self, SerialError> {
        config.validate()?;
        let warnings: Vec<String> = latency_timer_warning(&config.path).into_iter().collect();
        for w in &warnings {
            tracing::warn!("{w}");
        }
        let shared = Arc::new(Shared {
            path: config.path.display().to_string(),
            config,
            epoch: Instant::now(),
            writer: Mutex::new(None),
            latest: ArrayQueue::new(1),
            pending_rtt: std::array::from_fn(|_| AtomicU64::new(0)),
            late_seq: AtomicU32::new(0),
            refused_seq: AtomicU32::new(0),
            status: AtomicU8::new(LinkStatus::Connecting as u8),
            session: AtomicU32::new(0),
            failure: Mutex::new(None),
            hello: Mutex::new(None),
            limits: Mutex::new(None),
            peer_version: AtomicU8::new(0),
            counters: LinkCounters::default(),
            rtt: Mutex::new(DurationHistogram::new()),
            stop: AtomicBool::new(false),
            closing: AtomicBool::new(false),
            disable_acked: AtomicBool::new(false),
            fault_seen: AtomicBool::new(false),
            recorder,
            warnings,
            last_outage_us: AtomicU64::new(0),
            clock_offset_us: AtomicI64::new(NO_OFFSET),
            clock_updated_us: AtomicU64::new(0),
            give_up_at_us: AtomicU64::new(u64::MAX),
            last_sent_us: AtomicU64::new(0),
        });
        let (tx, rx) = mpsc::channel();
        let s = shared.clone();
        // Heartbeats must never wait behind inference: the link keeps real time beside the
        // control thread (below it), on the core no inference thread may use.
        let thread = crate::rt::threads::spawn(
            "mowam-serial",
            crate::rt::ThreadRole::Io,
            crate::rt::CorePlan::of_process(),
            move || link_main(&s, tx),
        )
        .map_err(SerialError::Thread)?;
        // Wait for the first handshake, but not past a Ctrl-C: with a long give-up time an
        // absent controller would otherwise keep the process from stopping.
        let first = loop {
            match rx.recv_timeout(READ_POLL * 4) {
                Err(mpsc::RecvTimeoutError::Timeout) if crate::record::interrupted() => {
                    shared.stop.store(true, Ordering::SeqCst);
                    let _ = thread.join();
                    return Err(SerialError::Interrupted {
                        path: shared.path.clone(),
                    });
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Ok(result) => break Ok(result),
                Err(mpsc::RecvTimeoutError::Disconnected) => break Err(()),
            }
        };
        let link = Self {
            shared,
            thread: Some(thread),
            last: None,
        };
        match first {
            Ok(Ok(())) => Ok(link),
            Ok(Err(e)) => Err(e),
            Err(()) => Err(SerialError::NotConnected {
                path: link.shared.path.clone(),
                reason: "the link thread stopped".into(),
                waited_ms: link.shared.epoch.elapsed().as_millis() as u64,
            }),
        }
    }

    /// Sends one message if the link is up; counted either way.
    pub fn send(&self, msg: &HostMessage) -> Result<(), SendError> {
        self.shared.send(msg, true)
    }

    /// The newest state feedback (possibly from an earlier session; compare
    /// [`LinkFeedback::session`] with [`session`](Self::session)).
    pub fn latest(&mut self) -> Option<&LinkFeedback> {
        while let Some(f) = self.shared.latest.pop() {
            self.last = Some(f);
        }
        self.last.as_ref()
    }

    /// The controller's clock now (µs), estimated from this session's feedback; `None` before
    /// any.
    pub fn controller_now_us(&self) -> Option<u64> {
        self.shared.controller_now_us()
    }

    /// The current session (changes with every handshake).
    pub fn session(&self) -> u32 {
        self.shared.session.load(Ordering::SeqCst)
    }

    /// Where the link stands.
    pub fn status(&self) -> LinkStatus {
        self.shared.status()
    }

    /// Why the link failed for good, if it did.
    pub fn failure(&self) -> Option<String> {
        lock(&self.shared.failure).clone()
    }

    /// The controller's hello from the latest handshake.
    pub fn controller(&self) -> Option<ControllerHello> {
        *lock(&self.shared.hello)
    }

    /// The controller's hard limits and the limits in force, from the latest handshake.
    pub fn limits(&self) -> Option<ControllerLimits> {
        lock(&self.shared.limits).clone()
    }

    /// The counters so far.
    pub fn stats(&self) -> LinkStats {
        self.shared.stats()
    }

    /// Setpoint → state round trips so far.
    pub fn round_trip(&self) -> RoundTrip {
        self.shared.round_trip()
    }

    /// A handle for reading status and counters from elsewhere.
    pub fn monitor(&self) -> LinkMonitor {
        LinkMonitor(self.shared.clone())
    }

    /// The highest setpoint seq refused as `Late` so far (0: none).
    pub fn late_seq(&self) -> u32 {
        self.shared.late_seq.load(Ordering::Relaxed)
    }

    /// The highest setpoint seq refused for any reason so far (0: none).
    pub fn refused_seq(&self) -> u32 {
        self.shared.refused_seq.load(Ordering::Relaxed)
    }

    pub(crate) fn count_dropped_command(&self) {
        LinkCounters::bump(&self.shared.counters.commands_dropped);
    }

    /// Disables the controller (if the link is up), stops the thread and closes the device.
    pub fn close(mut self) -> LinkStats {
        self.shutdown();
        self.stats()
    }

    fn shutdown(&mut self) {
        if let Some(t) = self.thread.take() {
            // The clean end of a run: motion off, then the port closed. The controller's
            // answer (feedback saying Disabled) must not read as a lost session.
            self.shared.closing.store(true, Ordering::SeqCst);
            if self.shared.send(&HostMessage::Disable, true).is_ok() {
                // Keep reading until the controller confirms motion is off, so the run ends
                // knowing it (the link thread sees the Ack).
                let until = Instant::now() + self.shared.config.handshake_timeout;
                while !self.shared.disable_acked.load(Ordering::SeqCst)
                    && Instant::now() < until
                    && !t.is_finished()
                {
                    thread::sleep(READ_POLL / 5);
                }
                if !self.shared.disable_acked.load(Ordering::SeqCst) {
                    tracing::warn!(
                        "the controller on {} did not acknowledge Disable within {} ms; its watchdog will hold the arm",
                        self.shared.path,
                        self.shared.config.handshake_timeout.as_millis()
                    );
                }
            }
            self.shared.stop.store(true, Ordering::SeqCst);
            let _ = t.join();
        }
    }
}

impl Drop for SerialLink {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The receiving half of an open device.
struct Rx {
    port: Box<dyn SerialPort>,
    decoder: Decoder<ControllerMessage>,
    buf: [u8; 512],
    session: u32,
    last_feedback_seq: Option<u32>,
}

impl Rx {
    /// Reads once (waiting up to [`READ_POLL`]); each intact message goes to `on_msg`, state
    /// feedback then into the latest-state slot. Damaged frames are counted and recorded.
    fn pump(
        &mut self,
        shared: &Shared,
        on_msg: &mut dyn FnMut(&ControllerMessage),
    ) -> io::Result<()> {
        let n = match self.port.read(&mut self.buf) {
            Ok(0) => {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "the device closed",
                ))
            }
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) =>
            {
                return Ok(())
            }
            Err(e) => return Err(e),
        };
        let c = &shared.counters;
        c.bytes_received.fetch_add(n as u64, Ordering::Relaxed);
        for result in self.decoder.feed(&self.buf[..n]) {
            let msg = match result {
                Ok(msg) => msg,
                Err(e) => {
                    if let DecodeError::VersionMismatch { got, .. } = e {
                        shared.peer_version.store(got, Ordering::Relaxed);
                    }
                    let total = c.reject(e);
                    tracing::debug!("serial frame rejected: {e}");
                    shared.event(LinkEvent::FrameRejected, total);
                    continue;
                }
            };
            LinkCounters::bump(&c.frames_received);
            match &msg {
                ControllerMessage::Ack(a) => {
                    LinkCounters::bump(&c.acks);
                    if a.of == HostMessageType::Disable && shared.closing.load(Ordering::SeqCst) {
                        shared.disable_acked.store(true, Ordering::SeqCst);
                    }
                }
                ControllerMessage::Nak(n) => {
                    LinkCounters::bump(&c.naks);
                    if n.reason == NakReason::Late {
                        LinkCounters::bump(&c.naks_late);
                        shared.late_seq.fetch_max(n.seq, Ordering::Relaxed);
                    }
                    if n.of == HostMessageType::JointSetpoint as u8 {
                        shared.refused_seq.fetch_max(n.seq, Ordering::Relaxed);
                    }
                    tracing::debug!(
                        "controller nak: {:?} of 0x{:02x} seq {}",
                        n.reason,
                        n.of,
                        n.seq
                    );
                }
                _ => {}
            }
            on_msg(&msg);
            if let ControllerMessage::State(fb) = msg {
                LinkCounters::bump(&c.feedback_received);
                if let Some(prev) = self.last_feedback_seq {
                    let gap = fb.seq.wrapping_sub(prev).wrapping_sub(1);
                    // A huge "gap" is a controller that restarted its counter, not loss.
                    if gap > 0 && gap < 1 << 16 {
                        c.feedback_gaps.fetch_add(u64::from(gap), Ordering::Relaxed);
                    }
                }
                self.last_feedback_seq = Some(fb.seq);
                shared.note_ack(fb.last_setpoint_seq);
                shared.note_clock(fb.controller_time_us, shared.now_us());
                shared.latest.force_push(LinkFeedback {
                    state: fb,
                    received_at: Instant::now(),
                    session: self.session,
                });
            }
        }
        Ok(())
    }
}

fn open_port(config: &SerialConfig) -> Result<Rx, serialport::Error> {
    let path = config.path.to_string_lossy();
    let poll = READ_POLL
        .min(config.heartbeat_period / 2)
        .max(Duration::from_millis(1));
    let reader = serialport::new(path, config.baud).timeout(poll).open()?;
    // Bytes from before this session (an earlier run, boot chatter) would only be rejected.
    let _ = reader.clear(ClearBuffer::Input);
    Ok(Rx {
        port: reader,
        decoder: Decoder::new(),
        buf: [0; 512],
        session: 0,
        last_feedback_seq: None,
    })
}

enum HandshakeError {
    /// Try again (after reopening the device when `port_broken`).
    Retry { reason: String, port_broken: bool },
    /// The controller cannot be used; retrying will not help.
    Fatal(String),
    /// The link is being closed.
    Stopped,
}

/// The handshake stopped because the link's give-up time came.
fn gave_up(what: &str) -> HandshakeError {
    HandshakeError::Retry {
        reason: format!("no answer to {what} before the give-up time"),
        port_broken: false,
    }
}

/// Sends `msg` up to [`HANDSHAKE_TRIES`] times, each time reading for `handshake_timeout`
/// until `answer` recognises the reply.
fn exchange<T>(
    shared: &Shared,
    rx: &mut Rx,
    msg: &HostMessage,
    what: &str,
    mut answer: impl FnMut(&ControllerMessage) -> Option<Result<T, HandshakeError>>,
) -> Result<T, HandshakeError> {
    for _ in 0..HANDSHAKE_TRIES {
        if let Err(e) = shared.send(msg, false) {
            return Err(HandshakeError::Retry {
                reason: format!("cannot send {what}: {e}"),
                port_broken: true,
            });
        }
        let deadline = Instant::now() + shared.config.handshake_timeout;
        let mut got = None;
        while got.is_none() && Instant::now() < deadline {
            if shared.stop.load(Ordering::SeqCst) {
                return Err(HandshakeError::Stopped);
            }
            if shared.past_give_up() {
                return Err(gave_up(what));
            }
            rx.pump(shared, &mut |m| {
                if got.is_none() {
                    got = answer(m);
                }
            })
            .map_err(|e| HandshakeError::Retry {
                reason: format!("the device failed during the handshake: {e}"),
                port_broken: true,
            })?;
            let peer = shared.peer_version.load(Ordering::Relaxed);
            if peer != 0 && got.is_none() {
                // It answers, in a language this host does not speak: waiting cannot help.
                return Err(HandshakeError::Fatal(format!(
                    "it speaks protocol version {peer}, this host speaks version {PROTOCOL_VERSION}; flash a firmware of version {PROTOCOL_VERSION} (docs/firmware-protocol.md §6)"
                )));
            }
        }
        if let Some(result) = got {
            return result;
        }
    }
    Err(HandshakeError::Retry {
        reason: format!(
            "no answer to {what} ({HANDSHAKE_TRIES} tries, {} ms each)",
            shared.config.handshake_timeout.as_millis()
        ),
        port_broken: false,
    })
}

/// Hello (a new session), ConfigureLimits if configured, Enable, then the first feedback of
/// the enabled session, so the arm has measured joints to start from.
fn handshake(
    shared: &Shared,
    rx: &mut Rx,
    session: u32,
) -> Result<ControllerHello, HandshakeError> {
    rx.session = session;
    rx.last_feedback_seq = None;
    shared.peer_version.store(0, Ordering::Relaxed);
    // A new session (a recovery the operator allowed) may be spoken to again.
    shared.fault_seen.store(false, Ordering::SeqCst);
    // A new session may be a new controller clock (after a reboot): learn it afresh.
    shared.clock_offset_us.store(NO_OFFSET, Ordering::Relaxed);
    shared.session.store(session, Ordering::SeqCst);
    if let Some(port) = lock(&shared.writer).as_mut() {
        // A lone delimiter ends whatever partial frame the controller holds.
        let _ = port.write_all(&[0]);
    }
    let hello = exchange(
        shared,
        rx,
        &HostMessage::Hello(Hello { session }),
        "Hello",
        |m| match m {
            ControllerMessage::Hello(h) if h.session == session => Some(Ok(*h)),
            _ => None,
        },
    )?;
    check_hello(&shared.config, &hello).map_err(HandshakeError::Fatal)?;
    *lock(&shared.hello) = Some(hello);
    let which = LimitsKind::Hard;
    let hard = exchange(
        shared,
        rx,
        &HostMessage::GetLimits(which),
        "GetLimits",
        |m| match m {
            ControllerMessage::Limits(r) if r.which == which => Some(Ok(r.limits.clone())),
            ControllerMessage::Nak(n) if n.of == HostMessageType::GetLimits as u8 => {
                Some(Err(session_gone(n.reason).unwrap_or_else(|| {
                    HandshakeError::Fatal(format!(
                        "it refused to report its hard limits ({})",
                        n.reason
                    ))
                })))
            }
            _ => None,
        },
    )?;
    if let Err(e) = hard.validate() {
        return Err(HandshakeError::Fatal(format!(
            "its hard limits are inconsistent: {e}"
        )));
    }
    let in_force = match &shared.config.limits {
        None => {
            check_watchdog(&shared.config, &hard).map_err(HandshakeError::Fatal)?;
            hard.clone()
        }
        Some(wanted) => {
            // Never looser than the hard limits, so the controller cannot refuse them as such.
            let limits = hard.intersect(wanted).map_err(|e| {
                HandshakeError::Fatal(format!(
                    "the host's limits and its hard limits leave nothing to move in: {e}"
                ))
            })?;
            // Refused before anything is configured: the watchdog time is known from GetLimits.
            check_watchdog(&shared.config, &limits).map_err(HandshakeError::Fatal)?;
            let msg = HostMessage::ConfigureLimits(limits.clone());
            exchange(shared, rx, &msg, "ConfigureLimits", |m| match m {
                ControllerMessage::Ack(a) if a.of == HostMessageType::ConfigureLimits => {
                    Some(Ok(()))
                }
                ControllerMessage::Nak(n) if n.of == HostMessageType::ConfigureLimits as u8 => {
                    if let Some(retry) = session_gone(n.reason) {
                        return Some(Err(retry));
                    }
                    let detail = match LimitsError::from_detail(n.seq) {
                        Some(e) if n.reason == NakReason::InvalidLimits => format!(": {e}"),
                        _ => String::new(),
                    };
                    Some(Err(HandshakeError::Fatal(format!(
                        "it refused the limits ({}){detail}",
                        n.reason
                    ))))
                }
                _ => None,
            })?;
            let stricter = hard_wins(wanted, &limits);
            if !stricter.is_empty() {
                let more = match stricter.len() {
                    n if n > 4 => format!(" and {} more", n - 4),
                    _ => String::new(),
                };
                tracing::info!(
                    "controller on {}: its hard limits are stricter than the host's on {}{more}; those are in force",
                    shared.path,
                    stricter[..stricter.len().min(4)].join(", ")
                );
            }
            limits
        }
    };
    *lock(&shared.limits) = Some(ControllerLimits { hard, in_force });
    exchange(shared, rx, &HostMessage::Enable, "Enable", |m| match m {
        ControllerMessage::Ack(a) if a.of == HostMessageType::Enable => Some(Ok(())),
        ControllerMessage::Nak(n) if n.of == HostMessageType::Enable as u8 => {
            Some(Err(HandshakeError::Retry {
                reason: format!("the controller refused Enable ({:?})", n.reason),
                port_broken: false,
            }))
        }
        _ => None,
    })?;
    let deadline = Instant::now() + shared.config.handshake_timeout * HANDSHAKE_TRIES;
    let mut enabled = false;
    while !enabled {
        if shared.past_give_up() {
            return Err(gave_up("the first feedback after Enable"));
        }
        if Instant::now() > deadline {
            return Err(HandshakeError::Retry {
                reason: "no state feedback after Enable".into(),
                port_broken: false,
            });
        }
        if shared.stop.load(Ordering::SeqCst) {
            return Err(HandshakeError::Stopped);
        }
        rx.pump(shared, &mut |m| {
            if let ControllerMessage::State(fb) = m {
                enabled |= matches!(fb.mode, Mode::Tracking | Mode::Holding);
            }
        })
        .map_err(|e| HandshakeError::Retry {
            reason: format!("the device failed during the handshake: {e}"),
            port_broken: true,
        })?;
    }
    Ok(hello)
}

/// A Nak `NoSession` in the middle of a handshake: the controller lost the session the Hello
/// opened (it rebooted after answering): start again, it is not the controller's verdict.
fn session_gone(reason: NakReason) -> Option<HandshakeError> {
    (reason == NakReason::NoSession).then(|| HandshakeError::Retry {
        reason: "the controller lost the session during the handshake (it restarted?)".into(),
        port_broken: false,
    })
}

/// The controller's Hello values this host cannot work with (the values are well formed;
/// whether they suit is the host's call, docs/firmware-protocol.md §4).
fn check_hello(config: &SerialConfig, hello: &ControllerHello) -> Result<(), String> {
    if let Some(n) = config.expected_joints {
        if hello.joint_count != n {
            return Err(format!(
                "it has {} joints; this arm needs {n}",
                hello.joint_count
            ));
        }
    }
    if !hello.capabilities.contains(Capabilities::JOINT_SETPOINTS) {
        return Err("it does not accept joint setpoints, which this host sends".into());
    }
    if hello.setpoint_capacity == 0 {
        return Err("it buffers no setpoints (setpoint_capacity 0)".into());
    }
    if hello.tick_period_us == 0 || hello.feedback_period_us == 0 {
        return Err(format!(
            "it reports a tick period of {} µs and a feedback period of {} µs; both must be positive",
            hello.tick_period_us, hello.feedback_period_us
        ));
    }
    let feedback = Duration::from_micros(u64::from(hello.feedback_period_us));
    if config.link_timeout < feedback * 2 {
        return Err(format!(
            "it sends state feedback every {} ms, so a link timeout of {} ms would declare the link lost between two reports; set timeout_ms to at least {} ms",
            feedback.as_millis(),
            config.link_timeout.as_millis(),
            (feedback * 2).as_millis()
        ));
    }
    Ok(())
}

/// The fields where the limits sent differ from the host's own: where the controller's hard
/// limit is the stricter one (watchdog times excepted: the host leaves those to the firmware).
fn hard_wins(wanted: &Limits, sent: &Limits) -> Vec<String> {
    wanted
        .fields()
        .zip(sent.fields())
        .filter(|((field, a), (_, b))| {
            a != b && !matches!(field, LimitField::HoldAfter | LimitField::FaultAfter)
        })
        .map(|((field, _), _)| field.to_string())
        .collect()
}

/// The heartbeat period must keep the watchdog in force fed with room for a lost heartbeat.
fn check_watchdog(config: &SerialConfig, limits: &Limits) -> Result<(), String> {
    let hold = Duration::from_micros(u64::from(limits.watchdog.hold_after_us));
    if config.heartbeat_period * 2 > hold {
        return Err(format!(
            "its watchdog holds the arm after {} ms without a heartbeat, and heartbeat_ms={} is more than half of that; set heartbeat_ms to at most {}",
            hold.as_millis(),
            config.heartbeat_period.as_millis(),
            (hold / 2).as_millis()
        ));
    }
    Ok(())
}

enum Served {
    Stopped,
    Lost {
        reason: String,
        port_broken: bool,
        /// The controller faulted (a latched fault: code, detail).
        fault: Option<(FaultCode, u32)>,
    },
    /// The run cannot go on (unusable feedback that persisted): fail, stop feeding the
    /// watchdog.
    Failed(String),
}

/// What a fault code means, for the message that stops the run.
fn fault_meaning(code: FaultCode) -> String {
    match code {
        FaultCode::NONE => "no fault code was reported".into(),
        FaultCode::WATCHDOG_TIMEOUT => {
            "watchdog timeout: no setpoint or heartbeat reached the controller in time".into()
        }
        FaultCode::INVALID_MEASUREMENT => {
            "invalid measurement: the firmware measured a non-finite or wrongly sized state".into()
        }
        c if c.is_firmware() => format!(
            "firmware fault {:#06x}: see the controller firmware's documentation",
            c.0
        ),
        c => format!("code {:#06x}, reserved by this protocol version", c.0),
    }
}

/// Why a state feedback cannot be used, if it cannot.
fn unusable(fb: &StateFeedback, joint_count: Option<u8>) -> Option<(&'static str, bool)> {
    if let Some(n) = joint_count {
        if fb.joints.len() != usize::from(n) {
            return Some(("a joint count other than the handshake's", true));
        }
    }
    let finite = fb.gripper.is_finite()
        && fb
            .joints
            .iter()
            .all(|j| j.position.is_finite() && j.velocity.is_finite());
    (!finite).then_some(("a non-finite position, velocity or gripper value", false))
}

/// Runs an enabled session until it is lost or the link is closed.
fn serve(shared: &Shared, rx: &mut Rx, sup: &mut Supervisor) -> Served {
    let joint_count = lock(&shared.hello).map(|h| h.joint_count);
    // Since when every state feedback has been unusable (None: the last one was fine).
    let mut bad_since: Option<Duration> = None;
    let mut bad_why = "";
    // A Nak `Faulted`, or faulted feedback, can overtake the Fault message that carries the
    // code and detail: wait for it, at most a link timeout (a latched fault must never be
    // mistaken for a lost session, whose fresh Hello would clear it).
    let mut pending_fault: Option<(Duration, FaultCode)> = None;
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Served::Stopped;
        }
        let now = shared.epoch.elapsed();
        if let Some((at, code)) = pending_fault {
            if now.saturating_sub(at) >= shared.config.link_timeout {
                return Served::Lost {
                    reason: format!(
                        "the controller is faulted (code {}, no Fault message)",
                        code.0
                    ),
                    port_broken: false,
                    fault: Some((code, 0)),
                };
            }
        }
        if let Some(since) = bad_since {
            let timeout = shared.config.bad_feedback_timeout;
            if now.saturating_sub(since) >= timeout {
                return Served::Failed(format!(
                    "the controller's state feedback has been unusable for {} ms ({bad_why}; {} non-finite, \
                     {} with a wrong joint count so far); the host commanded Hold and stopped feeding \
                     the watchdog, so the controller holds the arm. Check the controller's sensors and \
                     firmware, then restart",
                    now.saturating_sub(since).as_millis(),
                    shared.counters.feedback_non_finite.load(Ordering::Relaxed),
                    shared.counters.feedback_wrong_joints.load(Ordering::Relaxed),
                ));
            }
        }
        let duties = sup.poll(now);
        if let Some(reason) = duties.lost {
            // Once the controller showed a fault the host sends nothing, heartbeats included,
            // so supervision may call the link lost first: it is still that fault.
            return Served::Lost {
                reason: reason.to_string(),
                port_broken: false,
                fault: pending_fault.map(|(_, code)| (code, 0)),
            };
        }
        if duties.heartbeat_missed {
            let n = LinkCounters::bump(&shared.counters.heartbeats_missed);
            shared.event(LinkEvent::HeartbeatMissed, n);
        }
        if let Some(counter) = duties.heartbeat {
            // A failed heartbeat is counted; supervision notices if they keep failing.
            let _ = shared.send(&HostMessage::Heartbeat(Heartbeat { counter }), false);
        }
        let mut lost: Option<(String, Option<(FaultCode, u32)>)> = None;
        let mut went_bad = false;
        let epoch = shared.epoch;
        let read = rx.pump(shared, &mut |m| match m {
            ControllerMessage::State(fb) => {
                // The controller is alive and talking, whatever it measured.
                sup.feedback(epoch.elapsed(), fb.last_heartbeat);
                match unusable(fb, joint_count) {
                    Some((why, wrong_count)) => {
                        let counter = if wrong_count {
                            &shared.counters.feedback_wrong_joints
                        } else {
                            &shared.counters.feedback_non_finite
                        };
                        let n = LinkCounters::bump(counter);
                        shared.event(LinkEvent::BadFeedback, n);
                        bad_why = why;
                        if bad_since.is_none() {
                            bad_since = Some(epoch.elapsed());
                            went_bad = true;
                        }
                    }
                    None => bad_since = None,
                }
                match fb.mode {
                    Mode::Faulted => {
                        shared.fault_seen.store(true, Ordering::SeqCst);
                        let at = pending_fault.map_or(epoch.elapsed(), |(at, _)| at);
                        pending_fault = Some((at, fb.fault));
                    }
                    Mode::Disabled | Mode::AwaitingHello => {
                        lost.get_or_insert((
                            "the controller left the enabled session".into(),
                            None,
                        ));
                    }
                    Mode::Tracking | Mode::Holding => {}
                }
            }
            ControllerMessage::Fault(f) => {
                shared.fault_seen.store(true, Ordering::SeqCst);
                // The Fault message carries the detail: it wins over faulted feedback.
                lost = Some((
                    format!(
                        "the controller faulted (code {}, detail {})",
                        f.code.0, f.detail
                    ),
                    Some((f.code, f.detail)),
                ));
            }
            ControllerMessage::Nak(n) => match n.reason {
                NakReason::NoSession => {
                    lost.get_or_insert((
                        "the controller has no session (it restarted)".into(),
                        None,
                    ));
                }
                NakReason::Faulted => {
                    shared.fault_seen.store(true, Ordering::SeqCst);
                    pending_fault.get_or_insert((epoch.elapsed(), FaultCode::NONE));
                }
                NakReason::NotEnabled => {
                    lost.get_or_insert((
                        format!("the controller is not enabled ({:?})", n.reason),
                        None,
                    ));
                }
                _ => {}
            },
            // Answers to handshake requests (a late duplicate, or a Hello not ours: ignored).
            ControllerMessage::Ack(_)
            | ControllerMessage::Hello(_)
            | ControllerMessage::Limits(_) => {}
        });
        if went_bad {
            // Nothing measured can be trusted: the arm holds until feedback is usable again.
            tracing::warn!(
                "unusable state feedback from the controller on {} ({bad_why}); commanding Hold",
                shared.path
            );
            let _ = shared.send(&HostMessage::Hold, false);
        }
        if let Err(e) = read {
            return Served::Lost {
                reason: format!("the device failed: {e}"),
                port_broken: true,
                fault: pending_fault.map(|(_, code)| (code, 0)),
            };
        }
        if let Some((reason, fault)) = lost {
            let fault = fault.or(pending_fault.map(|(_, code)| (code, 0)));
            if shared.closing.load(Ordering::SeqCst) && fault.is_none() {
                return Served::Stopped;
            }
            return Served::Lost {
                reason,
                port_broken: false,
                fault,
            };
        }
    }
}

/// The link thread: open, handshake, serve; after a loss, again, until closed or given up.
fn link_main(shared: &Shared, ready: mpsc::Sender<Result<(), SerialError>>) {
    let config = &shared.config;
    let mut ready = Some(ready);
    let mut sup = Supervisor::new(
        Timeouts {
            link_timeout: config.link_timeout,
            heartbeat_period: config.heartbeat_period,
            give_up_after: config.give_up_after,
        },
        shared.epoch.elapsed(),
    );
    let mut rx: Option<Rx> = None;
    let mut last_error = String::from("the device was never opened");
    // Distinct per run, so a stale hello from an earlier run is never taken for ours.
    let mut session = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.subsec_nanos());
    let mut lost_at: Option<Instant> = None;
    while !shared.stop.load(Ordering::SeqCst) {
        let now = shared.epoch.elapsed();
        if sup.should_give_up(now) {
            let waited = sup.down_for(now);
            match ready.take() {
                Some(tx) => {
                    shared.set_status(LinkStatus::Failed, true);
                    let _ = tx.send(Err(SerialError::NotConnected {
                        path: shared.path.clone(),
                        reason: last_error,
                        waited_ms: waited.as_millis() as u64,
                    }));
                }
                None => shared.fail(format!(
                    "the serial link to {} was lost {:.1} s ago and did not come back ({last_error}); \
                     the controller holds the arm on its watchdog",
                    shared.path,
                    waited.as_secs_f64()
                )),
            }
            return;
        }
        let Some(port) = rx.as_mut() else {
            match open_port(config).and_then(|r| {
                let mut w = r.port.try_clone()?;
                w.set_timeout(config.write_timeout)?;
                Ok((r, w))
            }) {
                Ok((r, w)) => {
                    *lock(&shared.writer) = Some(w);
                    rx = Some(r);
                }
                Err(e) => {
                    last_error = format!("cannot open {}: {e}", shared.path);
                    thread::sleep(config.retry_interval);
                }
            }
            continue;
        };
        session = session.wrapping_add(1).max(1);
        let give_up_at = sup.give_up_at().map_or(u64::MAX, |t| t.as_micros() as u64);
        shared.give_up_at_us.store(give_up_at, Ordering::Relaxed);
        match handshake(shared, port, session) {
            Ok(_) => {}
            Err(HandshakeError::Stopped) => break,
            Err(HandshakeError::Fatal(reason)) => {
                let e = SerialError::Incompatible {
                    path: shared.path.clone(),
                    reason,
                };
                match ready.take() {
                    Some(tx) => {
                        shared.set_status(LinkStatus::Failed, true);
                        let _ = tx.send(Err(e));
                    }
                    None => shared.fail(e.to_string()),
                }
                return;
            }
            Err(HandshakeError::Retry {
                reason,
                port_broken,
            }) => {
                LinkCounters::bump(&shared.counters.handshake_failures);
                tracing::debug!("serial handshake on {} failed: {reason}", shared.path);
                last_error = reason;
                if port_broken {
                    rx = None;
                    *lock(&shared.writer) = None;
                }
                thread::sleep(config.retry_interval);
                continue;
            }
        }
        sup.up(shared.epoch.elapsed());
        shared.give_up_at_us.store(u64::MAX, Ordering::Relaxed);
        // Gaps are measured within a session, not across an outage.
        shared.last_sent_us.store(0, Ordering::Relaxed);
        shared.set_status(LinkStatus::Up, false);
        match (ready.take(), lost_at.take()) {
            (Some(tx), _) => {
                shared.event(LinkEvent::Connected, 0);
                let _ = tx.send(Ok(()));
            }
            (None, lost) => {
                let n = LinkCounters::bump(&shared.counters.reconnects);
                let outage = lost.map_or(Duration::ZERO, |t| t.elapsed());
                shared
                    .last_outage_us
                    .store(outage.as_micros().max(1) as u64, Ordering::Relaxed);
                shared.event(LinkEvent::Reconnected, n);
                tracing::info!(
                    "serial link to {} back after {:.0} ms (new session)",
                    shared.path,
                    outage.as_secs_f64() * 1e3
                );
            }
        }
        let Some(port) = rx.as_mut() else { continue };
        match serve(shared, port, &mut sup) {
            Served::Stopped => break,
            Served::Failed(why) => {
                shared.fail(why);
                return;
            }
            Served::Lost {
                reason,
                port_broken,
                fault,
            } => {
                if let Some((code, detail)) = fault {
                    let n = LinkCounters::bump(&shared.counters.controller_faults);
                    shared.event(LinkEvent::Fault, n);
                    let recovered = shared.counters.faults_recovered.load(Ordering::Relaxed);
                    if recovered >= u64::from(config.recover_faults) {
                        // A latched fault asks for a person: no Hello (which would clear it),
                        // no more commands; the controller keeps the arm held.
                        shared.fail(format!(
                            "the controller on {} faulted and latched it: {} (detail {detail}). \
                             The arm is held by the controller; mowam sends it nothing more. Find \
                             and clear the cause, then restart the run{}",
                            shared.path,
                            fault_meaning(code),
                            if config.recover_faults == 0 {
                                " (or allow automatic recovery with ?recover_faults=N)".to_string()
                            } else {
                                format!(
                                    "; {recovered} automatic recoveries (recover_faults={}) are used up",
                                    config.recover_faults
                                )
                            }
                        ));
                        return;
                    }
                    LinkCounters::bump(&shared.counters.faults_recovered);
                    tracing::warn!(
                        "controller fault on {} ({}): clearing it with a fresh Hello as recover_faults={} allows ({} of {})",
                        shared.path,
                        fault_meaning(code),
                        config.recover_faults,
                        recovered + 1,
                        config.recover_faults
                    );
                }
                shared.set_status(LinkStatus::Lost, port_broken);
                if port_broken {
                    rx = None;
                }
                let n = LinkCounters::bump(&shared.counters.losses);
                shared.event(LinkEvent::Lost, n);
                tracing::warn!(
                    "serial link to {} lost: {reason}; the controller holds the arm on its watchdog; reconnecting",
                    shared.path
                );
                lost_at = Some(Instant::now());
                sup.down(shared.epoch.elapsed());
                last_error = reason;
            }
        }
    }
    shared.set_status(LinkStatus::Closed, true);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unusable_hello_values_are_named() {
        let config = SerialConfig::new("/dev/null");
        let good = ControllerHello {
            session: 1,
            capabilities: Capabilities::JOINT_SETPOINTS,
            joint_count: 7,
            setpoint_capacity: 32,
            tick_period_us: 1000,
            feedback_period_us: 20_000,
        };
        check_hello(&config, &good).unwrap();
        let bad = |f: fn(&mut ControllerHello), needle: &str| {
            let mut h = good;
            f(&mut h);
            let e = check_hello(&config, &h).unwrap_err();
            assert!(e.contains(needle), "{needle}: {e}");
        };
        bad(
            |h| h.capabilities = Capabilities::GRIPPER,
            "joint setpoints",
        );
        bad(|h| h.setpoint_capacity = 0, "setpoint_capacity 0");
        bad(|h| h.tick_period_us = 0, "must be positive");
        bad(|h| h.feedback_period_us = 0, "must be positive");
        bad(
            |h| h.feedback_period_us = 150_000,
            "timeout_ms to at least 300",
        );
        let mut seven = config.clone();
        seven.expected_joints = Some(6);
        assert!(check_hello(&seven, &good).unwrap_err().contains("7 joints"));
    }

    #[test]
    fn the_heartbeat_must_fit_twice_in_the_watchdog_hold_time() {
        let config = SerialConfig::new("/dev/null"); // heartbeats every 25 ms
        let mut limits = crate::robot::serial::host_limits(&Default::default(), 10.0);
        limits.watchdog.hold_after_us = 50_000;
        check_watchdog(&config, &limits).unwrap();
        limits.watchdog.hold_after_us = 40_000;
        let e = check_watchdog(&config, &limits).unwrap_err();
        assert!(e.contains("heartbeat_ms to at most 20"), "{e}");
    }

    #[test]
    fn the_fields_where_the_hard_limits_win_are_named() {
        let wanted = crate::robot::serial::host_limits(&Default::default(), 10.0);
        assert!(hard_wins(&wanted, &wanted).is_empty());
        let mut sent = wanted.clone();
        sent.joints[3].max_velocity = 1.0;
        sent.workspace.max[2] = 0.5;
        sent.watchdog.hold_after_us = 100_000;
        assert_eq!(
            hard_wins(&wanted, &sent),
            ["joint 3 max_velocity", "workspace max z"]
        );
    }

    #[test]
    fn the_clock_offset_keeps_the_least_delayed_sample_and_follows_drift() {
        // True offset 1000 µs; messages delayed by 50..5000 µs.
        let mut o = NO_OFFSET;
        for (i, delay) in [3000, 50, 4000, 5000, 200].iter().enumerate() {
            o = next_offset(o, 1000 - delay, if i == 0 { 0 } else { 20_000 });
        }
        assert!((930..=950).contains(&o), "{o}");
        // A clock running 100 ppm slower: the estimate follows within the relax rate.
        let mut o = 0;
        for s in 1..=100 {
            o = next_offset(o, -100 * s, 1_000_000);
        }
        assert!((-10_100..=-9_900).contains(&o), "{o}");
    }
}
