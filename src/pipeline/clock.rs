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

/// Virtual time that only moves when told to: sleeping jumps straight to the deadline.
///
/// Used by the as-fast-as-possible evaluation mode and by deterministic tests.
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
        self.set(deadline);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_jumps_and_never_goes_back() {
        let c = ManualClock::new();
        c.sleep_until(Duration::from_millis(50));
        assert_eq!(c.now(), Duration::from_millis(50));
        c.sleep_until(Duration::from_millis(10));
        assert_eq!(c.now(), Duration::from_millis(50));
        c.advance(Duration::from_millis(5));
        assert_eq!(c.now(), Duration::from_millis(55));
    }

    #[test]
    fn real_clock_sleeps_at_least_until_the_deadline() {
        let c = RealClock::new();
        let d = c.now() + Duration::from_millis(2);
        c.sleep_until(d);
        assert!(c.now() >= d);
    }
}
