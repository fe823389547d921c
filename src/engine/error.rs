//! Errors from loading ONNX Runtime and building sessions.

use std::path::PathBuf;

use super::Provider;

/// Why ONNX Runtime or an execution provider could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EngineError {
    /// No library was found at any place we look.
    #[error("ONNX Runtime library not found. Looked in:\n{}\nInstall it with `scripts/setup.sh`, or pass --ort-lib PATH / set ORT_DYLIB_PATH to a libonnxruntime.so (>= 1.{min_minor})", tried.join("\n"))]
    LibraryNotFound {
        /// Each place looked, with why it did not qualify.
        tried: Vec<String>,
        /// Minimum minor version the build needs.
        min_minor: u32,
    },
    /// A library was found but could not be loaded.
    #[error("cannot load ONNX Runtime from {} ({source_of}): {reason}. {hint}", path.display())]
    LibraryLoad {
        /// The library file.
        path: PathBuf,
        /// Where that path came from (`--ort-lib`, `ORT_DYLIB_PATH`...).
        source_of: String,
        /// What went wrong.
        reason: String,
        /// What to do.
        hint: String,
    },
    /// An earlier load failed in this process; ONNX Runtime cannot be retried in-process.
    #[error("ONNX Runtime failed to load earlier in this process and cannot be retried: {0}")]
    EarlierFailure(String),
    /// The process already loaded a different library.
    #[error("ONNX Runtime is already loaded from {} in this process; cannot also load {}", loaded.display(), requested.display())]
    AlreadyLoaded {
        /// The library in use.
        loaded: PathBuf,
        /// The one asked for now.
        requested: PathBuf,
    },
    /// The requested execution provider cannot run.
    #[error("execution provider {provider} is unavailable: {reason}. {}", if *can_fall_back { "Pass --fallback cpu to run on the CPU instead (logged), or fix the provider; `mowam-run doctor` shows what this machine supports" } else { "`mowam-run doctor` shows what this machine supports" })]
    ProviderUnavailable {
        /// The provider asked for.
        provider: Provider,
        /// Why it cannot run.
        reason: String,
        /// Whether `--fallback cpu` would help.
        can_fall_back: bool,
    },
    /// ONNX Runtime refused a graph: the file is not loadable (unknown operator, invalid
    /// graph), which makes the bundle invalid.
    #[error("ONNX Runtime cannot load {graph}: {message}. The bundle's graph is not loadable by this ONNX Runtime; re-export it with operators and opsets it supports")]
    Session {
        /// The graph file.
        graph: String,
        /// ONNX Runtime's message (names the node and operator).
        message: String,
    },
    /// ONNX Runtime could not prepare a session before reading the graph.
    #[error("ONNX Runtime cannot set up a session for {graph}: {message}")]
    SessionSetup {
        /// The graph file.
        graph: String,
        /// ONNX Runtime's message.
        message: String,
    },
    /// TensorRT engines for this bundle and machine were never built, and building them now
    /// would stall start-up for minutes.
    #[error("no prebuilt TensorRT engines for {} in {} (cache key {}: bundle checksums, {}, candidates_max {}): {}. Build them once with `mowam-run engines build --model {} --candidates-max {}` (same --config and provider settings), or pass --allow-engine-build to build them now", .0.bundle, .0.dir.display(), .0.key, .0.components, .0.k_max, .0.detail, .0.bundle, .0.k_max)]
    EnginesNotBuilt(Box<NotBuilt>),
    /// The start-up check found nodes on a provider other than the requested one.
    #[error("placement check of {graph} on {provider} failed: {detail}. The graph does not run where it was asked to; `mowam-run doctor` shows what this machine supports")]
    Placement {
        /// The graph file.
        graph: String,
        /// The provider its session was built for.
        provider: Provider,
        /// Where its nodes ran, or why the profile could not be read.
        detail: String,
    },
    /// Invalid engine settings.
    #[error("invalid engine setting: {0}")]
    Config(String),
}

impl EngineError {
    /// Exit code (see [`crate::EXIT_CODES`]): a graph ONNX Runtime cannot load is an invalid
    /// bundle (3), a setting that cannot work is bad input (2), the rest is ONNX Runtime or
    /// the provider being unavailable (4).
    pub fn exit_code(&self) -> i32 {
        match self {
            EngineError::Session { .. } => 3,
            EngineError::Config(_) => 2,
            _ => 4,
        }
    }
}

/// What [`EngineError::EnginesNotBuilt`] reports (boxed: it is the largest error).
#[derive(Debug)]
pub struct NotBuilt {
    /// The bundle folder.
    pub bundle: String,
    /// The cache folder that should hold them.
    pub dir: std::path::PathBuf,
    /// Its key.
    pub key: String,
    /// The rest of the key: ONNX Runtime, TensorRT, GPU, precision.
    pub components: String,
    /// Largest K in the key.
    pub k_max: usize,
    /// What is missing (the marker, or which graph's engine files).
    pub detail: String,
}
