//! Run statistics: fixed-size histograms the control thread can update without allocating.

use std::time::Duration;

/// Log-spaced histogram of durations from 1 µs to ~1 s; allocation-free updates.
#[derive(Debug, Clone)]
pub struct DurationHistogram {
    buckets: [u64; 64],
    count: u64,
    max: Duration,
    sum: Duration,
}

const BUCKETS_PER_DECADE: f64 = 10.0;

impl DurationHistogram {
    /// Empty.
    pub fn new() -> Self {
        Self {
            buckets: [0; 64],
            count: 0,
            max: Duration::ZERO,
            sum: Duration::ZERO,
        }
    }

    fn bucket(d: Duration) -> usize {
        let us = d.as_secs_f64() * 1e6;
        if us <= 1.0 {
            return 0;
        }
        ((us.log10() * BUCKETS_PER_DECADE) as usize + 1).min(63)
    }

    fn upper(b: usize) -> Duration {
        Duration::from_secs_f64(10f64.powf(b as f64 / BUCKETS_PER_DECADE) * 1e-6)
    }

    /// Adds one sample.
    pub fn record(&mut self, d: Duration) {
        self.buckets[Self::bucket(d)] += 1;
        self.count += 1;
        self.sum += d;
        self.max = self.max.max(d);
    }

    /// Samples so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Largest sample.
    pub fn max(&self) -> Duration {
        self.max
    }

    /// Mean sample.
    pub fn mean(&self) -> Duration {
        if self.count == 0 {
            Duration::ZERO
        } else {
            self.sum / self.count as u32
        }
    }

    /// Upper edge of the bucket holding quantile `q` (within ~26 % of the true value).
    pub fn quantile(&self, q: f64) -> Duration {
        if self.count == 0 {
            return Duration::ZERO;
        }
        let target = ((self.count as f64) * q).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (b, n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= target {
                return Self::upper(b).min(self.max);
            }
        }
        self.max
    }
}

impl Default for DurationHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// Exact percentiles of a sample list (nearest rank), for off-thread statistics.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((sorted.len() as f64) * q).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// [`percentile`] of values in any order, finite ones only (NaN when there are none).
pub fn percentile_of(values: &[f64], q: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    percentile(&v, q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_bracket_the_samples() {
        let mut h = DurationHistogram::new();
        for us in 1..=1000u64 {
            h.record(Duration::from_micros(us));
        }
        let p50 = h.quantile(0.5).as_secs_f64() * 1e6;
        assert!((500.0..=650.0).contains(&p50), "{p50}");
        assert_eq!(h.quantile(1.0), Duration::from_micros(1000));
        assert_eq!(h.count(), 1000);
    }

    #[test]
    fn exact_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert!(percentile(&[], 0.5).is_nan());
    }
}
