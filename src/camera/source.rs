//! What every camera source is: one view's frames, converted into the bundle's layout, each with
//! the time its exposure happened on the pipeline's clock and the driver's sequence number.
//!
//! A source owns its buffers (the driver's, its decoder's, its converter's), all allocated when
//! it is opened; [`ViewSource::next_frame`] writes into a caller-owned slice and allocates
//! nothing. Timestamps are the driver's (V4L2's `VIDIOC_DQBUF` time, a GStreamer buffer's PTS),
//! mapped once per episode onto the pipeline clock by [`MonotonicMap`], so observation age is
//! measured from when the light hit the sensor, not from when the capture call returned.

use std::{sync::Arc, time::Duration};

use crate::rt::Clock;

/// When a frame was taken and which one it was.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameStamp {
    /// Exposure (or driver) time on the pipeline clock: time since the run clock's zero.
    pub exposure: Duration,
    /// The source's frame sequence number; a gap between two delivered frames is frames the
    /// driver or pipeline dropped.
    pub sequence: u64,
}

/// A source's running counts, since it was opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SourceCounters {
    /// Frames delivered to the caller.
    pub delivered: u64,
    /// Frames lost before they reached us (sequence gaps, frames overwritten in a full queue).
    pub dropped: u64,
    /// Frames that arrived but could not be decoded (corrupt or truncated MJPEG, a short
    /// buffer): dropped and counted, never passed on.
    pub corrupt: u64,
}

/// A camera that cannot be opened or stopped working. Each message names the view and the
/// device or pipeline.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// The configuration cannot work (unknown source kind, unsupported format, a size the
    /// device does not offer, a view the bundle does not have): bad input, exit 2.
    #[error("camera {view}: {message}")]
    Config {
        /// The view.
        view: String,
        /// What is wrong and what to do.
        message: String,
    },
    /// The device or pipeline failed (missing device, unplugged, an I/O error, a pipeline
    /// error message): a robot-side fault, exit 6.
    #[error("camera {view} ({source_name}): {message}")]
    Device {
        /// The view.
        view: String,
        /// The device path or source string.
        source_name: String,
        /// What happened.
        message: String,
    },
    /// The source has nothing more to give (a replayed recording or a video file that ended).
    #[error("camera {view} ({source_name}): no more frames ({message})")]
    Ended {
        /// The view.
        view: String,
        /// The source.
        source_name: String,
        /// Why.
        message: String,
    },
}

impl CameraError {
    /// Whether this is a setting that cannot work (exit 2) rather than hardware (exit 6).
    pub fn is_config(&self) -> bool {
        matches!(self, CameraError::Config { .. })
    }
}

/// One view's frames.
pub trait ViewSource: Send {
    /// Writes the newest frame not yet returned into `out` (`height × width × 3` RGB in the
    /// bundle's size, fitted with the bundle's resize mode) and returns its stamp. When no
    /// new frame is there, waits up to `timeout` for one; `Ok(None)` when none came (a stalled
    /// camera is the caller's to judge). Frames older than the newest are skipped and count
    /// as neither dropped nor corrupt; a corrupt frame is counted and skipped. Allocates
    /// nothing.
    fn next_frame(
        &mut self,
        out: &mut [u8],
        timeout: Duration,
    ) -> Result<Option<FrameStamp>, CameraError>;

    /// Maps the source's timestamps onto `clock` from now on and discards frames queued before
    /// (called before every episode, whose clock starts at zero).
    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError>;

    /// The nominal time between frames (from the negotiated rate), if known.
    fn frame_period(&self) -> Option<Duration>;

    /// Counts since the source was opened.
    fn counters(&self) -> SourceCounters;

    /// One line for the terminal: kind, device or pipeline, format, size and rate.
    fn describe(&self) -> String;

    /// Whether the source delivers JPEG frames (as negotiated when it opened): a recording
    /// then stores its images as JPEG too (`foxglove.CompressedImage`).
    fn is_jpeg(&self) -> bool {
        false
    }
}

/// Maps CLOCK_MONOTONIC timestamps (what V4L2 and GStreamer's system clock give) onto a
/// pipeline clock: one offset sampled at [`MonotonicMap::sample`]. The run clock is an
/// `Instant`, which is CLOCK_MONOTONIC on Linux, so the offset does not drift.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MonotonicMap {
    /// CLOCK_MONOTONIC time at the pipeline clock's zero, ns (may be negative in theory, so
    /// signed).
    zero_ns: i128,
}

impl MonotonicMap {
    /// Samples both clocks now.
    pub fn sample(clock: &dyn Clock) -> MonotonicMap {
        // Pipeline time read between two monotonic reads: the midpoint bounds the error by half
        // the gap, a microsecond or so, unless the thread was preempted in between (a loaded
        // machine): the tightest of a few samples.
        let mut best: Option<(i128, i128)> = None;
        for _ in 0..8 {
            let a = monotonic_ns();
            let p = clock.now().as_nanos() as i128;
            let b = monotonic_ns();
            if best.is_none_or(|(gap, _)| b - a < gap) {
                best = Some((b - a, (a + b) / 2 - p));
            }
            if b - a < 20_000 {
                break;
            }
        }
        MonotonicMap {
            zero_ns: best.map_or(0, |(_, zero)| zero),
        }
    }

    /// A map whose pipeline zero is at `zero_ns` of CLOCK_MONOTONIC (tests, replays).
    pub fn with_zero(zero_ns: i128) -> MonotonicMap {
        MonotonicMap { zero_ns }
    }

    /// A CLOCK_MONOTONIC time (ns) on the pipeline clock; times before its zero map to zero.
    pub fn to_pipeline(&self, monotonic_ns: i128) -> Duration {
        let ns = (monotonic_ns - self.zero_ns).max(0);
        Duration::from_nanos(u64::try_from(ns).unwrap_or(u64::MAX))
    }
}

/// CLOCK_MONOTONIC now, ns.
pub fn monotonic_ns() -> i128 {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec into the pointer it is given, which points
        // at a live local.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        if rc == 0 {
            return i128::from(ts.tv_sec) * 1_000_000_000 + i128::from(ts.tv_nsec);
        }
    }
    // Not reached on Linux; elsewhere a process-local monotonic time keeps the map consistent.
    static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    START
        .get_or_init(std::time::Instant::now)
        .elapsed()
        .as_nanos() as i128
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rt::RealClock;

    #[test]
    fn a_monotonic_time_taken_now_maps_to_the_pipeline_clock_now() {
        let clock = RealClock::new();
        std::thread::sleep(Duration::from_millis(3));
        let map = MonotonicMap::sample(&clock);
        // Bracketed by pipeline reads, so a preemption between them widens the bracket
        // instead of failing the test on a loaded machine.
        let before = clock.now();
        let mapped = map.to_pipeline(monotonic_ns());
        let after = clock.now();
        let slack = Duration::from_micros(50);
        assert!(
            mapped + slack >= before && mapped <= after + slack,
            "{before:?} <= {mapped:?} <= {after:?}"
        );
        // Before the clock's zero is zero, not a wrap.
        assert_eq!(map.to_pipeline(0), Duration::ZERO);
    }
}
