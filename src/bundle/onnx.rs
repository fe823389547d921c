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

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        assert!(GraphSignature::from_bytes(&[0xff, 0xff, 0xff, 0x01, 0x02]).is_err());
    }
}
