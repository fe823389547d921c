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

/// A one-node `Identity` model (float32 [N] → [N]), built in memory.
///
/// `doctor` registers each execution provider on it to learn whether the provider really
/// works here, without needing any bundle on disk.
pub(crate) fn identity_model_bytes() -> Vec<u8> {
    let tensor = |name: &str| ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: ElemType::F32.onnx_code(),
                shape: Some(TensorShapeProto {
                    dim: vec![DimensionProto {
                        value: Some(DimValue::Param("N".into())),
                    }],
                }),
            }),
        }),
    };
    let model = ModelProto {
        ir_version: 10,
        producer_name: "mowam-doctor".into(),
        graph: Some(GraphProto {
            name: "probe".into(),
            node: vec![NodeProto {
                input: vec!["x".into()],
                output: vec!["y".into()],
                op_type: "Identity".into(),
                ..Default::default()
            }],
            input: vec![tensor("x")],
            output: vec![tensor("y")],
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
    fn identity_model_round_trips_through_the_decoder() {
        let sig = GraphSignature::from_bytes(&identity_model_bytes()).unwrap();
        assert_eq!(sig.ir_version, 10);
        assert_eq!(sig.default_opset, Some(18));
        assert_eq!(sig.inputs.len(), 1);
        assert_eq!(sig.inputs[0].describe(), "float32 [N]");
        assert_eq!(sig.output("y").unwrap().dtype, Some(ElemType::F32));
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        assert!(GraphSignature::from_bytes(&[0xff, 0xff, 0xff, 0x01, 0x02]).is_err());
    }
}
