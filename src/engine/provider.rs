//! Execution providers: which one to use, and registering it without silent CPU fallback.

use std::fmt;

use ort::{ep, session::builder::SessionBuilder};
use serde::Deserialize;

/// An execution provider mowam can run graphs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    /// ONNX Runtime's CPU kernels.
    Cpu,
    /// NVIDIA CUDA.
    Cuda,
    /// NVIDIA TensorRT (nodes TensorRT cannot take run on CUDA, never on the CPU).
    Tensorrt,
}

impl Provider {
    /// Every provider, in `doctor` order.
    pub const ALL: [Provider; 3] = [Provider::Cpu, Provider::Cuda, Provider::Tensorrt];

    /// ONNX Runtime's name for the provider.
    pub fn ort_name(self) -> &'static str {
        match self {
            Self::Cpu => "CPUExecutionProvider",
            Self::Cuda => "CUDAExecutionProvider",
            Self::Tensorrt => "TensorrtExecutionProvider",
        }
    }

    /// Providers that must be compiled into the library for this one to run.
    pub(crate) fn required_in_library(self) -> &'static [&'static str] {
        match self {
            Self::Cpu => &["CPUExecutionProvider"],
            Self::Cuda => &["CUDAExecutionProvider"],
            Self::Tensorrt => &["TensorrtExecutionProvider", "CUDAExecutionProvider"],
        }
    }
}

impl fmt::Display for Provider {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Tensorrt => "tensorrt",
        })
    }
}

/// What to do when the requested provider cannot run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Fallback {
    /// Run on the CPU instead, with a loud warning.
    Cpu,
}

/// Registers `provider` on `builder` so that a failure is an error, and forbids ONNX Runtime
/// from quietly placing nodes on the CPU.
pub(crate) fn register(
    builder: SessionBuilder,
    provider: Provider,
    device_id: i32,
) -> Result<SessionBuilder, String> {
    let eps = match provider {
        Provider::Cpu => return Ok(builder),
        Provider::Cuda => vec![ep::CUDA::default()
            .with_device_id(device_id)
            .build()
            .error_on_failure()],
        Provider::Tensorrt => vec![
            ep::TensorRT::default()
                .with_device_id(device_id)
                .build()
                .error_on_failure(),
            ep::CUDA::default()
                .with_device_id(device_id)
                .build()
                .error_on_failure(),
        ],
    };
    let builder = builder
        .with_execution_providers(eps)
        .map_err(|e| e.to_string())?;
    builder
        .with_disable_cpu_fallback()
        .map_err(|e| e.to_string())
}
