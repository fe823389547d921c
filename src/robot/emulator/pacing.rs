//! Pacing of what the emulated controller sends: its replies share the line at the line's
//! byte rate, and a flood of bad frames cannot turn into a flood of Naks. The rule is
//! documented at [`REPLY_BURST_BYTES`].

/// The most bytes the reply budget holds, and the deepest it goes into debt: a burst of
/// about 36 Naks, or 5 state feedback frames.
///
/// **The reply pacing rule.** The line carries `baud / 10` bytes per second (8N1: the
/// device's baud, or [`EmulatorConfig::pty_baud`](super::EmulatorConfig::pty_baud) for a
/// pseudo-terminal). A budget of bytes refills at that rate on the controller clock, tick by
/// tick, and holds at most `REPLY_BURST_BYTES`; it starts full (and again after a reboot).
/// Every frame the controller sends is charged to it, whole frame on the wire (COBS and
/// delimiter included). State feedback, Fault, Hello, Ack — every message but a Nak — is
/// always sent, even when that takes the budget below zero (never below
/// `-REPLY_BURST_BYTES`). A Nak is sent only when the budget covers its whole frame;
/// otherwise it is *suppressed*: neither queued nor written, and counted in
/// [`EmulatorReport::naks_suppressed`](super::EmulatorReport::naks_suppressed), apart from
/// [`EmulatorReport::frames_unsent`](super::EmulatorReport::frames_unsent) (writes that
/// failed). So from boot to a tick at controller time `t` the controller writes at most
/// `REPLY_BURST_BYTES + t · baud / 10` bytes unless the other messages alone need more, and
/// Naks never take it past that.
pub const REPLY_BURST_BYTES: u32 = 512;

/// The reply budget; see [`REPLY_BURST_BYTES`] for the rule it keeps.
#[derive(Debug, Clone)]
pub(crate) struct ReplyBudget {
    bytes_per_us: f64,
    credit: f64,
}

impl ReplyBudget {
    /// A full budget for a line of `baud` (8N1).
    pub(crate) fn new(baud: u32) -> Self {
        Self {
            bytes_per_us: f64::from(baud) / 10.0 / 1e6,
            credit: f64::from(REPLY_BURST_BYTES),
        }
    }

    /// Refills for `dt_us` of controller time (one tick's).
    pub(crate) fn refill(&mut self, dt_us: u64) {
        let depth = f64::from(REPLY_BURST_BYTES);
        self.credit = (self.credit + dt_us as f64 * self.bytes_per_us).min(depth);
    }

    /// Back to full (a fresh controller).
    pub(crate) fn reset(&mut self) {
        self.credit = f64::from(REPLY_BURST_BYTES);
    }

    /// Whether a frame of `len` bytes goes out, charging it if so: always for a message
    /// that must not be dropped (`droppable` false), for a Nak only when covered.
    pub(crate) fn admit(&mut self, len: usize, droppable: bool) -> bool {
        let len = len as f64;
        if droppable {
            if self.credit < len {
                return false;
            }
            self.credit -= len;
        } else {
            self.credit = (self.credit - len).max(-f64::from(REPLY_BURST_BYTES));
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAK: usize = 14;
    const FEEDBACK: usize = 94;

    #[test]
    fn a_flood_of_naks_gets_the_burst_then_the_line_rate() {
        // 115200 baud at 1 kHz ticks: 11.52 bytes per tick.
        let mut b = ReplyBudget::new(115_200);
        let mut sent = 0usize;
        let mut offered = 0usize;
        for tick in 0..1000u64 {
            b.refill(if tick == 0 { 0 } else { 1000 });
            for _ in 0..20 {
                offered += 1;
                sent += usize::from(b.admit(NAK, true));
            }
        }
        // One second: the burst plus 11520 bytes of line, in whole Naks.
        let bound = (REPLY_BURST_BYTES as usize + 11_520) / NAK;
        assert!(
            sent <= bound && sent + 2 >= bound,
            "{sent} of {offered}, bound {bound}"
        );
    }

    #[test]
    fn feedback_always_goes_and_naks_get_what_it_leaves() {
        let mut b = ReplyBudget::new(115_200);
        let (mut naks, mut feedback) = (0usize, 0usize);
        for tick in 0..1000u64 {
            b.refill(1000);
            if tick % 20 == 0 {
                assert!(b.admit(FEEDBACK, false), "feedback is never dropped");
                feedback += 1;
            }
            for _ in 0..20 {
                naks += usize::from(b.admit(NAK, true));
            }
        }
        assert_eq!(feedback, 50);
        let left = REPLY_BURST_BYTES as usize + 11_520 - 50 * FEEDBACK;
        assert!(naks <= left / NAK && naks + 2 >= left / NAK, "{naks}");
    }

    #[test]
    fn essential_traffic_above_the_line_runs_into_bounded_debt() {
        let mut b = ReplyBudget::new(115_200);
        for _ in 0..100 {
            b.refill(1000);
            assert!(b.admit(FEEDBACK, false));
        }
        assert!(
            !b.admit(NAK, true),
            "no room for Naks while the line is over-full"
        );
        // The debt is bounded: the budget recovers within a bounded time once it eases.
        let mut ticks = 0;
        while !b.admit(NAK, true) {
            b.refill(1000);
            ticks += 1;
        }
        let most = (2 * REPLY_BURST_BYTES as usize + NAK) * 1000 / 11_520 + 1;
        assert!(ticks <= most, "{ticks} ticks > {most}");
    }
}
