//! The cameras of a run as the pipeline sees them: one synchronised frame set per observation.
//!
//! [`Cameras`] is what the observation thread calls. The simulator implements it directly (it
//! renders every view from one snapshot); real sources are [`ViewSource`]s gathered by a
//! [`CameraRig`]:
//!
//! ```text
//!  mowam-cam-<view> (one per view)             mowam-observe
//!  next_frame → pooled buffer ──filled──►  ring of the last 4 frames per view
//!        ▲                                   │  anchor = the view whose newest frame is oldest;
//!        └──────────── free ◄────────────────┘  every other view: its frame nearest the anchor;
//!                                               spread > tolerance or a frame too old: rejected
//! ```
//!
//! Every frame buffer is allocated when the rig opens and moves between the lock-free queues
//! by pointer; neither thread allocates per frame. A view that stops delivering is reported,
//! the observation goes stale (the arm holds as for any stale observation), and after
//! `stall_timeout` the run ends as a robot fault naming the camera.

use std::{
    collections::VecDeque,
    sync::{
        atomic::{AtomicBool, AtomicU64, Ordering},
        Arc, Mutex,
    },
    thread::JoinHandle,
    time::Duration,
};

use crossbeam_queue::ArrayQueue;

use super::{CameraError, FrameStamp, RigSettings, SourceCounters, ViewSource};
use crate::rt::{threads, Clock, CorePlan, ThreadRole};

/// Frames kept per view for matching (the last this many).
const RING: usize = 4;
/// Frames in flight between a grabber and the rig.
const FILLED: usize = 2;
/// How long a grabber waits for a frame before it looks at its stop and attach requests.
const GRAB_POLL: Duration = Duration::from_millis(50);
/// How long [`CameraRig::attach`] waits for the grabbers to take the new clock.
const ATTACH_WAIT: Duration = Duration::from_secs(3);
/// Pause between attempts to reopen a camera that went away.
const REOPEN_EVERY: Duration = Duration::from_millis(250);
/// Default sync tolerance when no view knows its frame period.
const DEFAULT_TOLERANCE: Duration = Duration::from_millis(20);

/// The per-view counts a [`Cameras`] keeps (the observation thread adds the latencies).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ViewCounters {
    /// The view.
    pub view: String,
    /// The source, as [`ViewSource::describe`] gives it.
    pub source: String,
    /// The source's own counts (frames delivered, dropped, corrupt).
    pub source_counts: SourceCounters,
    /// Frame sets rejected because this view's frame was the furthest from the others.
    pub sync_rejections: u64,
    /// Frame sets rejected because this view's frame was older than `max_observation_age`.
    pub stale: u64,
    /// Times this view stopped delivering for longer than `stall_after`.
    pub stalls: u64,
}

/// One frame set per observation, in the bundle's view order.
pub trait Cameras: Send {
    /// Takes `clock` as the time base from now on (before each episode's first capture).
    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError>;

    /// Fills `out` (`[V, H, W, 3]`) with one frame per view and `stamps` (one per view) as of
    /// pipeline time `now`. `Ok(false)`: no new set that passes the sync rule yet (`out` may
    /// have been written). Allocation-free.
    fn capture(
        &mut self,
        now: Duration,
        out: &mut [u8],
        stamps: &mut [FrameStamp],
    ) -> Result<bool, CameraError>;

    /// Counts per view so far.
    fn counters(&self) -> Vec<ViewCounters>;

    /// One line per view: where its frames come from.
    fn describe(&self) -> Vec<String>;

    /// The projected fingertips and palm in each view as of the last capture, `(view,
    /// [left_x, left_y, right_x, right_y, palm_x, palm_y])` in pixels, where the source knows
    /// them (the simulator does; a real camera would need the hand's pose and the camera's
    /// calibration). Recorded with each observation and used to draw the predicted tracks.
    fn keypoints(&self) -> Vec<(String, [f32; 6])> {
        Vec::new()
    }

    /// Views whose source delivers JPEG frames (their recorded images are JPEG as well).
    fn jpeg_views(&self) -> Vec<String> {
        Vec::new()
    }
}

/// A frame that has been delivered: its stamp, when the grabber had it, and its pixels.
struct Frame {
    stamp: FrameStamp,
    /// Pipeline time the grabber had the converted frame (exposure → buffer latency).
    arrived: Duration,
    data: Box<[u8]>,
}

/// Reopens a view's source after it failed (an unplugged camera plugged back in).
pub type Reopen = Box<dyn FnMut() -> Result<Box<dyn ViewSource>, CameraError> + Send>;

/// What a grabber thread and the rig share.
struct GrabLink {
    filled: ArrayQueue<Frame>,
    free: ArrayQueue<Box<[u8]>>,
    stop: AtomicBool,
    /// The clock the grabber should attach to, with the epoch it belongs to.
    attach: Mutex<Option<(u64, Arc<dyn Clock>)>>,
    attached_epoch: AtomicU64,
    /// Set when the source failed; cleared when it is back.
    down: Mutex<Option<CameraError>>,
    delivered: AtomicU64,
    dropped: AtomicU64,
    corrupt: AtomicU64,
    /// Counts of sources that failed and were reopened, added to the live source's counts.
    carried: Mutex<SourceCounters>,
}

impl GrabLink {
    fn set_counts(&self, c: SourceCounters) {
        let base = self.carried.lock().map(|b| *b).unwrap_or_default();
        self.delivered
            .store(base.delivered + c.delivered, Ordering::Relaxed);
        self.dropped
            .store(base.dropped + c.dropped, Ordering::Relaxed);
        self.corrupt
            .store(base.corrupt + c.corrupt, Ordering::Relaxed);
    }

    fn counts(&self) -> SourceCounters {
        SourceCounters {
            delivered: self.delivered.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            corrupt: self.corrupt.load(Ordering::Relaxed),
        }
    }
}

/// The grabber thread's loop: pull frames into pooled buffers until stopped.
fn grab(mut source: Box<dyn ViewSource>, mut reopen: Option<Reopen>, link: Arc<GrabLink>) {
    let mut clock: Option<Arc<dyn Clock>> = None;
    let mut healthy = true;
    while !link.stop.load(Ordering::Relaxed) {
        if let Some((e, c)) = link.attach.lock().ok().and_then(|mut a| a.take()) {
            if let Err(err) = source.attach(&c) {
                mark_down(&link, err);
                healthy = false;
            }
            clock = Some(c);
            link.attached_epoch.store(e, Ordering::SeqCst);
        }
        let Some(clock_now) = clock.clone() else {
            std::thread::park_timeout(GRAB_POLL);
            continue;
        };
        if !healthy {
            // The source failed: try to open it again until stopped (a USB camera plugged
            // back in gets a fresh handle).
            std::thread::park_timeout(REOPEN_EVERY);
            let Some(again) = reopen.as_mut() else {
                continue;
            };
            if let Ok(mut fresh) = again() {
                if fresh.attach(&clock_now).is_ok() {
                    if let Ok(mut carried) = link.carried.lock() {
                        let old = source.counters();
                        carried.delivered += old.delivered;
                        carried.dropped += old.dropped;
                        carried.corrupt += old.corrupt;
                    }
                    source = fresh;
                    healthy = true;
                    if let Ok(mut d) = link.down.lock() {
                        *d = None;
                    }
                }
            }
            continue;
        }
        let mut buf = match link.free.pop() {
            Some(b) => b,
            // Every spare buffer is queued: reuse the oldest frame nobody has taken.
            None => match link.filled.pop() {
                Some(f) => f.data,
                None => {
                    std::thread::park_timeout(Duration::from_millis(1));
                    continue;
                }
            },
        };
        match source.next_frame(&mut buf, GRAB_POLL) {
            Ok(Some(stamp)) => {
                let frame = Frame {
                    stamp,
                    arrived: clock_now.now(),
                    data: buf,
                };
                if let Some(old) = link.filled.force_push(frame) {
                    let _ = link.free.push(old.data);
                }
            }
            Ok(None) => {
                let _ = link.free.push(buf);
            }
            Err(e) => {
                let _ = link.free.push(buf);
                // A stream that ended (a file, a replay) stays ended: opening it again would
                // play it again from the start.
                if matches!(e, CameraError::Ended { .. }) {
                    reopen = None;
                }
                mark_down(&link, e);
                healthy = false;
            }
        }
        link.set_counts(source.counters());
    }
}

fn mark_down(link: &GrabLink, e: CameraError) {
    tracing::warn!("{e}");
    if let Ok(mut d) = link.down.lock() {
        d.get_or_insert(e);
    }
}

/// One view of a rig.
struct RigView {
    name: String,
    describe: String,
    jpeg: bool,
    period: Option<Duration>,
    link: Arc<GrabLink>,
    thread: Option<JoinHandle<()>>,
    ring: VecDeque<Frame>,
    /// Pipeline time of the last frame seen (or of the attach), for stall detection.
    last_arrival: Duration,
    stalled: bool,
    stalls: u64,
    sync_rejections: u64,
    stale: u64,
}

impl RigView {
    fn take_new(&mut self) -> bool {
        let mut any = false;
        while let Some(f) = self.link.filled.pop() {
            if self.ring.len() == RING {
                if let Some(old) = self.ring.pop_front() {
                    let _ = self.link.free.push(old.data);
                }
            }
            self.last_arrival = self.last_arrival.max(f.arrived);
            self.ring.push_back(f);
            any = true;
        }
        any
    }
}

fn abs_diff(a: Duration, b: Duration) -> Duration {
    a.abs_diff(b)
}

/// The sync rule: which frame of each view forms the set. `frames[v]` lists the exposures of
/// the frames view `v` has; the chosen index per view goes to `chosen`. Returns the set's
/// spread, or `None` when a view has no frame. Allocation-free.
pub fn choose_set(frames: &[&[Duration]], chosen: &mut [usize]) -> Option<Duration> {
    // The anchor: the view whose newest frame is the oldest; a set can be no newer than that.
    let mut t = Duration::MAX;
    for f in frames {
        t = t.min(f.iter().max().copied()?);
    }
    if frames.is_empty() {
        return None;
    }
    let (mut lo, mut hi) = (Duration::MAX, Duration::ZERO);
    for (v, f) in frames.iter().enumerate() {
        let i = (0..f.len()).min_by_key(|&i| abs_diff(f[i], t))?;
        chosen[v] = i;
        lo = lo.min(f[i]);
        hi = hi.max(f[i]);
    }
    Some(hi - lo)
}

/// Real cameras, one [`ViewSource`] per view, each on its own grabber thread.
pub struct CameraRig {
    views: Vec<RigView>,
    frame_len: usize,
    tolerance: Duration,
    settings: RigSettings,
    max_age: Duration,
    epoch: u64,
    /// Sequence numbers of the last set published and the last rejected (not counted twice).
    last_set: Vec<u64>,
    last_rejected: Vec<u64>,
    chosen: Vec<usize>,
    exposures: Vec<[Duration; RING]>,
    counts: Vec<usize>,
    /// Per view, exposure → buffer latency of the frame in the last published set.
    buffer_latency: Vec<Duration>,
}

/// One view to open: its name, its source, and how to reopen it.
pub struct RigInput {
    /// The bundle's view name.
    pub view: String,
    /// The opened source.
    pub source: Box<dyn ViewSource>,
    /// How to open it again after it fails (`None`: it stays down).
    pub reopen: Option<Reopen>,
}

impl CameraRig {
    /// Starts a grabber per view; `frame_len` is one view's `height × width × 3` bytes,
    /// `max_age` the pipeline's `max_observation_age`.
    pub fn start(
        inputs: Vec<RigInput>,
        frame_len: usize,
        settings: RigSettings,
        max_age: Duration,
        cores: &CorePlan,
    ) -> Result<CameraRig, CameraError> {
        let mut views = Vec::with_capacity(inputs.len());
        for input in inputs {
            let buffers = RING + FILLED + 2;
            let link = Arc::new(GrabLink {
                filled: ArrayQueue::new(FILLED),
                free: ArrayQueue::new(buffers),
                stop: AtomicBool::new(false),
                attach: Mutex::new(None),
                attached_epoch: AtomicU64::new(0),
                down: Mutex::new(None),
                delivered: AtomicU64::new(0),
                dropped: AtomicU64::new(0),
                corrupt: AtomicU64::new(0),
                carried: Mutex::new(SourceCounters::default()),
            });
            for _ in 0..buffers {
                let _ = link.free.push(vec![0u8; frame_len].into_boxed_slice());
            }
            let describe = input.source.describe();
            let jpeg = input.source.is_jpeg();
            let period = input.source.frame_period();
            let name = format!("mowam-cam-{}", input.view);
            let thread = {
                let link = link.clone();
                let (source, reopen) = (input.source, input.reopen);
                threads::spawn(&name, ThreadRole::Worker, cores, move || {
                    grab(source, reopen, link)
                })
                .map_err(|e| CameraError::Device {
                    view: input.view.clone(),
                    source_name: describe.clone(),
                    message: format!("cannot start its capture thread: {e}"),
                })?
            };
            views.push(RigView {
                name: input.view,
                describe,
                jpeg,
                period,
                link,
                thread: Some(thread),
                ring: VecDeque::with_capacity(RING),
                last_arrival: Duration::ZERO,
                stalled: false,
                stalls: 0,
                sync_rejections: 0,
                stale: 0,
            });
        }
        let tolerance = settings.max_spread.unwrap_or_else(|| {
            views
                .iter()
                .filter_map(|v| v.period)
                .min()
                .map(|p| p / 2)
                .unwrap_or(DEFAULT_TOLERANCE)
        });
        let n = views.len();
        Ok(CameraRig {
            views,
            frame_len,
            tolerance,
            settings,
            max_age,
            epoch: 0,
            last_set: vec![u64::MAX; n],
            last_rejected: vec![u64::MAX; n],
            chosen: vec![0; n],
            exposures: vec![[Duration::ZERO; RING]; n],
            counts: vec![0; n],
            buffer_latency: vec![Duration::ZERO; n],
        })
    }

    /// The largest exposure spread a set may have.
    pub fn tolerance(&self) -> Duration {
        self.tolerance
    }

    /// Checks for views that stopped: reports a stall once, and fails after `stall_timeout`.
    fn check_stalls(&mut self, now: Duration) -> Result<(), CameraError> {
        for v in &mut self.views {
            let quiet = now.saturating_sub(v.last_arrival);
            if quiet > self.settings.stall_timeout {
                let why = v
                    .link
                    .down
                    .lock()
                    .ok()
                    .and_then(|d| d.as_ref().map(|e| format!(" (last error: {e})")))
                    .unwrap_or_default();
                return Err(CameraError::Device {
                    view: v.name.clone(),
                    source_name: v.describe.clone(),
                    message: format!(
                        "no frame for {:.1} s, more than [cameras] stall_timeout_ms = {}{why}; the arm was held since it stopped. Check the cable and `mowam-run cameras`",
                        quiet.as_secs_f64(),
                        self.settings.stall_timeout.as_millis()
                    ),
                });
            }
            if quiet > self.settings.stall_after && !v.stalled {
                v.stalled = true;
                v.stalls += 1;
                tracing::warn!(
                    "camera {} ({}) stopped delivering {} ms ago; the arm holds until it is back",
                    v.name,
                    v.describe,
                    quiet.as_millis()
                );
            } else if quiet <= self.settings.stall_after && v.stalled {
                v.stalled = false;
                tracing::info!("camera {} ({}) delivers again", v.name, v.describe);
            }
        }
        Ok(())
    }
}

impl Cameras for CameraRig {
    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        self.epoch += 1;
        for v in &self.views {
            if let Ok(mut a) = v.link.attach.lock() {
                *a = Some((self.epoch, clock.clone()));
            }
            if let Some(t) = &v.thread {
                t.thread().unpark();
            }
        }
        let start = std::time::Instant::now();
        for v in &mut self.views {
            while v.link.attached_epoch.load(Ordering::SeqCst) != self.epoch {
                if start.elapsed() > ATTACH_WAIT {
                    return Err(CameraError::Device {
                        view: v.name.clone(),
                        source_name: v.describe.clone(),
                        message: format!(
                            "its capture thread did not take the episode's clock within {} s",
                            ATTACH_WAIT.as_secs()
                        ),
                    });
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            // Frames of the previous episode are on another clock.
            while let Some(f) = v.link.filled.pop() {
                let _ = v.link.free.push(f.data);
            }
            while let Some(f) = v.ring.pop_front() {
                let _ = v.link.free.push(f.data);
            }
            v.last_arrival = clock.now();
            v.stalled = false;
        }
        self.last_set.fill(u64::MAX);
        self.last_rejected.fill(u64::MAX);
        Ok(())
    }

    fn capture(
        &mut self,
        now: Duration,
        out: &mut [u8],
        stamps: &mut [FrameStamp],
    ) -> Result<bool, CameraError> {
        for v in &mut self.views {
            v.take_new();
        }
        self.check_stalls(now)?;
        if self.views.iter().any(|v| v.ring.is_empty()) {
            return Ok(false);
        }
        for (v, view) in self.views.iter().enumerate() {
            self.counts[v] = view.ring.len();
            for (i, f) in view.ring.iter().enumerate() {
                self.exposures[v][i] = f.stamp.exposure;
            }
        }
        // Fixed-size views of the exposure lists: no allocation.
        let mut lists: [&[Duration]; crate::bundle::MAX_VIEWS] = [&[]; crate::bundle::MAX_VIEWS];
        let n = self.views.len();
        for (v, list) in lists.iter_mut().enumerate().take(n) {
            *list = &self.exposures[v][..self.counts[v]];
        }
        let Some(spread) = choose_set(&lists[..n], &mut self.chosen) else {
            return Ok(false);
        };
        let same_as = |set: &[u64], views: &[RigView], chosen: &[usize]| {
            views
                .iter()
                .zip(chosen)
                .zip(set)
                .all(|((v, &i), &s)| v.ring[i].stamp.sequence == s)
        };
        if same_as(&self.last_set, &self.views, &self.chosen) {
            return Ok(false);
        }
        let oldest = (0..n)
            .map(|v| self.views[v].ring[self.chosen[v]].stamp.exposure)
            .min()
            .unwrap_or_default();
        let too_old = now.saturating_sub(oldest) > self.max_age;
        if spread > self.tolerance && !too_old {
            // The anchor's next frame may simply not be here yet (the other views ran ahead by
            // less than a frame): that is waiting, not a rejection. Only a view overdue by
            // half a frame or more holds the set back.
            let (newest, period) = self
                .views
                .iter()
                .map(|v| {
                    (
                        v.ring.back().map_or(Duration::ZERO, |f| f.stamp.exposure),
                        v.period.unwrap_or(self.tolerance * 2),
                    )
                })
                .min_by_key(|(t, _)| *t)
                .unwrap_or_default();
            if now.saturating_sub(newest) <= period + period / 2 {
                return Ok(false);
            }
        }
        if spread > self.tolerance || too_old {
            if !same_as(&self.last_rejected, &self.views, &self.chosen) {
                for v in 0..n {
                    self.last_rejected[v] = self.views[v].ring[self.chosen[v]].stamp.sequence;
                }
                // Blame the view holding the set back: too old, the one with the oldest
                // frame; too wide, the one whose newest frame is the oldest (the anchor), as
                // no frame of the others is near it.
                let blame = (0..n)
                    .min_by_key(|&v| {
                        let ring = &self.views[v].ring;
                        if too_old {
                            ring[self.chosen[v]].stamp.exposure
                        } else {
                            ring.back().map_or(Duration::ZERO, |f| f.stamp.exposure)
                        }
                    })
                    .unwrap_or(0);
                if too_old {
                    self.views[blame].stale += 1;
                } else {
                    self.views[blame].sync_rejections += 1;
                }
            }
            return Ok(false);
        }
        for (v, (dst, stamp)) in out
            .chunks_exact_mut(self.frame_len)
            .zip(stamps.iter_mut())
            .enumerate()
            .take(n)
        {
            let f = &self.views[v].ring[self.chosen[v]];
            dst.copy_from_slice(&f.data);
            *stamp = f.stamp;
            self.last_set[v] = f.stamp.sequence;
            self.buffer_latency[v] = f.arrived.saturating_sub(f.stamp.exposure);
        }
        Ok(true)
    }

    fn counters(&self) -> Vec<ViewCounters> {
        self.views
            .iter()
            .map(|v| ViewCounters {
                view: v.name.clone(),
                source: v.describe.clone(),
                source_counts: v.link.counts(),
                sync_rejections: v.sync_rejections,
                stale: v.stale,
                stalls: v.stalls,
            })
            .collect()
    }

    fn describe(&self) -> Vec<String> {
        self.views
            .iter()
            .map(|v| format!("{}: {}", v.name, v.describe))
            .collect()
    }

    fn jpeg_views(&self) -> Vec<String> {
        self.views
            .iter()
            .filter(|v| v.jpeg)
            .map(|v| v.name.clone())
            .collect()
    }
}

impl CameraRig {
    /// Per view, from exposure to the grabber having the converted frame, for the frames of
    /// the last published set (what `cameras check` reports).
    pub fn buffer_latencies(&self) -> &[Duration] {
        &self.buffer_latency
    }
}

impl Drop for CameraRig {
    fn drop(&mut self) {
        for v in &self.views {
            v.link.stop.store(true, Ordering::SeqCst);
            if let Some(t) = &v.thread {
                t.thread().unpark();
            }
        }
        for v in &mut self.views {
            if let Some(t) = v.thread.take() {
                let _ = t.join();
            }
        }
    }
}

/// A rig shared between episodes: each episode's observation thread borrows it through this
/// handle (one user at a time, so the lock is never contended).
#[derive(Clone)]
pub struct SharedRig(pub Arc<Mutex<CameraRig>>);

impl SharedRig {
    /// Wraps a rig.
    pub fn new(rig: CameraRig) -> SharedRig {
        SharedRig(Arc::new(Mutex::new(rig)))
    }

    fn with<T>(&self, f: impl FnOnce(&mut CameraRig) -> T) -> T {
        let mut guard = match self.0.lock() {
            Ok(g) => g,
            // A panic elsewhere while holding it leaves the rig usable: its state is counters
            // and buffers.
            Err(poisoned) => poisoned.into_inner(),
        };
        f(&mut guard)
    }
}

impl Cameras for SharedRig {
    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        self.with(|r| r.attach(clock))
    }

    fn capture(
        &mut self,
        now: Duration,
        out: &mut [u8],
        stamps: &mut [FrameStamp],
    ) -> Result<bool, CameraError> {
        self.with(|r| r.capture(now, out, stamps))
    }

    fn counters(&self) -> Vec<ViewCounters> {
        self.with(|r| r.counters())
    }

    fn describe(&self) -> Vec<String> {
        self.with(|r| r.describe())
    }

    fn jpeg_views(&self) -> Vec<String> {
        self.with(|r| r.jpeg_views())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: &[u64]) -> Vec<Duration> {
        v.iter().map(|&m| Duration::from_millis(m)).collect()
    }

    #[test]
    fn a_set_takes_each_views_frame_nearest_the_oldest_newest_frame() {
        // 30 fps view and a 15 fps view, unsynchronised: the slow view's newest frame (t=100)
        // is the anchor; the fast view's frame at 99 is nearest, not its newest (123).
        let fast = ms(&[66, 99, 123]);
        let slow = ms(&[33, 100]);
        let mut chosen = [0; 2];
        let spread = choose_set(&[&fast, &slow], &mut chosen).unwrap();
        assert_eq!(chosen, [1, 1]);
        assert_eq!(spread, Duration::from_millis(1));
        // A view with no frames: no set.
        assert!(choose_set(&[&fast, &[]], &mut chosen).is_none());
    }

    #[test]
    fn a_lagging_view_makes_a_wide_set() {
        let fresh = ms(&[200, 233, 266]);
        let lagging = ms(&[100]);
        let mut chosen = [0; 2];
        let spread = choose_set(&[&fresh, &lagging], &mut chosen).unwrap();
        assert_eq!(chosen, [0, 0]);
        assert_eq!(spread, Duration::from_millis(100));
    }
}
