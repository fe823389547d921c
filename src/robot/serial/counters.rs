//! Link counters: atomics the link thread and the arm bump without locking, and the
//! [`LinkStats`] snapshot reported at the end of a run.

use std::{
    fmt,
    sync::atomic::{AtomicU64, Ordering},
    time::Duration,
};

use firmware_bridge::DecodeError;

/// Defines the atomic counter block and its plain snapshot from one list of fields.
macro_rules! link_counters {
    ($($(#[$doc:meta])* $field:ident,)*) => {
        /// The live counters (one per link, shared by its threads).
        #[derive(Debug, Default)]
        pub(crate) struct LinkCounters {
            $(pub(crate) $field: AtomicU64,)*
            rejected: [AtomicU64; 5],
        }

        /// What a link has done so far; see [`SerialLink::stats`](super::SerialLink::stats).
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
        pub struct LinkStats {
            $($(#[$doc])* pub $field: u64,)*
            /// Received frames that failed their checks, by kind.
            pub rejected: RejectCounts,
        }

        impl LinkCounters {
            pub(crate) fn snapshot(&self) -> LinkStats {
                let r = |i: usize| self.rejected[i].load(Ordering::Relaxed);
                LinkStats {
                    $($field: self.$field.load(Ordering::Relaxed),)*
                    rejected: RejectCounts {
                        cobs: r(0),
                        crc: r(1),
                        too_short: r(2),
                        too_long: r(3),
                        peer: r(4),
                    },
                }
            }
        }
    };
}

link_counters! {
    /// Frames written to the device.
    frames_sent,
    /// Bytes written to the device.
    bytes_sent,
    /// Joint setpoints among the frames sent.
    setpoints_sent,
    /// Holds among the frames sent.
    holds_sent,
    /// Heartbeats among the frames sent.
    heartbeats_sent,
    /// Writes that failed or timed out (the frame was lost).
    send_errors,
    /// Intact messages received.
    frames_received,
    /// Bytes read from the device.
    bytes_received,
    /// State feedback messages received.
    feedback_received,
    /// Feedback messages the controller sent that never arrived (gaps in its sequence).
    feedback_gaps,
    /// Acks received.
    acks,
    /// Naks received, all reasons.
    naks,
    /// Naks saying a setpoint arrived after its time (the lead then grows).
    naks_late,
    /// Times the controller stopped echoing heartbeats for a while.
    heartbeats_missed,
    /// Fault messages (or faulted feedback) from the controller.
    controller_faults,
    /// Latched faults cleared automatically with a fresh Hello (`recover_faults`).
    faults_recovered,
    /// State feedback with a non-finite position, velocity or gripper value (not used).
    feedback_non_finite,
    /// State feedback with a joint count other than the handshake's (not used).
    feedback_wrong_joints,
    /// Times the link was declared lost.
    losses,
    /// Times it came back with a fresh handshake.
    reconnects,
    /// Handshakes that failed and were retried.
    handshake_failures,
    /// Pipeline commands not sent: the link was down, or no usable state feedback of this
    /// session was there to build a setpoint on.
    commands_dropped,
    /// Largest time between two frames sent while the link was up (µs): what the
    /// controller's watchdog has to tolerate.
    max_send_gap_us,
}

impl LinkCounters {
    /// Counts one rejected frame by its kind; returns the total rejected so far.
    pub(crate) fn reject(&self, error: DecodeError) -> u64 {
        let i = match error {
            DecodeError::Cobs => 0,
            DecodeError::Crc => 1,
            DecodeError::TooShort => 2,
            DecodeError::TooLong => 3,
            _ => 4,
        };
        self.rejected[i].fetch_add(1, Ordering::Relaxed);
        self.rejected
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .sum()
    }

    /// Adds one to a counter.
    pub(crate) fn bump(counter: &AtomicU64) -> u64 {
        counter.fetch_add(1, Ordering::Relaxed) + 1
    }
}

/// Rejected frames by kind (see `docs/firmware-protocol.md` §2.3).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RejectCounts {
    /// Not valid COBS (corrupted bytes, or a partial frame after connecting).
    pub cobs: u64,
    /// CRC-32C mismatch.
    pub crc: u64,
    /// Shorter than a header and CRC.
    pub too_short: u64,
    /// Longer than the largest frame.
    pub too_long: u64,
    /// Intact but not understood (another protocol version, unknown type, bad length).
    pub peer: u64,
}

impl RejectCounts {
    /// All kinds together.
    pub fn total(&self) -> u64 {
        self.cobs + self.crc + self.too_short + self.too_long + self.peer
    }
}

impl LinkStats {
    /// Whether anything went wrong on the link: rejected frames, naks, send errors, missed
    /// heartbeats, faults or losses.
    pub fn had_errors(&self) -> bool {
        self.rejected.total()
            + self.naks
            + self.send_errors
            + self.heartbeats_missed
            + self.controller_faults
            + self.feedback_non_finite
            + self.feedback_wrong_joints
            + self.losses
            > 0
    }
}

impl fmt::Display for LinkStats {
    /// Two lines: traffic, then trouble.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = &self.rejected;
        writeln!(
            f,
            "sent {} frames ({} setpoints, {} holds, {} heartbeats, {} B), received {} ({} state, {} B)",
            self.frames_sent,
            self.setpoints_sent,
            self.holds_sent,
            self.heartbeats_sent,
            self.bytes_sent,
            self.frames_received,
            self.feedback_received,
            self.bytes_received
        )?;
        write!(
            f,
            "{} rejected (crc {}, cobs {}, short {}, long {}, peer {}), {} naks ({} late), {} send errors, \
             {} state gaps, {} unusable states (non-finite {}, wrong joint count {}), {} heartbeats missed, \
             {} faults ({} recovered), lost {} times, reconnected {} times, {} commands not sent (link down, or no usable state to build on), \
             largest gap between frames sent {:.1} ms",
            r.total(),
            r.crc,
            r.cobs,
            r.too_short,
            r.too_long,
            r.peer,
            self.naks,
            self.naks_late,
            self.send_errors,
            self.feedback_gaps,
            self.feedback_non_finite + self.feedback_wrong_joints,
            self.feedback_non_finite,
            self.feedback_wrong_joints,
            self.heartbeats_missed,
            self.controller_faults,
            self.faults_recovered,
            self.losses,
            self.reconnects,
            self.commands_dropped,
            self.max_send_gap_us as f64 / 1e3
        )
    }
}

/// Setpoint → state round trips: a setpoint's send until feedback acknowledges it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoundTrip {
    /// Round trips measured.
    pub count: u64,
    /// Median (histogram bucket edge, within ~26 %).
    pub p50: Duration,
    /// 99th percentile (bucket edge).
    pub p99: Duration,
    /// Largest.
    pub max: Duration,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_are_counted_by_kind_and_rendered() {
        let c = LinkCounters::default();
        assert_eq!(c.reject(DecodeError::Crc), 1);
        assert_eq!(c.reject(DecodeError::Cobs), 2);
        assert_eq!(c.reject(DecodeError::UnknownType { msg_type: 9 }), 3);
        LinkCounters::bump(&c.losses);
        let s = c.snapshot();
        assert_eq!(
            (s.rejected.crc, s.rejected.cobs, s.rejected.peer),
            (1, 1, 1)
        );
        assert!(s.had_errors());
        let text = s.to_string();
        assert!(text.contains("3 rejected (crc 1, cobs 1"), "{text}");
        assert!(text.contains("lost 1 times"), "{text}");
        assert!(!LinkStats::default().had_errors());
    }
}
