//! Time, injected: the control loop and its tests never read the wall clock directly.

use std::{
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc,
    },
    time::{Duration, Instant},
};

/// A monotonic clock measured from the start of a run.
pub trait Clock: Send + Sync {
    /// Time since the run started.
    fn now(&self) -> Duration;
    /// Blocks until `deadline` (time since start); returns at once if it has passed.
    fn sleep_until(&self, deadline: Duration);

    /// Like `sleep_until`, but gives up when `stop` is set (checked at least every 10 ms of
    /// real time); returns whether the deadline was reached.
    fn sleep_until_unless(&self, deadline: Duration, stop: &std::sync::atomic::AtomicBool) -> bool {
        loop {
            if stop.load(Ordering::Relaxed) {
                return false;
            }
            let now = self.now();
            if now >= deadline {
                return true;
            }
            self.sleep_until(deadline.min(now + Duration::from_millis(10)));
        }
    }
}

/// The real monotonic clock.
#[derive(Debug, Clone)]
pub struct RealClock {
    start: Instant,
}

impl RealClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        Self {
            start: Instant::now(),
        }
    }
}

impl Default for RealClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for RealClock {
    fn now(&self) -> Duration {
        self.start.elapsed()
    }

    fn sleep_until(&self, deadline: Duration) {
        // Sleep most of the way, then spin the last stretch: thread::sleep alone overshoots by
        // the scheduler's slack (often 50–100 µs), which would show up as period jitter.
        const SPIN: Duration = Duration::from_micros(200);
        loop {
            let now = self.now();
            if now >= deadline {
                return;
            }
            let left = deadline - now;
            if left > SPIN {
                std::thread::sleep(left - SPIN);
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// Virtual time that only moves when told to (`advance` / `set`).
///
/// `sleep_until` waits for whoever drives the clock to move it past the deadline, so threads
/// sleeping on it stay in step with a test that advances time tick by tick.
#[derive(Debug, Clone, Default)]
pub struct ManualClock {
    nanos: Arc<AtomicU64>,
}

impl ManualClock {
    /// A clock at zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Moves time forward by `by`.
    pub fn advance(&self, by: Duration) {
        self.nanos.fetch_add(by.as_nanos() as u64, Ordering::SeqCst);
    }

    /// Sets the time (never backwards).
    pub fn set(&self, to: Duration) {
        self.nanos.fetch_max(to.as_nanos() as u64, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::SeqCst))
    }

    fn sleep_until(&self, deadline: Duration) {
        while self.now() < deadline {
            std::thread::park_timeout(Duration::from_micros(200));
        }
    }

    fn sleep_until_unless(&self, deadline: Duration, stop: &std::sync::atomic::AtomicBool) -> bool {
        // Time may never move again (the driver stopped), so poll the stop flag while waiting.
        while self.now() < deadline {
            if stop.load(Ordering::Relaxed) {
                return false;
            }
            std::thread::park_timeout(Duration::from_micros(200));
        }
        true
    }
}

/// `secs` seconds as a [`Duration`], or a message naming `what` (the flag or key the value
/// came from). `Duration::from_secs_f64` panics on NaN, negatives and values past ~584 billion
/// years, so every user-derived float goes through here (or [`period_of_rate`],
/// [`duration_from_millis`]) instead.
pub fn duration_from_secs(what: &str, secs: f64) -> Result<Duration, String> {
    Duration::try_from_secs_f64(secs).map_err(|_| {
        format!("{what} is {secs:?} s, which is not a duration; give a finite, non-negative number")
    })
}

/// The period of `hz` ticks per second, named `what` in the message; `hz` must lie within
/// `range` (which the caller picks so that the period means something for that loop).
pub fn period_of_rate(
    what: &str,
    hz: f64,
    range: std::ops::RangeInclusive<f64>,
) -> Result<Duration, String> {
    if !(hz.is_finite() && range.contains(&hz) && hz > 0.0) {
        return Err(format!(
            "{what} is {hz:?} Hz; give a rate from {:?} to {:?} Hz",
            range.start(),
            range.end()
        ));
    }
    duration_from_secs(what, 1.0 / hz)
}

/// `ms` milliseconds as a [`Duration`], named `what` in the message; `ms` must lie within
/// `range`.
pub fn duration_from_millis(
    what: &str,
    ms: f64,
    range: std::ops::RangeInclusive<f64>,
) -> Result<Duration, String> {
    if !(ms.is_finite() && range.contains(&ms)) {
        return Err(format!(
            "{what} is {ms:?} ms; give a number of milliseconds from {:?} to {:?}",
            range.start(),
            range.end()
        ));
    }
    duration_from_secs(what, ms / 1e3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_conversions_refuse_what_a_duration_cannot_hold_and_name_the_value() {
        assert_eq!(
            duration_from_secs("x", 1.5).unwrap(),
            Duration::from_millis(1500)
        );
        for bad in [f64::NAN, -1.0, 1e300, f64::INFINITY] {
            let e = duration_from_secs("--delay-ms", bad).unwrap_err();
            assert!(e.contains("--delay-ms"), "{e}");
        }
        assert_eq!(
            period_of_rate("rate", 20.0, 0.1..=1e4).unwrap(),
            Duration::from_millis(50)
        );
        for bad in [1e-300, 0.0, -5.0, 1e300, f64::NAN] {
            let e = period_of_rate("--feedback-hz", bad, 0.1..=1e4).unwrap_err();
            assert!(
                e.contains("--feedback-hz") && e.contains("0.1 to 10000.0 Hz"),
                "{e}"
            );
        }
        assert!(
            duration_from_millis("max_observation_age", 1e300, 0.0..=3.6e6)
                .unwrap_err()
                .contains("1e300 ms")
        );
        assert_eq!(
            duration_from_millis("d", 0.0, 0.0..=1.0).unwrap(),
            Duration::ZERO
        );
    }

    #[test]
    fn manual_clock_sleepers_wake_when_time_is_moved_past_their_deadline() {
        let c = ManualClock::new();
        let sleeper = {
            let c = c.clone();
            std::thread::spawn(move || {
                c.sleep_until(Duration::from_millis(50));
                c.now()
            })
        };
        c.advance(Duration::from_millis(30));
        std::thread::sleep(Duration::from_millis(20));
        assert!(!sleeper.is_finished(), "woke before its deadline");
        c.set(Duration::from_millis(60));
        assert_eq!(sleeper.join().unwrap(), Duration::from_millis(60));
        c.set(Duration::from_millis(10));
        assert_eq!(c.now(), Duration::from_millis(60), "never backwards");
    }

    #[test]
    fn real_clock_sleeps_at_least_until_the_deadline() {
        let c = RealClock::new();
        let d = c.now() + Duration::from_millis(2);
        c.sleep_until(d);
        assert!(c.now() >= d);
    }
}
