//! Link supervision as a pure function of time: when to send a heartbeat, when the link is
//! lost, when to give up. Times are `Duration`s since the link started, passed in by the
//! caller, so every decision is tested here without a clock or a device.

use std::time::Duration;

/// Why a link that was up is declared lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LostReason {
    /// No state feedback for this long.
    NoFeedback(Duration),
    /// Feedback flows but has not echoed a new heartbeat for this long: the controller does
    /// not hear us.
    NotHeard(Duration),
}

impl std::fmt::Display for LostReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoFeedback(d) => write!(f, "no state feedback for {} ms", d.as_millis()),
            Self::NotHeard(d) => write!(
                f,
                "the controller has not echoed a heartbeat for {} ms (it does not hear the host)",
                d.as_millis()
            ),
        }
    }
}

/// What the link thread should do now.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Duties {
    /// Send a heartbeat with this counter.
    pub heartbeat: Option<u32>,
    /// Heartbeats went unechoed for several periods (reported once per streak).
    pub heartbeat_missed: bool,
    /// The link is lost.
    pub lost: Option<LostReason>,
}

/// The timing settings supervision needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Timeouts {
    pub link_timeout: Duration,
    pub heartbeat_period: Duration,
    pub give_up_after: Duration,
}

/// Supervision state of one link (across its sessions).
#[derive(Debug, Clone)]
pub(crate) struct Supervisor {
    t: Timeouts,
    up: bool,
    last_feedback: Duration,
    next_heartbeat: Duration,
    /// Counter of the last heartbeat sent (never 0: the controller reports 0 for "none").
    heartbeat_sent: u32,
    heartbeat_echo: u32,
    echo_changed_at: Duration,
    missed_reported: bool,
    down_since: Duration,
}

impl Supervisor {
    /// A link not yet up, started at `now`.
    pub(crate) fn new(t: Timeouts, now: Duration) -> Self {
        Self {
            t,
            up: false,
            last_feedback: now,
            next_heartbeat: now,
            heartbeat_sent: 0,
            heartbeat_echo: 0,
            echo_changed_at: now,
            missed_reported: false,
            down_since: now,
        }
    }

    /// A handshake completed at `now`: a new session, whose controller has echoed nothing.
    pub(crate) fn up(&mut self, now: Duration) {
        self.up = true;
        self.last_feedback = now;
        self.next_heartbeat = now;
        self.heartbeat_echo = 0;
        self.echo_changed_at = now;
        self.missed_reported = false;
        // What is "sent" now is relative to the new session, which echoes 0 until it hears one.
        self.heartbeat_sent = self.heartbeat_sent.max(1);
        self.heartbeat_echo = self.heartbeat_sent;
    }

    /// The link went down at `now`.
    pub(crate) fn down(&mut self, now: Duration) {
        self.up = false;
        self.down_since = now;
    }

    /// State feedback arrived at `now`, echoing heartbeat `last_heartbeat`.
    pub(crate) fn feedback(&mut self, now: Duration, last_heartbeat: u32) {
        self.last_feedback = now;
        if last_heartbeat != self.heartbeat_echo {
            self.heartbeat_echo = last_heartbeat;
            self.echo_changed_at = now;
            self.missed_reported = false;
        }
    }

    /// What is due at `now`.
    pub(crate) fn poll(&mut self, now: Duration) -> Duties {
        let mut d = Duties::default();
        if !self.up {
            return d;
        }
        let silent = now.saturating_sub(self.last_feedback);
        if silent > self.t.link_timeout {
            d.lost = Some(LostReason::NoFeedback(silent));
            return d;
        }
        if self.heartbeat_echo != self.heartbeat_sent {
            let unechoed = now.saturating_sub(self.echo_changed_at);
            if unechoed > self.t.link_timeout {
                d.lost = Some(LostReason::NotHeard(unechoed));
                return d;
            }
            let missed_after = (self.t.heartbeat_period * 4).max(self.t.link_timeout / 2);
            if unechoed > missed_after && !self.missed_reported {
                self.missed_reported = true;
                d.heartbeat_missed = true;
            }
        }
        if now >= self.next_heartbeat {
            // Counters skip 0, which the controller uses for "no heartbeat yet".
            self.heartbeat_sent = self.heartbeat_sent.wrapping_add(1).max(1);
            // On a fixed schedule, so the lateness of each poll does not stretch the period;
            // after a stall longer than a period, start again from now (no burst).
            let next = self.next_heartbeat + self.t.heartbeat_period;
            self.next_heartbeat = if next <= now {
                now + self.t.heartbeat_period
            } else {
                next
            };
            d.heartbeat = Some(self.heartbeat_sent);
        }
        d
    }

    /// Whether the link has been down (or never up) for longer than `give_up_after`.
    pub(crate) fn should_give_up(&self, now: Duration) -> bool {
        !self.up && now.saturating_sub(self.down_since) > self.t.give_up_after
    }

    /// When the link gives up if it stays down (`None` while up).
    pub(crate) fn give_up_at(&self) -> Option<Duration> {
        (!self.up).then(|| self.down_since + self.t.give_up_after)
    }

    /// How long the link has been down (zero while up).
    pub(crate) fn down_for(&self, now: Duration) -> Duration {
        if self.up {
            Duration::ZERO
        } else {
            now.saturating_sub(self.down_since)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    fn sup() -> Supervisor {
        Supervisor::new(
            Timeouts {
                link_timeout: 200 * MS,
                heartbeat_period: 25 * MS,
                give_up_after: 2000 * MS,
            },
            Duration::ZERO,
        )
    }

    #[test]
    fn heartbeats_follow_the_period_and_skip_zero() {
        let mut s = sup();
        assert_eq!(
            s.poll(Duration::ZERO),
            Duties::default(),
            "nothing before up"
        );
        s.up(10 * MS);
        assert_eq!(s.poll(10 * MS).heartbeat, Some(2));
        assert_eq!(s.poll(20 * MS).heartbeat, None);
        s.feedback(30 * MS, 2);
        assert_eq!(s.poll(35 * MS).heartbeat, Some(3));
        s.heartbeat_sent = u32::MAX;
        s.next_heartbeat = Duration::ZERO;
        assert_eq!(s.poll(40 * MS).heartbeat, Some(1));
    }

    #[test]
    fn silence_past_the_timeout_is_a_loss() {
        let mut s = sup();
        s.up(Duration::ZERO);
        let mut echo = 0;
        for t in (0..200).step_by(20) {
            s.feedback(t * MS, echo);
            let d = s.poll(t * MS);
            assert_eq!(d.lost, None);
            echo = d.heartbeat.unwrap_or(echo);
        }
        // Last feedback at 180 ms.
        assert_eq!(s.poll(380 * MS).lost, None);
        assert_eq!(
            s.poll(381 * MS).lost,
            Some(LostReason::NoFeedback(201 * MS))
        );
    }

    #[test]
    fn unechoed_heartbeats_are_missed_then_lost() {
        let mut s = sup();
        s.up(Duration::ZERO);
        let mut missed = 0;
        let mut lost = None;
        for t in (0..=260).step_by(5) {
            // Feedback keeps coming but always echoes the heartbeat of the old session.
            s.feedback(t * MS, 1);
            let d = s.poll(t * MS);
            missed += d.heartbeat_missed as u32;
            if d.lost.is_some() {
                lost = Some((t, d.lost));
                break;
            }
        }
        assert_eq!(missed, 1, "reported once per streak");
        let (t, reason) = lost.expect("lost");
        assert!(matches!(reason, Some(LostReason::NotHeard(_))));
        assert!((200..=210).contains(&t), "{t}");
    }

    #[test]
    fn echoes_keep_the_link_up() {
        let mut s = sup();
        s.up(Duration::ZERO);
        let mut last_sent = 0;
        for t in (0..2000).step_by(5) {
            let d = s.poll(t * MS);
            assert_eq!(d.lost, None, "at {t} ms");
            assert!(!d.heartbeat_missed, "at {t} ms");
            if let Some(c) = d.heartbeat {
                last_sent = c;
            }
            if t % 20 == 0 {
                s.feedback(t * MS, last_sent);
            }
        }
    }

    #[test]
    fn give_up_counts_from_the_start_or_the_loss() {
        let mut s = sup();
        assert!(!s.should_give_up(2000 * MS));
        assert!(s.should_give_up(2001 * MS));
        s.up(2001 * MS);
        assert!(!s.should_give_up(9000 * MS), "never while up");
        s.down(9000 * MS);
        assert_eq!(s.down_for(9500 * MS), 500 * MS);
        assert!(!s.should_give_up(11000 * MS));
        assert!(s.should_give_up(11001 * MS));
    }

    #[test]
    fn heartbeats_keep_their_period_when_polls_are_late() {
        let mut sup = sup();
        let start = Duration::from_secs(1);
        sup.up(start);
        // Polls every 5 ms, as the link's reads time out; feedback echoes each heartbeat.
        let mut sent = 0;
        let mut t = start;
        while t < start + Duration::from_secs(1) {
            if let Some(c) = sup.poll(t).heartbeat {
                sent += 1;
                sup.feedback(t, c);
            }
            t += Duration::from_millis(5) + Duration::from_micros(700);
        }
        // 1 s / 25 ms = 40 (41 counting the one at the start), however late each poll.
        assert!((40..=41).contains(&sent), "{sent} heartbeats in 1 s");
    }
}
