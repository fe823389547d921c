//! Latency profiling: where every millisecond of a chunk and a control tick goes.
//!
//! ```text
//!  stage spans (tracing, target mowam::stage) ─┐
//!  control thread: record() (lock-free queue) ─┴─► Profiler ─► summary table (p50/p90/p99/max)
//!                                                            ├─► Chrome/Perfetto trace (--trace)
//!  ONNX Runtime's per-operator profile (--ort-profile) ─────────► top operators per graph
//!  profile sweep over K ─► latency, overhead, peak memory per K ─► JSON, SVG plot, K for a budget
//!  ONNX graphs ─► FLOPs, bytes per call (flops) ─┬─► GFLOP/s, GB/s, share of peak (roofline)
//!  one large MatMul through ONNX Runtime (peak) ─┘
//! ```

mod budget;
mod error;
pub mod flops;
pub mod memory;
pub mod ort_profile;
pub mod peak;
pub mod plot;
pub mod roofline;
mod sink;
mod stage;
mod summary;
pub mod sweep;
mod trace;

pub use budget::{check_budget, parse_candidates, pick_candidates};
pub use error::ProfilingError;
pub use sink::{global, install_global, record, Profiler, Sample, MAX_SAMPLES};
pub use stage::{Stage, TARGET};
pub use summary::{format_table, percentile, summarize, summarize_values, StageSummary};
pub use trace::{chrome_trace, write_chrome_trace};
