//! ONNX Runtime: loading the library, choosing the execution provider, building sessions.
//!
//! A requested provider that cannot run is an error ([`EngineError::ProviderUnavailable`])
//! unless the configuration asks for [`Fallback::Cpu`]; then the fallback is logged as a
//! warning and recorded on the session, so reports can show it.

mod error;
pub mod jetson;
mod library;
pub mod placement;
mod provider;
pub mod tensorrt;

use std::path::{Path, PathBuf};

use ort::session::{builder::GraphOptimizationLevel, Session};
use serde::Deserialize;

pub use error::{EngineError, NotBuilt};
pub use library::{
    candidates, locate, project_local_dir, LibrarySource, LoadedLibrary, ThreadPools, LIB_NAME,
    MIN_ORT_MINOR,
};
pub use provider::{Fallback, IoBindingMode, Provider};
pub use tensorrt::{EnginePlan, TensorrtConfig};

/// Whose threads run a session's operators (`[runtime] thread_pool`, `--thread-pool`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ThreadPoolMode {
    /// One pool for the whole process, its threads started by mowam on the non-control cores.
    #[default]
    Global,
    /// Each session its own pool of `intra_threads`, started by ONNX Runtime (affinity set
    /// to the non-control cores; scheduling class inherited from the thread that loads).
    PerSession,
}

/// How sessions are built. Also the `[runtime]` table of the config file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EngineConfig {
    /// Execution provider for every graph.
    pub provider: Provider,
    /// What to do when `provider` cannot run; `None` makes that an error.
    pub fallback: Option<Fallback>,
    /// Threads inside one operator, in the process's one pool (the inference thread included);
    /// `None`: one per non-control core. Pool threads always stay off the control core.
    pub intra_threads: Option<usize>,
    /// Threads across independent operators; `None` is ONNX Runtime's default.
    pub inter_threads: Option<usize>,
    /// One pool for the process (`global`, the default: real time needs the pool's threads on
    /// known cores and classes) or one per session (`per-session`, ONNX Runtime's own default;
    /// for comparison — each graph then has `intra_threads` threads of its own).
    pub thread_pool: ThreadPoolMode,
    /// Whether idle pool threads spin before they sleep (`None`: on, as ONNX Runtime does,
    /// unless there are more intra-op threads than non-control cores: then off).
    pub spin: Option<bool>,
    /// When a chunk may skip the encoder and reuse the previous chunk's keys/values
    /// (default: never).
    pub encoder_reuse: crate::policy::EncoderReuse,
    /// GPU index for CUDA and TensorRT.
    pub device_id: i32,
    /// Explicit ONNX Runtime library (`--ort-lib`).
    pub ort_lib: Option<PathBuf>,
    /// IoBinding between graphs: `auto` (on for cuda/tensorrt), `on`, `off`.
    pub io_binding: IoBindingMode,
    /// CUDA graph capture: refused at load ([`CUDA_GRAPH_REFUSED`] says why); kept so that a
    /// config or flag asking for it gets that reason instead of "unknown key".
    pub cuda_graph: bool,
    /// Let TensorRT build missing engines while loading (minutes on a Jetson); otherwise a
    /// missing engine cache is an error that says how to prebuild.
    pub allow_engine_build: bool,
    /// `[runtime.tensorrt]`: precision, caches, largest K.
    pub tensorrt: TensorrtConfig,
    /// Folder for ONNX Runtime's per-operator profiles (`--ort-profile`); one file per graph,
    /// written when [`GraphSession::end_profiling`] is called.
    #[serde(skip)]
    pub ort_profile_dir: Option<PathBuf>,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            provider: Provider::Cpu,
            fallback: None,
            intra_threads: None,
            inter_threads: None,
            thread_pool: ThreadPoolMode::Global,
            spin: None,
            encoder_reuse: crate::policy::EncoderReuse::Off,
            device_id: 0,
            ort_lib: None,
            io_binding: IoBindingMode::Auto,
            cuda_graph: false,
            allow_engine_build: false,
            tensorrt: TensorrtConfig::default(),
            ort_profile_dir: None,
        }
    }
}

/// A session with the provider it really runs on.
pub struct GraphSession {
    /// The ONNX Runtime session.
    pub session: Session,
    /// The provider the session was built for.
    pub provider: Provider,
    /// Set when the requested provider could not run and the CPU was used instead.
    pub fallback_reason: Option<String>,
    /// ONNX Runtime profiling is on and not yet ended.
    profiling: bool,
}

impl GraphSession {
    /// Ends ONNX Runtime's profiling of this session and returns the profile file it wrote;
    /// `None` when profiling was not enabled.
    pub fn end_profiling(&mut self) -> Option<Result<PathBuf, EngineError>> {
        self.profiling.then(|| {
            self.profiling = false;
            self.session
                .end_profiling()
                .map(PathBuf::from)
                .map_err(|e| EngineError::Config(format!("ending ONNX Runtime profiling: {e}")))
        })
    }
}

/// The loaded ONNX Runtime plus the configuration sessions are built with.
#[derive(Clone)]
pub struct Engine {
    env: ort::environment::Environment,
    library: LoadedLibrary,
    config: EngineConfig,
    /// The threads sessions run on (the process's pool, or the size of each session's own).
    pools: ThreadPools,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("library", &self.library)
            .field("config", &self.config)
            .finish()
    }
}

/// Why `cuda_graph` is refused: a captured CUDA graph replays fixed device addresses and
/// shapes, but the sampler binds fresh `t`, candidate and output buffers at every step, and K
/// changes within one process (engine builds run K = 1 and the largest K, the placement check
/// K ≥ 2, the latency budget several), so replay would compute with stale buffers.
pub const CUDA_GRAPH_REFUSED: &str = "--cuda-graph / [runtime] cuda_graph is not supported: CUDA graph replay needs fixed device buffers and one K per session, but mowam binds new buffers at every denoising step and changes K within a run, so a replay would silently compute with stale inputs; leave it off";

/// The most threads a pool may be given: ONNX Runtime pins each to cores with an affinity
/// string of bounded length, and far fewer than this already oversubscribe any machine.
pub const MAX_THREADS: usize = 256;

impl Engine {
    /// Loads ONNX Runtime (once per process) for `config`.
    pub fn load(config: EngineConfig) -> Result<Self, EngineError> {
        for (name, v) in [
            ("intra_threads", config.intra_threads),
            ("inter_threads", config.inter_threads),
        ] {
            let flag = name.replace('_', "-");
            if v == Some(0) {
                return Err(EngineError::Config(format!(
                    "--{flag} / [runtime] {name} is 0; give at least 1, or leave it unset for the default"
                )));
            }
            if let Some(n) = v.filter(|&n| n > MAX_THREADS) {
                return Err(EngineError::Config(format!(
                    "--{flag} / [runtime] {name} is {n}; give at most {MAX_THREADS} (one per core is the useful most), or leave it unset for the default"
                )));
            }
        }
        if config.cuda_graph {
            return Err(EngineError::Config(CUDA_GRAPH_REFUSED.into()));
        }
        let pools = ThreadPools::new(
            config.intra_threads,
            config.inter_threads,
            config.spin,
            crate::rt::CorePlan::of_process(),
        );
        let (env, library) = library::load(config.ort_lib.as_deref(), &pools)?;
        Ok(Self {
            env,
            library,
            config,
            pools,
        })
    }

    /// The library in use.
    pub fn library(&self) -> &LoadedLibrary {
        &self.library
    }

    /// The configuration sessions are built with.
    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    /// Thread pool, threads, spinning and encoder reuse in words, for reports.
    pub fn describe_threads(&self) -> String {
        let p = &self.pools;
        format!(
            "{} thread pool, {} intra-op thread(s) on cores {:?}, spinning {}, encoder reuse {}",
            match self.config.thread_pool {
                ThreadPoolMode::Global => "one (global)",
                ThreadPoolMode::PerSession => "per-session",
            },
            p.intra,
            p.plan.others,
            if p.spin == Some(false) { "off" } else { "on" },
            self.config.encoder_reuse
        )
    }

    /// Builds a session for the graph at `path` on the configured provider.
    pub fn session_from_file(&self, path: &Path) -> Result<GraphSession, EngineError> {
        self.session_for_graph(path, &SessionOptions::default())
    }

    /// Like [`Engine::session_from_file`], with TensorRT options and profiling.
    pub fn session_for_graph(
        &self,
        path: &Path,
        options: &SessionOptions,
    ) -> Result<GraphSession, EngineError> {
        let label = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        self.session_with(
            &label,
            self.config.provider,
            self.config.fallback,
            options,
            |b| b.commit_from_file(path),
        )
    }

    /// The TensorRT plan for `bundle` when the configured provider is TensorRT and the library
    /// has it; `None` otherwise (then there are no engines to plan).
    pub fn engine_plan(
        &self,
        bundle: &crate::bundle::Bundle,
    ) -> Result<Option<EnginePlan>, EngineError> {
        if self.config.provider != Provider::Tensorrt || !self.has_provider(Provider::Tensorrt) {
            return Ok(None);
        }
        let platform = tensorrt::Platform::detect(&self.library.version, self.config.device_id);
        EnginePlan::new(bundle, platform, &self.config.tensorrt).map(Some)
    }

    /// Whether every library part `provider` needs is compiled in.
    pub fn has_provider(&self, provider: Provider) -> bool {
        provider
            .required_in_library()
            .iter()
            .all(|n| self.library.providers.iter().any(|p| p == n))
    }

    /// Builds a session for an in-memory graph on `provider`, never falling back.
    pub fn session_from_memory(
        &self,
        label: &str,
        provider: Provider,
        bytes: &[u8],
    ) -> Result<GraphSession, EngineError> {
        self.session_with(label, provider, None, &SessionOptions::default(), |b| {
            b.commit_from_memory(bytes)
        })
    }

    /// Like [`Engine::session_from_memory`], writing an ONNX Runtime profile under `prefix`.
    pub fn profiled_session_from_memory(
        &self,
        label: &str,
        provider: Provider,
        bytes: &[u8],
        prefix: &Path,
    ) -> Result<GraphSession, EngineError> {
        let options = SessionOptions {
            profile_prefix: Some(prefix.to_path_buf()),
            ..SessionOptions::default()
        };
        self.session_with(label, provider, None, &options, |b| {
            b.commit_from_memory(bytes)
        })
    }

    fn session_with(
        &self,
        label: &str,
        provider: Provider,
        fallback: Option<Fallback>,
        options: &SessionOptions,
        commit: impl Fn(&mut ort::session::builder::SessionBuilder) -> ort::Result<Session>,
    ) -> Result<GraphSession, EngineError> {
        match self.try_session(label, provider, options, &commit) {
            Ok(session) => Ok(GraphSession {
                session,
                provider,
                fallback_reason: None,
                profiling: options.profile_prefix.is_some()
                    || self.config.ort_profile_dir.is_some(),
            }),
            Err(Failure::Provider(reason)) => match fallback {
                Some(Fallback::Cpu) if provider != Provider::Cpu => {
                    tracing::warn!(
                        graph = label,
                        "PROVIDER FALLBACK: {provider} cannot run ({reason}); running {label} on the CPU because --fallback cpu was given"
                    );
                    let session = self
                        .try_session(label, Provider::Cpu, options, &commit)
                        .map_err(|f| f.into_error(label, Provider::Cpu))?;
                    Ok(GraphSession {
                        session,
                        provider: Provider::Cpu,
                        fallback_reason: Some(reason),
                        profiling: options.profile_prefix.is_some()
                            || self.config.ort_profile_dir.is_some(),
                    })
                }
                _ => Err(Failure::Provider(reason).into_error(label, provider)),
            },
            Err(other) => Err(other.into_error(label, provider)),
        }
    }

    fn try_session(
        &self,
        label: &str,
        provider: Provider,
        options: &SessionOptions,
        commit: &impl Fn(&mut ort::session::builder::SessionBuilder) -> ort::Result<Session>,
    ) -> Result<Session, Failure> {
        if let Some(missing) = provider
            .required_in_library()
            .iter()
            .find(|name| !self.library.providers.iter().any(|p| p == *name))
        {
            return Err(Failure::Provider(format!(
                "the ONNX Runtime library at {} was built without {missing} (it has: {})",
                self.library.path.display(),
                self.library.providers.join(", ")
            )));
        }
        // Failures before the graph is read are ONNX Runtime's, not the graph's.
        let setup = |e: &dyn std::fmt::Display| Failure::Setup(e.to_string());
        let mut builder = Session::builder(&self.env)
            .map_err(|e| setup(&e))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| setup(&e))?;
        // Thread counts live in the environment's one pool (set at load); sessions use it,
        // unless each is to have its own (then pinned the same way, to the non-control cores).
        if self.config.thread_pool == ThreadPoolMode::PerSession {
            let pools = &self.pools;
            builder = builder
                .with_independent_thread_pool()
                .map_err(|e| setup(&e))?
                .with_intra_threads(pools.intra)
                .map_err(|e| setup(&e))?;
            if pools.intra > 1 {
                builder = builder
                    .with_config_entry(
                        "session.intra_op_thread_affinities",
                        pools.plan.ort_affinity(pools.intra - 1),
                    )
                    .map_err(|e| setup(&e))?;
            }
            if let Some(spin) = pools.spin {
                builder = builder
                    .with_intra_op_spinning(spin)
                    .map_err(|e| setup(&e))?;
            }
        }
        let profile_prefix = options.profile_prefix.clone().or_else(|| {
            self.config
                .ort_profile_dir
                .as_ref()
                .map(|dir| dir.join(format!("ort-{}", label.trim_end_matches(".onnx"))))
        });
        if let Some(prefix) = &profile_prefix {
            builder = builder.with_profiling(prefix).map_err(|e| setup(&e))?;
        }
        let provider_options = provider::ProviderOptions {
            tensorrt: options.tensorrt.as_ref(),
        };
        let mut builder =
            provider::register(builder, provider, self.config.device_id, &provider_options)
                .map_err(Failure::Provider)?;
        commit(&mut builder).map_err(|e| {
            let msg = e.to_string();
            // ONNX Runtime checks the model (protobuf, graph, operators known to it) before
            // any provider sees it: those codes mean the file, on every provider. With CPU
            // fallback disabled, a provider that cannot take a valid graph fails later, with
            // another code; on the CPU whatever remains is the graph's too.
            let graph_fault = matches!(
                e.code(),
                ort::ErrorCode::InvalidGraph
                    | ort::ErrorCode::InvalidProtobuf
                    | ort::ErrorCode::NoModel
                    | ort::ErrorCode::NoSuchFile
            );
            if provider != Provider::Cpu && !graph_fault {
                Failure::Provider(format!("{label}: {msg}"))
            } else {
                Failure::Other(msg)
            }
        })
    }
}

/// Per-graph session settings.
#[derive(Debug, Clone, Default)]
pub struct SessionOptions {
    /// TensorRT options for this graph (ignored on other providers).
    pub tensorrt: Option<tensorrt::GraphOptions>,
    /// Write an ONNX Runtime profile (`<prefix>_<time>.json`), for the placement check.
    pub profile_prefix: Option<PathBuf>,
}

enum Failure {
    Provider(String),
    /// ONNX Runtime could not set up a session builder (no graph involved yet).
    Setup(String),
    /// The graph itself cannot be loaded.
    Other(String),
}

impl Failure {
    fn into_error(self, label: &str, provider: Provider) -> EngineError {
        match self {
            Failure::Provider(reason) => EngineError::ProviderUnavailable {
                provider,
                reason,
                can_fall_back: provider != Provider::Cpu,
            },
            Failure::Setup(message) => EngineError::SessionSetup {
                graph: label.to_string(),
                message,
            },
            Failure::Other(message) => EngineError::Session {
                graph: label.to_string(),
                message,
            },
        }
    }
}

/// Whether one provider really executes a graph on this machine.
#[derive(Debug, Clone)]
pub struct ProviderProbe {
    /// The provider.
    pub provider: Provider,
    /// Compiled into the loaded library.
    pub compiled_in: bool,
    /// `Ok` with where its nodes ran when the arithmetic probe graph was built, run and
    /// profiled on it, gave the exact result and had every node on the provider; otherwise
    /// why not.
    pub works: Result<placement::Placement, String>,
}

/// A fresh folder for ONNX Runtime profiles under the system temp folder.
pub fn profile_dir(tag: &str) -> Result<PathBuf, EngineError> {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "mowam-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).map_err(|e| {
        EngineError::Config(format!(
            "cannot create a folder for ONNX Runtime profiles at {}: {e}",
            dir.display()
        ))
    })?;
    Ok(dir)
}

impl Engine {
    /// Builds, runs and profiles a small arithmetic graph (`(a·b + c) ⊙ s`, see
    /// `crate::bundle::arithmetic_probe_model_bytes`) on each provider, with no fallback;
    /// checks that the result is exactly [`crate::bundle::ARITHMETIC_PROBE_OUTPUT`] (with
    /// [`check_probe_output`]) and, from the profile, that every node ran on that provider.
    pub fn probe_providers(&self) -> Vec<ProviderProbe> {
        let model = crate::bundle::arithmetic_probe_model_bytes();
        Provider::ALL
            .iter()
            .map(|&provider| {
                let compiled_in = self.has_provider(provider);
                let works = profile_dir("probe")
                    .map_err(|e| e.to_string())
                    .and_then(|dir| {
                        let r = self.probe_one(provider, &model, &dir);
                        let _ = std::fs::remove_dir_all(&dir);
                        r
                    });
                ProviderProbe {
                    provider,
                    compiled_in,
                    works,
                }
            })
            .collect()
    }

    fn probe_one(
        &self,
        provider: Provider,
        model: &[u8],
        dir: &Path,
    ) -> Result<placement::Placement, String> {
        let mut s = self
            .profiled_session_from_memory("probe", provider, model, &dir.join("probe"))
            .map_err(|e| match e {
                EngineError::ProviderUnavailable { reason, .. } => reason,
                other => other.to_string(),
            })?;
        let mut inputs = Vec::new();
        for t in &crate::bundle::ARITHMETIC_PROBE_INPUTS {
            let value = ort::value::Tensor::from_array((t.shape, t.values.to_vec()))
                .map_err(|e| e.to_string())?;
            inputs.push((t.name, value));
        }
        {
            let out = s
                .session
                .run(inputs)
                .map_err(|e| format!("running the arithmetic probe failed: {e}"))?;
            let y = crate::bundle::ARITHMETIC_PROBE_OUTPUT.name;
            let (shape, values) = out[y]
                .try_extract_tensor::<f32>()
                .map_err(|e| format!("the arithmetic probe's output {y}: {e}"))?;
            check_probe_output(shape, values)?;
        }
        let file = s.session.end_profiling().map_err(|e| e.to_string())?;
        let placement = placement::Placement::from_profile_file(Path::new(&file))?;
        placement.verify(provider)?;
        Ok(placement)
    }
}

/// Checks the arithmetic probe's output against [`crate::bundle::ARITHMETIC_PROBE_OUTPUT`]:
/// same shape and every value equal, with no tolerance (the probe's numbers are exact in every
/// precision a provider may use, so any difference, NaN included, is a wrong result). The
/// error says what was computed and what was expected.
pub fn check_probe_output(shape: &[i64], values: &[f32]) -> Result<(), String> {
    let want = &crate::bundle::ARITHMETIC_PROBE_OUTPUT;
    let want_shape: Vec<i64> = want.shape.iter().map(|&n| n as i64).collect();
    if shape != want_shape.as_slice() {
        return Err(format!(
            "the arithmetic probe returned shape {shape:?}, expected {want_shape:?}"
        ));
    }
    let exact = values.len() == want.values.len()
        && values
            .iter()
            .zip(want.values)
            .all(|(got, want)| got == want);
    if exact {
        Ok(())
    } else {
        Err(format!(
            "computed (a·b + c)·s = {} but the exact result is {}: this provider's kernels give wrong numbers here (e.g. a build without kernels for this GPU's architecture)",
            probe_values(values),
            probe_values(want.values)
        ))
    }
}

/// `[21, -5, 12, 18]`: the probe's values as `doctor` prints them.
pub fn probe_values(values: &[f32]) -> String {
    let v: Vec<String> = values.iter().map(f32::to_string).collect();
    format!("[{}]", v.join(", "))
}
