//! FLOPs and bytes of a bundle's graphs at a given K, counted from the ONNX files themselves.
//!
//! ```text
//!  graph.onnx ─► nodes, declared shapes (inputs, outputs, value_info), initializer shapes
//!  contract dims (K = k, H, A, …) and encoder output shapes ─► shapes of the graph's inputs
//!     ─► symbolic dims bound ─► every tensor's shape (declared, else inferred forward)
//!     ─► per node: FLOPs (MatMul/Gemm/Conv/attention) and bytes (operands read + results written)
//! ```
//!
//! FLOPs are 2 per multiply-add of the operators that do matrix arithmetic; elementwise,
//! normalisation and softmax work is not counted as FLOPs but its bytes are. Bytes assume
//! every operand of every node is read from memory once and every result written once
//! (no fusion, no cache reuse), except for view operators (Reshape, Squeeze, …) that move
//! nothing. A node whose shapes cannot be determined is listed in
//! [`GraphWork::unknown`], never counted as zero.

mod count;
mod graph;
mod shapes;

use std::{
    collections::HashMap,
    path::{Path, PathBuf},
};

use serde::Serialize;

use crate::bundle::{contract_input_dims, Bundle, ContractDim, Dim, GraphSignature, Role};
pub(crate) use graph::{Attr, ConstTensor, OpGraph, OpNode, MAX_KEPT_INTS};
use shapes::{Shape, Value};

/// Why a graph's work cannot be counted.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FlopsError {
    /// The file cannot be read.
    #[error("{path}: cannot read the graph: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not an ONNX model.
    #[error("{path}: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A node contradicts itself or its inputs (e.g. a matrix product whose inner
    /// dimensions differ).
    #[error("{file}: node {node} ({op}): {problem}")]
    Node {
        /// The graph file.
        file: String,
        /// The node's name (or `#index` when the file gives none).
        node: String,
        /// Its operator.
        op: String,
        /// What is wrong.
        problem: String,
    },
    /// A graph input's declared shape disagrees with the shape it is fed.
    #[error("{file}: input {tensor}: {problem}")]
    Input {
        /// The graph file.
        file: String,
        /// The input.
        tensor: String,
        /// What disagrees.
        problem: String,
    },
}

/// A node whose FLOPs or bytes could not be counted, and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnknownWork {
    /// Node name (or `#index`).
    pub node: String,
    /// Operator, with its domain when not `ai.onnx`.
    pub op: String,
    /// `"flops"` or `"bytes"`.
    pub missing: &'static str,
    /// Why.
    pub why: String,
}

/// The work of one graph call at fixed dims.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GraphWork {
    /// The graph file, as the manifest names it.
    pub file: String,
    /// All counted FLOPs: `matmul_flops + conv_flops + attention_flops`.
    pub flops: u64,
    /// MatMul and Gemm (and their fused/quantised forms): 2 × output elements × inner size.
    pub matmul_flops: u64,
    /// Convolutions: 2 × output elements × input channels per group × kernel window.
    pub conv_flops: u64,
    /// Fused attention operators (`com.microsoft` MultiHeadAttention).
    pub attention_flops: u64,
    /// Bytes read and written by every node (views excluded).
    pub bytes: u64,
    /// Nodes in the graph.
    pub nodes: usize,
    /// Nodes whose FLOPs were counted.
    pub flop_nodes: usize,
    /// Nodes whose FLOPs or bytes are not in the totals.
    pub unknown: Vec<UnknownWork>,
}

impl GraphWork {
    /// Arithmetic intensity, FLOP per byte; `None` without bytes.
    pub fn intensity(&self) -> Option<f64> {
        (self.bytes > 0).then(|| self.flops as f64 / self.bytes as f64)
    }
}

/// One call of each graph of a bundle at one K.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BundleWork {
    /// Candidates.
    pub k: usize,
    /// The encoder.
    pub encoder: GraphWork,
    /// One denoiser step (all K candidates).
    pub denoiser: GraphWork,
    /// The verifier, if the bundle has one.
    pub verifier: Option<GraphWork>,
}

/// A graph's work and every tensor shape that was determined.
struct Analysis {
    work: GraphWork,
    shapes: HashMap<String, Vec<u64>>,
}

/// Counts the work of one ONNX file with its inputs fed the given shapes (inputs not named
/// keep their declared shapes).
pub fn count_file(path: &Path, feeds: &[(&str, &[u64])]) -> Result<GraphWork, FlopsError> {
    let graph = decode(path)?;
    let file = path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    count_graph(&graph, &file, feeds)
}

/// Like [`count_file`], for a model in memory (`file` names it in errors).
#[cfg(test)]
pub(crate) fn count_model(
    file: &str,
    bytes: &[u8],
    feeds: &[(&str, &[u64])],
) -> Result<GraphWork, FlopsError> {
    let graph = GraphSignature::decode_ops(bytes).map_err(|e| FlopsError::Decode {
        path: PathBuf::from(file),
        message: e.to_string(),
    })?;
    count_graph(&graph, file, feeds)
}

fn count_graph(
    graph: &OpGraph,
    file: &str,
    feeds: &[(&str, &[u64])],
) -> Result<GraphWork, FlopsError> {
    let feeds = feeds
        .iter()
        .map(|(n, s)| (n.to_string(), s.to_vec()))
        .collect();
    Ok(analyse(graph, file, &feeds)?.work)
}

fn decode(path: &Path) -> Result<OpGraph, FlopsError> {
    let bytes = std::fs::read(path).map_err(|source| FlopsError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    GraphSignature::decode_ops(&bytes).map_err(|e| FlopsError::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// A bundle's graphs, decoded once, to count at any K.
#[derive(Debug, Clone)]
pub struct BundleCounter {
    dims: crate::bundle::Dims,
    graphs: Vec<(Role, String, OpGraph)>,
}

impl BundleCounter {
    /// Decodes every graph of `bundle`.
    pub fn open(bundle: &Bundle) -> Result<Self, FlopsError> {
        let graphs = bundle
            .graphs
            .values()
            .map(|g| Ok((g.role, g.file.clone(), decode(&g.path)?)))
            .collect::<Result<_, FlopsError>>()?;
        Ok(Self {
            dims: bundle.dims,
            graphs,
        })
    }

    /// One call of each graph with K = `k`: the contract's sizes and K feed the runtime
    /// inputs, the encoder's output shapes feed the inputs passed through from it.
    pub fn at(&self, k: usize) -> Result<BundleWork, FlopsError> {
        let mut encoder_shapes = HashMap::new();
        let mut works: HashMap<Role, GraphWork> = HashMap::new();
        // The encoder first: its outputs feed the others.
        let mut order: Vec<&(Role, String, OpGraph)> = self.graphs.iter().collect();
        order.sort_by_key(|(role, _, _)| *role != Role::Encoder);
        for (role, file, graph) in order {
            let mut feeds = HashMap::new();
            for name in &graph.inputs {
                let shape = match contract_input_dims(*role, name, &self.dims) {
                    Some(dims) => Some(
                        dims.iter()
                            .map(|d| match d {
                                ContractDim::One => 1,
                                ContractDim::Candidates => k as u64,
                                ContractDim::Size(n) => *n as u64,
                            })
                            .collect(),
                    ),
                    None if *role != Role::Encoder => encoder_shapes.get(name).cloned(),
                    None => None,
                };
                if let Some(shape) = shape {
                    feeds.insert(name.clone(), shape);
                }
            }
            let analysis = analyse(graph, file, &feeds)?;
            if *role == Role::Encoder {
                encoder_shapes = analysis.shapes;
            }
            works.insert(*role, analysis.work);
        }
        let mut take = |role| works.remove(&role);
        Ok(BundleWork {
            k,
            encoder: take(Role::Encoder).unwrap_or_default(),
            denoiser: take(Role::Denoiser).unwrap_or_default(),
            verifier: take(Role::Verifier),
        })
    }
}

/// Node label for messages.
fn node_label(node: &OpNode, index: usize) -> String {
    if node.name.is_empty() {
        format!("#{index}")
    } else {
        node.name.clone()
    }
}

fn op_label(node: &OpNode) -> String {
    if node.domain.is_empty() || node.domain == "ai.onnx" {
        node.op_type.clone()
    } else {
        format!("{}:{}", node.domain, node.op_type)
    }
}

/// Binds the symbolic dims of the declared inputs to the fed shapes.
fn bind(
    graph: &OpGraph,
    file: &str,
    feeds: &HashMap<String, Vec<u64>>,
) -> Result<HashMap<String, u64>, FlopsError> {
    let mut bound: HashMap<String, (u64, String)> = HashMap::new();
    for name in &graph.inputs {
        let (Some(fed), Some(shape)) = (
            feeds.get(name),
            graph.declared.get(name).and_then(|s| s.shape.as_ref()),
        ) else {
            continue;
        };
        let problem = |problem: String| FlopsError::Input {
            file: file.to_string(),
            tensor: name.clone(),
            problem,
        };
        if fed.len() != shape.len() {
            return Err(problem(format!(
                "declared with rank {}, fed rank {} ({fed:?})",
                shape.len(),
                fed.len()
            )));
        }
        for (axis, (dim, &size)) in shape.iter().zip(fed).enumerate() {
            match dim {
                Dim::Fixed(n) if *n != size as i64 => {
                    return Err(problem(format!("axis {axis} is declared {n}, fed {size}")))
                }
                Dim::Symbolic(s) => match bound.get(s) {
                    Some((other, at)) if *other != size => {
                        return Err(problem(format!(
                            "axis {axis} ({s}) is fed {size}, but {at} binds {s} to {other}"
                        )))
                    }
                    Some(_) => {}
                    None => {
                        bound.insert(s.clone(), (size, name.clone()));
                    }
                },
                _ => {}
            }
        }
    }
    Ok(bound.into_iter().map(|(s, (n, _))| (s, n)).collect())
}

fn declared_value(graph: &OpGraph, name: &str, bound: &HashMap<String, u64>) -> Option<Value> {
    let sig = graph.declared.get(name)?;
    let shape = sig.shape.as_ref().map(|dims| {
        dims.iter()
            .map(|d| match d {
                Dim::Fixed(n) => u64::try_from(*n).ok(),
                Dim::Symbolic(s) => bound.get(s).copied(),
                Dim::Unknown => None,
            })
            .collect()
    });
    Some(Value::of_shape(sig.dtype, shape))
}

/// What the file declares, completed by what inference found (the file wins where both know).
fn merge(declared: Option<Value>, inferred: Value) -> Value {
    let Some(d) = declared else { return inferred };
    let shape = match (d.shape, inferred.shape) {
        (Some(a), Some(b)) if a.len() == b.len() => {
            Some(a.iter().zip(&b).map(|(x, y)| x.or(*y)).collect::<Shape>())
        }
        (Some(a), _) => Some(a),
        (None, b) => b,
    };
    Value {
        dtype: d.dtype.or(inferred.dtype),
        shape,
        ints: inferred.ints,
    }
}

fn analyse(
    graph: &OpGraph,
    file: &str,
    feeds: &HashMap<String, Vec<u64>>,
) -> Result<Analysis, FlopsError> {
    let bound = bind(graph, file, feeds)?;
    let mut values: HashMap<String, Value> = HashMap::new();
    for (name, t) in &graph.initializers {
        values.insert(name.clone(), Value::of_tensor(t));
    }
    for name in &graph.inputs {
        let declared = declared_value(graph, name, &bound).unwrap_or_default();
        let v = match feeds.get(name) {
            Some(fed) => {
                Value::of_shape(declared.dtype, Some(fed.iter().map(|&d| Some(d)).collect()))
            }
            None => declared,
        };
        values.insert(name.clone(), v);
    }
    let mut work = GraphWork {
        file: file.to_string(),
        nodes: graph.nodes.len(),
        ..GraphWork::default()
    };
    for (index, node) in graph.nodes.iter().enumerate() {
        let fail = |problem: String| FlopsError::Node {
            file: file.to_string(),
            node: node_label(node, index),
            op: op_label(node),
            problem,
        };
        let ins: Vec<Option<&Value>> = node
            .inputs
            .iter()
            .map(|n| if n.is_empty() { None } else { values.get(n) })
            .collect();
        let inferred = shapes::infer(node, &ins).map_err(&fail)?;
        let outs: Vec<Value> = node
            .outputs
            .iter()
            .zip(inferred)
            .map(|(name, v)| merge(declared_value(graph, name, &bound), v))
            .collect();
        let local = graph
            .functions
            .contains(&(node.domain.clone(), node.op_type.clone()));
        let out_refs: Vec<Option<&Value>> = outs.iter().map(Some).collect();
        let mut unknown: Vec<(&'static str, String)> = Vec::new();
        match count::flops(node, &ins, &out_refs, local).map_err(&fail)? {
            count::Flops::Counted(kind, n) => {
                let slot = match kind {
                    count::Kind::MatMul => &mut work.matmul_flops,
                    count::Kind::Conv => &mut work.conv_flops,
                    count::Kind::Attention => &mut work.attention_flops,
                };
                *slot = slot
                    .checked_add(n)
                    .ok_or_else(|| fail("FLOPs overflow 64 bits".into()))?;
                work.flop_nodes += 1;
            }
            count::Flops::NotCounted => {}
            count::Flops::Unknown(why) => unknown.push(("flops", why)),
        }
        if !count::is_view(node) {
            let operands = node
                .inputs
                .iter()
                .zip(&ins)
                .chain(node.outputs.iter().zip(&out_refs))
                .filter(|(name, _)| !name.is_empty());
            let mut bytes = 0u64;
            let mut missing = None;
            for (name, v) in operands {
                match count::tensor_bytes(*v, name) {
                    Ok(b) => {
                        bytes = bytes
                            .checked_add(b)
                            .ok_or_else(|| fail("bytes overflow 64 bits".into()))?
                    }
                    Err(why) => {
                        missing = Some(why);
                        break;
                    }
                }
            }
            match missing {
                None => {
                    work.bytes = work
                        .bytes
                        .checked_add(bytes)
                        .ok_or_else(|| fail("bytes overflow 64 bits".into()))?
                }
                Some(why) => unknown.push(("bytes", why)),
            }
        }
        work.unknown
            .extend(unknown.into_iter().map(|(missing, why)| UnknownWork {
                node: node_label(node, index),
                op: op_label(node),
                missing,
                why,
            }));
        for (name, v) in node.outputs.iter().zip(outs) {
            if !name.is_empty() {
                values.insert(name.clone(), v);
            }
        }
    }
    work.flops = work
        .matmul_flops
        .checked_add(work.conv_flops)
        .and_then(|n| n.checked_add(work.attention_flops))
        .ok_or_else(|| FlopsError::Node {
            file: file.to_string(),
            node: "(all)".into(),
            op: "-".into(),
            problem: "FLOPs overflow 64 bits".into(),
        })?;
    let shapes = values
        .into_iter()
        .filter_map(|(n, v)| v.dims().map(|d| (n, d)))
        .collect();
    Ok(Analysis { work, shapes })
}
