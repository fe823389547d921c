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

#[cfg(test)]
mod tests {
    use super::*;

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
