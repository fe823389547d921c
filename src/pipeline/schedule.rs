//! When to ask for the next chunk: from the measured inference latency, in control steps.
//!
//! A chunk computed from the observation at step `o` arrives at about `o + d`, where `d` is the
//! inference delay. For it to take over right after the current chunk has executed `execute`
//! actions, the request goes out `d95 + margin` steps before that point, with `d95` the 95th
//! percentile of recent delays — so the arm almost never runs out.

/// Recent inference delays, in control steps; fixed capacity, no allocation.
#[derive(Debug, Clone)]
pub struct LatencyTracker {
    ring: [u32; 64],
    len: usize,
    next: usize,
}

impl LatencyTracker {
    /// An empty tracker.
    pub fn new() -> Self {
        Self {
            ring: [0; 64],
            len: 0,
            next: 0,
        }
    }

    /// Records one delay (steps from observation to arrival).
    pub fn record(&mut self, steps: u32) {
        self.ring[self.next] = steps;
        self.next = (self.next + 1) % self.ring.len();
        self.len = (self.len + 1).min(self.ring.len());
    }

    /// The 95th percentile of recorded delays (nearest rank), or `None` before any.
    pub fn p95(&self) -> Option<u32> {
        if self.len == 0 {
            return None;
        }
        let mut sorted = self.ring;
        let s = &mut sorted[..self.len];
        s.sort_unstable();
        let rank = ((self.len as f64) * 0.95).ceil() as usize;
        Some(s[rank.clamp(1, self.len) - 1])
    }
}

impl Default for LatencyTracker {
    fn default() -> Self {
        Self::new()
    }
}

/// Whether to request the next chunk at step `now`, given the active chunk's observation step.
///
/// The next observation is taken `execute` steps after the active chunk's, so each chunk plays
/// `execute` actions (indices `d .. d + execute`) — but never so late that, at the p95 delay
/// plus `margin`, the active chunk would run past its horizon first.
pub fn should_request(
    now: u64,
    active_obs_step: Option<u64>,
    execute: usize,
    horizon: usize,
    d95: u32,
    margin: u32,
) -> bool {
    match active_obs_step {
        None => true,
        Some(o) => {
            let latest = (horizon as u64).saturating_sub(u64::from(d95) + u64::from(margin));
            now >= o + (execute as u64).min(latest)
        }
    }
}

/// Checks `d ≤ s ≤ H − d` (inference delay d, execution horizon s, chunk length H).
pub fn check_horizons(delay: usize, execute: usize, horizon: usize) -> Result<(), String> {
    if delay > execute {
        return Err(format!(
            "inference takes {delay} control steps but the chunk executes only {execute} (control.execute) before the next takes over: \
             the arm would run out; lower the control rate, raise execute, use fewer candidates or a faster provider"
        ));
    }
    if execute + delay > horizon {
        return Err(format!(
            "execute ({execute}) + inference delay ({delay}) exceeds the chunk horizon ({horizon}): the next chunk would arrive after this one ran out; lower execute"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn p95_is_the_nearest_rank() {
        let mut t = LatencyTracker::new();
        assert_eq!(t.p95(), None);
        for d in 1..=20 {
            t.record(d);
        }
        assert_eq!(t.p95(), Some(19));
        t.record(100);
        assert_eq!(t.p95(), Some(20));
    }

    #[test]
    fn old_delays_fall_out_of_the_window() {
        let mut t = LatencyTracker::new();
        for _ in 0..64 {
            t.record(50);
        }
        for _ in 0..64 {
            t.record(2);
        }
        assert_eq!(t.p95(), Some(2));
    }

    #[test]
    fn request_goes_out_execute_steps_after_the_last_observation() {
        // Active chunk observed at 100, executes 10 of 32, d95 = 3, margin 1.
        assert!(!should_request(109, Some(100), 10, 32, 3, 1));
        assert!(should_request(110, Some(100), 10, 32, 3, 1));
        assert!(should_request(0, None, 10, 32, 3, 1));
    }

    #[test]
    fn a_slow_policy_requests_early_enough_not_to_run_out() {
        // d95 = 25 on a 32-step chunk: request by step 32 - 26 = 6 after the observation.
        assert!(should_request(106, Some(100), 10, 32, 25, 1));
        assert!(!should_request(105, Some(100), 10, 32, 25, 1));
    }

    #[test]
    fn horizons_are_validated() {
        assert!(check_horizons(3, 10, 32).is_ok());
        assert!(check_horizons(11, 10, 32)
            .unwrap_err()
            .contains("executes only 10"));
        assert!(check_horizons(8, 30, 32)
            .unwrap_err()
            .contains("exceeds the chunk horizon"));
    }
}
