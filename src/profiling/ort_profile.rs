//! ONNX Runtime's own per-operator profile (`--ort-profile`): reading the JSON file a
//! session writes and summarising it as the operators that took the most time.
//!
//! ONNX Runtime writes a Chrome-trace array. Kernel executions are `"cat": "Node"` events
//! named `<node>_kernel_time` whose `args` carry `op_name` and `provider`; session events
//! (`model_run`, …) are `"cat": "Session"`. Fence and internal reshape events carry no
//! `op_name` and are ignored.

use std::{collections::HashMap, path::Path};

use serde::Deserialize;

use super::ProfilingError;

/// One kernel execution.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeEvent {
    /// Node name in the graph (without the `_kernel_time` suffix).
    pub node: String,
    /// Operator type (`MatMul`, `Softmax`, …).
    pub op: String,
    /// The execution provider that ran it (`CPUExecutionProvider`, `TensorrtExecutionProvider`, …).
    pub provider: String,
    /// Duration in microseconds.
    pub dur_us: u64,
    /// Element type (`float`, `int64`, …) and shape of each input, as profiled.
    pub inputs: Vec<TypeShape>,
    /// Likewise for each output.
    pub outputs: Vec<TypeShape>,
}

/// An input or output of a profiled node: ONNX Runtime's element type name and the shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeShape {
    /// `float`, `int64`, `bool`, …
    pub dtype: String,
    /// Dimensions.
    pub shape: Vec<i64>,
}

impl TypeShape {
    /// Elements (0 for a shape with a negative dimension).
    pub fn elements(&self) -> u64 {
        self.shape
            .iter()
            .try_fold(1u64, |n, &d| {
                u64::try_from(d).ok().map(|d| n.saturating_mul(d))
            })
            .unwrap_or(0)
    }
}

#[derive(Deserialize)]
struct RawEvent {
    #[serde(default)]
    cat: String,
    #[serde(default)]
    name: String,
    #[serde(default)]
    dur: u64,
    #[serde(default)]
    args: RawArgs,
}

#[derive(Deserialize, Default)]
struct RawArgs {
    op_name: Option<String>,
    provider: Option<String>,
    /// `[{"float": [1, 16]}, …]`, one single-entry map per input.
    #[serde(default)]
    input_type_shape: Vec<HashMap<String, Vec<i64>>>,
    #[serde(default)]
    output_type_shape: Vec<HashMap<String, Vec<i64>>>,
}

fn type_shapes(raw: Vec<HashMap<String, Vec<i64>>>) -> Vec<TypeShape> {
    raw.into_iter()
        .flat_map(|m| {
            m.into_iter()
                .map(|(dtype, shape)| TypeShape { dtype, shape })
        })
        .collect()
}

/// Reads the kernel events of a profile file.
pub fn read(path: &Path) -> Result<Vec<NodeEvent>, ProfilingError> {
    let bytes = std::fs::read(path).map_err(|e| ProfilingError::OrtProfile {
        path: path.to_path_buf(),
        problem: e.to_string(),
    })?;
    parse(&bytes).map_err(|problem| ProfilingError::OrtProfile {
        path: path.to_path_buf(),
        problem,
    })
}

/// Parses the kernel events of a profile's bytes.
pub fn parse(bytes: &[u8]) -> Result<Vec<NodeEvent>, String> {
    let raw: Vec<RawEvent> = serde_json::from_slice(bytes)
        .map_err(|e| format!("not an ONNX Runtime profile (a JSON array of events): {e}"))?;
    Ok(raw
        .into_iter()
        .filter(|e| e.cat == "Node")
        .filter_map(|e| {
            let node = e.name.strip_suffix("_kernel_time")?.to_string();
            Some(NodeEvent {
                node,
                op: e.args.op_name?,
                provider: e.args.provider.unwrap_or_else(|| "unknown".into()),
                dur_us: e.dur,
                inputs: type_shapes(e.args.input_type_shape),
                outputs: type_shapes(e.args.output_type_shape),
            })
        })
        .collect())
}

/// The profiles ONNX Runtime wrote into `dir` since `since` (one file per session, named
/// `ort-<graph>_<time>.json` by the engine), merged per graph, sorted by graph name.
pub fn collect_dir(
    dir: &Path,
    since: std::time::SystemTime,
) -> Result<Vec<(String, Vec<NodeEvent>)>, ProfilingError> {
    let err = |problem: String| ProfilingError::OrtProfile {
        path: dir.to_path_buf(),
        problem,
    };
    let mut per_graph: std::collections::BTreeMap<String, Vec<NodeEvent>> = Default::default();
    for entry in std::fs::read_dir(dir).map_err(|e| err(e.to_string()))? {
        let entry = entry.map_err(|e| err(e.to_string()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(graph) = name
            .strip_prefix("ort-")
            .and_then(|n| n.strip_suffix(".json"))
            // ONNX Runtime appends `_<date>_<time>_<ms>` to the prefix.
            .and_then(|n| n.rsplitn(4, '_').nth(3))
            .map(|g| format!("{g}.onnx"))
        else {
            continue;
        };
        let fresh = entry
            .metadata()
            .and_then(|m| m.modified())
            .is_ok_and(|t| t >= since);
        if fresh {
            per_graph
                .entry(graph)
                .or_default()
                .extend(read(&entry.path())?);
        }
    }
    if per_graph.is_empty() {
        return Err(err(
            "no profile files from this run (ONNX Runtime writes them when its sessions end)"
                .into(),
        ));
    }
    Ok(per_graph.into_iter().collect())
}

/// Time per operator type within one graph.
#[derive(Debug, Clone, PartialEq)]
pub struct OpTotal {
    /// Operator type.
    pub op: String,
    /// Providers that ran it, sorted.
    pub providers: Vec<String>,
    /// Kernel executions.
    pub calls: u64,
    /// Total time in microseconds.
    pub total_us: u64,
}

/// Operators by total time, largest first (ties by name, so the order is stable).
pub fn top_operators(events: &[NodeEvent]) -> Vec<OpTotal> {
    let mut by_op: HashMap<&str, OpTotal> = HashMap::new();
    for e in events {
        let t = by_op.entry(e.op.as_str()).or_insert_with(|| OpTotal {
            op: e.op.clone(),
            providers: Vec::new(),
            calls: 0,
            total_us: 0,
        });
        t.calls += 1;
        t.total_us += e.dur_us;
        if !t.providers.contains(&e.provider) {
            t.providers.push(e.provider.clone());
            t.providers.sort();
        }
    }
    let mut out: Vec<OpTotal> = by_op.into_values().collect();
    out.sort_by(|a, b| b.total_us.cmp(&a.total_us).then_with(|| a.op.cmp(&b.op)));
    out
}

/// Kernel executions per provider: how much of a graph really ran where.
pub fn calls_per_provider(events: &[NodeEvent]) -> Vec<(String, u64)> {
    let mut counts: HashMap<&str, u64> = HashMap::new();
    for e in events {
        *counts.entry(e.provider.as_str()).or_default() += 1;
    }
    let mut out: Vec<(String, u64)> = counts
        .into_iter()
        .map(|(p, n)| (p.to_string(), n))
        .collect();
    out.sort();
    out
}

/// A printable table of the `n` most expensive operators of each graph.
pub fn format_top(per_graph: &[(String, Vec<NodeEvent>)], n: usize) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    for (graph, events) in per_graph {
        let total: u64 = events.iter().map(|e| e.dur_us).sum();
        let _ = writeln!(
            s,
            "{graph}: {} kernel runs, {:.2} ms in kernels",
            events.len(),
            total as f64 / 1e3
        );
        let _ = writeln!(
            s,
            "  {:<24} {:>8} {:>11} {:>7}  provider",
            "operator", "calls", "total ms", "share"
        );
        for t in top_operators(events).into_iter().take(n) {
            let share = if total > 0 {
                100.0 * t.total_us as f64 / total as f64
            } else {
                0.0
            };
            let _ = writeln!(
                s,
                "  {:<24} {:>8} {:>11.3} {:>6.1}%  {}",
                t.op,
                t.calls,
                t.total_us as f64 / 1e3,
                share,
                t.providers.join(",")
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = r#"[
      {"cat":"Session","pid":1,"tid":1,"dur":850,"ts":1,"ph":"X","name":"model_run","args":{}},
      {"cat":"Node","pid":1,"tid":1,"dur":37,"ts":2,"ph":"X","name":"gemm_input_reshape_kernel_time","args":{"parameter_size":"16"}},
      {"cat":"Node","pid":1,"tid":1,"dur":152,"ts":3,"ph":"X","name":"node_MatMul_20_kernel_time","args":{"op_name":"MatMul","provider":"CPUExecutionProvider"}},
      {"cat":"Node","pid":1,"tid":1,"dur":48,"ts":4,"ph":"X","name":"node_MatMul_21_kernel_time","args":{"op_name":"MatMul","provider":"CPUExecutionProvider"}},
      {"cat":"Node","pid":1,"tid":1,"dur":120,"ts":5,"ph":"X","name":"softmax_kernel_time","args":{"op_name":"Softmax","provider":"CUDAExecutionProvider"}},
      {"cat":"Node","pid":1,"tid":1,"dur":3,"ts":6,"ph":"X","name":"node_MatMul_20_fence_before","args":{"op_name":"MatMul"}}
    ]"#;

    #[test]
    fn kernel_events_are_kept_and_fences_and_internal_events_dropped() {
        let ev = parse(SAMPLE.as_bytes()).unwrap();
        assert_eq!(ev.len(), 3);
        assert_eq!(ev[0].node, "node_MatMul_20");
        assert_eq!(ev[2].provider, "CUDAExecutionProvider");
    }

    #[test]
    fn operators_are_ranked_by_total_time() {
        let ev = parse(SAMPLE.as_bytes()).unwrap();
        let top = top_operators(&ev);
        assert_eq!(top[0].op, "MatMul");
        assert_eq!((top[0].calls, top[0].total_us), (2, 200));
        assert_eq!(top[1].op, "Softmax");
        assert_eq!(
            calls_per_provider(&ev),
            vec![
                ("CPUExecutionProvider".to_string(), 2),
                ("CUDAExecutionProvider".to_string(), 1)
            ]
        );
        let table = format_top(&[("denoiser.onnx".into(), ev)], 1);
        assert!(
            table.contains("MatMul") && !table.contains("Softmax"),
            "{table}"
        );
    }

    #[test]
    fn a_file_that_is_not_a_profile_is_a_clear_error() {
        let e = parse(b"{\"not\": \"an array\"}").unwrap_err();
        assert!(e.contains("not an ONNX Runtime profile"), "{e}");
    }
}
