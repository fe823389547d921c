//! The device-free part of streaming: which of several dequeued buffers to deliver, how many
//! frames a sequence gap lost, and what time a buffer's timestamp stands for. Kept apart from
//! the ioctls so the unit tests below can drive it without a camera.

use super::sys;

/// One dequeued buffer, as far as choosing and stamping it goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Dequeued {
    /// The driver's buffer index.
    pub(crate) index: u32,
    /// Bytes of frame data.
    pub(crate) bytesused: u32,
    /// `V4L2_BUF_FLAG_*`.
    pub(crate) flags: u32,
    /// The driver's timestamp, ns (of the clock `flags` names).
    pub(crate) driver_ns: i128,
    /// CLOCK_MONOTONIC when `VIDIOC_DQBUF` returned it, ns.
    pub(crate) dequeued_ns: i128,
    /// The driver's sequence number, extended to 64 bits by [`SequenceTracker`].
    pub(crate) sequence: u64,
}

impl Dequeued {
    /// Whether the driver flagged the data as damaged.
    pub(crate) fn is_error(&self) -> bool {
        self.flags & sys::BUF_FLAG_ERROR != 0
    }
}

/// What to do with a buffer just dequeued while others may be waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Choice {
    /// The buffer to deliver if nothing newer comes.
    pub(crate) keep: Option<Dequeued>,
    /// A buffer to queue again at once (older, or flagged as an error).
    pub(crate) release: Option<Dequeued>,
    /// Whether `release` is a frame the driver flagged as damaged (count it as corrupt).
    pub(crate) released_corrupt: bool,
}

/// Keeps the newest usable of the buffers dequeued so far. A buffer flagged
/// `V4L2_BUF_FLAG_ERROR` never displaces a good one (it is released and counted as corrupt);
/// an older good one is released and counts as nothing (the trait's "skipped" frames).
pub(crate) fn choose(kept: Option<Dequeued>, incoming: Dequeued) -> Choice {
    if incoming.is_error() {
        return Choice {
            keep: kept,
            release: Some(incoming),
            released_corrupt: true,
        };
    }
    Choice {
        keep: Some(incoming),
        release: kept,
        released_corrupt: false,
    }
}

/// Turns the driver's 32-bit sequence numbers into a 64-bit count and the frames lost between
/// them. Every dequeued buffer is observed, delivered or not, so skipping older frames is never
/// counted as a drop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct SequenceTracker {
    /// The last sequence number seen, and its 64-bit extension.
    last: Option<(u32, u64)>,
}

impl SequenceTracker {
    /// Records `sequence`; returns its 64-bit extension and the frames missing since the last
    /// one (`sequence - last - 1`, modulo 2³²). A step backwards or a repeat (a driver that
    /// restarted its count) loses nothing and restarts the count there.
    pub(crate) fn observe(&mut self, sequence: u32) -> (u64, u64) {
        let (extended, dropped) = match self.last {
            None => (u64::from(sequence), 0),
            Some((last, extended)) => {
                let step = sequence.wrapping_sub(last);
                if step == 0 || step > u32::MAX / 2 {
                    (u64::from(sequence), 0)
                } else {
                    (extended + u64::from(step), u64::from(step - 1))
                }
            }
        };
        self.last = Some((sequence, extended));
        (extended, dropped)
    }
}

/// Where a buffer's time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TimestampSource {
    /// The driver's CLOCK_MONOTONIC timestamp, taken at the start of exposure.
    DriverStartOfExposure,
    /// The driver's CLOCK_MONOTONIC timestamp, taken when the frame ended (the V4L2 default).
    DriverEndOfFrame,
    /// No monotonic timestamp from the driver (unknown or copied): the time `VIDIOC_DQBUF`
    /// returned the buffer, later than the exposure by the transfer and queueing time.
    Dequeue,
}

impl TimestampSource {
    /// What a buffer with these flags carries.
    pub(crate) fn of(flags: u32) -> TimestampSource {
        if flags & sys::BUF_FLAG_TIMESTAMP_MASK != sys::BUF_FLAG_TIMESTAMP_MONOTONIC {
            TimestampSource::Dequeue
        } else if flags & sys::BUF_FLAG_TSTAMP_SRC_MASK == sys::BUF_FLAG_TSTAMP_SRC_SOE {
            TimestampSource::DriverStartOfExposure
        } else {
            TimestampSource::DriverEndOfFrame
        }
    }

    /// For `describe()`.
    pub(crate) fn describe(self) -> &'static str {
        match self {
            TimestampSource::DriverStartOfExposure => "driver timestamps (start of exposure)",
            TimestampSource::DriverEndOfFrame => "driver timestamps (end of frame)",
            TimestampSource::Dequeue => {
                "dequeue-time timestamps (the driver gives no monotonic time; later than exposure)"
            }
        }
    }
}

/// A `struct timeval` as ns.
pub(crate) fn timeval_ns(tv: libc::timeval) -> i128 {
    i128::from(tv.tv_sec) * 1_000_000_000 + i128::from(tv.tv_usec) * 1_000
}

/// The CLOCK_MONOTONIC time (ns) a buffer stands for: the driver's when it says it is
/// monotonic, never later than when it was dequeued (a frame cannot come from the future; some
/// UVC cameras' clock recovery overshoots at start-up), else the dequeue time.
pub(crate) fn exposure_ns(buffer: &Dequeued) -> i128 {
    match TimestampSource::of(buffer.flags) {
        TimestampSource::Dequeue => buffer.dequeued_ns,
        _ => buffer.driver_ns.min(buffer.dequeued_ns),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buf(index: u32, sequence: u64, flags: u32) -> Dequeued {
        Dequeued {
            index,
            bytesused: 100,
            flags,
            driver_ns: 1_000,
            dequeued_ns: 2_000,
            sequence,
        }
    }

    #[test]
    fn the_newest_good_buffer_is_kept_and_the_rest_released() {
        let (a, b) = (buf(0, 10, 0), buf(1, 11, 0));
        let c = choose(None, a);
        assert_eq!((c.keep, c.release), (Some(a), None));
        let c = choose(c.keep, b);
        assert_eq!(
            (c.keep, c.release, c.released_corrupt),
            (Some(b), Some(a), false)
        );
        // A damaged newer frame does not displace a good one; it is released as corrupt.
        let bad = buf(2, 12, sys::BUF_FLAG_ERROR);
        let c = choose(Some(b), bad);
        assert_eq!(
            (c.keep, c.release, c.released_corrupt),
            (Some(b), Some(bad), true)
        );
        let c = choose(None, bad);
        assert_eq!((c.keep, c.release), (None, Some(bad)));
    }

    #[test]
    fn sequence_gaps_are_drops_and_wraps_are_not() {
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(5), (5, 0));
        assert_eq!(t.observe(6), (6, 0));
        // 7 and 8 never arrived.
        assert_eq!(t.observe(9), (9, 2));
        let mut t = SequenceTracker::default();
        t.observe(u32::MAX - 1);
        assert_eq!(t.observe(u32::MAX), (u64::from(u32::MAX), 0));
        assert_eq!(t.observe(1), (u64::from(u32::MAX) + 2, 1));
        // A restart (backwards) or a repeat loses nothing.
        assert_eq!(t.observe(0), (0, 0));
        assert_eq!(t.observe(0), (0, 0));
        assert_eq!(t.observe(1), (1, 0));
    }

    #[test]
    fn monotonic_timestamps_are_used_and_others_fall_back_to_dequeue_time() {
        let mono = sys::BUF_FLAG_TIMESTAMP_MONOTONIC;
        let soe = mono | sys::BUF_FLAG_TSTAMP_SRC_SOE;
        assert_eq!(
            TimestampSource::of(soe),
            TimestampSource::DriverStartOfExposure
        );
        assert_eq!(TimestampSource::of(mono), TimestampSource::DriverEndOfFrame);
        assert_eq!(TimestampSource::of(0), TimestampSource::Dequeue);
        assert_eq!(
            TimestampSource::of(sys::BUF_FLAG_TIMESTAMP_COPY),
            TimestampSource::Dequeue
        );
        assert_eq!(exposure_ns(&buf(0, 0, mono)), 1_000);
        assert_eq!(exposure_ns(&buf(0, 0, 0)), 2_000);
        // From the future: clamped to the dequeue time.
        let mut b = buf(0, 0, soe);
        b.driver_ns = 5_000;
        assert_eq!(exposure_ns(&b), 2_000);
        let tv = libc::timeval {
            tv_sec: 12,
            tv_usec: 345_678,
        };
        assert_eq!(timeval_ns(tv), 12_345_678_000);
    }
}
