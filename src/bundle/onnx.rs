//! Just enough of the ONNX protobuf schema to check a graph before ONNX Runtime sees it.
//!
//! Reading the signature ourselves lets `inspect` and bundle validation work without the ONNX
//! Runtime library (e.g. on a build host or under qemu), and lets us name the exact tensor and
//! dimension that disagrees with the manifest instead of surfacing a runtime shape error
//! mid-inference. Field numbers follow `onnx/onnx.proto3`; fields we do not declare are skipped
//! by the decoder.

use std::fmt;

use prost::Message;

/// `ModelProto`, trimmed to what validation needs.
#[derive(Clone, PartialEq, Message)]
pub(crate) struct ModelProto {
    #[prost(int64, tag = "1")]
    pub ir_version: i64,
    #[prost(string, tag = "2")]
    pub producer_name: String,
    #[prost(string, tag = "3")]
    pub producer_version: String,
    #[prost(message, optional, tag = "7")]
    pub graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    pub opset_import: Vec<OperatorSetIdProto>,
    #[prost(message, repeated, tag = "25")]
    pub functions: Vec<FunctionProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    pub domain: String,
    #[prost(int64, tag = "2")]
    pub version: i64,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    pub name: String,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    pub input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    pub output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct FunctionProto {
    #[prost(message, repeated, tag = "7")]
    pub node: Vec<NodeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<AttributeProto>,
    #[prost(string, tag = "7")]
    pub domain: String,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct AttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, optional, tag = "5")]
    pub t: Option<TensorProto>,
    #[prost(message, optional, tag = "6")]
    pub g: Option<GraphProto>,
    #[prost(message, repeated, tag = "10")]
    pub tensors: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    pub graphs: Vec<GraphProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(string, tag = "8")]
    pub name: String,
    #[prost(message, repeated, tag = "13")]
    pub external_data: Vec<StringStringEntryProto>,
    /// 0 = DEFAULT (inline), 1 = EXTERNAL.
    #[prost(int32, tag = "14")]
    pub data_location: i32,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    pub key: String,
    #[prost(string, tag = "2")]
    pub value: String,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct ValueInfoProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, optional, tag = "2")]
    pub r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct TypeProto {
    #[prost(message, optional, tag = "1")]
    pub tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    pub elem_type: i32,
    #[prost(message, optional, tag = "2")]
    pub shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    pub dim: Vec<DimensionProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct DimensionProto {
    #[prost(oneof = "DimValue", tags = "1, 2")]
    pub value: Option<DimValue>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
pub(crate) enum DimValue {
    #[prost(int64, tag = "1")]
    Fixed(i64),
    #[prost(string, tag = "2")]
    Param(String),
}

/// Element type of a tensor, as ONNX numbers them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElemType {
    /// 32-bit float.
    F32,
    /// 8-bit unsigned integer.
    U8,
    /// Boolean (one byte per element).
    Bool,
    /// 64-bit signed integer.
    I64,
    /// 16-bit float.
    F16,
    /// Any other ONNX element type, by number.
    Other(i32),
}

impl ElemType {
    pub(crate) fn from_onnx(code: i32) -> Self {
        match code {
            1 => Self::F32,
            2 => Self::U8,
            7 => Self::I64,
            9 => Self::Bool,
            10 => Self::F16,
            other => Self::Other(other),
        }
    }

    pub(crate) fn onnx_code(self) -> i32 {
        match self {
            Self::F32 => 1,
            Self::U8 => 2,
            Self::I64 => 7,
            Self::Bool => 9,
            Self::F16 => 10,
            Self::Other(c) => c,
        }
    }
}

impl fmt::Display for ElemType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::F32 => f.write_str("float32"),
            Self::U8 => f.write_str("uint8"),
            Self::Bool => f.write_str("bool"),
            Self::I64 => f.write_str("int64"),
            Self::F16 => f.write_str("float16"),
            Self::Other(c) => write!(f, "onnx-type-{c}"),
        }
    }
}

/// One dimension of a declared tensor shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dim {
    /// A fixed size.
    Fixed(i64),
    /// A named symbolic size such as `K`.
    Symbolic(String),
    /// Neither a size nor a name: anything goes.
    Unknown,
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Fixed(n) => write!(f, "{n}"),
            Self::Symbolic(s) => f.write_str(s),
            Self::Unknown => f.write_str("?"),
        }
    }
}

/// A graph input or output as declared in the model file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSig {
    /// Tensor name.
    pub name: String,
    /// Element type; `None` when the graph declares a non-tensor value.
    pub dtype: Option<ElemType>,
    /// Declared shape; `None` when the rank is not declared.
    pub shape: Option<Vec<Dim>>,
}

impl TensorSig {
    /// `float32 [K, 32, 7]`-style rendering for messages and `inspect`.
    pub fn describe(&self) -> String {
        let dtype = self
            .dtype
            .map_or("non-tensor".to_string(), |d| d.to_string());
        match &self.shape {
            Some(dims) => {
                let dims: Vec<String> = dims.iter().map(Dim::to_string).collect();
                format!("{dtype} [{}]", dims.join(", "))
            }
            None => format!("{dtype} [rank unknown]"),
        }
    }
}

/// What validation needs to know about one ONNX file.
#[derive(Debug, Clone)]
pub struct GraphSignature {
    /// ONNX IR version of the file.
    pub ir_version: i64,
    /// Opset of the default (`ai.onnx`) domain, if imported.
    pub default_opset: Option<i64>,
    /// Producer, e.g. `pytorch 2.11`.
    pub producer: String,
    /// Graph inputs that are not initializers, in declaration order.
    pub inputs: Vec<TensorSig>,
    /// Graph outputs in declaration order.
    pub outputs: Vec<TensorSig>,
    /// `location` of every tensor stored as external data, in file order.
    pub external_locations: Vec<String>,
}

/// Why a file could not be read as an ONNX model.
#[derive(Debug, thiserror::Error)]
#[error("not a readable ONNX model: {0}")]
pub struct DecodeFailure(#[from] prost::DecodeError);

impl GraphSignature {
    /// Decodes the parts of an ONNX model file that validation uses.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, DecodeFailure> {
        let model = ModelProto::decode(bytes)?;
        let graph = model.graph.unwrap_or_default();
        let initializers: std::collections::HashSet<&str> =
            graph.initializer.iter().map(|t| t.name.as_str()).collect();
        let inputs = graph
            .input
            .iter()
            .filter(|v| !initializers.contains(v.name.as_str()))
            .map(sig_of)
            .collect();
        let outputs = graph.output.iter().map(sig_of).collect();
        let mut external_locations = Vec::new();
        collect_external(&graph, &mut external_locations);
        for function in &model.functions {
            for node in &function.node {
                collect_external_in_node(node, &mut external_locations);
            }
        }
        let default_opset = model
            .opset_import
            .iter()
            .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
            .map(|o| o.version);
        let producer = format!("{} {}", model.producer_name, model.producer_version)
            .trim()
            .to_string();
        Ok(Self {
            ir_version: model.ir_version,
            default_opset,
            producer,
            inputs,
            outputs,
            external_locations,
        })
    }

    /// The declared input called `name`.
    pub fn input(&self, name: &str) -> Option<&TensorSig> {
        self.inputs.iter().find(|t| t.name == name)
    }

    /// The declared output called `name`.
    pub fn output(&self, name: &str) -> Option<&TensorSig> {
        self.outputs.iter().find(|t| t.name == name)
    }
}

fn sig_of(v: &ValueInfoProto) -> TensorSig {
    let tensor = v.r#type.as_ref().and_then(|t| t.tensor_type.as_ref());
    TensorSig {
        name: v.name.clone(),
        dtype: tensor.map(|t| ElemType::from_onnx(t.elem_type)),
        shape: tensor.and_then(|t| t.shape.as_ref()).map(|s| {
            s.dim
                .iter()
                .map(|d| match &d.value {
                    Some(DimValue::Fixed(n)) => Dim::Fixed(*n),
                    Some(DimValue::Param(p)) if !p.is_empty() => Dim::Symbolic(p.clone()),
                    _ => Dim::Unknown,
                })
                .collect()
        }),
    }
}

fn collect_external(graph: &GraphProto, out: &mut Vec<String>) {
    for tensor in &graph.initializer {
        push_location(tensor, out);
    }
    for node in &graph.node {
        collect_external_in_node(node, out);
    }
}

fn collect_external_in_node(node: &NodeProto, out: &mut Vec<String>) {
    for attr in &node.attribute {
        if let Some(t) = &attr.t {
            push_location(t, out);
        }
        for t in &attr.tensors {
            push_location(t, out);
        }
        if let Some(g) = &attr.g {
            collect_external(g, out);
        }
        for g in &attr.graphs {
            collect_external(g, out);
        }
    }
}

fn push_location(tensor: &TensorProto, out: &mut Vec<String>) {
    if tensor.data_location != 1 {
        return;
    }
    if let Some(loc) = tensor.external_data.iter().find(|e| e.key == "location") {
        if !out.contains(&loc.value) {
            out.push(loc.value.clone());
        }
    }
}

// ---- the whole graph, for counting work (`crate::profiling::flops`) ----
//
// Separate messages from the signature's above: these keep node attributes, `value_info` and
// initializer contents, which validation has no use for (and `raw_data` would copy every
// weight during validation).

#[derive(Clone, PartialEq, Message)]
struct OpsModelProto {
    #[prost(message, optional, tag = "7")]
    graph: Option<OpsGraphProto>,
    #[prost(message, repeated, tag = "25")]
    functions: Vec<OpsFunctionProto>,
}

#[derive(Clone, PartialEq, Message)]
struct OpsFunctionProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(string, tag = "10")]
    domain: String,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct OpsGraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<OpsNodeProto>,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<DataTensorProto>,
    #[prost(message, repeated, tag = "11")]
    pub input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    pub output: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "13")]
    pub value_info: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct OpsNodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<OpsAttributeProto>,
    #[prost(string, tag = "7")]
    pub domain: String,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct OpsAttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(float, tag = "2")]
    pub f: f32,
    #[prost(int64, tag = "3")]
    pub i: i64,
    #[prost(bytes = "vec", tag = "4")]
    pub s: Vec<u8>,
    #[prost(message, optional, tag = "5")]
    pub t: Option<DataTensorProto>,
    #[prost(int64, repeated, tag = "8")]
    pub ints: Vec<i64>,
    /// `AttributeType`: 1 FLOAT, 2 INT, 3 STRING, 4 TENSOR, 7 INTS; 0 in old files.
    #[prost(int32, tag = "20")]
    pub r#type: i32,
}

#[derive(Clone, PartialEq, Message)]
pub(crate) struct DataTensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(int32, repeated, tag = "5")]
    pub int32_data: Vec<i32>,
    #[prost(int64, repeated, tag = "7")]
    pub int64_data: Vec<i64>,
    #[prost(string, tag = "8")]
    pub name: String,
    #[prost(bytes = "vec", tag = "9")]
    pub raw_data: Vec<u8>,
}

impl GraphSignature {
    /// Decodes the main graph of an ONNX model file whole — nodes and attributes, declared
    /// shapes of inputs, outputs and intermediates, initializer shapes — for counting its
    /// work. (An associated function so that `profiling` can reach it: this module is
    /// private to `bundle`.)
    pub(crate) fn decode_ops(
        bytes: &[u8],
    ) -> Result<crate::profiling::flops::OpGraph, DecodeFailure> {
        let model = OpsModelProto::decode(bytes)?;
        Ok(op_graph(
            model.graph.unwrap_or_default(),
            model.functions.into_iter().map(|f| (f.domain, f.name)),
        ))
    }

    /// A model computing `sum(Expand(x, shape) · Expand(y, shape))` for the GEMM peak of
    /// `profile`: `x`, `y` float32 [1, 1] and `shape` int64 [2] are inputs, so nothing folds
    /// at load time and the only large work is one `shape[0]×shape[1]` matrix product; the
    /// scalar output keeps device-to-host copies out of the timing. With ones in, the sum is
    /// n³ for square n: exact in float32 for n ≤ 4096 whatever the summation order (every
    /// partial sum is a multiple of n below 2³⁶), so the caller can check the product ran.
    /// (An associated function for the same reason as [`GraphSignature::decode_ops`].)
    pub(crate) fn gemm_peak_model_bytes() -> Vec<u8> {
        let tensor = |name: &str, elem: ElemType, dims: &[i64]| ValueInfoProto {
            name: name.to_string(),
            r#type: Some(TypeProto {
                tensor_type: Some(TensorTypeProto {
                    elem_type: elem.onnx_code(),
                    shape: Some(TensorShapeProto {
                        dim: dims
                            .iter()
                            .map(|&n| DimensionProto {
                                value: Some(DimValue::Fixed(n)),
                            })
                            .collect(),
                    }),
                }),
            }),
        };
        let node = |op: &str, inputs: &[&str], out: &str| NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            op_type: op.into(),
            name: format!("peak_{out}"),
            ..Default::default()
        };
        let model = ModelProto {
            ir_version: 10,
            producer_name: "mowam-profile-peak".into(),
            graph: Some(GraphProto {
                name: "gemm_peak".into(),
                node: vec![
                    node("Expand", &["x", "shape"], "a"),
                    node("Expand", &["y", "shape"], "b"),
                    node("MatMul", &["a", "b"], "c"),
                    node("ReduceSum", &["c"], "sum"),
                ],
                input: vec![
                    tensor("x", ElemType::F32, &[1, 1]),
                    tensor("y", ElemType::F32, &[1, 1]),
                    tensor("shape", ElemType::I64, &[2]),
                ],
                output: vec![ValueInfoProto {
                    name: "sum".into(),
                    r#type: Some(TypeProto {
                        tensor_type: Some(TensorTypeProto {
                            elem_type: ElemType::F32.onnx_code(),
                            shape: None,
                        }),
                    }),
                }],
                ..Default::default()
            }),
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: 18,
            }],
            ..Default::default()
        };
        model.encode_to_vec()
    }
}

fn op_graph(
    graph: OpsGraphProto,
    functions: impl Iterator<Item = (String, String)>,
) -> crate::profiling::flops::OpGraph {
    use crate::profiling::flops::{OpGraph, OpNode};
    let initializers: std::collections::HashMap<_, _> = graph
        .initializer
        .into_iter()
        .map(|t| (t.name.clone(), const_tensor(t)))
        .collect();
    let inputs = graph
        .input
        .iter()
        .filter(|v| !initializers.contains_key(&v.name))
        .map(|v| v.name.clone())
        .collect();
    // Graph inputs and outputs declare what the file promises; value_info only annotates, so
    // it never overrides them.
    let mut declared = std::collections::HashMap::new();
    for v in graph
        .value_info
        .iter()
        .chain(&graph.input)
        .chain(&graph.output)
    {
        declared.insert(v.name.clone(), sig_of(v));
    }
    let nodes = graph
        .node
        .into_iter()
        .map(|n| OpNode {
            name: n.name,
            op_type: n.op_type,
            domain: n.domain,
            inputs: n.input,
            outputs: n.output,
            attrs: n
                .attribute
                .into_iter()
                .map(|a| (a.name.clone(), attr_of(a)))
                .collect(),
        })
        .collect();
    OpGraph {
        nodes,
        declared,
        initializers,
        inputs,
        functions: functions.collect(),
    }
}

fn attr_of(a: OpsAttributeProto) -> crate::profiling::flops::Attr {
    use crate::profiling::flops::Attr;
    match a.r#type {
        1 => Attr::Float(a.f),
        2 => Attr::Int(a.i),
        3 => Attr::Str(String::from_utf8_lossy(&a.s).into_owned()),
        4 => a.t.map_or(Attr::Other, |t| Attr::Tensor(const_tensor(t))),
        7 => Attr::Ints(a.ints),
        // Files from before attributes carried their type: whichever field is set.
        0 if !a.ints.is_empty() => Attr::Ints(a.ints),
        0 if a.t.is_some() => a.t.map_or(Attr::Other, |t| Attr::Tensor(const_tensor(t))),
        0 if !a.s.is_empty() => Attr::Str(String::from_utf8_lossy(&a.s).into_owned()),
        0 if a.f != 0.0 => Attr::Float(a.f),
        0 => Attr::Int(a.i),
        _ => Attr::Other,
    }
}

fn const_tensor(t: DataTensorProto) -> crate::profiling::flops::ConstTensor {
    use crate::profiling::flops::{ConstTensor, MAX_KEPT_INTS};
    let dtype = ElemType::from_onnx(t.data_type);
    let count = t
        .dims
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(usize::try_from(d).ok()?));
    let ints = match (dtype, count) {
        (ElemType::I64 | ElemType::Other(6), Some(n)) if n <= MAX_KEPT_INTS => {
            let width = if dtype == ElemType::I64 { 8 } else { 4 };
            let values: Vec<i64> = if !t.raw_data.is_empty() {
                if t.raw_data.len() != n * width {
                    Vec::new()
                } else {
                    t.raw_data
                        .chunks_exact(width)
                        .map(|c| {
                            let mut b = [0u8; 8];
                            b[..width].copy_from_slice(c);
                            if width == 8 {
                                i64::from_le_bytes(b)
                            } else {
                                i64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                            }
                        })
                        .collect()
                }
            } else if dtype == ElemType::I64 {
                t.int64_data
            } else {
                t.int32_data.into_iter().map(i64::from).collect()
            };
            // A count that disagrees with the shape (external data, a truncated file) is no value.
            (values.len() == n).then_some(values)
        }
        _ => None,
    };
    ConstTensor {
        dims: t.dims,
        dtype,
        ints,
    }
}

/// One float32 tensor of the arithmetic probe: name, shape and row-major values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeTensor {
    /// Graph input or output name.
    pub name: &'static str,
    /// Shape (rank 2).
    pub shape: [usize; 2],
    /// Values, row-major.
    pub values: &'static [f32],
}

/// Inputs of [`arithmetic_probe_model_bytes`]: `a` [2, 3], `b` [3, 2], `c` [2, 2], `s` [2, 2].
///
/// Every value, product and partial sum of `(a·b + c) ⊙ s` is a multiple of 0.5 no larger
/// than 24 in magnitude, so it is exact in float32 and in every reduced precision a GPU may
/// use for it (TF32's 10-bit and float16's 10-bit mantissas, bfloat16's 7 bits), in any
/// summation order: the result must equal [`ARITHMETIC_PROBE_OUTPUT`] bit for bit, with no
/// tolerance. The values are distinct and asymmetric, so zeros, stale memory, an identity
/// copy, a transposed operand or a skipped `Add`/`Mul` all give other numbers.
pub const ARITHMETIC_PROBE_INPUTS: [ProbeTensor; 4] = [
    ProbeTensor {
        name: "a",
        shape: [2, 3],
        values: &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
    },
    ProbeTensor {
        name: "b",
        shape: [3, 2],
        values: &[1.0, -2.0, 0.0, 1.0, 3.0, 2.0],
    },
    ProbeTensor {
        name: "c",
        shape: [2, 2],
        values: &[0.5, -1.0, 2.0, -3.0],
    },
    ProbeTensor {
        name: "s",
        shape: [2, 2],
        values: &[2.0, -1.0, 0.5, 3.0],
    },
];

/// The exact output `y = (a·b + c) ⊙ s` of [`arithmetic_probe_model_bytes`] for
/// [`ARITHMETIC_PROBE_INPUTS`]: a·b = [[10, 6], [22, 9]], + c = [[10.5, 5], [24, 6]].
pub const ARITHMETIC_PROBE_OUTPUT: ProbeTensor = ProbeTensor {
    name: "y",
    shape: [2, 2],
    values: &[21.0, -5.0, 12.0, 18.0],
};

/// `y = (a·b + c) ⊙ s` (MatMul, Add, Mul) with fixed float32 shapes, built in memory.
///
/// `doctor` runs it on each execution provider to learn whether the provider really computes
/// here: unlike a copy, it launches real kernels (a matrix product and the provider's own
/// element-wise kernels), so a library without kernels for this GPU's architecture fails or
/// gives wrong numbers, and the result is compared with [`ARITHMETIC_PROBE_OUTPUT`]. Every
/// operand is a graph input, never an initializer, so no optimisation can fold the arithmetic
/// away at load time; the fixed shapes leave no shape computation for the CPU.
pub(crate) fn arithmetic_probe_model_bytes() -> Vec<u8> {
    let tensor = |t: &ProbeTensor| ValueInfoProto {
        name: t.name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: ElemType::F32.onnx_code(),
                shape: Some(TensorShapeProto {
                    dim: t
                        .shape
                        .iter()
                        .map(|&n| DimensionProto {
                            value: Some(DimValue::Fixed(n as i64)),
                        })
                        .collect(),
                }),
            }),
        }),
    };
    let node = |op: &str, a: &str, b: &str, out: &str| NodeProto {
        input: vec![a.into(), b.into()],
        output: vec![out.into()],
        op_type: op.into(),
        name: format!("probe_{}", op.to_lowercase()),
        ..Default::default()
    };
    let [a, b, c, s] = &ARITHMETIC_PROBE_INPUTS;
    let y = &ARITHMETIC_PROBE_OUTPUT;
    let model = ModelProto {
        ir_version: 10,
        producer_name: "mowam-doctor".into(),
        graph: Some(GraphProto {
            name: "probe".into(),
            node: vec![
                node("MatMul", a.name, b.name, "ab"),
                node("Add", "ab", c.name, "abc"),
                node("Mul", "abc", s.name, y.name),
            ],
            input: ARITHMETIC_PROBE_INPUTS.iter().map(tensor).collect(),
            output: vec![tensor(y)],
            ..Default::default()
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 18,
        }],
        ..Default::default()
    };
    model.encode_to_vec()
}

/// The sampler's Euler update as a graph, `x_next = x + v * dt` for actions and motion, so
/// the IoBinding path can keep the candidates on the device between denoising steps. Shapes
/// are left open; `dt` is `[1]`.
pub(crate) fn euler_model_bytes() -> Vec<u8> {
    let tensor = |name: &str, shape: Option<TensorShapeProto>| ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: ElemType::F32.onnx_code(),
                shape,
            }),
        }),
    };
    let one = Some(TensorShapeProto {
        dim: vec![DimensionProto {
            value: Some(DimValue::Fixed(1)),
        }],
    });
    let node = |op: &str, a: &str, b: &str, out: &str| NodeProto {
        input: vec![a.into(), b.into()],
        output: vec![out.into()],
        op_type: op.into(),
        name: out.into(),
        ..Default::default()
    };
    let model = ModelProto {
        ir_version: 10,
        producer_name: "mowam-euler".into(),
        graph: Some(GraphProto {
            name: "euler".into(),
            // Multiply first, then add: the same two roundings as the host's scaled_add.
            node: vec![
                node("Mul", "v_action", "dt", "step_action"),
                node("Add", "x_action", "step_action", "x_action_next"),
                node("Mul", "v_motion", "dt", "step_motion"),
                node("Add", "x_motion", "step_motion", "x_motion_next"),
            ],
            input: vec![
                tensor("x_action", None),
                tensor("v_action", None),
                tensor("x_motion", None),
                tensor("v_motion", None),
                tensor("dt", one),
            ],
            output: vec![tensor("x_action_next", None), tensor("x_motion_next", None)],
            ..Default::default()
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 18,
        }],
        ..Default::default()
    };
    model.encode_to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arithmetic_probe_round_trips_through_the_decoder() {
        let sig = GraphSignature::from_bytes(&arithmetic_probe_model_bytes()).unwrap();
        assert_eq!(sig.ir_version, 10);
        assert_eq!(sig.default_opset, Some(18));
        let inputs: Vec<String> = sig.inputs.iter().map(|t| t.describe()).collect();
        assert_eq!(
            inputs,
            [
                "float32 [2, 3]",
                "float32 [3, 2]",
                "float32 [2, 2]",
                "float32 [2, 2]"
            ]
        );
        assert_eq!(sig.output("y").unwrap().describe(), "float32 [2, 2]");
    }

    #[test]
    fn the_probe_expectation_is_the_exact_arithmetic() {
        // Recompute (a·b + c) ⊙ s in f64 from the inputs, so a typo in either constant fails.
        let [a, b, c, s] = &ARITHMETIC_PROBE_INPUTS;
        let (n, k, m) = (a.shape[0], a.shape[1], b.shape[1]);
        assert_eq!(b.shape[0], k);
        let mut want = Vec::new();
        for i in 0..n {
            for j in 0..m {
                let dot: f64 = (0..k)
                    .map(|l| f64::from(a.values[i * k + l]) * f64::from(b.values[l * m + j]))
                    .sum();
                want.push((dot + f64::from(c.values[i * m + j])) * f64::from(s.values[i * m + j]));
            }
        }
        let got: Vec<f64> = ARITHMETIC_PROBE_OUTPUT
            .values
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        assert_eq!(got, want);
        assert_eq!(ARITHMETIC_PROBE_OUTPUT.shape, [n, m]);
        // Exact in bfloat16 too (8 significant bits): every value and partial sum is a
        // multiple of 0.5 below 128.
        for t in ARITHMETIC_PROBE_INPUTS
            .iter()
            .chain([&ARITHMETIC_PROBE_OUTPUT])
        {
            assert_eq!(t.values.len(), t.shape[0] * t.shape[1], "{}", t.name);
            for v in t.values {
                assert!(
                    (v * 2.0).fract() == 0.0 && v.abs() < 128.0,
                    "{}: {v}",
                    t.name
                );
            }
        }
    }

    // ---- counting work (crate::profiling::flops) on hand-built graphs ----

    use crate::profiling::flops::{count_model, FlopsError, GraphWork};

    enum D {
        N(i64),
        S(&'static str),
    }

    fn vi(name: &str, elem: ElemType, dims: Option<&[D]>) -> ValueInfoProto {
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto {
                tensor_type: Some(TensorTypeProto {
                    elem_type: elem.onnx_code(),
                    shape: dims.map(|dims| TensorShapeProto {
                        dim: dims
                            .iter()
                            .map(|d| DimensionProto {
                                value: Some(match d {
                                    D::N(n) => DimValue::Fixed(*n),
                                    D::S(s) => DimValue::Param(s.to_string()),
                                }),
                            })
                            .collect(),
                    }),
                }),
            }),
        }
    }

    fn f32_vi(name: &str, dims: &[D]) -> ValueInfoProto {
        vi(name, ElemType::F32, Some(dims))
    }

    /// A weight: shape only, no data (as external data would be).
    fn weight(name: &str, dims: &[i64]) -> DataTensorProto {
        DataTensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: ElemType::F32.onnx_code(),
            ..Default::default()
        }
    }

    fn int64s(name: &str, dims: &[i64], values: &[i64]) -> DataTensorProto {
        DataTensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: ElemType::I64.onnx_code(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        }
    }

    fn int_attr(name: &str, i: i64) -> OpsAttributeProto {
        OpsAttributeProto {
            name: name.into(),
            i,
            r#type: 2,
            ..Default::default()
        }
    }

    fn ints_attr(name: &str, ints: &[i64]) -> OpsAttributeProto {
        OpsAttributeProto {
            name: name.into(),
            ints: ints.to_vec(),
            r#type: 7,
            ..Default::default()
        }
    }

    fn op(
        op_type: &str,
        name: &str,
        inputs: &[&str],
        outputs: &[&str],
        attribute: Vec<OpsAttributeProto>,
    ) -> OpsNodeProto {
        OpsNodeProto {
            op_type: op_type.into(),
            name: name.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute,
            ..Default::default()
        }
    }

    fn model(graph: OpsGraphProto) -> Vec<u8> {
        OpsModelProto {
            graph: Some(graph),
            functions: Vec::new(),
        }
        .encode_to_vec()
    }

    fn count(graph: OpsGraphProto, feeds: &[(&str, &[u64])]) -> GraphWork {
        count_model("test.onnx", &model(graph), feeds).unwrap()
    }

    #[test]
    fn a_matmul_of_known_shape_counts_from_first_principles() {
        // [K, 3, 5] · [5, 7] at K = 4: 4·3·7 outputs, each 5 multiply-adds.
        let graph = OpsGraphProto {
            node: vec![op("MatMul", "mm", &["x", "w"], &["y"], vec![])],
            initializer: vec![weight("w", &[5, 7])],
            input: vec![f32_vi("x", &[D::S("K"), D::N(3), D::N(5)])],
            // No value_info, and the output undeclared: its shape is inferred.
            output: vec![vi("y", ElemType::F32, None)],
            ..Default::default()
        };
        let w = count(graph.clone(), &[("x", &[4, 3, 5])]);
        assert_eq!((w.flops, w.matmul_flops), (2 * 4 * 3 * 7 * 5, 840));
        assert_eq!(w.bytes, (4 * 3 * 5 + 5 * 7 + 4 * 3 * 7) * 4);
        assert_eq!((w.nodes, w.flop_nodes), (1, 1));
        assert!(w.unknown.is_empty(), "{:?}", w.unknown);
        assert_eq!(w.intensity(), Some(840.0 / 716.0));
        // K scales the count linearly.
        assert_eq!(count(graph, &[("x", &[1, 3, 5])]).flops, 2 * 3 * 7 * 5);
    }

    #[test]
    fn gemm_transposes_and_convolution_windows_count_from_first_principles() {
        // Aᵀ·Bᵀ + c with A [5, 3], B [7, 5]: M = 3, N = 7, inner 5.
        let gemm = OpsGraphProto {
            node: vec![op(
                "Gemm",
                "g",
                &["a", "b", "c"],
                &["y"],
                vec![int_attr("transA", 1), int_attr("transB", 1)],
            )],
            initializer: vec![weight("b", &[7, 5]), weight("c", &[7])],
            input: vec![f32_vi("a", &[D::N(5), D::N(3)])],
            ..Default::default()
        };
        let w = count(gemm, &[]);
        assert_eq!(w.matmul_flops, 2 * 3 * 7 * 5);
        assert_eq!(w.bytes, (15 + 35 + 7 + 3 * 7) * 4);
        // 3×3 kernel, stride 2, pad 1 on 9×9: (9 + 2 - 3) / 2 + 1 = 5 per side; each output
        // reduces 3 channels × 9 taps. Then a depthwise 3×3 (group 4) on the 5×5 result.
        let conv = OpsGraphProto {
            node: vec![
                op(
                    "Conv",
                    "c1",
                    &["x", "w1"],
                    &["h"],
                    vec![
                        ints_attr("strides", &[2, 2]),
                        ints_attr("pads", &[1, 1, 1, 1]),
                    ],
                ),
                op(
                    "Conv",
                    "c2",
                    &["h", "w2"],
                    &["y"],
                    vec![int_attr("group", 4)],
                ),
            ],
            initializer: vec![weight("w1", &[4, 3, 3, 3]), weight("w2", &[4, 1, 3, 3])],
            input: vec![f32_vi("x", &[D::N(1), D::N(3), D::N(9), D::N(9)])],
            ..Default::default()
        };
        let w = count(conv, &[]);
        assert_eq!(w.conv_flops, 2 * (4 * 5 * 5) * 27 + 2 * (4 * 3 * 3) * 9);
        assert_eq!(w.flops, w.conv_flops);
        let first = (3 * 81 + 4 * 27 + 4 * 25) * 4;
        let second = (4 * 25 + 4 * 9 + 4 * 9) * 4;
        assert_eq!(w.bytes, first + second);
        assert!(w.unknown.is_empty(), "{:?}", w.unknown);
    }

    #[test]
    fn shapes_computed_in_the_graph_are_followed_without_value_info() {
        // The dynamo pattern: K read back with Shape → Gather → Unsqueeze → Concat, then a
        // Reshape by that computed shape, a Transpose and a MatMul: [K, 6] → [K, 2, 3] →
        // [K, 3, 2] · [2, 4] = [K, 3, 4], 2·K·3·4·2 FLOPs.
        let graph = OpsGraphProto {
            node: vec![
                op("Shape", "shape", &["x"], &["s"], vec![]),
                op(
                    "Gather",
                    "k",
                    &["s", "zero"],
                    &["k0"],
                    vec![int_attr("axis", 0)],
                ),
                op("Unsqueeze", "k1", &["k0", "axis0"], &["k1"], vec![]),
                op(
                    "Concat",
                    "cat",
                    &["k1", "two_three"],
                    &["target"],
                    vec![int_attr("axis", 0)],
                ),
                op("Reshape", "r", &["x", "target"], &["r"], vec![]),
                op(
                    "Transpose",
                    "t",
                    &["r"],
                    &["t"],
                    vec![ints_attr("perm", &[0, 2, 1])],
                ),
                op("MatMul", "mm", &["t", "w"], &["y"], vec![]),
            ],
            initializer: vec![
                int64s("zero", &[], &[0]),
                int64s("axis0", &[1], &[0]),
                int64s("two_three", &[2], &[2, 3]),
                weight("w", &[2, 4]),
            ],
            input: vec![f32_vi("x", &[D::S("K"), D::N(6)])],
            ..Default::default()
        };
        let w = count(graph, &[("x", &[5, 6])]);
        assert!(w.unknown.is_empty(), "{:?}", w.unknown);
        assert_eq!(w.matmul_flops, 2 * 5 * 3 * 4 * 2);
        // Shape, Unsqueeze and Reshape are views; Gather and Concat move int64 scalars and
        // vectors; Transpose moves [5, 2, 3] twice; MatMul reads t and w, writes y.
        let gather = 2 * 8 + 8 + 8;
        let concat = 8 + 2 * 8 + 3 * 8;
        let transpose = 2 * 30 * 4;
        let matmul = (30 + 8 + 60) * 4;
        assert_eq!(w.bytes, gather + concat + transpose + matmul);
    }

    #[test]
    fn the_committed_graphs_count_the_same_without_their_value_info() {
        // The exporter writes value_info for every intermediate; with it deleted, shape
        // inference alone must reach the same numbers (tests/profile_flops.rs has where the
        // expected ones come from: ONNX's own shape inference).
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let k4: [(&str, &[u64]); 3] = [
            ("x_action", &[4, 32, 7]),
            ("x_motion", &[4, 32, 1, 10]),
            ("t", &[4]),
        ];
        let motion: [(&str, &[u64]); 1] = [("motion", &[4, 32, 1, 10])];
        // (bundle, graph, input shapes, FLOPs, bytes)
        type Case<'a> = (&'a str, &'a str, &'a [(&'a str, &'a [u64])], u64, u64);
        let cases: [Case; 6] = [
            (
                "mowam-tiny",
                "encoder",
                &[],
                107_139_072 + 6_291_456,
                24_239_208,
            ),
            ("mowam-tiny", "denoiser", &k4, 231_880_704, 57_092_395),
            ("mowam-tiny", "verifier", &motion, 99_607_552, 21_813_991),
            (
                "mowam-mini",
                "encoder",
                &[],
                28_450_816 + 30_801_920,
                19_858_948,
            ),
            ("mowam-mini", "denoiser", &k4, 206_587_904, 47_485_995),
            ("mowam-mini", "verifier", &motion, 26_833_408, 10_503_655),
        ];
        for (bundle, graph, feeds, flops, bytes) in cases {
            let file = root.join(bundle).join(format!("{graph}.onnx"));
            let mut m = OpsModelProto::decode(std::fs::read(&file).unwrap().as_slice()).unwrap();
            let g = m.graph.as_mut().unwrap();
            assert!(!g.value_info.is_empty(), "{}", file.display());
            g.value_info.clear();
            let w = count_model(graph, &m.encode_to_vec(), feeds).unwrap();
            assert!(w.unknown.is_empty(), "{bundle} {graph}: {:?}", w.unknown);
            assert_eq!((w.flops, w.bytes), (flops, bytes), "{bundle} {graph}");
        }
    }

    #[test]
    fn what_cannot_be_counted_is_listed_never_zero() {
        let graph = OpsGraphProto {
            node: vec![
                // No FLOP rule: listed, its bytes still counted from the declared shapes.
                op("Einsum", "ein", &["a", "a"], &["e"], vec![]),
                // An input nothing describes: neither FLOPs nor bytes.
                op("MatMul", "blind", &["u", "w"], &["v"], vec![]),
                op("Add", "add", &["e", "e"], &["sum"], vec![]),
            ],
            initializer: vec![weight("w", &[4, 4])],
            input: vec![
                f32_vi("a", &[D::N(2), D::N(4)]),
                vi("u", ElemType::F32, None),
            ],
            value_info: vec![f32_vi("e", &[D::N(2), D::N(4)])],
            ..Default::default()
        };
        let w = count(graph, &[]);
        assert_eq!(w.flops, 0);
        let listed: Vec<(&str, &str, &str)> = w
            .unknown
            .iter()
            .map(|u| (u.node.as_str(), u.op.as_str(), u.missing))
            .collect();
        assert_eq!(
            listed,
            [
                ("ein", "Einsum", "flops"),
                ("blind", "MatMul", "flops"),
                ("blind", "MatMul", "bytes")
            ]
        );
        assert!(w.unknown[0].why.contains("no FLOP rule"), "{:?}", w.unknown);
        assert!(
            w.unknown[1].why.contains("shape of input u"),
            "{:?}",
            w.unknown
        );
        // Einsum: a twice and e; Add: e twice and sum.
        assert_eq!(w.bytes, 3 * 8 * 4 + 3 * 8 * 4);
        // The peak benchmark's product has its size fed at run time: not countable offline.
        let peak = count_model("peak", &GraphSignature::gemm_peak_model_bytes(), &[]).unwrap();
        assert!(peak
            .unknown
            .iter()
            .any(|u| u.op == "MatMul" && u.missing == "flops"));
    }

    #[test]
    fn a_call_of_a_model_local_function_is_not_counted_as_zero() {
        let graph = OpsGraphProto {
            node: vec![OpsNodeProto {
                domain: "custom".into(),
                ..op("Block", "b0", &["x"], &["y"], vec![])
            }],
            input: vec![f32_vi("x", &[D::N(2)])],
            output: vec![f32_vi("y", &[D::N(2)])],
            ..Default::default()
        };
        let bytes = OpsModelProto {
            graph: Some(graph),
            functions: vec![OpsFunctionProto {
                name: "Block".into(),
                domain: "custom".into(),
            }],
        }
        .encode_to_vec();
        let w = count_model("f.onnx", &bytes, &[]).unwrap();
        assert_eq!(w.unknown.len(), 1, "{:?}", w.unknown);
        assert_eq!(w.unknown[0].op, "custom:Block");
        assert!(w.unknown[0].why.contains("model-local function"));
    }

    #[test]
    fn malformed_nodes_are_typed_errors_naming_file_and_node() {
        // x [2, 3] against a [4, 5] weight, or a reshape of its 6 elements to [4, -1].
        let cases = [
            (
                op("MatMul", "mm", &["x", "w"], &["y"], vec![]),
                "inner dimensions differ",
            ),
            (
                op(
                    "Transpose",
                    "t",
                    &["x"],
                    &["y"],
                    vec![ints_attr("perm", &[0, 0])],
                ),
                "not a permutation",
            ),
            (
                op("Gemm", "g", &["x", "w"], &["y"], vec![]),
                "inner dimensions differ",
            ),
            (
                op("Add", "add", &["x", "w"], &["y"], vec![]),
                "cannot broadcast",
            ),
            (
                op("Reshape", "r", &["x", "shape"], &["y"], vec![]),
                "cannot reshape",
            ),
        ];
        for (node, want) in cases {
            let name = node.name.clone();
            let graph = OpsGraphProto {
                node: vec![node],
                initializer: vec![weight("w", &[4, 5]), int64s("shape", &[2], &[4, -1])],
                input: vec![f32_vi("x", &[D::N(2), D::N(3)])],
                ..Default::default()
            };
            let err = count_model("bad.onnx", &model(graph), &[]).unwrap_err();
            let msg = err.to_string();
            assert!(
                matches!(&err, FlopsError::Node { file, node, .. } if file == "bad.onnx" && *node == name),
                "{msg}"
            );
            assert!(msg.contains(want), "{msg}");
        }
        // Input shapes that disagree with the declaration, and bytes that are no model.
        let graph = OpsGraphProto {
            node: vec![],
            input: vec![
                f32_vi("p", &[D::S("K"), D::N(3)]),
                f32_vi("q", &[D::S("K")]),
            ],
            ..Default::default()
        };
        let err =
            count_model("in.onnx", &model(graph), &[("p", &[2, 3]), ("q", &[5])]).unwrap_err();
        assert!(
            matches!(&err, FlopsError::Input { tensor, .. } if tensor == "q"),
            "{err}"
        );
        assert!(err.to_string().contains("binds K to 2"), "{err}");
        assert!(matches!(
            count_model("junk", &[0xff, 0xff, 0xff, 0x01], &[]),
            Err(FlopsError::Decode { .. })
        ));
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        assert!(GraphSignature::from_bytes(&[0xff, 0xff, 0xff, 0x01, 0x02]).is_err());
    }
}
