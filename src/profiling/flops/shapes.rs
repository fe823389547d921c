//! Forward shape inference for the operators the reference exporter writes (and the usual
//! others around them), for tensors whose shape the file does not declare. Small integer
//! tensors (shapes, axes) carry their values along, so `Shape → Concat → Expand` and
//! `Reshape` by a computed shape resolve too. Anything not covered stays unknown: the
//! counter reports it rather than guessing.

use super::graph::{Attr, ConstTensor, OpNode};
use crate::bundle::ElemType;

/// Dimensions; `None` where unknown.
pub(super) type Shape = Vec<Option<u64>>;

/// What is known about one tensor.
#[derive(Debug, Clone, Default, PartialEq)]
pub(super) struct Value {
    pub(super) dtype: Option<ElemType>,
    /// `None`: rank unknown.
    pub(super) shape: Option<Shape>,
    /// Elements of a small integer tensor, row-major, where known.
    pub(super) ints: Option<Vec<Option<i64>>>,
}

impl Value {
    pub(super) fn of_shape(dtype: Option<ElemType>, shape: Option<Shape>) -> Self {
        Self {
            dtype,
            shape,
            ints: None,
        }
    }

    /// A constant tensor (initializer or `Constant` value): its dtype, shape and, for a small
    /// integer one, its elements.
    pub(super) fn of_tensor(t: &ConstTensor) -> Self {
        Self {
            dtype: Some(t.dtype),
            shape: t
                .dims
                .iter()
                .map(|&d| u64::try_from(d).ok().map(Some))
                .collect(),
            ints: t
                .ints
                .as_ref()
                .map(|v| v.iter().map(|&i| Some(i)).collect()),
        }
    }

    /// Every dimension, when all are known.
    pub(super) fn dims(&self) -> Option<Vec<u64>> {
        self.shape.as_ref()?.iter().copied().collect()
    }

    fn rank(&self) -> Option<usize> {
        self.shape.as_ref().map(Vec::len)
    }

    /// Every element, when all are known.
    fn all_ints(&self) -> Option<Vec<i64>> {
        self.ints.as_ref()?.iter().copied().collect()
    }
}

/// Problems that make a node malformed (not merely unknown).
type Malformed = String;

/// The outputs of `node` given what is known of its inputs (`None`: an omitted optional
/// input or a tensor nothing describes); always `node.outputs.len()` values, unknown where
/// nothing follows. An error means the node contradicts itself (e.g. a matrix product whose
/// inner dimensions differ).
pub(super) fn infer(node: &OpNode, ins: &[Option<&Value>]) -> Result<Vec<Value>, Malformed> {
    let mut outs = vec![Value::default(); node.outputs.len()];
    if outs.is_empty() {
        return Ok(outs);
    }
    let input = |i: usize| ins.get(i).copied().flatten();
    let in0 = input(0);
    let dtype0 = in0.and_then(|v| v.dtype);
    let first = match node.op_type.as_str() {
        "Add" | "Sub" | "Mul" | "Div" | "Pow" | "Mod" | "Max" | "Min" | "Sum" | "Mean"
        | "PRelu" | "BitShift" => {
            let mut v = Value::of_shape(dtype0, broadcast(ins)?);
            v.ints = int_arith(&node.op_type, input(0), input(1));
            v
        }
        "Equal" | "Less" | "Greater" | "LessOrEqual" | "GreaterOrEqual" | "And" | "Or" | "Xor" => {
            Value::of_shape(Some(ElemType::Bool), broadcast(ins)?)
        }
        "Where" => Value::of_shape(input(1).and_then(|v| v.dtype), broadcast(ins)?),
        "Identity" => in0.cloned().unwrap_or_default(),
        "Cast" => {
            let to = ElemType::from_onnx(node.int("to", 0) as i32);
            let integer = matches!(to, ElemType::I64 | ElemType::Other(6));
            Value {
                dtype: Some(to),
                shape: in0.and_then(|v| v.shape.clone()),
                ints: in0.and_then(|v| v.ints.clone()).filter(|_| integer),
            }
        }
        "IsNaN" | "IsInf" => {
            Value::of_shape(Some(ElemType::Bool), in0.and_then(|v| v.shape.clone()))
        }
        "Not"
        | "Neg"
        | "Abs"
        | "Relu"
        | "LeakyRelu"
        | "Elu"
        | "Selu"
        | "Sigmoid"
        | "HardSigmoid"
        | "HardSwish"
        | "Tanh"
        | "Erf"
        | "Gelu"
        | "FastGelu"
        | "BiasGelu"
        | "QuickGelu"
        | "Sqrt"
        | "Exp"
        | "Log"
        | "Reciprocal"
        | "Cos"
        | "Sin"
        | "Tan"
        | "Floor"
        | "Ceil"
        | "Round"
        | "Sign"
        | "Softplus"
        | "Softsign"
        | "Mish"
        | "Clip"
        | "Softmax"
        | "LogSoftmax"
        | "CumSum"
        | "Dropout"
        | "LayerNormalization"
        | "SimplifiedLayerNormalization"
        | "SkipLayerNormalization"
        | "SkipSimplifiedLayerNormalization"
        | "RMSNormalization"
        | "Trilu" => Value::of_shape(dtype0, in0.and_then(|v| v.shape.clone())),
        "MatMul" | "MatMulInteger" | "FusedMatMul" => {
            let dtype = if node.op_type == "MatMulInteger" {
                Some(ElemType::Other(6))
            } else {
                dtype0
            };
            let shape = match (
                in0.and_then(|v| v.shape.as_ref()),
                input(1).and_then(|v| v.shape.as_ref()),
            ) {
                (Some(a), Some(b)) => matmul(node, a, b)?,
                _ => None,
            };
            Value::of_shape(dtype, shape)
        }
        "Gemm" => Value::of_shape(dtype0, gemm(node, in0, input(1))?),
        "Conv" => Value::of_shape(dtype0, conv(node, in0, input(1))?),
        "Transpose" => Value::of_shape(dtype0, transpose(node, in0)?),
        "Reshape" => {
            let mut v = Value::of_shape(dtype0, reshape(node, in0, input(1))?);
            v.ints = in0.and_then(|v| v.ints.clone());
            v
        }
        "Expand" => {
            let target = input(1).and_then(|v| v.ints.as_ref()).map(|t| {
                t.iter()
                    .map(|d| d.and_then(|d| u64::try_from(d).ok()))
                    .collect::<Shape>()
            });
            let shape = match (in0.and_then(|v| v.shape.as_ref()), target.as_ref()) {
                (Some(a), Some(t)) => broadcast_two(a, t)?,
                _ => None,
            };
            Value::of_shape(dtype0, shape)
        }
        "Unsqueeze" => {
            let mut v = Value::of_shape(dtype0, unsqueeze(node, in0, input(1))?);
            v.ints = in0.and_then(|v| v.ints.clone());
            v
        }
        "Squeeze" => {
            let mut v = Value::of_shape(dtype0, squeeze(node, in0, input(1))?);
            v.ints = in0.and_then(|v| v.ints.clone());
            v
        }
        "Flatten" => Value::of_shape(dtype0, flatten(node, in0)),
        "Concat" => concat(node, ins)?,
        "Split" => return split(node, in0, input(1), outs.len()),
        // Quantised graphs (int8 variants): y uint8 like x, then the scalar scale and zero point.
        "DynamicQuantizeLinear" => {
            outs[0] = Value::of_shape(Some(ElemType::U8), in0.and_then(|v| v.shape.clone()));
            if let Some(o) = outs.get_mut(1) {
                *o = Value::of_shape(Some(ElemType::F32), Some(Vec::new()));
            }
            if let Some(o) = outs.get_mut(2) {
                *o = Value::of_shape(Some(ElemType::U8), Some(Vec::new()));
            }
            return Ok(outs);
        }
        "Slice" => slice(node, ins)?,
        "Gather" => gather(node, in0, input(1))?,
        "Tile" => Value::of_shape(dtype0, tile(in0, input(1))?),
        "ReduceMean" | "ReduceSum" | "ReduceMax" | "ReduceMin" | "ReduceProd" | "ReduceL1"
        | "ReduceL2" | "ReduceLogSum" | "ReduceLogSumExp" | "ReduceSumSquare" => {
            Value::of_shape(dtype0, reduce(node, in0, input(1))?)
        }
        "ArgMax" | "ArgMin" => {
            let shape = match in0.and_then(|v| v.shape.as_ref()) {
                Some(s) => {
                    let axis = norm_axis(node.int("axis", 0), s.len(), node)?;
                    Some(reduced(s, &[axis], node.int("keepdims", 1) != 0))
                }
                None => None,
            };
            Value::of_shape(Some(ElemType::I64), shape)
        }
        "Shape" => shape_of(node, in0),
        "Size" => Value {
            dtype: Some(ElemType::I64),
            shape: Some(Vec::new()),
            ints: in0
                .and_then(Value::dims)
                .map(|d| vec![i64::try_from(d.iter().product::<u64>()).ok()]),
        },
        "Constant" => constant(node),
        "ConstantOfShape" => {
            let dtype = match node.attr("value") {
                Some(Attr::Tensor(t)) => t.dtype,
                _ => ElemType::F32,
            };
            let shape = in0.and_then(|v| v.ints.as_ref()).map(|t| {
                t.iter()
                    .map(|d| d.and_then(|d| u64::try_from(d).ok()))
                    .collect()
            });
            Value::of_shape(Some(dtype), shape)
        }
        _ => return Ok(outs),
    };
    outs[0] = first;
    // Secondary outputs the graphs may use: LayerNormalization's mean and inverse deviation,
    // Dropout's mask.
    match node.op_type.as_str() {
        "LayerNormalization" => {
            if let Some(s) = in0.and_then(|v| v.shape.as_ref()) {
                let axis = norm_axis(node.int("axis", -1), s.len(), node)?;
                let mut stat = s.clone();
                stat.iter_mut().skip(axis).for_each(|d| *d = Some(1));
                for out in outs.iter_mut().skip(1) {
                    *out = Value::of_shape(Some(ElemType::F32), Some(stat.clone()));
                }
            }
        }
        "Dropout" => {
            if let Some(mask) = outs.get_mut(1) {
                *mask = Value::of_shape(Some(ElemType::Bool), in0.and_then(|v| v.shape.clone()));
            }
        }
        _ => {}
    }
    Ok(outs)
}

/// Multidirectional (numpy) broadcast of every present input; unknown if any is.
fn broadcast(ins: &[Option<&Value>]) -> Result<Option<Shape>, Malformed> {
    let mut out: Shape = Vec::new();
    for v in ins.iter().flatten() {
        let Some(s) = &v.shape else { return Ok(None) };
        match broadcast_two(&out, s)? {
            Some(b) => out = b,
            None => return Ok(None),
        }
    }
    Ok(Some(out))
}

fn broadcast_two(a: &Shape, b: &Shape) -> Result<Option<Shape>, Malformed> {
    let rank = a.len().max(b.len());
    let at = |s: &Shape, i: usize| {
        // Missing leading axes broadcast as 1.
        let pad = rank - s.len();
        if i < pad {
            Some(1)
        } else {
            s[i - pad]
        }
    };
    let mut out = Vec::with_capacity(rank);
    for i in 0..rank {
        let d = match (at(a, i), at(b, i)) {
            (Some(x), Some(y)) if x == y => Some(x),
            (Some(1), other) | (other, Some(1)) => other,
            (Some(_), Some(_)) => {
                return Err(format!(
                    "cannot broadcast {} with {}",
                    fmt_shape(a),
                    fmt_shape(b)
                ))
            }
            // A valid graph broadcasts the unknown one to the known size.
            (Some(x), None) | (None, Some(x)) => Some(x),
            (None, None) => None,
        };
        out.push(d);
    }
    Ok(Some(out))
}

/// `[2, K?, 3]`-style rendering for messages.
pub(super) fn fmt_shape(s: &Shape) -> String {
    let d: Vec<String> = s
        .iter()
        .map(|d| d.map_or_else(|| "?".to_string(), |n| n.to_string()))
        .collect();
    format!("[{}]", d.join(", "))
}

/// Elementwise integer arithmetic on small known vectors (shape computations).
fn int_arith(op: &str, a: Option<&Value>, b: Option<&Value>) -> Option<Vec<Option<i64>>> {
    let (a, b) = (a?.ints.as_ref()?, b?.ints.as_ref()?);
    let n = a.len().max(b.len());
    if !(a.len() == n || a.len() == 1) || !(b.len() == n || b.len() == 1) {
        return None;
    }
    let pick = |v: &[Option<i64>], i: usize| if v.len() == 1 { v[0] } else { v[i] };
    Some(
        (0..n)
            .map(|i| {
                let (x, y) = (pick(a, i)?, pick(b, i)?);
                match op {
                    "Add" => x.checked_add(y),
                    "Sub" => x.checked_sub(y),
                    "Mul" => x.checked_mul(y),
                    "Div" => x.checked_div(y),
                    _ => None,
                }
            })
            .collect(),
    )
}

fn norm_axis(axis: i64, rank: usize, node: &OpNode) -> Result<usize, Malformed> {
    let r = rank as i64;
    let a = if axis < 0 { axis + r } else { axis };
    if (0..r).contains(&a) {
        Ok(a as usize)
    } else {
        Err(format!(
            "axis {axis} is out of range for rank {rank} ({})",
            node.op_type
        ))
    }
}

fn matmul(node: &OpNode, a: &Shape, b: &Shape) -> Result<Option<Shape>, Malformed> {
    if a.is_empty() || b.is_empty() {
        return Err("a matrix product of a scalar".into());
    }
    if node.op_type == "FusedMatMul"
        && (node.int("transBatchA", 0) != 0 || node.int("transBatchB", 0) != 0)
    {
        return Ok(None);
    }
    let mut a2 = if a.len() == 1 {
        vec![Some(1), a[0]]
    } else {
        a.clone()
    };
    let mut b2 = if b.len() == 1 {
        vec![b[0], Some(1)]
    } else {
        b.clone()
    };
    if node.op_type == "FusedMatMul" {
        if node.int("transA", 0) != 0 && a.len() > 1 {
            let n = a2.len();
            a2.swap(n - 1, n - 2);
        }
        if node.int("transB", 0) != 0 && b.len() > 1 {
            let n = b2.len();
            b2.swap(n - 1, n - 2);
        }
    }
    let (ka, kb) = (a2[a2.len() - 1], b2[b2.len() - 2]);
    if let (Some(x), Some(y)) = (ka, kb) {
        if x != y {
            return Err(format!(
                "inner dimensions differ: {} · {}",
                fmt_shape(a),
                fmt_shape(b)
            ));
        }
    }
    let Some(mut out) = broadcast_two(&a2[..a2.len() - 2].to_vec(), &b2[..b2.len() - 2].to_vec())?
    else {
        return Ok(None);
    };
    if a.len() > 1 {
        out.push(a2[a2.len() - 2]);
    }
    if b.len() > 1 {
        out.push(b2[b2.len() - 1]);
    }
    Ok(Some(out))
}

fn gemm(node: &OpNode, a: Option<&Value>, b: Option<&Value>) -> Result<Option<Shape>, Malformed> {
    let (Some(a), Some(b)) = (
        a.and_then(|v| v.shape.as_ref()),
        b.and_then(|v| v.shape.as_ref()),
    ) else {
        return Ok(None);
    };
    if a.len() != 2 || b.len() != 2 {
        return Err(format!(
            "Gemm takes matrices, got {} and {}",
            fmt_shape(a),
            fmt_shape(b)
        ));
    }
    let (m, ka) = if node.int("transA", 0) != 0 {
        (a[1], a[0])
    } else {
        (a[0], a[1])
    };
    let (kb, n) = if node.int("transB", 0) != 0 {
        (b[1], b[0])
    } else {
        (b[0], b[1])
    };
    if let (Some(x), Some(y)) = (ka, kb) {
        if x != y {
            return Err(format!(
                "inner dimensions differ: {} · {} (transA {}, transB {})",
                fmt_shape(a),
                fmt_shape(b),
                node.int("transA", 0),
                node.int("transB", 0)
            ));
        }
    }
    Ok(Some(vec![m, n]))
}

fn conv(node: &OpNode, x: Option<&Value>, w: Option<&Value>) -> Result<Option<Shape>, Malformed> {
    let (Some(x), Some(w)) = (
        x.and_then(|v| v.shape.as_ref()),
        w.and_then(|v| v.shape.as_ref()),
    ) else {
        return Ok(None);
    };
    if x.len() < 3 || w.len() != x.len() {
        return Err(format!(
            "Conv takes [N, C, spatial…] data and a weight of the same rank, got {} and {}",
            fmt_shape(x),
            fmt_shape(w)
        ));
    }
    let spatial = x.len() - 2;
    let group = node.int("group", 1).max(1) as u64;
    if let (Some(c), Some(wc)) = (x[1], w[1]) {
        if c != wc * group {
            return Err(format!(
                "{c} input channels, but the weight {} takes {wc} per group × {group} groups",
                fmt_shape(w)
            ));
        }
    }
    let list = |name: &str, default: i64, len: usize| -> Result<Vec<i64>, Malformed> {
        match node.ints(name) {
            Some(v) if v.len() == len => Ok(v.to_vec()),
            Some(v) => Err(format!("{name} has {} values, expected {len}", v.len())),
            None => Ok(vec![default; len]),
        }
    };
    let kernel: Vec<Option<i64>> = match node.ints("kernel_shape") {
        Some(k) if k.len() == spatial => k.iter().map(|&k| Some(k)).collect(),
        Some(k) => {
            return Err(format!(
                "kernel_shape has {} values, expected {spatial}",
                k.len()
            ))
        }
        None => w[2..].iter().map(|d| d.map(|d| d as i64)).collect(),
    };
    let strides = list("strides", 1, spatial)?;
    let dilations = list("dilations", 1, spatial)?;
    let pads = list("pads", 0, 2 * spatial)?;
    let auto_pad = match node.attr("auto_pad") {
        Some(Attr::Str(s)) => s.as_str(),
        _ => "NOTSET",
    };
    let mut out = vec![x[0], w[0]];
    for i in 0..spatial {
        let (Some(d), Some(k)) = (x[2 + i], kernel[i]) else {
            out.push(None);
            continue;
        };
        let (d, s, dil) = (d as i64, strides[i], dilations[i]);
        if s <= 0 || dil <= 0 || k <= 0 {
            return Err("kernel, strides and dilations must be positive".into());
        }
        let span = (k - 1) * dil + 1;
        let o = match auto_pad {
            "SAME_UPPER" | "SAME_LOWER" => (d + s - 1) / s,
            "VALID" => (d - span).div_euclid(s) + 1,
            _ => (d + pads[i] + pads[i + spatial] - span).div_euclid(s) + 1,
        };
        if o < 0 {
            return Err(format!(
                "the kernel ({k}, dilation {dil}) does not fit the padded input ({d})"
            ));
        }
        out.push(Some(o as u64));
    }
    Ok(Some(out))
}

fn transpose(node: &OpNode, x: Option<&Value>) -> Result<Option<Shape>, Malformed> {
    let Some(s) = x.and_then(|v| v.shape.as_ref()) else {
        return Ok(None);
    };
    let perm: Vec<i64> = match node.ints("perm") {
        Some(p) => p.to_vec(),
        None => (0..s.len() as i64).rev().collect(),
    };
    let mut seen = vec![false; s.len()];
    let mut out = Vec::with_capacity(s.len());
    for &p in &perm {
        let i = usize::try_from(p).ok().filter(|&i| i < s.len() && !seen[i]);
        let Some(i) = i else {
            return Err(format!(
                "perm {perm:?} is not a permutation of rank {}",
                s.len()
            ));
        };
        seen[i] = true;
        out.push(s[i]);
    }
    if out.len() != s.len() {
        return Err(format!(
            "perm {perm:?} is not a permutation of rank {}",
            s.len()
        ));
    }
    Ok(Some(out))
}

fn reshape(
    node: &OpNode,
    x: Option<&Value>,
    target: Option<&Value>,
) -> Result<Option<Shape>, Malformed> {
    let Some(t) = target.and_then(Value::all_ints) else {
        return Ok(None);
    };
    let input = x.and_then(|v| v.shape.as_ref());
    let allowzero = node.int("allowzero", 0) != 0;
    let mut out: Shape = Vec::with_capacity(t.len());
    let mut infer_at = None;
    for (i, &d) in t.iter().enumerate() {
        out.push(match d {
            0 if !allowzero => match input {
                Some(s) if i < s.len() => s[i],
                Some(s) => {
                    return Err(format!(
                        "shape {t:?} copies axis {i} of the input, which has rank {}",
                        s.len()
                    ))
                }
                None => None,
            },
            -1 if infer_at.is_none() => {
                infer_at = Some(i);
                None
            }
            -1 => return Err(format!("shape {t:?} has more than one -1")),
            d if d < 0 => return Err(format!("shape {t:?} has a negative size")),
            d => Some(d as u64),
        });
    }
    let total = input.and_then(|s| s.iter().try_fold(1u64, |a, d| a.checked_mul((*d)?)));
    let rest = out
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != infer_at)
        .try_fold(1u64, |a, (_, d)| a.checked_mul((*d)?));
    match (infer_at, total, rest) {
        (Some(i), Some(total), Some(rest)) if rest > 0 => {
            if total % rest != 0 {
                return Err(format!(
                    "cannot reshape {} ({total} elements) to {t:?}",
                    fmt_shape(input.map_or(&Vec::new(), |s| s))
                ));
            }
            out[i] = Some(total / rest);
        }
        (None, Some(total), Some(rest)) if total != rest => {
            return Err(format!(
                "cannot reshape {} ({total} elements) to {t:?} ({rest} elements)",
                fmt_shape(input.map_or(&Vec::new(), |s| s))
            ));
        }
        _ => {}
    }
    Ok(Some(out))
}

/// Axes from the second input (opset 13+) or the `axes` attribute (older); `Ok(None)` when
/// given as an input whose values are unknown.
fn axes_of(node: &OpNode, axes_input: Option<&Value>) -> Option<Option<Vec<i64>>> {
    match (
        node.inputs.get(1).is_some_and(|n| !n.is_empty()),
        axes_input,
    ) {
        (true, Some(v)) => v.all_ints().map(Some),
        (true, None) => None,
        (false, _) => Some(node.ints("axes").map(<[i64]>::to_vec)),
    }
}

fn unsqueeze(
    node: &OpNode,
    x: Option<&Value>,
    axes: Option<&Value>,
) -> Result<Option<Shape>, Malformed> {
    let (Some(s), Some(Some(axes))) = (x.and_then(|v| v.shape.as_ref()), axes_of(node, axes))
    else {
        return Ok(None);
    };
    let rank = s.len() + axes.len();
    let mut at = Vec::with_capacity(axes.len());
    for &a in &axes {
        let a = norm_axis(a, rank, node)?;
        if at.contains(&a) {
            return Err(format!("axes {axes:?} repeat an axis"));
        }
        at.push(a);
    }
    let mut rest = s.iter();
    Ok(Some(
        (0..rank)
            .map(|i| {
                if at.contains(&i) {
                    Some(1)
                } else {
                    rest.next().copied().flatten()
                }
            })
            .collect(),
    ))
}

fn squeeze(
    node: &OpNode,
    x: Option<&Value>,
    axes: Option<&Value>,
) -> Result<Option<Shape>, Malformed> {
    let (Some(s), Some(axes)) = (x.and_then(|v| v.shape.as_ref()), axes_of(node, axes)) else {
        return Ok(None);
    };
    let drop: Vec<usize> = match axes {
        Some(axes) => axes
            .iter()
            .map(|&a| norm_axis(a, s.len(), node))
            .collect::<Result<_, _>>()?,
        None => {
            // Every axis of size 1: only decidable when every size is known.
            if s.iter().any(Option::is_none) {
                return Ok(None);
            }
            (0..s.len()).filter(|&i| s[i] == Some(1)).collect()
        }
    };
    for &i in &drop {
        if let Some(d) = s[i] {
            if d != 1 {
                return Err(format!(
                    "cannot squeeze axis {i} of {} (size {d})",
                    fmt_shape(s)
                ));
            }
        }
    }
    Ok(Some(
        s.iter()
            .enumerate()
            .filter(|(i, _)| !drop.contains(i))
            .map(|(_, d)| *d)
            .collect(),
    ))
}

fn flatten(node: &OpNode, x: Option<&Value>) -> Option<Shape> {
    let s = x?.shape.as_ref()?;
    let r = s.len() as i64;
    let axis = node.int("axis", 1);
    let axis = if axis < 0 { axis + r } else { axis };
    if !(0..=r).contains(&axis) {
        return None;
    }
    let prod = |d: &[Option<u64>]| d.iter().try_fold(1u64, |a, d| a.checked_mul((*d)?));
    let (head, tail) = s.split_at(axis as usize);
    Some(vec![prod(head), prod(tail)])
}

fn concat(node: &OpNode, ins: &[Option<&Value>]) -> Result<Value, Malformed> {
    let present: Vec<Option<&Value>> = node
        .inputs
        .iter()
        .zip(ins)
        .filter(|(n, _)| !n.is_empty())
        .map(|(_, v)| *v)
        .collect();
    let dtype = present.iter().flatten().find_map(|v| v.dtype);
    let shapes: Option<Vec<&Shape>> = present
        .iter()
        .map(|v| v.and_then(|v| v.shape.as_ref()))
        .collect();
    let shape = match shapes {
        Some(shapes) if !shapes.is_empty() => {
            let rank = shapes[0].len();
            if shapes.iter().any(|s| s.len() != rank) {
                return Err("inputs of different ranks".into());
            }
            let axis = norm_axis(node.int("axis", 0), rank, node)?;
            let mut out = shapes[0].clone();
            out[axis] = shapes.iter().try_fold(0u64, |a, s| a.checked_add(s[axis]?));
            for (i, d) in out.iter_mut().enumerate().filter(|(i, _)| *i != axis) {
                *d = shapes.iter().find_map(|s| s[i]);
            }
            Some(out)
        }
        _ => None,
    };
    // Values concatenate only for vectors (shape computations).
    let ints = present
        .iter()
        .map(|v| {
            v.filter(|v| v.rank() == Some(1))
                .and_then(|v| v.ints.clone())
        })
        .collect::<Option<Vec<_>>>()
        .map(|parts| parts.concat());
    Ok(Value { dtype, shape, ints })
}

fn split(
    node: &OpNode,
    x: Option<&Value>,
    sizes: Option<&Value>,
    n_out: usize,
) -> Result<Vec<Value>, Malformed> {
    let dtype = x.and_then(|v| v.dtype);
    let unknown = vec![Value::of_shape(dtype, None); n_out];
    let Some(s) = x.and_then(|v| v.shape.as_ref()) else {
        return Ok(unknown);
    };
    let axis = norm_axis(node.int("axis", 0), s.len(), node)?;
    let given = node.inputs.get(1).is_some_and(|n| !n.is_empty());
    let parts: Vec<Option<u64>> = if given {
        let Some(v) = sizes.and_then(Value::all_ints) else {
            return Ok(unknown);
        };
        v.iter().map(|&d| u64::try_from(d).ok()).collect()
    } else if let Some(v) = node.ints("split") {
        v.iter().map(|&d| u64::try_from(d).ok()).collect()
    } else {
        let Some(d) = s[axis] else { return Ok(unknown) };
        let n = node.int("num_outputs", n_out as i64).max(1) as u64;
        // The last part is smaller when the axis does not divide evenly (opset 18).
        let chunk = d.div_ceil(n);
        (0..n)
            .map(|i| {
                Some(if i + 1 < n {
                    chunk
                } else {
                    d.saturating_sub(chunk * (n - 1))
                })
            })
            .collect()
    };
    if parts.len() != n_out {
        return Err(format!("{} split sizes for {n_out} outputs", parts.len()));
    }
    if let (Some(d), Some(sum)) = (
        s[axis],
        parts.iter().try_fold(0u64, |a, p| a.checked_add((*p)?)),
    ) {
        if d != sum {
            return Err(format!("split sizes add up to {sum}, the axis is {d}"));
        }
    }
    Ok(parts
        .into_iter()
        .map(|p| {
            let mut shape = s.clone();
            shape[axis] = p;
            Value::of_shape(dtype, Some(shape))
        })
        .collect())
}

fn slice(node: &OpNode, ins: &[Option<&Value>]) -> Result<Value, Malformed> {
    let x = ins.first().copied().flatten();
    let dtype = x.and_then(|v| v.dtype);
    let unknown = Value::of_shape(dtype, None);
    let Some(s) = x.and_then(|v| v.shape.as_ref()) else {
        return Ok(unknown);
    };
    // Bounds: inputs 1..=4 (opset 10+) or attributes (older).
    let arg = |i: usize, attr: &str| -> Option<Option<Vec<i64>>> {
        if node.inputs.len() > 1 {
            match node.inputs.get(i).filter(|n| !n.is_empty()) {
                Some(_) => ins
                    .get(i)
                    .copied()
                    .flatten()
                    .and_then(Value::all_ints)
                    .map(Some),
                None => Some(None),
            }
        } else {
            Some(node.ints(attr).map(<[i64]>::to_vec))
        }
    };
    let (Some(Some(starts)), Some(Some(ends)), Some(axes), Some(steps)) = (
        arg(1, "starts"),
        arg(2, "ends"),
        arg(3, "axes"),
        arg(4, "steps"),
    ) else {
        return Ok(unknown);
    };
    let axes = axes.unwrap_or_else(|| (0..starts.len() as i64).collect());
    let steps = steps.unwrap_or_else(|| vec![1; starts.len()]);
    if ends.len() != starts.len() || axes.len() != starts.len() || steps.len() != starts.len() {
        return Err("starts, ends, axes and steps differ in length".into());
    }
    let mut out = s.clone();
    let mut picked: Option<(i128, i128, i128)> = None;
    for j in 0..starts.len() {
        let axis = norm_axis(axes[j], s.len(), node)?;
        let step = i128::from(steps[j]);
        if step == 0 {
            return Err("a slice step of 0".into());
        }
        let Some(d) = s[axis] else {
            out[axis] = None;
            continue;
        };
        let d = i128::from(d);
        let norm = |v: i64| {
            if v < 0 {
                i128::from(v) + d
            } else {
                i128::from(v)
            }
        };
        let (start, end) = if step > 0 {
            (norm(starts[j]).clamp(0, d), norm(ends[j]).clamp(0, d))
        } else {
            (
                norm(starts[j]).clamp(0, d - 1),
                norm(ends[j]).clamp(-1, d - 1),
            )
        };
        let len = if step > 0 {
            (end - start + step - 1).div_euclid(step)
        } else {
            (start - end - step - 1).div_euclid(-step)
        }
        .max(0);
        out[axis] = Some(len as u64);
        if axis == 0 {
            picked = Some((start, step, len));
        }
    }
    let ints = match (x.and_then(|v| v.ints.as_ref()), picked) {
        (Some(values), Some((start, step, len))) if s.len() == 1 => (0..len)
            .map(|i| {
                usize::try_from(start + i * step)
                    .ok()
                    .and_then(|i| values.get(i).copied())
            })
            .collect(),
        (Some(values), None) if s.len() == 1 => Some(values.clone()),
        _ => None,
    };
    Ok(Value {
        dtype,
        shape: Some(out),
        ints,
    })
}

fn gather(node: &OpNode, data: Option<&Value>, idx: Option<&Value>) -> Result<Value, Malformed> {
    let dtype = data.and_then(|v| v.dtype);
    let (Some(s), Some(q)) = (
        data.and_then(|v| v.shape.as_ref()),
        idx.and_then(|v| v.shape.as_ref()),
    ) else {
        return Ok(Value::of_shape(dtype, None));
    };
    if s.is_empty() {
        return Err("Gather from a scalar".into());
    }
    let axis = norm_axis(node.int("axis", 0), s.len(), node)?;
    let mut out: Shape = s[..axis].to_vec();
    out.extend(q.iter().copied());
    out.extend(s[axis + 1..].iter().copied());
    let ints = match (
        data.and_then(|v| v.ints.as_ref()),
        idx.and_then(Value::all_ints),
    ) {
        (Some(values), Some(picks)) if s.len() == 1 => Some(
            picks
                .iter()
                .map(|&i| {
                    let i = if i < 0 { i + values.len() as i64 } else { i };
                    usize::try_from(i)
                        .ok()
                        .and_then(|i| values.get(i).copied().flatten())
                })
                .collect(),
        ),
        _ => None,
    };
    Ok(Value {
        dtype,
        shape: Some(out),
        ints,
    })
}

fn tile(x: Option<&Value>, repeats: Option<&Value>) -> Result<Option<Shape>, Malformed> {
    let (Some(s), Some(r)) = (
        x.and_then(|v| v.shape.as_ref()),
        repeats.and_then(Value::all_ints),
    ) else {
        return Ok(None);
    };
    if r.len() != s.len() {
        return Err(format!("{} repeats for rank {}", r.len(), s.len()));
    }
    Ok(Some(
        s.iter()
            .zip(&r)
            .map(|(d, &r)| d.and_then(|d| d.checked_mul(u64::try_from(r).ok()?)))
            .collect(),
    ))
}

fn reduce(
    node: &OpNode,
    x: Option<&Value>,
    axes: Option<&Value>,
) -> Result<Option<Shape>, Malformed> {
    let (Some(s), Some(axes)) = (x.and_then(|v| v.shape.as_ref()), axes_of(node, axes)) else {
        return Ok(None);
    };
    let keep = node.int("keepdims", 1) != 0;
    let axes: Vec<usize> = match axes.filter(|a| !a.is_empty()) {
        Some(a) => a
            .iter()
            .map(|&a| norm_axis(a, s.len(), node))
            .collect::<Result<_, _>>()?,
        None if node.int("noop_with_empty_axes", 0) != 0 => return Ok(Some(s.clone())),
        None => (0..s.len()).collect(),
    };
    Ok(Some(reduced(s, &axes, keep)))
}

fn reduced(s: &Shape, axes: &[usize], keep: bool) -> Shape {
    s.iter()
        .enumerate()
        .filter_map(|(i, d)| match (axes.contains(&i), keep) {
            (true, true) => Some(Some(1)),
            (true, false) => None,
            (false, _) => Some(*d),
        })
        .collect()
}

fn shape_of(node: &OpNode, x: Option<&Value>) -> Value {
    let mut v = Value::of_shape(Some(ElemType::I64), None);
    let Some(s) = x.and_then(|v| v.shape.as_ref()) else {
        return v;
    };
    let r = s.len() as i64;
    let clamp = |i: i64| (if i < 0 { i + r } else { i }).clamp(0, r) as usize;
    let (start, end) = (clamp(node.int("start", 0)), clamp(node.int("end", r)));
    let dims: Vec<Option<i64>> = s[start..end.max(start)]
        .iter()
        .map(|d| d.and_then(|d| i64::try_from(d).ok()))
        .collect();
    v.shape = Some(vec![Some(dims.len() as u64)]);
    v.ints = Some(dims);
    v
}

fn constant(node: &OpNode) -> Value {
    let scalar = |dtype, ints| Value {
        dtype: Some(dtype),
        shape: Some(Vec::new()),
        ints,
    };
    if let Some(Attr::Tensor(t)) = node.attr("value") {
        return Value::of_tensor(t);
    }
    match (
        node.attr("value_int"),
        node.attr("value_ints"),
        node.attr("value_float"),
    ) {
        (Some(Attr::Int(i)), _, _) => scalar(ElemType::I64, Some(vec![Some(*i)])),
        (_, Some(Attr::Ints(v)), _) => Value {
            dtype: Some(ElemType::I64),
            shape: Some(vec![Some(v.len() as u64)]),
            ints: Some(v.iter().map(|&i| Some(i)).collect()),
        },
        (_, _, Some(Attr::Float(_))) => scalar(ElemType::F32, None),
        _ => Value::default(),
    }
}
