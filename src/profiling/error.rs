//! Errors of the profiler and of the profile sweep.

use std::path::PathBuf;

/// What went wrong while profiling or writing a profile.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ProfilingError {
    /// An output file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// An output path cannot be used, or its file could not be written whole.
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// ONNX Runtime's profile file could not be read or parsed.
    #[error("ONNX Runtime profile {path}: {problem}")]
    OrtProfile {
        /// The file ONNX Runtime wrote.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// The request cannot be served (bad candidate list, unknown plot format, …).
    #[error("{0}")]
    Request(String),
    /// The GEMM peak benchmark could not run or computed a wrong result.
    #[error("GEMM peak benchmark: {0}")]
    Peak(String),
    /// No candidate count fits the latency budget.
    #[error("no candidate count fits the latency budget of {budget_ms} ms: the smallest measured, K = {k}, has p99 {p99_ms:.2} ms; raise --latency-budget, use a faster provider or a smaller bundle")]
    NothingFits {
        /// The budget.
        budget_ms: f64,
        /// The smallest K measured.
        k: usize,
        /// Its p99 chunk latency.
        p99_ms: f64,
    },
}
