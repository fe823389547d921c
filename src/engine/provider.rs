//! Execution providers: which one to use, and registering it so that a failure is an error.

use std::fmt;

use ort::{ep, session::builder::SessionBuilder};
use serde::Deserialize;

/// Whether graphs exchange tensors through ONNX Runtime's IoBinding (device-resident
/// encoder outputs) or through plain `run` calls.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum IoBindingMode {
    /// On for CUDA and TensorRT, off for the CPU.
    #[default]
    Auto,
    /// Always (also on the CPU, where it gives the same numbers as `off`).
    On,
    /// Never.
    Off,
}

impl IoBindingMode {
    /// Whether binding is used for graphs on `provider`.
    pub fn enabled_for(self, provider: Provider) -> bool {
        match self {
            Self::Auto => provider != Provider::Cpu,
            Self::On => true,
            Self::Off => false,
        }
    }
}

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

/// Per-session provider settings beyond the provider itself.
#[derive(Debug, Clone, Default)]
pub(crate) struct ProviderOptions<'a> {
    /// TensorRT options of this graph (caches, profile, precision).
    pub tensorrt: Option<&'a super::tensorrt::GraphOptions>,
}

/// Registers `provider` on `builder` so that a failure to register is an error.
///
/// ONNX Runtime's CPU fallback stays allowed on CUDA and TensorRT: the CUDA provider itself
/// puts shape arithmetic on the CPU (a graph with a dynamic K has such a chain), and with the
/// fallback disabled such a session cannot be created at all. That no other node ends on
/// the CPU is checked instead from a profiled chunk ([`super::placement::Placement::verify`]),
/// before any command uses the sessions.
pub(crate) fn register(
    builder: SessionBuilder,
    provider: Provider,
    device_id: i32,
    options: &ProviderOptions<'_>,
) -> Result<SessionBuilder, String> {
    let cuda = || {
        ep::CUDA::default()
            .with_device_id(device_id)
            .build()
            .error_on_failure()
    };
    let eps = match provider {
        Provider::Cpu => return Ok(builder),
        Provider::Cuda => vec![cuda()],
        Provider::Tensorrt => {
            let mut trt = ep::TensorRT::default().with_device_id(device_id);
            if let Some(o) = options.tensorrt {
                trt = o.apply(trt);
            }
            // Nodes TensorRT cannot take go to CUDA (registered after it).
            vec![trt.build().error_on_failure(), cuda()]
        }
    };
    builder
        .with_execution_providers(eps)
        .map_err(|e| e.to_string())
}
