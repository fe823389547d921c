//! Per-stage latency histograms and the table printed at the end of `run` and `profile`.

use std::fmt::Write;

use serde::Serialize;

use super::{Sample, Stage};

/// Distribution of one stage's durations.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageSummary {
    /// Span name of the stage.
    pub stage: &'static str,
    /// Samples.
    pub count: usize,
    /// Median, ms.
    pub p50_ms: f64,
    /// 90th percentile, ms.
    pub p90_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Largest, ms.
    pub max_ms: f64,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Sum, ms.
    pub total_ms: f64,
}

pub use crate::rt::stats::percentile;

/// The distribution of `values` (ms) under `stage`'s name.
pub fn summarize_values(stage: &'static str, values: &mut [f64]) -> StageSummary {
    values.sort_by(f64::total_cmp);
    let total: f64 = values.iter().sum();
    StageSummary {
        stage,
        count: values.len(),
        p50_ms: percentile(values, 0.50),
        p90_ms: percentile(values, 0.90),
        p99_ms: percentile(values, 0.99),
        max_ms: values.last().copied().unwrap_or(f64::NAN),
        mean_ms: if values.is_empty() {
            f64::NAN
        } else {
            total / values.len() as f64
        },
        total_ms: total,
    }
}

/// One summary per stage that has samples, in pipeline order.
pub fn summarize(samples: &[Sample]) -> Vec<StageSummary> {
    Stage::ALL
        .into_iter()
        .filter_map(|stage| {
            let mut v: Vec<f64> = samples
                .iter()
                .filter(|s| s.stage == stage)
                .map(|s| s.dur_ns as f64 / 1e6)
                .collect();
            (!v.is_empty()).then(|| summarize_values(stage.name(), &mut v))
        })
        .collect()
}

/// The summaries as an aligned table.
pub fn format_table(summaries: &[StageSummary]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "  {:<17} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "stage (ms)", "count", "p50", "p90", "p99", "max", "mean"
    );
    for r in summaries {
        let _ = writeln!(
            s,
            "  {:<17} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            r.stage, r.count, r.p50_ms, r.p90_ms, r.p99_ms, r.max_ms, r.mean_ms
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(stage: Stage, ms: f64) -> Sample {
        Sample {
            stage,
            thread: 1,
            start_ns: 0,
            dur_ns: (ms * 1e6) as u64,
        }
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&v, 1.0), 100.0);
        assert_eq!(percentile(&[7.0], 0.99), 7.0);
        assert!(percentile(&[], 0.5).is_nan());
    }

    #[test]
    fn each_stage_is_summarised_from_its_own_samples_only() {
        let mut samples = vec![sample(Stage::Encoder, 2.0); 10];
        samples.extend(vec![sample(Stage::DenoiseStep, 1.0); 100]);
        samples.push(sample(Stage::DenoiseStep, 9.0));
        let s = summarize(&samples);
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].stage, s[0].count, s[0].p50_ms), ("encoder", 10, 2.0));
        assert_eq!((s[1].stage, s[1].count), ("denoise_step", 101));
        assert_eq!((s[1].p50_ms, s[1].max_ms), (1.0, 9.0));
        let table = format_table(&s);
        assert!(table.contains("denoise_step") && !table.contains("verifier"));
    }
}
