//! The crate-wide error, and the process exit code for each kind.

/// Any error from mowam's library.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The bundle is missing, unreadable or breaks the contract.
    #[error(transparent)]
    Bundle(#[from] crate::bundle::BundleError),
    /// ONNX Runtime or an execution provider cannot be used.
    #[error(transparent)]
    Engine(#[from] crate::engine::EngineError),
    /// The policy could not produce a chunk.
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// An input or output file is wrong.
    #[error(transparent)]
    Npz(#[from] crate::npz::NpzError),
    /// The config file is wrong.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The closed loop could not run or stopped on a fault.
    #[error(transparent)]
    Pipeline(#[from] crate::pipeline::PipelineError),
    /// Profiling could not measure or write its output.
    #[error(transparent)]
    Profiling(#[from] crate::profiling::ProfilingError),
    /// A task, demonstration or evaluation request is wrong, or its files cannot be written.
    #[error(transparent)]
    Task(#[from] crate::tasks::TaskError),
}

impl Error {
    /// Exit code: 6 robot fault (the arm was left holding, or no usable controller answered), 2 bad input or request, 3 invalid bundle, 4 ONNX Runtime or provider
    /// unavailable, 5 inference failed (a graph errored or produced NaN).
    pub fn exit_code(&self) -> i32 {
        use crate::policy::PolicyError as P;
        match self {
            Error::Npz(_) | Error::Config(_) | Error::Profiling(_) | Error::Task(_) => 2,
            Error::Bundle(_) => 3,
            Error::Engine(_) => 4,
            Error::Policy(p) | Error::Pipeline(crate::pipeline::PipelineError::Policy(p)) => {
                match p {
                    P::Engine(_) => 4,
                    P::Input { .. } | P::Request(_) => 2,
                    _ => 5,
                }
            }
            Error::Pipeline(crate::pipeline::PipelineError::Config(_)) => 2,
            Error::Pipeline(_) => 6,
        }
    }
}
