//! `mowam-run profile`: the latency of a full chunk and of each stage, the runtime overhead
//! and peak memory, for each K of a list — the inference-time scaling curve of a bundle on
//! this machine and provider.

use serde::Serialize;

use super::{
    memory, summarize, summarize_values, Profiler, ProfilingError, Sample, Stage, StageSummary,
};
use crate::{
    bundle::Language,
    policy::{ChunkPolicy, ChunkRequest, Noise, Observation},
};

/// What to measure.
#[derive(Debug, Clone)]
pub struct SweepConfig {
    /// Candidate counts, increasing.
    pub candidates: Vec<usize>,
    /// Measured chunks per K.
    pub iters: usize,
    /// Unmeasured chunks per K before those (lazy initialisation, caches, allocator).
    pub warmup: usize,
    /// Noise seed of the first chunk; chunk `i` uses `seed + i`.
    pub seed: u64,
}

/// The measurements for one K.
#[derive(Debug, Clone, Serialize)]
pub struct KResult {
    /// Candidates per chunk.
    pub k: usize,
    /// Full chunk latency (observation to decoded actions, capture excluded).
    pub chunk: StageSummary,
    /// Every stage seen while producing these chunks (capture included).
    pub stages: Vec<StageSummary>,
    /// Time inside ONNX Runtime's run calls per chunk.
    pub in_runtime: StageSummary,
    /// Chunk wall time minus time inside ONNX Runtime, per chunk.
    pub overhead: StageSummary,
    /// Mean overhead as a share of mean chunk time, percent.
    pub overhead_pct: f64,
    /// Peak resident memory of the process while these chunks ran, MiB.
    pub peak_rss_mib: Option<f64>,
}

/// A whole sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepReport {
    /// The bundle's manifest name.
    pub name: String,
    /// Bundle name, directory and instruction.
    pub bundle: String,
    /// Execution provider per graph (with the fallback reason, if any).
    pub providers: Vec<(String, String, Option<String>)>,
    /// CPU model and cores.
    pub machine: String,
    /// ONNX Runtime version.
    pub onnxruntime: String,
    /// Thread pool, intra-op threads, spinning and encoder reuse, in words (empty for a
    /// remote policy).
    pub runtime: String,
    /// Measured chunks per K.
    pub iters: usize,
    /// Warm-up chunks per K.
    pub warmup: usize,
    /// One entry per K.
    pub results: Vec<KResult>,
    /// The budget asked for and the K it allows.
    pub budget: Option<BudgetChoice>,
    /// Ctrl-C stopped the sweep: `results` holds the K values measured before it.
    pub interrupted: bool,
    /// K > 1 was timed without a verifier (`--unverified`): K candidates sampled, the
    /// first kept.
    pub unverified: bool,
    /// FLOPs and bytes per graph and chunk, the rates reached and the share of the GEMM
    /// peak; `None` for a remote policy.
    pub work: Option<super::roofline::WorkReport>,
}

/// The outcome of `--latency-budget`.
#[derive(Debug, Clone, Serialize)]
pub struct BudgetChoice {
    /// Budget for the p99 chunk latency, ms.
    pub budget_ms: f64,
    /// The largest K that fits, if any.
    pub k: Option<usize>,
    /// Why none fits.
    pub problem: Option<String>,
}

impl SweepReport {
    /// `(K, p99 chunk ms)` pairs.
    pub fn p99s(&self) -> Vec<(usize, f64)> {
        self.results.iter().map(|r| (r.k, r.chunk.p99_ms)).collect()
    }

    /// Applies a latency budget to the measurements.
    pub fn choose(&mut self, budget_ms: f64) -> Result<usize, ProfilingError> {
        let r = super::pick_candidates(&self.p99s(), budget_ms);
        self.budget = Some(BudgetChoice {
            budget_ms,
            k: r.as_ref().ok().copied(),
            problem: r.as_ref().err().map(ToString::to_string),
        });
        r
    }

    /// The human-readable report: the K table, then each K's stage table.
    pub fn render(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "profile    {} on {}", self.bundle, self.machine);
        let _ = writeln!(s, "onnxruntime {}", self.onnxruntime);
        if !self.runtime.is_empty() {
            let _ = writeln!(s, "runtime    {}", self.runtime);
        }
        for (g, p, fb) in &self.providers {
            let _ = writeln!(
                s,
                "graph      {g}: {p}{}",
                fb.as_ref()
                    .map(|r| format!(" (FALLBACK: {r})"))
                    .unwrap_or_default()
            );
        }
        let _ = writeln!(
            s,
            "chunks     {} measured per K after {} warm-up\n",
            self.iters, self.warmup
        );
        let _ = writeln!(
            s,
            "  {:>4} {:>9} {:>9} {:>9} {:>9} {:>11} {:>10} {:>8} {:>10}",
            "K",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "max ms",
            "in ORT ms",
            "overhead",
            "ovh %",
            "peak MiB"
        );
        for r in &self.results {
            let _ = writeln!(
                s,
                "  {:>4} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>11.2} {:>10.3} {:>7.2}% {:>10}",
                r.k,
                r.chunk.p50_ms,
                r.chunk.p90_ms,
                r.chunk.p99_ms,
                r.chunk.max_ms,
                r.in_runtime.p50_ms,
                r.overhead.p50_ms,
                r.overhead_pct,
                r.peak_rss_mib
                    .map_or_else(|| "n/a".into(), |m| format!("{m:.1}"))
            );
        }
        let _ = writeln!(
            s,
            "  (overhead = chunk wall time minus time inside ONNX Runtime's run calls, p50 per chunk)"
        );
        if let Some(w) = &self.work {
            s.push_str(&w.render());
        }
        for r in &self.results {
            let _ = writeln!(s, "\nK = {}\n{}", r.k, super::format_table(&r.stages));
        }
        if self.interrupted {
            let _ = writeln!(
                s,
                "stopped    by interrupt: only the K values above were measured"
            );
        }
        if let Some(b) = &self.budget {
            match (b.k, &b.problem) {
                (Some(k), _) => {
                    let _ = writeln!(
                        s,
                        "budget     {} ms for the p99 chunk latency: K = {k} is the largest that fits",
                        b.budget_ms
                    );
                }
                (None, Some(p)) => {
                    let _ = writeln!(s, "budget     {p}");
                }
                _ => {}
            }
        }
        s
    }
}

/// Measures `policy` for each K of `cfg`. `capture` yields one observation per chunk (timed
/// as the capture stage); `progress(done, total)` is called after every chunk. Stage times come
/// from `profiler`, whose layer must be installed in the `tracing` subscriber; the measured
/// chunks' samples are returned with the results (for a trace).
///
/// Ctrl-C (once a handler is installed, [`crate::record::interrupted`]) ends the sweep after
/// the chunk in progress, or within it between denoising steps: the K values measured whole
/// are returned, fewer than asked for; none measured is an error.
pub fn sweep(
    policy: &mut dyn ChunkPolicy,
    language: &Language,
    cfg: &SweepConfig,
    profiler: &Profiler,
    capture: &mut dyn FnMut() -> Result<Observation, crate::Error>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Vec<KResult>, Vec<Sample>), crate::Error> {
    if cfg.candidates.is_empty() || cfg.iters == 0 {
        return Err(ProfilingError::Request(
            "give at least one candidate count and --iters of at least 1".into(),
        )
        .into());
    }
    for &k in &cfg.candidates {
        policy.check_candidates(k)?;
    }
    let total = cfg.candidates.len() * (cfg.iters + cfg.warmup);
    let mut done = 0;
    let mut results = Vec::new();
    let mut kept = Vec::new();
    // `None`: stopped by interrupt.
    let mut one = |policy: &mut dyn ChunkPolicy, k: usize, i: usize| -> Result<_, crate::Error> {
        if crate::record::interrupted() {
            return Ok(None);
        }
        let obs = {
            let _span = crate::stage_span!("capture").entered();
            capture()?
        };
        let noise = Noise::Seeded(cfg.seed + i as u64);
        let request = ChunkRequest {
            obs: &obs,
            lang: language,
            candidates: k,
            noise: &noise,
            guidance: None,
            step: i as u64,
        };
        let mut result = policy.chunk(&request);
        // A remote policy reconnecting: its reconnect window bounds the retries.
        while matches!(&result, Err(e) if e.is_transient()) {
            result = policy.chunk(&request);
        }
        match result {
            Ok(chunk) => Ok(Some(chunk.timing)),
            Err(crate::policy::PolicyError::Interrupted) => Ok(None),
            Err(e) => Err(e.into()),
        }
    };
    let stopped = |results: Vec<KResult>, kept| {
        if results.is_empty() {
            Err(ProfilingError::Request(
                "stopped by interrupt before any candidate count was measured whole".into(),
            )
            .into())
        } else {
            Ok((results, kept))
        }
    };
    for &k in &cfg.candidates {
        for i in 0..cfg.warmup {
            if one(policy, k, i)?.is_none() {
                return stopped(results, kept);
            }
            done += 1;
            progress(done, total);
        }
        profiler.take();
        let peak_tracked = memory::reset_peak();
        let mut in_rt = Vec::with_capacity(cfg.iters);
        let mut overhead = Vec::with_capacity(cfg.iters);
        let mut totals = Vec::with_capacity(cfg.iters);
        for i in 0..cfg.iters {
            let Some(t) = one(policy, k, cfg.warmup + i)? else {
                profiler.take();
                return stopped(results, kept);
            };
            in_rt.push(t.in_runtime().as_secs_f64() * 1e3);
            overhead.push(t.overhead().as_secs_f64() * 1e3);
            totals.push(t.total.as_secs_f64() * 1e3);
            done += 1;
            progress(done, total);
        }
        let peak = (peak_tracked || results.is_empty())
            .then(memory::peak_rss_bytes)
            .flatten()
            .map(|b| b as f64 / (1024.0 * 1024.0));
        let samples = profiler.take();
        let stages = summarize(&samples);
        let chunk = stages
            .iter()
            .find(|s| s.stage == Stage::Chunk.name())
            .cloned()
            .ok_or_else(|| {
                ProfilingError::Request(
                    "no stage spans reached the profiler: install Profiler::layer() in the tracing subscriber".into(),
                )
            })?;
        let mean_total = totals.iter().sum::<f64>() / totals.len() as f64;
        let mean_overhead = overhead.iter().sum::<f64>() / overhead.len() as f64;
        results.push(KResult {
            k,
            chunk,
            stages,
            in_runtime: summarize_values("in_runtime", &mut in_rt),
            overhead: summarize_values("overhead", &mut overhead),
            overhead_pct: 100.0 * mean_overhead / mean_total,
            peak_rss_mib: peak,
        });
        kept.extend(samples);
    }
    Ok((results, kept))
}

/// CPU model and core count, for reports.
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores, {}", std::env::consts::OS)
}
