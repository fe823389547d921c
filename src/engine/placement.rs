//! Which execution provider really ran each node: read from an ONNX Runtime profile.
//!
//! Registering a provider with errors on failure and the CPU fallback disabled already makes a
//! provider that cannot take a graph an error; this check confirms it from the other side, by
//! running the graph once with profiling on and reading the provider of every node event.

use std::{collections::BTreeMap, path::Path};

use super::Provider;

/// Node counts per provider from one profiled run of one graph.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Placement {
    /// Distinct nodes seen, by the provider that ran them.
    pub nodes_by_provider: BTreeMap<String, usize>,
}

impl Placement {
    /// Counts the kernel events of an ONNX Runtime profile (read with
    /// [`crate::profiling::ort_profile::parse`]) by provider, each node once.
    pub fn from_profile_json(text: &str) -> Result<Self, String> {
        let events = crate::profiling::ort_profile::parse(text.as_bytes())?;
        let mut seen = std::collections::BTreeSet::new();
        let mut out = Placement::default();
        // A node runs once per `run`; count it once per provider.
        for e in events {
            if seen.insert((e.node, e.provider.clone())) {
                *out.nodes_by_provider.entry(e.provider).or_default() += 1;
            }
        }
        Ok(out)
    }

    /// Reads a profile file and deletes it.
    pub fn from_profile_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            format!(
                "cannot read the ONNX Runtime profile {}: {e}",
                path.display()
            )
        })?;
        let _ = std::fs::remove_file(path);
        Self::from_profile_json(&text)
    }

    /// Total nodes seen.
    pub fn total(&self) -> usize {
        self.nodes_by_provider.values().sum()
    }

    /// Nodes on providers `requested` does not allow (TensorRT allows CUDA for the nodes it
    /// hands over, and both allow no CPU node).
    pub fn foreign(&self, requested: Provider) -> Vec<(String, usize)> {
        let allowed: &[&str] = match requested {
            Provider::Cpu => &["CPUExecutionProvider"],
            Provider::Cuda => &["CUDAExecutionProvider"],
            Provider::Tensorrt => &["TensorrtExecutionProvider", "CUDAExecutionProvider"],
        };
        self.nodes_by_provider
            .iter()
            .filter(|(p, _)| !allowed.contains(&p.as_str()))
            .map(|(p, n)| (p.clone(), *n))
            .collect()
    }

    /// Checks that every node ran where `requested` allows; the error lists where they ran.
    pub fn verify(&self, requested: Provider) -> Result<(), String> {
        if self.total() == 0 {
            return Err("the profiled run recorded no node events".into());
        }
        let foreign = self.foreign(requested);
        if foreign.is_empty() {
            Ok(())
        } else {
            Err(format!(
                "{} of {} nodes did not run on {requested}: {}",
                foreign.iter().map(|(_, n)| n).sum::<usize>(),
                self.total(),
                self.summary()
            ))
        }
    }

    /// `12 on CPUExecutionProvider, 1 on CUDAExecutionProvider`.
    pub fn summary(&self) -> String {
        self.nodes_by_provider
            .iter()
            .map(|(p, n)| format!("{n} on {p}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PROFILE: &str = r#"[
      {"cat":"Session","name":"session_initialization","args":{}},
      {"cat":"Node","name":"TRTKernel_graph_main_0_kernel_time","args":{"op_name":"TRTKernel_graph_main_0","provider":"TensorrtExecutionProvider"}},
      {"cat":"Node","name":"TRTKernel_graph_main_0_kernel_time","args":{"op_name":"TRTKernel_graph_main_0","provider":"TensorrtExecutionProvider"}},
      {"cat":"Node","name":"Memcpy_fence_before","args":{"provider":"CUDAExecutionProvider"}},
      {"cat":"Node","name":"Memcpy_kernel_time","args":{"op_name":"MemcpyFromHost","provider":"CUDAExecutionProvider"}},
      {"cat":"Node","name":"Shape_3_kernel_time","args":{"op_name":"Shape","provider":"CPUExecutionProvider"}}
    ]"#;

    #[test]
    fn nodes_are_counted_once_per_provider_and_cpu_nodes_are_named() {
        let p = Placement::from_profile_json(PROFILE).unwrap();
        assert_eq!(p.total(), 3);
        assert_eq!(p.nodes_by_provider["TensorrtExecutionProvider"], 1);
        let e = p.verify(Provider::Tensorrt).unwrap_err();
        assert!(e.contains("1 of 3 nodes did not run on tensorrt"), "{e}");
        assert!(e.contains("1 on CPUExecutionProvider"), "{e}");
        assert!(p.verify(Provider::Cuda).is_err());
        assert!(p.verify(Provider::Cpu).is_err());
    }

    #[test]
    fn all_nodes_on_the_requested_provider_pass() {
        let p = Placement::from_profile_json(
            r#"[{"cat":"Node","name":"a_kernel_time","args":{"op_name":"Add","provider":"CPUExecutionProvider"}}]"#,
        )
        .unwrap();
        assert!(p.verify(Provider::Cpu).is_ok());
        assert!(p.verify(Provider::Cuda).is_err());
        assert!(Placement::default().verify(Provider::Cpu).is_err());
        assert!(Placement::from_profile_json("{").is_err());
    }
}
