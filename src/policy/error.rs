//! Errors from running the policy.

use crate::engine::EngineError;

/// Why a chunk could not be produced. No partial chunk is ever returned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// ONNX Runtime or a provider could not be set up.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// An input does not fit the bundle.
    #[error("{what}: {problem}")]
    Input {
        /// Which input (e.g. `observation images`).
        what: String,
        /// What is wrong and what was expected.
        problem: String,
    },
    /// A request the bundle cannot serve.
    #[error("{0}")]
    Request(String),
    /// A graph failed at run time.
    #[error("{graph} failed to run: {message}")]
    Run {
        /// The graph.
        graph: String,
        /// ONNX Runtime's message.
        message: String,
    },
    /// A graph returned a tensor of the wrong shape or type.
    #[error("{graph} returned {output} as {got}, expected {expected}")]
    Output {
        /// The graph.
        graph: String,
        /// The output tensor.
        output: String,
        /// What came back.
        got: String,
        /// What the contract says.
        expected: String,
    },
    /// The policy served elsewhere could not give the chunk.
    #[error(transparent)]
    Remote(#[from] crate::remote::RemoteError),
    /// Ctrl-C or SIGTERM arrived between two denoising steps: the chunk was abandoned so
    /// that a stop never waits for a long chunk (large K) to finish.
    #[error("stopped by interrupt in the middle of a chunk; the chunk is discarded")]
    Interrupted,
    /// A graph produced NaN or infinity; nothing from this chunk may reach the robot.
    #[error("{graph} produced a non-finite value in {output}{} at flat index {index}; the chunk is discarded", step.map(|s| format!(" at denoising step {s}")).unwrap_or_default())]
    NonFinite {
        /// The graph.
        graph: String,
        /// The output tensor.
        output: String,
        /// The denoising step, for the denoiser.
        step: Option<usize>,
        /// First offending element.
        index: usize,
    },
}

impl PolicyError {
    /// Whether asking again (with a fresh observation) may succeed: a remote policy that is
    /// reconnecting. Everything else stops the run.
    pub fn is_transient(&self) -> bool {
        matches!(self, PolicyError::Remote(r) if r.is_transient())
    }
}
