//! The MoWAM sampler: encode once, denoise K candidates jointly, verify, decode.
//!
//! ```text
//!  images, lang, state ──► encoder ──► K/V cache, pooled features (ONNX Runtime values, batch 1)
//!                                         │ handed by reference, never copied
//!  noise [K,…] ──► denoiser × N steps ◄───┤   (one call per step for all K candidates)
//!                        │                │
//!                        ▼                ▼
//!                  x_action, x_motion ──► verifier ──► score [K] ──► first argmax ──► decode
//! ```
//!
//! That loop is written once (`sampler`), over a backend that runs the graphs: plain `run`
//! calls (`host`) or IoBinding (`bound`), chosen at load time.

mod bound;
mod error;
mod guidance;
mod host;
mod inputs;
pub mod reuse;
mod sampler;
pub mod schedule;

use std::{
    collections::HashMap,
    time::{Duration, Instant},
};

use ndarray::{Array1, Array2, Array3, Array4, ArrayView, Axis, Dimension};
use ort::value::{DynValue, Tensor};

pub use error::PolicyError;
pub use guidance::Guidance;
pub use inputs::{Noise, Observation};
pub use reuse::EncoderReuse;
pub use schedule::Step;

use crate::{
    bundle::{Bundle, Dims, Language, Role, MOTION_COMPONENTS},
    engine::{Engine, GraphSession, Provider},
};

/// Upper bound on candidates per chunk, to turn a typo into an error instead of an OOM.
pub const MAX_CANDIDATES: usize = 1024;

/// Where one graph input comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Source {
    /// The observation's camera images.
    Images,
    /// The instruction's token embeddings.
    Lang,
    /// Which language tokens are real.
    LangMask,
    /// The normalised robot state.
    State,
    /// The candidates' actions.
    XAction,
    /// The candidates' motion.
    XMotion,
    /// Flow time of the step.
    T,
    /// The verifier's name for the candidates' motion.
    Motion,
    /// An encoder output of this name.
    Encoder(String),
}

impl Source {
    /// The source an input of this name is fed from; unknown names are encoder outputs.
    fn of(name: &str) -> Source {
        match name {
            "images" => Source::Images,
            "lang" => Source::Lang,
            "lang_mask" => Source::LangMask,
            "state" => Source::State,
            "x_action" => Source::XAction,
            "x_motion" => Source::XMotion,
            "t" => Source::T,
            "motion" => Source::Motion,
            other => Source::Encoder(other.to_string()),
        }
    }
}

/// What a graph takes and from where; kept apart from the session so both can be borrowed
/// at once (the plan shared, the session mutably) without cloning per step.
struct Plan {
    /// The graph's file name, for messages.
    label: String,
    /// Each input's name and where its value comes from, in signature order.
    inputs: Vec<(String, Source)>,
}

/// One graph of the bundle: its plan and its session.
struct Stage {
    /// What it takes.
    plan: Plan,
    /// Where it runs.
    session: GraphSession,
}

/// Wall time of each stage of one chunk.
#[derive(Debug, Clone, Default)]
pub struct ChunkTiming {
    /// Encoder `run` (zero when the chunk reused the previous chunk's encoder outputs).
    pub encoder: Duration,
    /// The chunk reused the previous encoder pass ([`EncoderReuse`]) instead of running it.
    pub encoder_reused: bool,
    /// Each denoiser `run`.
    pub steps: Vec<Duration>,
    /// Verifier `run`, if it ran.
    pub verifier: Option<Duration>,
    /// Everything from the call to the returned chunk.
    pub total: Duration,
}

impl ChunkTiming {
    /// Time spent inside ONNX Runtime's `run` calls.
    pub fn in_runtime(&self) -> Duration {
        self.encoder + self.steps.iter().sum::<Duration>() + self.verifier.unwrap_or_default()
    }

    /// Time spent in mowam itself: total minus time inside ONNX Runtime.
    pub fn overhead(&self) -> Duration {
        self.total.saturating_sub(self.in_runtime())
    }
}

/// One decoded action chunk and what led to it.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// float32 `[H, A]`, raw units, the chosen candidate.
    pub action: Array2<f32>,
    /// float32 `[H, Vm, 10]`, pixels, the chosen candidate.
    pub motion: Array3<f32>,
    /// Verifier scores `[K]`; `None` when no verifier ran (K = 1).
    pub scores: Option<Array1<f32>>,
    /// Index of the executed candidate: the verifier's (first maximum of `scores`) unless the
    /// producer's selection picked another (evaluation controls).
    pub chosen: usize,
    /// float32 `[K, H, A]`, raw units, every candidate.
    pub candidates_action: Array3<f32>,
    /// float32 `[K, H, Vm, 10]`, pixels, every candidate's motion (Vm = 0 when there is none:
    /// an action-only bundle, or a server that returns actions only).
    pub candidates_motion: Array4<f32>,
    /// Per-stage wall time.
    pub timing: ChunkTiming,
}

/// One chunk asked of a [`ChunkPolicy`].
#[derive(Debug, Clone, Copy)]
pub struct ChunkRequest<'a> {
    /// The observation.
    pub obs: &'a Observation,
    /// The instruction's embedding.
    pub lang: &'a Language,
    /// K (taken from `noise` when it holds tensors).
    pub candidates: usize,
    /// Where the initial noise comes from.
    pub noise: &'a Noise,
    /// The action prefix to hold to committed actions (inpainting).
    pub guidance: Option<&'a Guidance>,
    /// Control step of the observation.
    pub step: u64,
}

/// What turns observations into chunks for the pipeline: the local sampler ([`Policy`]) or
/// a policy served elsewhere ([`crate::remote::RemotePolicy`]). The producer, the executor
/// and everything after them are the same for both.
pub trait ChunkPolicy {
    /// Checks that `k` candidates can be served, before any work is done.
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError>;
    /// Produces one chunk.
    fn chunk(&mut self, req: &ChunkRequest<'_>) -> Result<Chunk, PolicyError>;
    /// Raw actions `[H, A]` in the model's units (for inpainting guidance).
    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32>;
    /// Motion in pixels `[H, Vm, 10]` in the model's units (for inpainting guidance); `None`
    /// when it cannot be held: an action-only bundle, or not the bundle's motion shape.
    fn motion_to_model(&self, pixels: ndarray::ArrayView3<'_, f32>) -> Option<Array3<f32>>;
}

impl ChunkPolicy for Policy {
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        Policy::check_candidates(self, k)
    }
    fn chunk(&mut self, r: &ChunkRequest<'_>) -> Result<Chunk, PolicyError> {
        self.infer_guided(r.obs, r.lang, r.candidates, r.noise, r.guidance)
    }
    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32> {
        Policy::actions_to_model(self, raw)
    }
    fn motion_to_model(&self, pixels: ndarray::ArrayView3<'_, f32>) -> Option<Array3<f32>> {
        motion_to_model(&self.bundle.manifest, pixels)
    }
}

impl<P: ChunkPolicy + ?Sized> ChunkPolicy for Box<P> {
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        (**self).check_candidates(k)
    }
    fn chunk(&mut self, req: &ChunkRequest<'_>) -> Result<Chunk, PolicyError> {
        (**self).chunk(req)
    }
    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32> {
        (**self).actions_to_model(raw)
    }
    fn motion_to_model(&self, pixels: ndarray::ArrayView3<'_, f32>) -> Option<Array3<f32>> {
        (**self).motion_to_model(pixels)
    }
}

/// A loaded bundle ready to produce chunks.
pub struct Policy {
    /// The bundle the graphs came from.
    bundle: Bundle,
    /// Its tensor sizes.
    dims: Dims,
    /// The Euler schedule: flow time and step size of each denoising step.
    steps: Vec<Step>,
    /// The noise level at each step, for inpainting guidance.
    sigmas: Vec<f64>,
    /// Runs once per chunk.
    encoder: Stage,
    /// Runs once per step.
    denoiser: Stage,
    /// Scores the candidates, if the bundle has one.
    verifier: Option<Stage>,
    /// Encoder outputs some later graph consumes.
    kept_outputs: Vec<String>,
    /// Set when graphs exchange tensors through IoBinding ([`bound`]).
    binding: Option<bound::Bound>,
    /// On TensorRT: the largest K the engines' profiles accept (a larger K would rebuild them).
    engine_k_max: Option<usize>,
    /// Timing only (`profile --unverified`): K > 1 without a verifier samples K candidates
    /// and keeps the first, the cost of sampling with nothing to choose among them.
    unverified: bool,
    /// When a chunk may skip the encoder (`[runtime] encoder_reuse`).
    reuse: EncoderReuse,
    /// The last encoder pass, kept while reuse is on.
    encoding: Option<reuse::Encoding>,
}

/// How [`Policy::load_with`] builds its sessions.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Profile every session into this folder (for the placement check).
    pub profile_dir: Option<std::path::PathBuf>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("bundle", &self.bundle.dir)
            .finish_non_exhaustive()
    }
}

impl Policy {
    /// Builds sessions for every graph of `bundle` on `engine`'s provider.
    pub fn load(bundle: Bundle, engine: &Engine) -> Result<Self, PolicyError> {
        Self::load_with(bundle, engine, &LoadOptions::default())
    }

    /// Like [`Policy::load`], with profiling. On TensorRT, engines come from the keyed cache;
    /// a cache never built is an error unless the engine config allows building.
    pub fn load_with(
        bundle: Bundle,
        engine: &Engine,
        options: &LoadOptions,
    ) -> Result<Self, PolicyError> {
        let plan = engine.engine_plan(&bundle)?;
        if let Some(plan) = &plan {
            if !plan.is_built() && !engine.config().allow_engine_build {
                return Err(crate::engine::EngineError::EnginesNotBuilt(Box::new(
                    crate::engine::NotBuilt {
                        bundle: bundle.dir.display().to_string(),
                        dir: plan.dir.clone(),
                        key: plan.key.clone(),
                        components: format!(
                            "ONNX Runtime {}, TensorRT {}, GPU {}, fp16={} bf16={} int8={}",
                            plan.platform.ort_version,
                            plan.platform.tensorrt_version,
                            plan.platform.gpu,
                            plan.config.fp16,
                            plan.config.bf16,
                            plan.config.int8
                        ),
                        k_max: plan.config.candidates_max,
                        detail: plan
                            .not_built_reason()
                            .unwrap_or_else(|| "not built".into()),
                    },
                ))
                .into());
            }
            plan.create_dirs()?;
        }
        let stage = |role: Role| -> Result<Option<Stage>, PolicyError> {
            let Some(graph) = bundle.graph(role) else {
                return Ok(None);
            };
            let session_options = crate::engine::SessionOptions {
                tensorrt: plan.as_ref().map(|p| p.graph_options(role, &graph.file)),
                profile_prefix: options
                    .profile_dir
                    .as_ref()
                    .map(|d| d.join(graph.file.trim_end_matches(".onnx"))),
            };
            let session = engine.session_for_graph(&graph.path, &session_options)?;
            let inputs = graph
                .signature
                .inputs
                .iter()
                .map(|i| (i.name.clone(), Source::of(&i.name)))
                .collect();
            Ok(Some(Stage {
                plan: Plan {
                    label: graph.file.clone(),
                    inputs,
                },
                session,
            }))
        };
        let encoder = stage(Role::Encoder)?
            .ok_or_else(|| PolicyError::Request("bundle has no encoder".into()))?;
        let denoiser = stage(Role::Denoiser)?
            .ok_or_else(|| PolicyError::Request("bundle has no denoiser".into()))?;
        let verifier = stage(Role::Verifier)?;
        if let Some(plan) = &plan {
            // Every session was committed: TensorRT built (or loaded) its engines, unless a
            // graph fell back. Marked built only when every graph's engine files are there.
            if !plan.is_built() {
                let stages = placements(&encoder, &denoiser, verifier.as_ref());
                // After an allowed fallback there are no engines for some graph: say so.
                if let Err(e) = plan.mark_built_checked(&bundle, &stages) {
                    tracing::warn!("TensorRT engines not marked built: {e}");
                }
            }
        }
        let engine_k_max = plan
            .as_ref()
            .filter(|_| encoder.session.fallback_reason.is_none())
            .map(|p| p.config.candidates_max);
        let stages = placements(&encoder, &denoiser, verifier.as_ref());
        let binding = match binding_provider(engine.config().io_binding, &stages)
            .map_err(PolicyError::Request)?
        {
            Some(on) => Some(bound::Bound::new(engine, on)?),
            None => None,
        };
        let mut kept_outputs: Vec<String> = bundle
            .routing
            .pass_through
            .values()
            .flatten()
            .cloned()
            .collect();
        kept_outputs.sort();
        kept_outputs.dedup();
        let s = &bundle.manifest.sampler;
        Ok(Self {
            dims: bundle.dims,
            steps: schedule::steps(s.steps, s.shift, s.time_scale),
            sigmas: schedule::sigmas(s.steps, s.shift),
            bundle,
            encoder,
            denoiser,
            verifier,
            kept_outputs,
            binding,
            engine_k_max,
            unverified: false,
            reuse: engine.config().encoder_reuse,
            encoding: None,
        })
    }

    /// Lets K > 1 run without a verifier, keeping candidate 0, for timing the cost of
    /// sampling K candidates (`profile --unverified`). Nothing chooses among them, so a run
    /// never does this.
    pub fn time_unverified_candidates(mut self) -> Self {
        self.unverified = true;
        self
    }

    /// Whether this policy exchanges tensors through IoBinding.
    pub fn uses_io_binding(&self) -> bool {
        self.binding.is_some()
    }

    /// The bundle this policy runs.
    pub fn bundle(&self) -> &Bundle {
        &self.bundle
    }

    /// Converts raw actions `[H, A]` to the model's normalised units (inverse of decoding).
    pub fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32> {
        actions_to_model(&self.bundle.manifest, raw)
    }

    /// The provider each graph runs on, with the fallback reason if one happened.
    pub fn providers(&self) -> Vec<(String, Provider, Option<String>)> {
        placements(&self.encoder, &self.denoiser, self.verifier.as_ref())
    }

    /// Ends ONNX Runtime's per-operator profiling (`--ort-profile`) and returns each graph's
    /// profile file; empty when profiling was off.
    pub fn end_profiling(&mut self) -> Result<Vec<(String, std::path::PathBuf)>, PolicyError> {
        let mut out = Vec::new();
        for stage in [
            Some(&mut self.encoder),
            Some(&mut self.denoiser),
            self.verifier.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            if let Some(file) = stage.session.end_profiling() {
                out.push((stage.plan.label.clone(), file?));
            }
        }
        Ok(out)
    }

    /// Checks that `k` candidates can be served, before any work is done.
    pub fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        if k == 0 || k > MAX_CANDIDATES {
            return Err(PolicyError::Request(format!(
                "candidates is {k}; it must be between 1 and {MAX_CANDIDATES}"
            )));
        }
        if k > 1 && self.verifier.is_none() && !self.unverified && !self.dims.has_motion() {
            return Err(PolicyError::Request(format!(
                "{k} candidates requested, but the bundle is action-only (no [motion]), so it has no verifier to choose among them; use --candidates 1, or a bundle with motion and a verifier"
            )));
        }
        if k > 1 && self.verifier.is_none() && !self.unverified {
            return Err(PolicyError::Request(format!(
                "{k} candidates requested, but the bundle has no verifier graph to choose among them; use --candidates 1 or add [graphs] verifier"
            )));
        }
        if let Some(k_max) = self.engine_k_max {
            if k > k_max {
                return Err(PolicyError::Request(format!(
                    "{k} candidates requested, but the TensorRT engines accept at most {k_max} ([runtime.tensorrt] candidates_max); a larger K would rebuild them on the control path. Build for it with `mowam-run engines build --candidates-max {k}` and set candidates_max = {k}"
                )));
            }
        }
        if let Some((role, tensor, n)) = &self.bundle.routing.fixed_candidates {
            if *n != k as i64 {
                return Err(PolicyError::Request(format!(
                    "{k} candidates requested, but the {} graph fixes {tensor}'s candidate axis to {n}; re-export it with a dynamic K",
                    role.name()
                )));
            }
        }
        Ok(())
    }

    /// Produces one chunk for `obs` and `lang` with `k` candidates.
    pub fn infer(
        &mut self,
        obs: &Observation,
        lang: &Language,
        k: usize,
        noise: &Noise,
    ) -> Result<Chunk, PolicyError> {
        self.infer_guided(obs, lang, k, noise, None)
    }

    /// Like [`Policy::infer`], with the action prefix held to committed actions (inpainting).
    pub fn infer_guided(
        &mut self,
        obs: &Observation,
        lang: &Language,
        k: usize,
        noise: &Noise,
        guidance: Option<&Guidance>,
    ) -> Result<Chunk, PolicyError> {
        let started = Instant::now();
        let k = noise.candidates().unwrap_or(k);
        let _chunk_span = crate::stage_span!("chunk", k).entered();
        self.check_candidates(k)?;
        obs.check(&self.dims)?;
        check_language(lang, &self.dims)?;
        if let Some(g) = guidance {
            let want = (self.dims.horizon, self.dims.action_dim);
            if g.actions.dim() != want || g.weights.len() != want.0 {
                return Err(PolicyError::Request(format!(
                    "inpainting guidance is [{}, {}] with {} weights, the bundle's chunk is [{}, {}]",
                    g.actions.nrows(),
                    g.actions.ncols(),
                    g.weights.len(),
                    want.0,
                    want.1
                )));
            }
            if let Some(m) = &g.motion {
                let want = (self.dims.horizon, self.dims.motion_views, MOTION_COMPONENTS);
                if !self.dims.has_motion() || m.dim() != want {
                    return Err(PolicyError::Request(format!(
                        "inpainting motion guidance is {:?}, the bundle's motion is [{}, {}, {}] (H, Vm, 10){}",
                        m.shape(),
                        want.0,
                        want.1,
                        want.2,
                        if self.dims.has_motion() { "" } else { ": an action-only bundle takes no motion guidance" }
                    )));
                }
            }
        }
        let noise = noise.draw(k, &self.dims)?;
        let mut timing = ChunkTiming::default();

        // Observation-level tensors: built once, batch 1, shared by every graph by reference.
        let preprocess = crate::stage_span!("preprocess").entered();
        let m = &self.bundle.manifest;
        let state: Array1<f32> = obs
            .state
            .iter()
            .zip(&m.observation.state_offset)
            .zip(&m.observation.state_scale)
            .map(|((v, o), s)| (v - o) / s)
            .collect();
        let obs_values = ObsValues {
            images: owned_tensor(obs.images.view().insert_axis(Axis(0)))?,
            lang: owned_tensor(lang.lang.view().insert_axis(Axis(0)))?,
            lang_mask: owned_tensor(lang.mask.view().insert_axis(Axis(0)))?,
            state: owned_tensor(state.view().insert_axis(Axis(0)))?,
        };
        drop(preprocess);

        // The previous pass is taken out either way: reused, it comes back after the chunk;
        // otherwise (or on an error) this chunk's pass replaces it.
        // A reused pass's outputs start in the backend, which the sampler then does not encode.
        let reuse = self.reuse;
        let mut reused = self.encoding.take().and_then(|mut e| {
            e.admit(reuse, &obs.images, &lang.lang, &lang.mask)
                .then_some(e)
        });
        timing.encoder_reused = reused.is_some();
        let graphs = Graphs {
            encoder: &mut self.encoder,
            denoiser: &mut self.denoiser,
            verifier: self.verifier.as_mut(),
            kept_outputs: &self.kept_outputs,
            obs: &obs_values,
            cache: reused
                .as_mut()
                .map(|e| std::mem::take(&mut e.cache))
                .unwrap_or_default(),
        };
        let (steps, sigmas) = (&self.steps, &self.sigmas);
        let (sampled, cache) = match &mut self.binding {
            Some(bound) => {
                let mut backend = bound::Binding::new(graphs, bound);
                let r = sampler::sample(&mut backend, steps, sigmas, noise, guidance, &mut timing);
                (r, backend.into_cache())
            }
            None => {
                let mut backend = host::Host(graphs);
                let r = sampler::sample(&mut backend, steps, sigmas, noise, guidance, &mut timing);
                (r, backend.0.cache)
            }
        };
        let (x_action, x_motion, scores) = sampled?;
        if self.reuse != EncoderReuse::Off {
            self.encoding = Some(match reused {
                Some(mut e) => {
                    e.cache = cache;
                    e
                }
                None => reuse::Encoding::new(cache, &obs.images, &lang.lang, &lang.mask),
            });
        }
        Ok(self.decode(x_action, x_motion, scores, timing, started))
    }

    /// Picks the chosen candidate and converts the model's units back to raw units.
    fn decode(
        &self,
        x_action: Array3<f32>,
        x_motion: ndarray::Array4<f32>,
        scores: Option<Array1<f32>>,
        mut timing: ChunkTiming,
        started: Instant,
    ) -> Chunk {
        let decode_span = crate::stage_span!("decode").entered();
        let chosen = scores.as_ref().map_or(0, first_argmax);
        let m = &self.bundle.manifest;
        let a = &m.action;
        let mut candidates_action = x_action;
        for mut row in candidates_action.lanes_mut(Axis(2)) {
            for ((v, s), o) in row.iter_mut().zip(&a.scale).zip(&a.offset) {
                *v = *v * s + o;
            }
        }
        // An action-only bundle has no motion: its candidates' motion is [K, H, 0, 10].
        let mut candidates_motion = x_motion;
        if let Some(mo) = &m.motion {
            for (view, mut per_view) in candidates_motion.axis_iter_mut(Axis(2)).enumerate() {
                let (offset, scale) = mo.affine(view);
                for mut comp in per_view.lanes_mut(Axis(2)) {
                    for ((v, s), o) in comp.iter_mut().zip(scale).zip(offset) {
                        *v = *v * s + o;
                    }
                }
            }
        }
        let motion = candidates_motion.index_axis(Axis(0), chosen).to_owned();
        let action = candidates_action.index_axis(Axis(0), chosen).to_owned();
        drop(decode_span);
        timing.total = started.elapsed();
        Chunk {
            action,
            motion,
            scores,
            chosen,
            candidates_action,
            candidates_motion,
            timing,
        }
    }
}

/// The observation as ONNX Runtime tensors, batch 1, built once per chunk.
struct ObsValues {
    /// uint8 `[1, V, height, width, 3]`.
    images: Tensor<u8>,
    /// float32 `[1, tokens, lang_dim]`.
    lang: Tensor<f32>,
    /// bool `[1, tokens]`.
    lang_mask: Tensor<bool>,
    /// float32 `[1, state_dim]`, normalised.
    state: Tensor<f32>,
}

/// One chunk's graphs and what they share, as a sampler backend borrows them from the policy.
struct Graphs<'p> {
    /// Runs once per chunk.
    encoder: &'p mut Stage,
    /// Runs once per step.
    denoiser: &'p mut Stage,
    /// Scores the final candidates, if the bundle has one.
    verifier: Option<&'p mut Stage>,
    /// Encoder outputs some later graph consumes.
    kept_outputs: &'p [String],
    /// The observation, shared by every graph.
    obs: &'p ObsValues,
    /// The kept encoder outputs, filled by the backend's encoder run.
    cache: HashMap<String, DynValue>,
}

/// The verifier was asked for though the bundle has none (the loop checks first).
fn no_verifier() -> PolicyError {
    PolicyError::Request("bundle has no verifier graph".into())
}

/// Takes the encoder outputs later graphs consume out of `out`, as ONNX Runtime values.
fn keep_outputs(
    graph: &str,
    kept: &[String],
    out: &mut ort::session::SessionOutputs<'_>,
) -> Result<HashMap<String, DynValue>, PolicyError> {
    kept.iter()
        .map(|name| {
            out.remove(name.as_str())
                .map(|v| (name.clone(), v))
                .ok_or_else(|| PolicyError::Output {
                    graph: graph.to_string(),
                    output: name.clone(),
                    got: "nothing".into(),
                    expected: "the output its signature declares".into(),
                })
        })
        .collect()
}

/// A failed `run` (or a result it gave that cannot be read) of `graph`.
fn run_err(graph: &str, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Run {
        graph: graph.to_string(),
        message: e.to_string(),
    }
}

/// An owned, standard-layout copy of `view` as an ONNX Runtime tensor.
fn owned_tensor<T, D>(view: ArrayView<'_, T, D>) -> Result<Tensor<T>, PolicyError>
where
    T: ort::value::PrimitiveTensorElementType + Clone + std::fmt::Debug + 'static,
    D: Dimension,
{
    Tensor::from_array(view.as_standard_layout().into_owned().into_dyn()).map_err(|e| {
        PolicyError::Input {
            what: "observation tensor".into(),
            problem: e.to_string(),
        }
    })
}

/// Refuses a language embedding whose shape is not the bundle's.
fn check_language(lang: &Language, dims: &Dims) -> Result<(), PolicyError> {
    if lang.lang.dim() != (dims.tokens, dims.lang_dim) || lang.mask.len() != dims.tokens {
        return Err(PolicyError::Input {
            what: "language embedding".into(),
            problem: format!(
                "is [{}, {}] with {} mask entries, the bundle needs [{}, {}]",
                lang.lang.nrows(),
                lang.lang.ncols(),
                lang.mask.len(),
                dims.tokens,
                dims.lang_dim
            ),
        });
    }
    Ok(())
}

/// Each graph's file, the provider its session runs on and why it fell back, if it did.
fn placements(
    encoder: &Stage,
    denoiser: &Stage,
    verifier: Option<&Stage>,
) -> Vec<(String, Provider, Option<String>)> {
    [Some(encoder), Some(denoiser), verifier]
        .into_iter()
        .flatten()
        .map(|s| {
            (
                s.plan.label.clone(),
                s.session.provider,
                s.session.fallback_reason.clone(),
            )
        })
        .collect()
}

/// The provider IoBinding binds for, or `None` for plain runs. Binding puts every stage's
/// tensors in one provider's memory, so it is used only when every graph runs on the same
/// provider: after a `--fallback cpu` that moved some graphs to the CPU, `auto` uses plain
/// runs (with a warning) and `on` is an error naming where each graph runs.
fn binding_provider(
    mode: crate::engine::IoBindingMode,
    stages: &[(String, Provider, Option<String>)],
) -> Result<Option<Provider>, String> {
    let Some(&(_, first, _)) = stages.first() else {
        return Ok(None);
    };
    if !mode.enabled_for(first) {
        return Ok(None);
    }
    if stages.iter().all(|&(_, p, _)| p == first) {
        return Ok(Some(first));
    }
    let placed: Vec<String> = stages
        .iter()
        .map(|(g, p, _)| format!("{g} on {p}"))
        .collect();
    match mode {
        crate::engine::IoBindingMode::On => Err(format!(
            "--io-binding on needs every graph on one provider, but {}; use --io-binding auto or off",
            placed.join(", ")
        )),
        _ => {
            tracing::warn!(
                "IoBinding off: the graphs run on different providers ({}), so tensors cannot stay in one device's memory",
                placed.join(", ")
            );
            Ok(None)
        }
    }
}

/// Raw actions `[H, A]` in the model's units: `(raw - offset) / scale` of `manifest`'s
/// `[action]`.
pub fn actions_to_model(
    manifest: &crate::bundle::Manifest,
    raw: ndarray::ArrayView2<'_, f32>,
) -> Array2<f32> {
    let a = &manifest.action;
    let mut out = raw.to_owned();
    for mut row in out.rows_mut() {
        for ((v, s), o) in row.iter_mut().zip(&a.scale).zip(&a.offset) {
            *v = (*v - o) / s;
        }
    }
    out
}

/// Motion in pixels `[H, Vm, 10]` to the model's units under `manifest`'s `[motion]` (the
/// inverse of decoding); `None` for an action-only bundle or another shape.
pub fn motion_to_model(
    manifest: &crate::bundle::Manifest,
    pixels: ndarray::ArrayView3<'_, f32>,
) -> Option<Array3<f32>> {
    let mo = manifest.motion.as_ref()?;
    let (h, vm, c) = pixels.dim();
    if h != manifest.action.horizon || vm != mo.views.len() || c != MOTION_COMPONENTS {
        return None;
    }
    let mut out = pixels.to_owned();
    for (view, mut per_view) in out.axis_iter_mut(Axis(1)).enumerate() {
        let (offset, scale) = mo.affine(view);
        for mut comp in per_view.lanes_mut(Axis(1)) {
            for ((v, s), o) in comp.iter_mut().zip(scale).zip(offset) {
                *v = (*v - o) / s;
            }
        }
    }
    Some(out)
}

/// Index of the first maximum; scores were checked finite.
pub fn first_argmax(scores: &Array1<f32>) -> usize {
    let mut best = 0;
    for (i, &s) in scores.iter().enumerate() {
        if s > scores[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{s, Array4};

    #[test]
    fn io_binding_only_when_every_graph_shares_a_provider() {
        use crate::engine::IoBindingMode as M;
        let st = |v: &[(&str, Provider)]| -> Vec<(String, Provider, Option<String>)> {
            v.iter().map(|&(g, p)| (g.to_string(), p, None)).collect()
        };
        let cuda = st(&[
            ("e", Provider::Cuda),
            ("d", Provider::Cuda),
            ("v", Provider::Cuda),
        ]);
        assert_eq!(binding_provider(M::Auto, &cuda), Ok(Some(Provider::Cuda)));
        assert_eq!(binding_provider(M::Off, &cuda), Ok(None));
        let cpu = st(&[("e", Provider::Cpu), ("d", Provider::Cpu)]);
        assert_eq!(binding_provider(M::Auto, &cpu), Ok(None));
        assert_eq!(binding_provider(M::On, &cpu), Ok(Some(Provider::Cpu)));
        // After --fallback cpu moved the denoiser: a CPU session must never get CUDA tensors.
        let mixed = st(&[
            ("e", Provider::Cuda),
            ("d", Provider::Cpu),
            ("v", Provider::Cuda),
        ]);
        assert_eq!(binding_provider(M::Auto, &mixed), Ok(None));
        let e = binding_provider(M::On, &mixed).unwrap_err();
        assert!(e.contains("d on cpu"), "{e}");
        let first_cpu = st(&[("e", Provider::Cpu), ("d", Provider::Cuda)]);
        assert!(binding_provider(M::On, &first_cpu).is_err());
    }

    #[test]
    fn argmax_takes_the_first_of_equal_maxima() {
        assert_eq!(first_argmax(&Array1::from(vec![0.1, 0.7, 0.3, 0.7])), 1);
        assert_eq!(first_argmax(&Array1::from(vec![-1.0])), 0);
        assert_eq!(first_argmax(&Array1::from(vec![2.0, 2.0])), 0);
    }

    /// H = 3, A = 2, Vm = 1; the observation sizes do not matter to noise.
    fn small_dims() -> Dims {
        Dims {
            views: 1,
            height: 1,
            width: 1,
            state_dim: 1,
            tokens: 1,
            lang_dim: 1,
            action_dim: 2,
            horizon: 3,
            motion_views: 1,
        }
    }

    #[test]
    fn seeded_noise_is_reproducible_and_paired_across_k() {
        let dims = small_dims();
        let (a1, m1) = Noise::Seeded(5).draw(2, &dims).unwrap();
        let (a2, m2) = Noise::Seeded(5).draw(2, &dims).unwrap();
        assert_eq!((a1.clone(), m1.clone()), (a2, m2));
        let (a3, _) = Noise::Seeded(6).draw(2, &dims).unwrap();
        assert_ne!(a1, a3);
        // Candidate k is the same at every K: K = 1 is candidate 0 of K = 2 and K = 8.
        let (a_one, m_one) = Noise::Seeded(5).draw(1, &dims).unwrap();
        let (a8, m8) = Noise::Seeded(5).draw(8, &dims).unwrap();
        for (a, m) in [(&a1, &m1), (&a8, &m8)] {
            assert_eq!(a.slice(s![..1, .., ..]), a_one);
            assert_eq!(m.slice(s![..1, .., .., ..]), m_one);
        }
        assert_eq!(a8.slice(s![..2, .., ..]), a1);
        assert_eq!(m8.slice(s![..2, .., .., ..]), m1);
        // Candidates differ from one another, and motion is not the action stream again.
        assert_ne!(a8.slice(s![0, .., ..]), a8.slice(s![1, .., ..]));
        assert_ne!(m1[[0, 0, 0, 0]], a1[[0, 0, 0]]);
        // Within a candidate the actions come first: a bundle with another motion size
        // draws the same actions.
        let mut wide = dims;
        wide.motion_views = 3;
        let (a_wide, _) = Noise::Seeded(5).draw(2, &wide).unwrap();
        assert_eq!(a_wide, a1);
        assert_eq!(m1.shape(), &[2, 3, 1, 10]);
        let mean: f32 = m1.iter().sum::<f32>() / m1.len() as f32;
        assert!(mean.abs() < 0.5, "standard normal, mean {mean}");
    }

    #[test]
    fn given_noise_of_the_wrong_shape_is_refused() {
        let dims = small_dims();
        let noise = Noise::Given {
            action: Array3::zeros((2, 3, 5)),
            motion: Array4::zeros((2, 3, 1, 10)),
        };
        let e = noise.draw(2, &dims).unwrap_err().to_string();
        assert!(e.contains("noise action") && e.contains("[2, 3, 5]"), "{e}");
        let mut bad = Array4::zeros((2, 3, 1, 10));
        bad[[1, 2, 0, 9]] = f32::NAN;
        let noise = Noise::Given {
            action: Array3::zeros((2, 3, 2)),
            motion: bad,
        };
        assert!(noise
            .draw(2, &dims)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
    }
}
