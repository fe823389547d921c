//! `mowam.toml`: the bundle manifest, parsed strictly.
//!
//! Unknown keys are errors rather than ignored: a misspelt `rate_hz` silently falling back to a
//! default would change how the arm moves.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::camera::convert::ResizeMode;

/// The only manifest format this runtime reads.
pub const SUPPORTED_FORMAT: u32 = 1;

/// Number of motion components per view and step (`m_dyn` 6 + `m_str` 4).
pub const MOTION_COMPONENTS: usize = 10;

/// Largest manifest file read: a manifest is a short TOML file (a few KiB).
pub const MAX_MANIFEST_BYTES: u64 = 1 << 20;

// Bounds on the manifest's numbers: what this runtime can serve in reasonable time and
// memory. A number outside them is almost surely a typo, and would otherwise run for ever
// (sampler steps) or allocate without end (sizes). docs/bundle-format.md lists them.
/// Most camera views.
pub const MAX_VIEWS: usize = 16;
/// Largest image side, pixels.
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Most language tokens L.
pub const MAX_TOKENS: usize = 4096;
/// Widest language embedding D.
pub const MAX_LANG_DIM: usize = 65536;
/// Most language values L × D.
pub const MAX_LANG_VALUES: usize = 1 << 24;
/// Longest action chunk H.
pub const MAX_HORIZON: usize = 1024;
/// Most flow-matching steps N (bundles use about 10).
pub const MAX_SAMPLER_STEPS: usize = 1000;
/// Largest schedule shift.
pub const MAX_SHIFT: f64 = 1000.0;
/// Largest sigma-to-timestep factor.
pub const MAX_TIME_SCALE: f64 = 1e6;
/// Slowest control rate, Hz.
pub const MIN_RATE_HZ: f64 = 1e-3;
/// Fastest control rate, Hz.
pub const MAX_RATE_HZ: f64 = 1e5;
/// Most precomputed instructions.
pub const MAX_INSTRUCTIONS: usize = 4096;

/// The parsed manifest, before cross-checks against the files.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Bundle format version; must be [`SUPPORTED_FORMAT`].
    pub format: u32,
    /// Human-readable model name.
    pub name: String,
    /// Camera views, image size and robot state.
    pub observation: ObservationSpec,
    /// Language embedding size and the precomputed instructions.
    pub language: LanguageSpec,
    /// Action chunk size and de-normalisation.
    pub action: ActionSpec,
    /// Predicted motion views and de-normalisation; `None` for an action-only bundle (no
    /// `[motion]`: the denoiser takes no `x_motion`, and there is no verifier).
    #[serde(default)]
    pub motion: Option<MotionSpec>,
    /// Flow-matching schedule.
    pub sampler: SamplerSpec,
    /// Control rate and execution horizon.
    pub control: ControlSpec,
    /// Graph file names by role.
    pub graphs: GraphFiles,
    /// sha256 (hex) of every file the manifest names, keyed by path inside the bundle.
    pub checksums: BTreeMap<String, String>,
}

impl Manifest {
    /// The views with predicted motion, in order; empty for an action-only bundle.
    pub fn motion_views(&self) -> &[String] {
        self.motion.as_ref().map_or(&[], |m| m.views.as_slice())
    }
}

/// `[observation]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// Camera order in the `images` tensor.
    pub views: Vec<String>,
    /// Image height in pixels, per view.
    pub height: usize,
    /// Image width in pixels, per view.
    pub width: usize,
    /// Robot state size.
    pub state_dim: usize,
    /// model state = (raw - offset) / scale.
    pub state_offset: Vec<f32>,
    /// See `state_offset`.
    pub state_scale: Vec<f32>,
    /// How a camera frame of another size is fitted to `height` × `width` (optional key,
    /// default [`ResizeMode::Stretch`]: bundles written before the key existed mean that).
    #[serde(default)]
    pub resize: ResizeMode,
}

// `observation.resize`. The type lives with the code that applies it (camera::convert); the
// manifest's spelling and its error are here.
impl<'de> Deserialize<'de> for ResizeMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(|_| {
            serde::de::Error::custom(format!(
                "observation.resize is {s:?}; it must be one of \"stretch\" (the default), \"crop\" or \"pad\""
            ))
        })
    }
}

/// `[language]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageSpec {
    /// L: tokens per instruction.
    pub tokens: usize,
    /// D: embedding width.
    pub dim: usize,
    /// Precomputed instructions.
    #[serde(default)]
    pub instructions: Vec<InstructionEntry>,
}

/// One `[[language.instructions]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstructionEntry {
    /// The instruction text, matched exactly by `--instruction`.
    pub text: String,
    /// `.npy` or `.npz` file inside the bundle.
    pub file: String,
}

/// `[action]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// A: action dimensions.
    pub dim: usize,
    /// H: actions per chunk.
    pub horizon: usize,
    /// raw action = model * scale + offset.
    pub offset: Vec<f32>,
    /// See `offset`.
    pub scale: Vec<f32>,
}

/// `[motion]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSpec {
    /// Vm views with predicted motion; a subset of the observation views.
    pub views: Vec<String>,
    /// pixels = model * scale + offset, per component: 10 numbers shared by every view, or
    /// 10 per view (Vm × 10, view by view), for views whose motion differs in scale.
    pub offset: Vec<f32>,
    /// See `offset`.
    pub scale: Vec<f32>,
}

impl MotionSpec {
    /// The 10 offsets and 10 scales of motion view `view` (shared or per view). The lengths
    /// were checked when the manifest was validated.
    pub fn affine(&self, view: usize) -> (&[f32], &[f32]) {
        (
            per_view_slice(&self.offset, view),
            per_view_slice(&self.scale, view),
        )
    }
}

/// View `view`'s 10 numbers of a shared (10) or per-view (Vm × 10) list.
fn per_view_slice(values: &[f32], view: usize) -> &[f32] {
    if values.len() == MOTION_COMPONENTS {
        return values;
    }
    let at = view * MOTION_COMPONENTS;
    values.get(at..at + MOTION_COMPONENTS).unwrap_or(&[])
}

/// `[sampler]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerSpec {
    /// N: flow-matching steps.
    pub steps: usize,
    /// Schedule shift; 1.0 is the plain linear schedule.
    pub shift: f64,
    /// Factor from sigma to the timestep fed to the denoiser.
    pub time_scale: f64,
}

/// `[control]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    /// Actions per second.
    pub rate_hz: f64,
    /// Actions executed per chunk before the next takes over.
    pub execute: usize,
}

/// `[graphs]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphFiles {
    /// Observation pass.
    pub encoder: String,
    /// One flow step.
    pub denoiser: String,
    /// Optional candidate scorer.
    pub verifier: Option<String>,
}

/// A semantic problem in a manifest that parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldProblem {
    /// Dotted key, e.g. `action.scale`.
    pub key: String,
    /// What is wrong and what would be right.
    pub problem: String,
}

impl Manifest {
    /// Checks every constraint that needs only the manifest itself.
    pub fn check_fields(&self) -> Vec<FieldProblem> {
        let mut out = Vec::new();
        let mut bad = |key: &str, problem: String| {
            out.push(FieldProblem {
                key: key.to_string(),
                problem,
            })
        };
        if self.format != SUPPORTED_FORMAT {
            bad(
                "format",
                format!(
                    "is {}, but this runtime reads format {SUPPORTED_FORMAT} only; re-export the bundle or upgrade mowam",
                    self.format
                ),
            );
        }
        let obs = &self.observation;
        if obs.views.is_empty() {
            bad(
                "observation.views",
                "is empty; list at least one camera".into(),
            );
        }
        if let Some(dup) = first_duplicate(&obs.views) {
            bad("observation.views", format!("names view {dup:?} twice"));
        }
        if obs.views.len() > MAX_VIEWS {
            bad(
                "observation.views",
                format!(
                    "lists {} views; this runtime takes at most {MAX_VIEWS}",
                    obs.views.len()
                ),
            );
        }
        for (key, v) in [
            ("observation.height", obs.height),
            ("observation.width", obs.width),
        ] {
            if v == 0 || v > MAX_IMAGE_SIDE {
                bad(
                    key,
                    format!("is {v}; it must be between 1 and {MAX_IMAGE_SIDE} pixels"),
                );
            }
        }
        check_affine(
            &mut bad,
            "observation.state_offset",
            &obs.state_offset,
            "observation.state_scale",
            &obs.state_scale,
            obs.state_dim,
            "observation.state_dim",
        );
        let lang = &self.language;
        if lang.tokens == 0 || lang.dim == 0 {
            bad("language", "tokens and dim must both be at least 1".into());
        }
        if lang.tokens > MAX_TOKENS
            || lang.dim > MAX_LANG_DIM
            || lang.tokens.saturating_mul(lang.dim) > MAX_LANG_VALUES
        {
            bad(
                "language",
                format!(
                    "tokens = {}, dim = {}: this runtime takes at most {MAX_TOKENS} tokens, a dim of at most {MAX_LANG_DIM} and at most {MAX_LANG_VALUES} values in all",
                    lang.tokens, lang.dim
                ),
            );
        }
        if lang.instructions.len() > MAX_INSTRUCTIONS {
            bad(
                "language.instructions",
                format!(
                    "lists {} instructions; at most {MAX_INSTRUCTIONS}",
                    lang.instructions.len()
                ),
            );
        }
        let texts: Vec<String> = lang.instructions.iter().map(|i| i.text.clone()).collect();
        if let Some(dup) = first_duplicate(&texts) {
            bad(
                "language.instructions",
                format!("lists the text {dup:?} twice"),
            );
        }
        let act = &self.action;
        if act.dim == 0 || act.horizon == 0 {
            bad("action", "dim and horizon must both be at least 1".into());
        }
        if act.horizon > MAX_HORIZON {
            bad(
                "action.horizon",
                format!(
                    "is {}; this runtime plays chunks of at most {MAX_HORIZON} actions",
                    act.horizon
                ),
            );
        }
        // Commands and arm states are fixed-size (the control thread never allocates).
        if act.dim > crate::robot::MAX_ACTION_DIM {
            bad(
                "action.dim",
                format!(
                    "is {}; this runtime carries at most {} action values per step",
                    act.dim,
                    crate::robot::MAX_ACTION_DIM
                ),
            );
        }
        if obs.state_dim > crate::robot::MAX_STATE_DIM {
            bad(
                "observation.state_dim",
                format!(
                    "is {}; this runtime carries at most {} state values",
                    obs.state_dim,
                    crate::robot::MAX_STATE_DIM
                ),
            );
        }
        check_affine(
            &mut bad,
            "action.offset",
            &act.offset,
            "action.scale",
            &act.scale,
            act.dim,
            "action.dim",
        );
        match &self.motion {
            Some(mot) => {
                if mot.views.is_empty() {
                    bad(
                        "motion.views",
                        "is empty; list at least one view with predicted motion, or leave [motion] out for an action-only bundle".into(),
                    );
                }
                for v in &mot.views {
                    if !obs.views.contains(v) {
                        bad(
                            "motion.views",
                            format!(
                                "names {v:?}, which is not in observation.views {:?}",
                                obs.views
                            ),
                        );
                    }
                }
                if let Some(dup) = first_duplicate(&mot.views) {
                    bad("motion.views", format!("names view {dup:?} twice"));
                }
                // 10 numbers shared by every view, or 10 per view (both keys the same form).
                let per_view = mot.views.len() * MOTION_COMPONENTS;
                let (expected, layout) =
                    if mot.offset.len() == per_view && per_view != MOTION_COMPONENTS {
                        (
                            per_view,
                            format!(
                                "motion.offset's per-view layout (10 per view, {} views)",
                                mot.views.len()
                            ),
                        )
                    } else {
                        (
                            MOTION_COMPONENTS,
                            format!(
                                "the motion layout (10 components shared by every view, or 10 per view: {per_view} for {} views)",
                                mot.views.len()
                            ),
                        )
                    };
                check_affine(
                    &mut bad,
                    "motion.offset",
                    &mot.offset,
                    "motion.scale",
                    &mot.scale,
                    expected,
                    &layout,
                );
            }
            // The verifier scores motion: without motion there is nothing for it to see.
            None if self.graphs.verifier.is_some() => bad(
                "graphs.verifier",
                "is set, but the bundle has no [motion]; a verifier scores predicted motion, so an action-only bundle has none (remove graphs.verifier, or add [motion] and export the motion branch)".into(),
            ),
            None => {}
        }
        let s = &self.sampler;
        if s.steps == 0 || s.steps > MAX_SAMPLER_STEPS {
            bad(
                "sampler.steps",
                format!(
                    "is {}; it must be between 1 and {MAX_SAMPLER_STEPS} (every chunk runs the denoiser this many times)",
                    s.steps
                ),
            );
        }
        if !(s.shift.is_finite() && s.shift > 0.0 && s.shift <= MAX_SHIFT) {
            bad(
                "sampler.shift",
                format!(
                    "is {}, must be a positive number of at most {MAX_SHIFT}",
                    s.shift
                ),
            );
        }
        if !(s.time_scale.is_finite() && s.time_scale > 0.0 && s.time_scale <= MAX_TIME_SCALE) {
            bad(
                "sampler.time_scale",
                format!(
                    "is {}, must be a positive number of at most {MAX_TIME_SCALE}",
                    s.time_scale
                ),
            );
        }
        let c = &self.control;
        if !(c.rate_hz.is_finite() && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&c.rate_hz)) {
            bad(
                "control.rate_hz",
                format!(
                    "is {}, must be between {MIN_RATE_HZ} and {MAX_RATE_HZ} Hz",
                    c.rate_hz
                ),
            );
        }
        if c.execute == 0 || c.execute > act.horizon {
            bad(
                "control.execute",
                format!(
                    "is {}, must be between 1 and action.horizon ({})",
                    c.execute, act.horizon
                ),
            );
        }
        out
    }

    /// Every file the manifest names, with the key that names it.
    pub fn named_files(&self) -> Vec<(String, String)> {
        let mut files = vec![
            ("graphs.encoder".to_string(), self.graphs.encoder.clone()),
            ("graphs.denoiser".to_string(), self.graphs.denoiser.clone()),
        ];
        if let Some(v) = &self.graphs.verifier {
            files.push(("graphs.verifier".to_string(), v.clone()));
        }
        for (i, ins) in self.language.instructions.iter().enumerate() {
            files.push((format!("language.instructions[{i}].file"), ins.file.clone()));
        }
        files
    }
}

fn check_affine(
    bad: &mut impl FnMut(&str, String),
    offset_key: &str,
    offset: &[f32],
    scale_key: &str,
    scale: &[f32],
    expected: usize,
    expected_from: &str,
) {
    for (key, values) in [(offset_key, offset), (scale_key, scale)] {
        if values.len() != expected {
            bad(
                key,
                format!(
                    "has {} numbers, but {expected_from} needs {expected}",
                    values.len()
                ),
            );
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            bad(
                key,
                format!("entry {i} is {}, not a finite number", values[i]),
            );
        }
    }
    if let Some(i) = scale.iter().position(|v| *v == 0.0) {
        bad(
            scale_key,
            format!("entry {i} is 0; a scale must be non-zero"),
        );
    }
}

fn first_duplicate(items: &[String]) -> Option<&String> {
    items
        .iter()
        .enumerate()
        .find(|(i, v)| items[..*i].contains(v))
        .map(|(_, v)| v)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A valid manifest in the contract's shape, for tests to mutate.
    pub(crate) const VALID: &str = r#"
format = 1
name = "t"
[observation]
views = ["agentview", "wrist"]
height = 8
width = 8
state_dim = 2
state_offset = [0.0, 0.0]
state_scale = [1.0, 2.0]
[language]
tokens = 4
dim = 3
[[language.instructions]]
text = "go"
file = "instructions/go.npy"
[action]
dim = 2
horizon = 4
offset = [0.0, 0.0]
scale = [1.0, 1.0]
[motion]
views = ["agentview"]
offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
scale = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
[sampler]
steps = 10
shift = 5.0
time_scale = 1000.0
[control]
rate_hz = 20.0
execute = 2
[graphs]
encoder = "encoder.onnx"
denoiser = "denoiser.onnx"
[checksums]
"#;

    fn problems(edit: impl Fn(&str) -> String) -> Vec<FieldProblem> {
        let m: Manifest = toml::from_str(&edit(VALID)).expect("still parses");
        m.check_fields()
    }

    #[test]
    fn the_valid_manifest_has_no_problems() {
        assert_eq!(problems(|s| s.to_string()), vec![]);
    }

    #[test]
    fn each_field_problem_names_its_key() {
        let cases: &[(&str, &str, &str)] = &[
            ("format = 1", "format = 2", "format"),
            (
                "state_scale = [1.0, 2.0]",
                "state_scale = [1.0]",
                "observation.state_scale",
            ),
            ("scale = [1.0, 1.0]", "scale = [1.0, 0.0]", "action.scale"),
            (
                "views = [\"agentview\"]",
                "views = [\"top\"]",
                "motion.views",
            ),
            (
                "offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]",
                "offset = [0, 0]",
                "motion.offset",
            ),
            ("steps = 10", "steps = 0", "sampler.steps"),
            ("steps = 10", "steps = 100000", "sampler.steps"),
            ("height = 8", "height = 100000", "observation.height"),
            ("horizon = 4", "horizon = 5000", "action.horizon"),
            ("tokens = 4", "tokens = 100000", "language"),
            (
                "time_scale = 1000.0",
                "time_scale = 1e300",
                "sampler.time_scale",
            ),
            ("rate_hz = 20.0", "rate_hz = 1e-300", "control.rate_hz"),
            ("rate_hz = 20.0", "rate_hz = 1e9", "control.rate_hz"),
            ("shift = 5.0", "shift = -1.0", "sampler.shift"),
            ("rate_hz = 20.0", "rate_hz = 0.0", "control.rate_hz"),
            ("execute = 2", "execute = 5", "control.execute"),
            (
                "views = [\"agentview\", \"wrist\"]",
                "views = [\"wrist\", \"wrist\"]",
                "observation.views",
            ),
        ];
        for (from, to, key) in cases {
            let p = problems(|s| s.replacen(from, to, 1));
            assert!(
                p.iter().any(|p| p.key == *key),
                "{from} -> {to}: expected a problem at {key}, got {p:?}"
            );
        }
    }

    #[test]
    fn motion_scales_are_shared_or_per_view() {
        let two = VALID.replacen(
            "views = [\"agentview\"]",
            "views = [\"agentview\", \"wrist\"]",
            1,
        );
        // Shared: 10 numbers for both views.
        assert_eq!(problems(|_| two.clone()), vec![]);
        // Per view: 20 numbers in both keys; view 1 reads the second ten.
        let per_view = two
            .replacen(
                "offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]",
                "offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]",
                1,
            )
            .replacen(
                "scale = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]",
                "scale = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 2, 3]",
                1,
            );
        assert_eq!(problems(|_| per_view.clone()), vec![]);
        let m: Manifest = toml::from_str(&per_view).unwrap();
        let mo = m.motion.as_ref().unwrap();
        assert_eq!(mo.affine(0), (&[0.0f32; 10][..], &[1.0f32; 10][..]));
        assert_eq!(mo.affine(1).0, &[1.0f32; 10][..]);
        assert_eq!(mo.affine(1).1[9], 3.0);
        // Mixed forms, or a count that is neither: named.
        let mixed = per_view.replacen(
            "scale = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 2, 3]",
            "scale = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]",
            1,
        );
        let p = problems(|_| mixed.clone());
        assert!(
            p.iter()
                .any(|p| p.key == "motion.scale" && p.problem.contains("per-view")),
            "{p:?}"
        );
        let odd = two.replacen(
            "offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]",
            "offset = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]",
            1,
        );
        let p = problems(|_| odd.clone());
        assert!(
            p.iter()
                .any(|p| p.key == "motion.offset" && p.problem.contains("20 for 2 views")),
            "{p:?}"
        );
    }

    #[test]
    fn motion_is_optional_and_then_there_is_no_verifier() {
        let start = VALID.find("[motion]").unwrap();
        let end = VALID.find("[sampler]").unwrap();
        let action_only = format!("{}{}", &VALID[..start], &VALID[end..]);
        let m: Manifest = toml::from_str(&action_only).unwrap();
        assert!(m.motion.is_none() && m.motion_views().is_empty());
        assert_eq!(m.check_fields(), vec![]);
        let with_verifier = action_only.replacen(
            "denoiser = \"denoiser.onnx\"",
            "denoiser = \"denoiser.onnx\"\nverifier = \"verifier.onnx\"",
            1,
        );
        let m: Manifest = toml::from_str(&with_verifier).unwrap();
        let p = m.check_fields();
        assert!(
            p.iter()
                .any(|p| p.key == "graphs.verifier" && p.problem.contains("no [motion]")),
            "{p:?}"
        );
        // An empty [motion] is not how to say "none".
        let empty = VALID.replacen("views = [\"agentview\"]", "views = []", 1);
        let p = problems(|_| empty.clone());
        assert!(
            p.iter()
                .any(|p| p.key == "motion.views" && p.problem.contains("leave [motion] out")),
            "{p:?}"
        );
    }

    #[test]
    fn unknown_keys_and_wrong_types_fail_to_parse_with_the_key_named() {
        let typo = VALID.replace("rate_hz = 20.0", "rate_Hz = 20.0");
        let e = toml::from_str::<Manifest>(&typo).unwrap_err().to_string();
        assert!(e.contains("rate_Hz"), "{e}");
        let wrong = VALID.replace("height = 8", "height = \"eight\"");
        let e = toml::from_str::<Manifest>(&wrong).unwrap_err().to_string();
        assert!(e.contains("height"), "{e}");
    }

    #[test]
    fn resize_defaults_to_stretch_and_takes_each_mode() {
        let m: Manifest = toml::from_str(VALID).unwrap();
        assert_eq!(m.observation.resize, ResizeMode::Stretch);
        for mode in ResizeMode::ALL {
            let text = VALID.replacen(
                "state_dim = 2",
                &format!("state_dim = 2\nresize = \"{mode}\""),
                1,
            );
            let m: Manifest = toml::from_str(&text).unwrap();
            assert_eq!(m.observation.resize, mode);
            assert_eq!(m.check_fields(), vec![]);
            assert_eq!(mode.as_str().parse::<ResizeMode>(), Ok(mode));
        }
    }

    #[test]
    fn an_unknown_resize_names_the_key_and_the_choices() {
        for bad in ["\"fit\"", "\"Stretch\"", "\"\"", "3"] {
            let text = VALID.replacen(
                "state_dim = 2",
                &format!("state_dim = 2\nresize = {bad}"),
                1,
            );
            let e = toml::from_str::<Manifest>(&text).unwrap_err().to_string();
            assert!(e.contains("resize"), "{bad}: {e}");
            if bad.starts_with('"') {
                for choice in ["observation.resize", "\"stretch\"", "\"crop\"", "\"pad\""] {
                    assert!(e.contains(choice), "{bad}: {e}");
                }
            }
        }
        // In another table it is an unknown key there, as before.
        let text = VALID.replacen("tokens = 4", "tokens = 4\nresize = \"pad\"", 1);
        let e = toml::from_str::<Manifest>(&text).unwrap_err().to_string();
        assert!(e.contains("unknown field `resize`"), "{e}");
    }
}
