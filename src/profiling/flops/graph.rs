//! An ONNX graph as the work counter sees it: nodes with their attributes, the shapes the file
//! declares, and the initializers' shapes (with the values of small integer ones, which are
//! shapes, axes and slice bounds). `bundle::onnx` decodes files into this form.

use std::collections::{HashMap, HashSet};

use crate::bundle::{ElemType, TensorSig};

/// Integer tensors up to this many elements keep their values: enough for any shape, axes or
/// slice bound, and far below any weight.
pub(crate) const MAX_KEPT_INTS: usize = 1024;

/// The main graph of one ONNX file.
#[derive(Debug, Clone, Default)]
pub(crate) struct OpGraph {
    /// Nodes in file order (ONNX requires topological order).
    pub(crate) nodes: Vec<OpNode>,
    /// Declared type and shape of graph inputs, outputs and intermediates (`value_info`).
    pub(crate) declared: HashMap<String, TensorSig>,
    /// Initializers by name.
    pub(crate) initializers: HashMap<String, ConstTensor>,
    /// Graph inputs that are not initializers, in declaration order.
    pub(crate) inputs: Vec<String>,
    /// `(domain, name)` of every model-local function: a node calling one hides its body.
    pub(crate) functions: HashSet<(String, String)>,
}

/// One node.
#[derive(Debug, Clone, Default)]
pub(crate) struct OpNode {
    /// Node name (may be empty in the file; then `op_type` and position name it).
    pub(crate) name: String,
    /// Operator, e.g. `MatMul`.
    pub(crate) op_type: String,
    /// Operator domain; empty for `ai.onnx`.
    pub(crate) domain: String,
    /// Input names; an empty name is an omitted optional input.
    pub(crate) inputs: Vec<String>,
    /// Output names.
    pub(crate) outputs: Vec<String>,
    /// Attributes by name.
    pub(crate) attrs: Vec<(String, Attr)>,
}

impl OpNode {
    /// The attribute called `name`.
    pub(crate) fn attr(&self, name: &str) -> Option<&Attr> {
        self.attrs.iter().find(|(n, _)| n == name).map(|(_, a)| a)
    }

    /// An integer attribute, or `default` when absent.
    pub(crate) fn int(&self, name: &str, default: i64) -> i64 {
        match self.attr(name) {
            Some(Attr::Int(i)) => *i,
            _ => default,
        }
    }

    /// An integer-list attribute.
    pub(crate) fn ints(&self, name: &str) -> Option<&[i64]> {
        match self.attr(name) {
            Some(Attr::Ints(v)) => Some(v),
            _ => None,
        }
    }
}

/// An attribute value, as far as counting needs it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Attr {
    /// `INT`.
    Int(i64),
    /// `INTS`.
    Ints(Vec<i64>),
    /// `FLOAT`.
    Float(f32),
    /// `STRING` (lossy UTF-8).
    Str(String),
    /// `TENSOR` (a `Constant`'s value).
    Tensor(ConstTensor),
    /// Anything else (graphs, lists of floats, strings or tensors).
    Other,
}

/// A tensor stored in the file: its shape and type, and its values when it is a small
/// integer tensor.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ConstTensor {
    /// Shape.
    pub(crate) dims: Vec<i64>,
    /// Element type.
    pub(crate) dtype: ElemType,
    /// Values of an int32/int64 tensor of at most [`MAX_KEPT_INTS`] elements stored inline.
    pub(crate) ints: Option<Vec<i64>>,
}
