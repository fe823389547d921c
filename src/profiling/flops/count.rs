//! The work of one node: FLOPs of the operators that do the arithmetic, bytes of every
//! operator that moves data.

use super::{graph::OpNode, shapes::Value};
use crate::bundle::ElemType;

/// Which kind of arithmetic a counted node does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    /// MatMul, Gemm and their fused/quantised forms.
    MatMul,
    /// Convolutions.
    Conv,
    /// Fused attention.
    Attention,
}

/// A node's FLOPs.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Flops {
    /// Counted: multiply-adds × 2.
    Counted(Kind, u64),
    /// An operator whose arithmetic is not counted as FLOPs (elementwise, normalisation,
    /// data movement): its cost is in its bytes.
    NotCounted,
    /// Cannot be counted; the reason.
    Unknown(String),
}

/// Operators that do no matrix arithmetic: their cost is counted as bytes only.
const NO_FLOPS: &[&str] = &[
    "Add",
    "Sub",
    "Mul",
    "Div",
    "Pow",
    "Mod",
    "Max",
    "Min",
    "Sum",
    "Mean",
    "PRelu",
    "BitShift",
    "Equal",
    "Less",
    "Greater",
    "LessOrEqual",
    "GreaterOrEqual",
    "And",
    "Or",
    "Xor",
    "Not",
    "Where",
    "Identity",
    "Cast",
    "IsNaN",
    "IsInf",
    "Neg",
    "Abs",
    "Relu",
    "LeakyRelu",
    "Elu",
    "Selu",
    "Sigmoid",
    "HardSigmoid",
    "HardSwish",
    "Tanh",
    "Erf",
    "Gelu",
    "FastGelu",
    "BiasGelu",
    "QuickGelu",
    "Sqrt",
    "Exp",
    "Log",
    "Reciprocal",
    "Cos",
    "Sin",
    "Tan",
    "Floor",
    "Ceil",
    "Round",
    "Sign",
    "Softplus",
    "Softsign",
    "Mish",
    "Clip",
    "Softmax",
    "LogSoftmax",
    "CumSum",
    "Dropout",
    "LayerNormalization",
    "DynamicQuantizeLinear",
    "SimplifiedLayerNormalization",
    "SkipLayerNormalization",
    "SkipSimplifiedLayerNormalization",
    "RMSNormalization",
    "Trilu",
    "Transpose",
    "Reshape",
    "Expand",
    "Unsqueeze",
    "Squeeze",
    "Flatten",
    "Concat",
    "Split",
    "Slice",
    "Gather",
    "GatherElements",
    "GatherND",
    "ScatterND",
    "ScatterElements",
    "Tile",
    "Pad",
    "ReduceMean",
    "ReduceSum",
    "ReduceMax",
    "ReduceMin",
    "ReduceProd",
    "ReduceL1",
    "ReduceL2",
    "ReduceLogSum",
    "ReduceLogSumExp",
    "ReduceSumSquare",
    "ArgMax",
    "ArgMin",
    "Shape",
    "Size",
    "Constant",
    "ConstantOfShape",
    "Range",
    "NonZero",
    "TopK",
];

/// Operators that only describe a tensor differently (ONNX Runtime aliases their output to
/// their input): no bytes move.
const VIEWS: &[&str] = &[
    "Reshape",
    "Squeeze",
    "Unsqueeze",
    "Flatten",
    "Identity",
    "Shape",
    "Size",
    "Constant",
];

/// Whether `node` moves no data.
pub(super) fn is_view(node: &OpNode) -> bool {
    VIEWS.contains(&node.op_type.as_str())
}

/// FLOPs of `node`, from the values of its inputs and outputs (`None`: undescribed or
/// omitted). `local_function`: the node calls a function defined in the model. An error
/// means the node is malformed (e.g. an arithmetic overflow of absurd dimensions).
pub(super) fn flops(
    node: &OpNode,
    ins: &[Option<&Value>],
    outs: &[Option<&Value>],
    local_function: bool,
) -> Result<Flops, String> {
    let dims = |v: Option<&Value>, what: &str, name: Option<&String>| {
        v.and_then(Value::dims).ok_or_else(|| {
            format!(
                "the shape of {what} {} is not known",
                name.map_or("(omitted)", |n| n.as_str())
            )
        })
    };
    let input = |i: usize| dims(ins.get(i).copied().flatten(), "input", node.inputs.get(i));
    let output = |i: usize| {
        dims(
            outs.get(i).copied().flatten(),
            "output",
            node.outputs.get(i),
        )
    };
    let product = |v: &[u64]| v.iter().try_fold(1u64, |a, &d| a.checked_mul(d));
    let overflow = || "the FLOP count overflows 64 bits".to_string();
    // 2 × elements of the output × the reduced length: one multiply and one add each.
    let mac = |out: &[u64], inner: u64| -> Result<u64, String> {
        product(out)
            .and_then(|n| n.checked_mul(inner))
            .and_then(|n| n.checked_mul(2))
            .ok_or_else(overflow)
    };
    let op = node.op_type.as_str();
    let counted = match op {
        "MatMul" | "MatMulInteger" | "FusedMatMul" => {
            let (a, out) = match (input(0), output(0)) {
                (Ok(a), Ok(out)) => (a, out),
                (Err(e), _) | (_, Err(e)) => return Ok(Flops::Unknown(e)),
            };
            if op == "FusedMatMul"
                && (node.int("transBatchA", 0) != 0 || node.int("transBatchB", 0) != 0)
            {
                return Ok(Flops::Unknown("FusedMatMul with transBatchA/B".into()));
            }
            let Some(&last) = a.last() else {
                return Err("a matrix product of a scalar".into());
            };
            let trans_a = op == "FusedMatMul" && node.int("transA", 0) != 0 && a.len() > 1;
            let inner = if trans_a { a[a.len() - 2] } else { last };
            Some((Kind::MatMul, mac(&out, inner)?))
        }
        "Gemm" => {
            let (a, out) = match (input(0), output(0)) {
                (Ok(a), Ok(out)) => (a, out),
                (Err(e), _) | (_, Err(e)) => return Ok(Flops::Unknown(e)),
            };
            if a.len() != 2 {
                return Err(format!("Gemm takes a matrix, input A has rank {}", a.len()));
            }
            let inner = if node.int("transA", 0) != 0 {
                a[0]
            } else {
                a[1]
            };
            Some((Kind::MatMul, mac(&out, inner)?))
        }
        "Conv" | "ConvInteger" => {
            let (w, out) = match (input(1), output(0)) {
                (Ok(w), Ok(out)) => (w, out),
                (Err(e), _) | (_, Err(e)) => return Ok(Flops::Unknown(e)),
            };
            // Each output element reduces over C/group input channels × the kernel window.
            let window = product(w.get(1..).unwrap_or(&[])).ok_or_else(overflow)?;
            Some((Kind::Conv, mac(&out, window)?))
        }
        "MultiHeadAttention" if node.domain == "com.microsoft" => {
            let (q, k, v) = match (input(0), input(1), input(2)) {
                (Ok(q), Ok(k), Ok(v)) => (q, k, v),
                (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => return Ok(Flops::Unknown(e)),
            };
            match (q.as_slice(), k.as_slice(), v.as_slice()) {
                // Q·Kᵀ over the head width and weights·V over the keys, all heads together.
                ([b, s, d], [_, l, _], [_, _, dv]) => {
                    let scores = mac(&[*b, *s, *l], *d)?;
                    let mixed = mac(&[*b, *s, *dv], *l)?;
                    Some((
                        Kind::Attention,
                        scores.checked_add(mixed).ok_or_else(overflow)?,
                    ))
                }
                _ => {
                    return Ok(Flops::Unknown(
                        "MultiHeadAttention counts separate 3-D query, key and value only".into(),
                    ))
                }
            }
        }
        _ => None,
    };
    Ok(match counted {
        Some((kind, n)) => Flops::Counted(kind, n),
        None if local_function => Flops::Unknown(format!(
            "calls the model-local function {}:{op}, whose body is not counted",
            node.domain
        )),
        None if NO_FLOPS.contains(&op)
            && matches!(node.domain.as_str(), "" | "ai.onnx" | "com.microsoft") =>
        {
            Flops::NotCounted
        }
        None => Flops::Unknown(format!(
            "no FLOP rule for {}{op}",
            if node.domain.is_empty() {
                String::new()
            } else {
                format!("{}:", node.domain)
            }
        )),
    })
}

/// Bits per element; `None` for strings and unknown types.
pub(super) fn bits(t: ElemType) -> Option<u64> {
    Some(match t {
        ElemType::F32 => 32,
        ElemType::U8 | ElemType::Bool => 8,
        ElemType::I64 => 64,
        ElemType::F16 => 16,
        ElemType::Other(c) => match c {
            3 | 17..=20 | 24 => 8,
            4 | 5 | 16 => 16,
            6 | 12 => 32,
            11 | 13 | 14 => 64,
            15 => 128,
            21..=23 => 4,
            _ => return None,
        },
    })
}

/// Bytes of one tensor, or why not known.
pub(super) fn tensor_bytes(v: Option<&Value>, name: &str) -> Result<u64, String> {
    let v = v.ok_or_else(|| format!("nothing describes {name}"))?;
    let dims = v
        .dims()
        .ok_or_else(|| format!("the shape of {name} is not known"))?;
    let b = v
        .dtype
        .and_then(bits)
        .ok_or_else(|| format!("the element type of {name} is not known"))?;
    dims.iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .and_then(|n| n.checked_mul(b))
        .map(|bits| bits.div_ceil(8))
        .ok_or_else(|| format!("the size of {name} overflows 64 bits"))
}
