//! Where a chunk's time goes against the machine's limit: the counted work of each graph
//! ([`super::flops`]) over its measured latency, as GFLOP/s, GB/s and a share of the GEMM
//! peak ([`super::peak`]), with the arithmetic intensity that says whether a graph is
//! compute- or memory-bound.

use std::fmt::Write;

use serde::Serialize;

use super::{
    flops::{BundleWork, GraphWork, UnknownWork},
    peak::Peak,
    sweep::KResult,
    Stage,
};

/// How the counts are defined, for readers of the JSON.
pub const METHOD: &str = "FLOPs: MatMul/Gemm/Conv/attention nodes, 2 per multiply-add (elementwise, normalisation and softmax work not counted as FLOPs); bytes: every operand of every node read once and every result written once (no fusion or cache reuse), views (Reshape, Squeeze, ...) excluded; counted from the ONNX graphs with K and the manifest's sizes substituted; rates are work / p50 latency";

/// The work section of a profile.
#[derive(Debug, Clone, Serialize)]
pub struct WorkReport {
    /// How the counts and rates are defined.
    pub method: &'static str,
    /// The GEMM peak, if it could be measured.
    pub peak: Option<Peak>,
    /// Why the peak is missing.
    pub peak_problem: Option<String>,
    /// Why the graphs could not be counted (then `results` is empty).
    pub count_problem: Option<String>,
    /// One entry per measured K.
    pub results: Vec<KWork>,
}

/// The work and rates at one K.
#[derive(Debug, Clone, Serialize)]
pub struct KWork {
    /// Candidates.
    pub k: usize,
    /// Each graph that ran, per call.
    pub graphs: Vec<GraphRate>,
    /// The whole chunk: every call of every graph.
    pub chunk: Rate,
}

/// One graph's counted work per call, and its measured rate.
#[derive(Debug, Clone, Serialize)]
pub struct GraphRate {
    /// Stage name: `encoder`, `denoise_step` or `verifier`.
    pub graph: &'static str,
    /// Calls per chunk (measured; below 1 for the encoder when chunks reuse its outputs).
    pub calls_per_chunk: f64,
    /// Counted work of one call.
    pub work: GraphWork,
    /// Rate of one call.
    pub rate: Rate,
}

/// Work over time.
#[derive(Debug, Clone, Serialize)]
pub struct Rate {
    /// FLOPs.
    pub flops: u64,
    /// Bytes moved.
    pub bytes: u64,
    /// FLOP per byte.
    pub flop_per_byte: Option<f64>,
    /// Median latency, ms.
    pub p50_ms: f64,
    /// FLOPs / p50, in 10⁹ per second.
    pub gflop_per_s: f64,
    /// Bytes / p50, in 10⁹ per second.
    pub gbyte_per_s: f64,
    /// `gflop_per_s` over the peak's (0–1); `None` without a peak.
    pub peak_share: Option<f64>,
}

impl Rate {
    fn new(flops: u64, bytes: u64, p50_ms: f64, peak: Option<&Peak>) -> Self {
        let per_s = |n: u64| n as f64 / (p50_ms * 1e6);
        Self {
            flops,
            bytes,
            flop_per_byte: (bytes > 0).then(|| flops as f64 / bytes as f64),
            p50_ms,
            gflop_per_s: per_s(flops),
            gbyte_per_s: per_s(bytes),
            peak_share: peak
                .filter(|p| p.gflop_per_s > 0.0)
                .map(|p| per_s(flops) / p.gflop_per_s),
        }
    }
}

/// Pairs each measured K with its counted work. Calls per chunk come from the stage counts
/// (the verifier runs only for K > 1), so the chunk's work is what really ran.
pub fn rates(works: &[BundleWork], results: &[KResult], peak: Option<&Peak>) -> Vec<KWork> {
    let mut out = Vec::new();
    for r in results {
        let Some(w) = works.iter().find(|w| w.k == r.k) else {
            continue;
        };
        let chunks = r.chunk.count.max(1) as u64;
        let mut graphs = Vec::new();
        let (mut flops, mut bytes) = (0u64, 0u64);
        for (stage, work) in [
            (Stage::Encoder, Some(&w.encoder)),
            (Stage::DenoiseStep, Some(&w.denoiser)),
            (Stage::Verifier, w.verifier.as_ref()),
        ] {
            let (Some(work), Some(s)) = (work, r.stages.iter().find(|s| s.stage == stage.name()))
            else {
                continue;
            };
            let calls = s.count as f64 / chunks as f64;
            let times = |n: u64| (n as f64 * calls).round() as u64;
            flops = flops.saturating_add(times(work.flops));
            bytes = bytes.saturating_add(times(work.bytes));
            graphs.push(GraphRate {
                graph: stage.name(),
                calls_per_chunk: calls,
                rate: Rate::new(work.flops, work.bytes, s.p50_ms, peak),
                work: work.clone(),
            });
        }
        out.push(KWork {
            k: r.k,
            graphs,
            chunk: Rate::new(flops, bytes, r.chunk.p50_ms, peak),
        });
    }
    out
}

impl WorkReport {
    /// The text section of the profile.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "\nwork per graph call, counted from the ONNX graphs; rates = work / p50 latency"
        );
        let _ = writeln!(
            s,
            "  (FLOPs: MatMul/Gemm/Conv/attention, 2 per multiply-add; bytes: every operand read and every result written once)"
        );
        match (&self.peak, &self.peak_problem) {
            (Some(p), _) => {
                let _ = writeln!(
                    s,
                    "peak       {:.1} GFLOP/s: {} ({:.2} ms)",
                    p.gflop_per_s, p.method, p.best_ms
                );
            }
            (None, Some(why)) => {
                let _ = writeln!(s, "peak       not measured: {why}");
            }
            (None, None) => {}
        }
        if let Some(why) = &self.count_problem {
            let _ = writeln!(s, "work       not counted: {why}");
            return s;
        }
        let _ = writeln!(
            s,
            "  {:>4}  {:<13} {:>5} {:>10} {:>9} {:>7} {:>9} {:>9} {:>8} {:>7}",
            "K", "graph", "calls", "MFLOP", "MB", "FLOP/B", "p50 ms", "GFLOP/s", "GB/s", "% peak"
        );
        for k in &self.results {
            let rows = k
                .graphs
                .iter()
                .map(|g| (g.graph, Some(g.calls_per_chunk), &g.rate))
                .chain([("chunk", None, &k.chunk)]);
            for (name, calls, r) in rows {
                let _ = writeln!(
                    s,
                    "  {:>4}  {:<13} {:>5} {:>10.1} {:>9.2} {:>7} {:>9.2} {:>9.2} {:>8.2} {:>7}",
                    k.k,
                    name,
                    calls.map_or_else(String::new, |c: f64| if c.fract() == 0.0 {
                        format!("{c:.0}")
                    } else {
                        format!("{c:.2}")
                    }),
                    r.flops as f64 / 1e6,
                    r.bytes as f64 / 1e6,
                    r.flop_per_byte
                        .map_or_else(|| "-".into(), |i| format!("{i:.2}")),
                    r.p50_ms,
                    r.gflop_per_s,
                    r.gbyte_per_s,
                    r.peak_share
                        .map_or_else(|| "-".into(), |p| format!("{:.1}%", 100.0 * p)),
                );
            }
        }
        let _ = writeln!(
            s,
            "  (chunk = every call of every graph over the p50 chunk latency; a graph far below the peak at a low FLOP/B is bound by memory traffic or per-node overhead, not arithmetic)"
        );
        // A node unknown at several K is listed once.
        let mut unknown: Vec<(&str, &UnknownWork)> = Vec::new();
        for g in self.results.iter().flat_map(|k| &k.graphs) {
            for u in &g.work.unknown {
                let seen = unknown
                    .iter()
                    .any(|(f, o)| *f == g.work.file && o.node == u.node && o.missing == u.missing);
                if !seen {
                    unknown.push((&g.work.file, u));
                }
            }
        }
        match unknown.as_slice() {
            [] => {
                let _ = writeln!(
                    s,
                    "unknown    none: every node's FLOPs and bytes are counted"
                );
            }
            some => {
                let _ = writeln!(
                    s,
                    "unknown    {} node counts are NOT in the totals above (all in --json):",
                    some.len()
                );
                for (file, u) in some.iter().take(5) {
                    let _ = writeln!(
                        s,
                        "           {file}: {} ({}) {}: {}",
                        u.node, u.op, u.missing, u.why
                    );
                }
            }
        }
        s
    }
}

/// What `mowam-run profile --help` says about the work section.
pub const HELP: &str = "Work against the machine's limit: for each graph call (encoder, denoiser step, verifier) and the whole chunk at each K, the report gives the FLOPs (MatMul/Gemm/Conv/attention nodes, 2 per multiply-add) and bytes moved (every operand of every node read and every result written once), counted from the ONNX graphs with K and the manifest's sizes substituted; the arithmetic intensity (FLOP/byte); and the rates reached (work / p50 latency) in GFLOP/s, GB/s and as a share of this machine's peak. The peak is measured once per run by one large float32 MatMul through the same ONNX Runtime library, provider and thread pool as the graphs. A graph near the peak is compute-bound; one far below it at a low intensity is bound by memory traffic or per-node overhead. Nodes whose work cannot be counted are listed, never counted as zero. JSON (--json): `work`.";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profiling::summarize_values;

    fn stage(name: &'static str, ms: &[f64]) -> crate::profiling::StageSummary {
        summarize_values(name, &mut ms.to_vec())
    }

    fn work(file: &str, flops: u64, bytes: u64) -> GraphWork {
        GraphWork {
            file: file.into(),
            flops,
            matmul_flops: flops,
            bytes,
            ..GraphWork::default()
        }
    }

    #[test]
    fn rates_use_measured_calls_and_p50s() {
        // Two chunks of 10 ms, each one encoder call (2 ms), 4 steps (1 ms), one verifier.
        let result = KResult {
            k: 2,
            chunk: stage("chunk", &[10.0, 10.0]),
            stages: vec![
                stage("encoder", &[2.0, 2.0]),
                stage("denoise_step", &[1.0; 8]),
                stage("verifier", &[0.5, 0.5]),
            ],
            in_runtime: stage("in_runtime", &[9.0, 9.0]),
            overhead: stage("overhead", &[1.0, 1.0]),
            overhead_pct: 10.0,
            peak_rss_mib: None,
        };
        let works = [BundleWork {
            k: 2,
            encoder: work("e.onnx", 4_000_000, 1_000_000),
            denoiser: work("d.onnx", 1_000_000, 2_000_000),
            verifier: Some(work("v.onnx", 500_000, 0)),
        }];
        let peak = Peak {
            gflop_per_s: 4.0,
            n: 128,
            best_ms: 1.0,
            runs: 7,
            provider: "cpu".into(),
            method: "test".into(),
        };
        let [k] = rates(&works, std::slice::from_ref(&result), Some(&peak))
            .try_into()
            .unwrap();
        let calls: Vec<(&str, f64)> = k
            .graphs
            .iter()
            .map(|g| (g.graph, g.calls_per_chunk))
            .collect();
        assert_eq!(
            calls,
            [("encoder", 1.0), ("denoise_step", 4.0), ("verifier", 1.0)]
        );
        // 4 MFLOP in 2 ms = 2 GFLOP/s = half the peak; 1 MB in 2 ms = 0.5 GB/s.
        let enc = &k.graphs[0].rate;
        assert!((enc.gflop_per_s - 2.0).abs() < 1e-12 && (enc.gbyte_per_s - 0.5).abs() < 1e-12);
        assert_eq!(enc.peak_share, Some(0.5));
        assert_eq!(enc.flop_per_byte, Some(4.0));
        assert_eq!(
            k.graphs[2].rate.flop_per_byte, None,
            "no bytes, no intensity"
        );
        // Chunk: 4 + 4·1 + 0.5 MFLOP over 10 ms.
        assert_eq!(k.chunk.flops, 8_500_000);
        assert_eq!(k.chunk.bytes, 9_000_000);
        assert!((k.chunk.gflop_per_s - 0.85).abs() < 1e-12);
        // A K with no counted work is left out rather than paired with another K's.
        assert!(rates(&[], &[result], None)[..].is_empty());
    }

    #[test]
    fn the_text_names_unknown_nodes_and_a_missing_peak() {
        let mut g = work("d.onnx", 1, 1);
        g.unknown.push(UnknownWork {
            node: "node_Einsum_3".into(),
            op: "Einsum".into(),
            missing: "flops",
            why: "no FLOP rule for Einsum".into(),
        });
        let rate = Rate::new(1, 1, 1.0, None);
        let report = WorkReport {
            method: METHOD,
            peak: None,
            peak_problem: Some("cannot build the benchmark session: x".into()),
            count_problem: None,
            results: vec![KWork {
                k: 1,
                graphs: vec![GraphRate {
                    graph: "denoise_step",
                    calls_per_chunk: 10.0,
                    work: g,
                    rate: rate.clone(),
                }],
                chunk: rate,
            }],
        };
        let text = report.render();
        assert!(
            text.contains("peak       not measured: cannot build"),
            "{text}"
        );
        assert!(
            text.contains("1 node counts are NOT in the totals"),
            "{text}"
        );
        assert!(
            text.contains("d.onnx: node_Einsum_3 (Einsum) flops: no FLOP rule"),
            "{text}"
        );
        assert!(!text.contains("unknown    none"), "{text}");
    }
}
