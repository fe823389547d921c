//! Which execution provider really ran each node: read from an ONNX Runtime profile.
//!
//! Registering a provider with errors on failure and the CPU fallback disabled already makes a
//! provider that cannot take a graph an error; this check confirms it from the other side, by
//! running the graph once with profiling on and reading the provider of every node event.

use std::{collections::BTreeMap, path::Path};

use super::Provider;
use crate::profiling::ort_profile::TypeShape;

/// Node counts per provider from one profiled run of one graph, and each node.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Placement {
    /// Distinct nodes seen, by the provider that ran them.
    pub nodes_by_provider: BTreeMap<String, usize>,
    /// Every distinct (node, provider) seen, in the order of first appearance.
    pub nodes: Vec<PlacedNode>,
}

/// One node of a profiled run and where it ran.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlacedNode {
    /// Node name in the graph.
    pub node: String,
    /// Operator type.
    pub op: String,
    /// The provider that ran it.
    pub provider: String,
    /// It only computes shapes: see [`is_shape_work`].
    pub shape_work: bool,
}

/// Largest integer output a node may produce and still count as shape arithmetic: a shape
/// vector has one element per dimension.
pub const MAX_SHAPE_ELEMENTS: u64 = 64;

/// Whether a node only does shape arithmetic: every output a small integer (or bool)
/// tensor, and every input one too, except for `Shape` and `Size`, which read only the
/// dimensions of theirs. ONNX Runtime's CUDA provider deliberately leaves such nodes on the
/// CPU (its `GetCpuPreferredNodes`: the values are needed on the host to size the next
/// kernel's launch); nothing else may run there.
pub fn is_shape_work(op: &str, inputs: &[TypeShape], outputs: &[TypeShape]) -> bool {
    let small_int = |t: &TypeShape| {
        matches!(t.dtype.as_str(), "int64" | "int32" | "bool") && t.elements() <= MAX_SHAPE_ELEMENTS
    };
    let reads_only_dims = matches!(op, "Shape" | "Size");
    !outputs.is_empty()
        && !op.starts_with("Memcpy")
        && outputs.iter().all(small_int)
        && (reads_only_dims || inputs.iter().all(small_int))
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
            if seen.insert((e.node.clone(), e.provider.clone())) {
                *out.nodes_by_provider.entry(e.provider.clone()).or_default() += 1;
                out.nodes.push(PlacedNode {
                    shape_work: is_shape_work(&e.op, &e.inputs, &e.outputs),
                    node: e.node,
                    op: e.op,
                    provider: e.provider,
                });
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

    /// Nodes on providers `requested` does not allow. TensorRT allows CUDA for the nodes it
    /// hands over; CUDA and TensorRT allow shape arithmetic on the CPU ([`is_shape_work`])
    /// and no other CPU node.
    pub fn foreign(&self, requested: Provider) -> Vec<&PlacedNode> {
        let allowed: &[&str] = match requested {
            Provider::Cpu => &["CPUExecutionProvider"],
            Provider::Cuda => &["CUDAExecutionProvider"],
            Provider::Tensorrt => &["TensorrtExecutionProvider", "CUDAExecutionProvider"],
        };
        let cpu_shapes_ok = requested != Provider::Cpu;
        self.nodes
            .iter()
            .filter(|n| {
                !(allowed.contains(&n.provider.as_str())
                    || (cpu_shapes_ok && n.provider == "CPUExecutionProvider" && n.shape_work))
            })
            .collect()
    }

    /// Nodes that ran on `provider`.
    pub fn on(&self, provider: &str) -> impl Iterator<Item = &PlacedNode> + '_ {
        let provider = provider.to_string();
        self.nodes.iter().filter(move |n| n.provider == provider)
    }

    /// Checks that every node ran where `requested` allows; the error lists where they ran
    /// and names the nodes that may not run where they did.
    pub fn verify(&self, requested: Provider) -> Result<(), String> {
        if self.total() == 0 {
            return Err("the profiled run recorded no node events".into());
        }
        let foreign = self.foreign(requested);
        if foreign.is_empty() {
            return Ok(());
        }
        let mut named: Vec<String> = foreign
            .iter()
            .take(8)
            .map(|n| format!("{} ({}) on {}", n.node, n.op, n.provider))
            .collect();
        if foreign.len() > 8 {
            named.push(format!("{} more", foreign.len() - 8));
        }
        Err(format!(
            "{} of {} nodes did not run on {requested}: {}; not allowed there: {}",
            foreign.len(),
            self.total(),
            self.summary(),
            named.join(", ")
        ))
    }

    /// `12 on CUDAExecutionProvider, 2 on CPUExecutionProvider (2 shape arithmetic)`.
    pub fn summary(&self) -> String {
        self.nodes_by_provider
            .iter()
            .map(|(p, n)| {
                let shapes = if p == "CPUExecutionProvider" {
                    self.on(p).filter(|n| n.shape_work).count()
                } else {
                    0
                };
                if shapes > 0 && shapes < *n {
                    format!("{n} on {p} ({shapes} shape arithmetic)")
                } else if shapes > 0 {
                    format!("{n} on {p} (shape arithmetic)")
                } else {
                    format!("{n} on {p}")
                }
            })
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

    /// The shape chain the CUDA provider leaves on the CPU (Shape of a float tensor, then
    /// integer Concat) passes for cuda and tensorrt; float compute or a copy there does not.
    #[test]
    fn shape_arithmetic_may_stay_on_the_cpu_and_nothing_else() {
        let node = |name: &str, op: &str, provider: &str, ins: &str, outs: &str| {
            format!(
                r#"{{"cat":"Node","name":"{name}_kernel_time","args":{{"op_name":"{op}","provider":"{provider}","input_type_shape":{ins},"output_type_shape":{outs}}}}}"#
            )
        };
        let cuda = "CUDAExecutionProvider";
        let cpu = "CPUExecutionProvider";
        let base = [
            node(
                "mm",
                "MatMul",
                cuda,
                r#"[{"float":[4,8]},{"float":[8,8]}]"#,
                r#"[{"float":[4,8]}]"#,
            ),
            node(
                "shape",
                "Shape",
                cpu,
                r#"[{"float":[4,8]}]"#,
                r#"[{"int64":[2]}]"#,
            ),
            node(
                "cat",
                "Concat",
                cpu,
                r#"[{"int64":[1]},{"int64":[2]}]"#,
                r#"[{"int64":[3]}]"#,
            ),
        ];
        let profile = |extra: &[String]| {
            let all: Vec<String> = base.iter().chain(extra).cloned().collect();
            Placement::from_profile_json(&format!("[{}]", all.join(","))).unwrap()
        };
        let ok = profile(&[]);
        assert!(
            ok.verify(Provider::Cuda).is_ok(),
            "{:?}",
            ok.verify(Provider::Cuda)
        );
        assert!(ok.verify(Provider::Tensorrt).is_ok());
        assert!(
            ok.summary()
                .contains("2 on CPUExecutionProvider (shape arithmetic)"),
            "{}",
            ok.summary()
        );
        for (bad, why) in [
            (
                node(
                    "add",
                    "Add",
                    cpu,
                    r#"[{"float":[4]},{"float":[4]}]"#,
                    r#"[{"float":[4]}]"#,
                ),
                "float compute",
            ),
            (
                node(
                    "copy",
                    "MemcpyToHost",
                    cpu,
                    r#"[{"int64":[2]}]"#,
                    r#"[{"int64":[2]}]"#,
                ),
                "a copy",
            ),
            (
                node(
                    "big",
                    "Add",
                    cpu,
                    r#"[{"int64":[4096]},{"int64":[4096]}]"#,
                    r#"[{"int64":[4096]}]"#,
                ),
                "large integer compute",
            ),
            (
                node(
                    "cast",
                    "Cast",
                    cpu,
                    r#"[{"int64":[2]}]"#,
                    r#"[{"float":[2]}]"#,
                ),
                "a float output",
            ),
        ] {
            let p = profile(&[bad]);
            let e = p.verify(Provider::Cuda).unwrap_err();
            assert!(e.contains("1 of 4 nodes did not run on cuda"), "{why}: {e}");
        }
        // Asked for the CPU, the GPU's nodes are foreign however small.
        assert!(ok.verify(Provider::Cpu).is_err());
    }
}
