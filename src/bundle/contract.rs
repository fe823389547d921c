//! The graph I/O contract: which inputs each graph may take, and with which shapes.
//!
//! Every graph input is either a runtime role (fed by the policy) or an encoder output passed
//! through unchanged. Checking this against the declared signatures at load time turns what
//! would be a mid-inference shape error into a message that names the tensor.

use std::collections::BTreeMap;

use super::{
    error::Problem,
    manifest::{Manifest, MOTION_COMPONENTS},
    onnx::{Dim, ElemType, GraphSignature, TensorSig},
};

/// The three graph roles of a bundle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    /// Observation pass.
    Encoder,
    /// One flow-matching step.
    Denoiser,
    /// Candidate scorer.
    Verifier,
}

impl Role {
    /// Lower-case name used in manifests and messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Encoder => "encoder",
            Self::Denoiser => "denoiser",
            Self::Verifier => "verifier",
        }
    }
}

/// How one dimension must look.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Want {
    /// Observation-level batch: exactly 1 (or symbolic).
    One,
    /// Candidate count: symbolic, or fixed (which then limits K).
    K,
    /// A size the manifest fixes.
    Size(usize, &'static str),
}

/// A tensor the runtime feeds or reads, with its expected type.
struct RoleTensor {
    name: &'static str,
    dtype: ElemType,
    dims: Vec<Want>,
    required: bool,
}

/// Sizes from the manifest that graph shapes are checked against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// V: camera views.
    pub views: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// Robot state size.
    pub state_dim: usize,
    /// L: language tokens.
    pub tokens: usize,
    /// D: language embedding width.
    pub lang_dim: usize,
    /// A: action dimensions.
    pub action_dim: usize,
    /// H: chunk length.
    pub horizon: usize,
    /// Vm: views with predicted motion; 0 for an action-only bundle (no `[motion]`).
    pub motion_views: usize,
}

impl Dims {
    /// Whether the bundle predicts motion (has `[motion]`); without it the denoiser takes
    /// no `x_motion` and gives no `v_motion`.
    pub fn has_motion(&self) -> bool {
        self.motion_views > 0
    }
}

impl Dims {
    pub(crate) fn of(m: &Manifest) -> Self {
        Self {
            views: m.observation.views.len(),
            height: m.observation.height,
            width: m.observation.width,
            state_dim: m.observation.state_dim,
            tokens: m.language.tokens,
            lang_dim: m.language.dim,
            action_dim: m.action.dim,
            horizon: m.action.horizon,
            motion_views: m.motion_views().len(),
        }
    }
}

fn t(name: &'static str, dtype: ElemType, dims: Vec<Want>, required: bool) -> RoleTensor {
    RoleTensor {
        name,
        dtype,
        dims,
        required,
    }
}

/// Observation-level inputs any graph may take (batch 1).
fn observation_inputs(d: &Dims, images_required: bool, lang_required: bool) -> Vec<RoleTensor> {
    use Want::*;
    vec![
        t(
            "images",
            ElemType::U8,
            vec![
                One,
                Size(d.views, "views"),
                Size(d.height, "height"),
                Size(d.width, "width"),
                Size(3, "RGB"),
            ],
            images_required,
        ),
        t(
            "lang",
            ElemType::F32,
            vec![
                One,
                Size(d.tokens, "language.tokens"),
                Size(d.lang_dim, "language.dim"),
            ],
            lang_required,
        ),
        t(
            "lang_mask",
            ElemType::Bool,
            vec![One, Size(d.tokens, "language.tokens")],
            false,
        ),
        t(
            "state",
            ElemType::F32,
            vec![One, Size(d.state_dim, "observation.state_dim")],
            false,
        ),
    ]
}

fn motion_dims(d: &Dims) -> Vec<Want> {
    use Want::*;
    vec![
        K,
        Size(d.horizon, "action.horizon"),
        Size(d.motion_views, "motion.views"),
        Size(MOTION_COMPONENTS, "motion components"),
    ]
}

fn role_inputs(role: Role, d: &Dims) -> Vec<RoleTensor> {
    use Want::*;
    match role {
        Role::Encoder => observation_inputs(d, true, true),
        Role::Denoiser => {
            let mut v = vec![
                t(
                    "x_action",
                    ElemType::F32,
                    vec![
                        K,
                        Size(d.horizon, "action.horizon"),
                        Size(d.action_dim, "action.dim"),
                    ],
                    true,
                ),
                t("t", ElemType::F32, vec![K], true),
            ];
            if d.has_motion() {
                v.insert(1, t("x_motion", ElemType::F32, motion_dims(d), true));
            }
            v.extend(
                observation_inputs(d, false, false)
                    .into_iter()
                    .filter(|r| r.name != "images"),
            );
            v
        }
        Role::Verifier => {
            let mut v = vec![t("motion", ElemType::F32, motion_dims(d), true)];
            v.extend(observation_inputs(d, false, false));
            v
        }
    }
}

fn role_outputs(role: Role, d: &Dims) -> Vec<RoleTensor> {
    use Want::*;
    match role {
        Role::Encoder => vec![],
        Role::Denoiser => vec![t(
            "v_action",
            ElemType::F32,
            vec![
                K,
                Size(d.horizon, "action.horizon"),
                Size(d.action_dim, "action.dim"),
            ],
            true,
        )]
        .into_iter()
        .chain(
            d.has_motion()
                .then(|| t("v_motion", ElemType::F32, motion_dims(d), true)),
        )
        .collect(),
        Role::Verifier => vec![t("score", ElemType::F32, vec![K], true)],
    }
}

/// One dimension of a runtime-fed input as the contract defines it, for building
/// TensorRT optimisation profiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContractDim {
    /// Observation batch, always 1.
    One,
    /// The candidate axis K.
    Candidates,
    /// A size fixed by the manifest.
    Size(usize),
}

/// The contract's dims for runtime-fed input `name` of `role`; `None` for names the runtime
/// does not feed (encoder outputs passed through).
pub fn contract_input_dims(role: Role, name: &str, d: &Dims) -> Option<Vec<ContractDim>> {
    role_inputs(role, d)
        .into_iter()
        .find(|r| r.name == name)
        .map(|r| {
            r.dims
                .iter()
                .map(|w| match w {
                    Want::One => ContractDim::One,
                    Want::K => ContractDim::Candidates,
                    Want::Size(n, _) => ContractDim::Size(*n),
                })
                .collect()
        })
}

/// What the contract check learned about how data flows between the graphs.
#[derive(Debug, Clone, Default)]
pub struct Routing {
    /// For each consuming graph, the encoder outputs it takes (pass-through), in input order.
    pub pass_through: BTreeMap<Role, Vec<String>>,
    /// For each graph, the runtime-role inputs it takes.
    pub runtime_inputs: BTreeMap<Role, Vec<String>>,
    /// Encoder outputs no graph consumes.
    pub unused_encoder_outputs: Vec<String>,
    /// A graph that fixes the candidate dimension: (graph, tensor, size).
    pub fixed_candidates: Option<(Role, String, i64)>,
}

/// Checks all graphs against the contract; returns the routing and every problem found.
pub(crate) fn check(
    dims: &Dims,
    graphs: &BTreeMap<Role, (String, GraphSignature)>,
) -> (Routing, Vec<Problem>) {
    let mut problems = Vec::new();
    let mut routing = Routing::default();
    let Some((enc_file, encoder)) = graphs.get(&Role::Encoder) else {
        return (routing, problems);
    };

    // Encoder outputs are observation-level: batch 1, and must not shadow runtime roles.
    let runtime_names: Vec<&str> = [Role::Denoiser, Role::Verifier]
        .iter()
        .flat_map(|r| role_inputs(*r, dims))
        .map(|r| r.name)
        .collect();
    for out in &encoder.outputs {
        let at = format!("{enc_file}: output {}", out.name);
        if runtime_names.contains(&out.name.as_str()) {
            problems.push(Problem::new(
                &at,
                format!(
                    "has the name of a runtime input ({}); rename the encoder output",
                    out.name
                ),
            ));
        }
        if let Some(Dim::Fixed(b)) = out.shape.as_ref().and_then(|s| s.first()) {
            if *b != 1 {
                problems.push(Problem::new(
                    &at,
                    format!("declares batch {b}; encoder outputs are observation-level and must have batch 1"),
                ));
            }
        }
    }
    check_declared(
        Role::Encoder,
        enc_file,
        encoder,
        &role_inputs(Role::Encoder, dims),
        &[],
        &mut routing,
        &mut problems,
    );

    let mut consumed = Vec::new();
    for role in [Role::Denoiser, Role::Verifier] {
        let Some((file, sig)) = graphs.get(&role) else {
            continue;
        };
        let expected = role_inputs(role, dims);
        check_declared(
            role,
            file,
            sig,
            &expected,
            &encoder.outputs,
            &mut routing,
            &mut problems,
        );
        for want in role_outputs(role, dims) {
            let at = format!("{file}: output {}", want.name);
            match sig.output(want.name) {
                None => problems.push(Problem::new(
                    at,
                    format!(
                        "is missing; the {} graph must output `{}` (it has: {})",
                        role.name(),
                        want.name,
                        names(&sig.outputs)
                    ),
                )),
                Some(got) => check_tensor(role, &at, got, &want, &mut routing, &mut problems),
            }
        }
        if role == Role::Denoiser && !dims.has_motion() && sig.output("v_motion").is_some() {
            problems.push(Problem::new(
                format!("{file}: output v_motion"),
                "is a motion velocity, but the manifest has no [motion]; add [motion] for a motion model, or export the action-only denoiser without it".to_string(),
            ));
        }
        consumed.extend(routing.pass_through.get(&role).cloned().unwrap_or_default());
    }
    routing.unused_encoder_outputs = encoder
        .outputs
        .iter()
        .map(|o| o.name.clone())
        .filter(|n| !consumed.contains(n))
        .collect();
    (routing, problems)
}

fn check_declared(
    role: Role,
    file: &str,
    sig: &GraphSignature,
    expected: &[RoleTensor],
    encoder_outputs: &[TensorSig],
    routing: &mut Routing,
    problems: &mut Vec<Problem>,
) {
    for want in expected.iter().filter(|w| w.required) {
        if sig.input(want.name).is_none() {
            problems.push(Problem::new(
                format!("{file}: input {}", want.name),
                format!(
                    "is missing; the {} graph must take `{}`",
                    role.name(),
                    want.name
                ),
            ));
        }
    }
    for input in &sig.inputs {
        let at = format!("{file}: input {}", input.name);
        if let Some(want) = expected.iter().find(|w| w.name == input.name) {
            check_tensor(role, &at, input, want, routing, problems);
            routing
                .runtime_inputs
                .entry(role)
                .or_default()
                .push(input.name.clone());
        } else if let Some(src) = encoder_outputs.iter().find(|o| o.name == input.name) {
            check_pass_through(&at, input, src, problems);
            routing
                .pass_through
                .entry(role)
                .or_default()
                .push(input.name.clone());
        } else if role == Role::Denoiser && input.name == "x_motion" {
            problems.push(Problem::new(
                at,
                "is the motion input, but the manifest has no [motion]; add [motion] (views, offset, scale) for a motion model, or export the action-only denoiser without it".to_string(),
            ));
        } else {
            let roles: Vec<&str> = expected.iter().map(|w| w.name).collect();
            problems.push(Problem::new(
                at,
                format!(
                    "is provided by nothing: it is neither a runtime input of the {} graph ({}) nor an encoder output ({})",
                    role.name(),
                    roles.join(", "),
                    if encoder_outputs.is_empty() { "none".to_string() } else { names(encoder_outputs) }
                ),
            ));
        }
    }
}

fn check_tensor(
    role: Role,
    at: &str,
    got: &TensorSig,
    want: &RoleTensor,
    routing: &mut Routing,
    problems: &mut Vec<Problem>,
) {
    if got.dtype != Some(want.dtype) {
        problems.push(Problem::new(
            at,
            format!("is {}, the contract says {}", got.describe(), want.dtype),
        ));
        return;
    }
    let Some(shape) = &got.shape else { return };
    if shape.len() != want.dims.len() {
        problems.push(Problem::new(
            at,
            format!(
                "has rank {} ({}), the contract says rank {}",
                shape.len(),
                got.describe(),
                want.dims.len()
            ),
        ));
        return;
    }
    for (axis, (dim, w)) in shape.iter().zip(&want.dims).enumerate() {
        let Dim::Fixed(n) = dim else { continue };
        match w {
            Want::One if *n != 1 => problems.push(Problem::new(
                at,
                format!("axis {axis} is {n}; observation-level tensors have batch 1 (the graph broadcasts to K itself)"),
            )),
            Want::K => match &routing.fixed_candidates {
                None => routing.fixed_candidates = Some((role, got.name.clone(), *n)),
                Some((other, tensor, m)) if m != n => problems.push(Problem::new(
                    at,
                    format!(
                        "fixes the candidate axis to {n}, but {}:{tensor} fixes it to {m}; no K can run",
                        other.name()
                    ),
                )),
                Some(_) => {}
            },
            Want::Size(size, from) if *n != *size as i64 => problems.push(Problem::new(
                at,
                format!("axis {axis} is {n}, but {from} is {size} ({})", got.describe()),
            )),
            _ => {}
        }
    }
}

fn check_pass_through(at: &str, input: &TensorSig, src: &TensorSig, problems: &mut Vec<Problem>) {
    if input.dtype != src.dtype {
        problems.push(Problem::new(
            at,
            format!(
                "is {}, but the encoder output of that name is {}",
                input.describe(),
                src.describe()
            ),
        ));
        return;
    }
    if let (Some(a), Some(b)) = (&input.shape, &src.shape) {
        let clash = a.len() != b.len()
            || a.iter()
                .zip(b)
                .any(|(x, y)| matches!((x, y), (Dim::Fixed(p), Dim::Fixed(q)) if p != q));
        if clash {
            problems.push(Problem::new(
                at,
                format!(
                    "is {}, but the encoder output of that name is {}",
                    input.describe(),
                    src.describe()
                ),
            ));
        }
    }
}

fn names(sigs: &[TensorSig]) -> String {
    sigs.iter()
        .map(|s| s.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sig(name: &str, dtype: ElemType, dims: &[Dim]) -> TensorSig {
        TensorSig {
            name: name.into(),
            dtype: Some(dtype),
            shape: Some(dims.to_vec()),
        }
    }
    fn k() -> Dim {
        Dim::Symbolic("K".into())
    }
    use Dim::Fixed as F;

    const D: Dims = Dims {
        views: 2,
        height: 8,
        width: 8,
        state_dim: 2,
        tokens: 4,
        lang_dim: 3,
        action_dim: 2,
        horizon: 4,
        motion_views: 1,
    };

    fn graph(inputs: Vec<TensorSig>, outputs: Vec<TensorSig>) -> GraphSignature {
        GraphSignature {
            ir_version: 10,
            default_opset: Some(18),
            producer: String::new(),
            inputs,
            outputs,
            external_locations: vec![],
        }
    }

    fn valid() -> BTreeMap<Role, (String, GraphSignature)> {
        let enc = graph(
            vec![
                sig("images", ElemType::U8, &[F(1), F(2), F(8), F(8), F(3)]),
                sig("lang", ElemType::F32, &[F(1), F(4), F(3)]),
                sig("lang_mask", ElemType::Bool, &[F(1), F(4)]),
            ],
            vec![
                sig("kv", ElemType::F32, &[F(1), F(16), F(32)]),
                sig("pooled", ElemType::F32, &[F(1), F(32)]),
                sig("spare", ElemType::F32, &[F(1)]),
            ],
        );
        let den = graph(
            vec![
                sig("x_action", ElemType::F32, &[k(), F(4), F(2)]),
                sig("x_motion", ElemType::F32, &[k(), F(4), F(1), F(10)]),
                sig("t", ElemType::F32, &[k()]),
                sig("state", ElemType::F32, &[F(1), F(2)]),
                sig("kv", ElemType::F32, &[F(1), F(16), F(32)]),
            ],
            vec![
                sig("v_action", ElemType::F32, &[k(), F(4), F(2)]),
                sig("v_motion", ElemType::F32, &[k(), F(4), F(1), F(10)]),
            ],
        );
        let ver = graph(
            vec![
                sig("motion", ElemType::F32, &[k(), F(4), F(1), F(10)]),
                sig("pooled", ElemType::F32, &[F(1), F(32)]),
            ],
            vec![sig("score", ElemType::F32, &[k()])],
        );
        BTreeMap::from([
            (Role::Encoder, ("encoder.onnx".to_string(), enc)),
            (Role::Denoiser, ("denoiser.onnx".to_string(), den)),
            (Role::Verifier, ("verifier.onnx".to_string(), ver)),
        ])
    }

    fn problems_after(
        edit: impl FnOnce(&mut BTreeMap<Role, (String, GraphSignature)>),
    ) -> Vec<String> {
        let mut g = valid();
        edit(&mut g);
        check(&D, &g).1.iter().map(|p| p.to_string()).collect()
    }

    #[test]
    fn an_action_only_denoiser_takes_and_gives_no_motion() {
        let dims = Dims {
            motion_views: 0,
            ..D
        };
        let action_only = |g: &mut BTreeMap<Role, (String, GraphSignature)>| {
            g.remove(&Role::Verifier);
            let den = &mut g.get_mut(&Role::Denoiser).unwrap().1;
            den.inputs.retain(|i| i.name != "x_motion");
            den.outputs.retain(|o| o.name != "v_motion");
        };
        let mut g = valid();
        action_only(&mut g);
        let (routing, problems) = check(&dims, &g);
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!(
            routing.runtime_inputs[&Role::Denoiser],
            vec!["x_action", "t", "state"]
        );
        // The motion denoiser under a manifest without [motion]: both ends named.
        let found: Vec<String> = check(&dims, &valid())
            .1
            .iter()
            .map(|p| p.to_string())
            .collect();
        for what in ["input x_motion", "output v_motion"] {
            assert!(
                found
                    .iter()
                    .any(|p| p.contains(what) && p.contains("no [motion]")),
                "{what}: {found:?}"
            );
        }
        // And the action-only denoiser under a manifest with [motion].
        let found = problems_after(action_only);
        assert!(
            found
                .iter()
                .any(|p| p.contains("x_motion") && p.contains("missing")),
            "{found:?}"
        );
        assert!(
            found
                .iter()
                .any(|p| p.contains("v_motion") && p.contains("missing")),
            "{found:?}"
        );
    }

    #[test]
    fn valid_graphs_route_pass_through_and_find_unused_outputs() {
        let (routing, problems) = check(&D, &valid());
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!(routing.pass_through[&Role::Denoiser], vec!["kv"]);
        assert_eq!(routing.pass_through[&Role::Verifier], vec!["pooled"]);
        assert_eq!(routing.unused_encoder_outputs, vec!["spare"]);
        assert_eq!(routing.fixed_candidates, None);
    }

    #[test]
    fn an_input_nothing_provides_is_named() {
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs.push(sig(
                "mystery",
                ElemType::F32,
                &[F(1)],
            ))
        });
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(
            p[0].starts_with("denoiser.onnx: input mystery: is provided by nothing"),
            "{p:?}"
        );
    }

    #[test]
    fn wrong_sizes_dtypes_and_ranks_are_named() {
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs[0] =
                sig("x_action", ElemType::F32, &[k(), F(4), F(3)])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("input x_action")
                    && m.contains("axis 2 is 3, but action.dim is 2")),
            "{p:?}"
        );
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs[2] = sig("t", ElemType::F16, &[k()])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("input t") && m.contains("float16") && m.contains("float32")),
            "{p:?}"
        );
        let p = problems_after(|g| {
            g.get_mut(&Role::Verifier).unwrap().1.outputs[0] =
                sig("score", ElemType::F32, &[k(), F(1)])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("output score") && m.contains("rank 2")),
            "{p:?}"
        );
    }

    #[test]
    fn missing_role_outputs_and_inputs_are_named() {
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser)
                .unwrap()
                .1
                .outputs
                .pop()
                .map(|_| ())
                .unwrap()
        });
        assert!(
            p.iter().any(|m| m.contains("output v_motion: is missing")),
            "{p:?}"
        );
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs.remove(2);
        });
        assert!(p.iter().any(|m| m.contains("input t: is missing")), "{p:?}");
    }

    #[test]
    fn observation_batch_must_be_one_and_pass_through_must_match() {
        let p = problems_after(|g| {
            g.get_mut(&Role::Encoder).unwrap().1.outputs[1] =
                sig("pooled", ElemType::F32, &[F(2), F(32)])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("encoder.onnx: output pooled") && m.contains("batch 2")),
            "{p:?}"
        );
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs[4] =
                sig("kv", ElemType::F32, &[F(1), F(16), F(64)])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("denoiser.onnx: input kv") && m.contains("encoder output")),
            "{p:?}"
        );
        let p = problems_after(|g| {
            g.get_mut(&Role::Denoiser).unwrap().1.inputs[3] =
                sig("state", ElemType::F32, &[F(4), F(2)])
        });
        assert!(
            p.iter()
                .any(|m| m.contains("input state") && m.contains("batch 1")),
            "{p:?}"
        );
    }

    #[test]
    fn a_fixed_candidate_axis_is_recorded() {
        let mut g = valid();
        g.get_mut(&Role::Denoiser).unwrap().1.inputs[2] = sig("t", ElemType::F32, &[F(4)]);
        let (routing, problems) = check(&D, &g);
        assert!(problems.is_empty());
        assert_eq!(
            routing.fixed_candidates,
            Some((Role::Denoiser, "t".into(), 4))
        );
    }
}
