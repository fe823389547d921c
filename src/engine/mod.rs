//! ONNX Runtime: loading the library, choosing the execution provider, building sessions.
//!
//! A requested provider that cannot run is an error ([`EngineError::ProviderUnavailable`])
//! unless the configuration asks for [`Fallback::Cpu`]; then the fallback is logged as a
//! warning and recorded on the session, so reports can show it.

mod error;
mod library;
mod provider;

use std::path::{Path, PathBuf};

use ort::session::{builder::GraphOptimizationLevel, Session};
use serde::Deserialize;

pub use error::EngineError;
pub use library::{
    candidates, locate, project_local_dir, LibrarySource, LoadedLibrary, LIB_NAME, MIN_ORT_MINOR,
};
pub use provider::{Fallback, Provider};

/// How sessions are built. Also the `[runtime]` table of the config file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EngineConfig {
    /// Execution provider for every graph.
    pub provider: Provider,
    /// What to do when `provider` cannot run; `None` makes that an error.
    pub fallback: Option<Fallback>,
    /// Threads inside one operator; `None` is ONNX Runtime's default (one per core).
    pub intra_threads: Option<usize>,
    /// Threads across independent operators; `None` is ONNX Runtime's default.
    pub inter_threads: Option<usize>,
    /// GPU index for CUDA and TensorRT.
    pub device_id: i32,
    /// Explicit ONNX Runtime library (`--ort-lib`).
    pub ort_lib: Option<PathBuf>,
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
            device_id: 0,
            ort_lib: None,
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
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("library", &self.library)
            .field("config", &self.config)
            .finish()
    }
}

impl Engine {
    /// Loads ONNX Runtime (once per process) for `config`.
    pub fn load(config: EngineConfig) -> Result<Self, EngineError> {
        for (name, v) in [
            ("intra_threads", config.intra_threads),
            ("inter_threads", config.inter_threads),
        ] {
            if v == Some(0) {
                return Err(EngineError::Config(format!(
                    "{name} = 0; leave it unset for ONNX Runtime's default or give at least 1"
                )));
            }
        }
        let (env, library) = library::load(config.ort_lib.as_deref())?;
        Ok(Self {
            env,
            library,
            config,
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

    /// Builds a session for the graph at `path` on the configured provider.
    pub fn session_from_file(&self, path: &Path) -> Result<GraphSession, EngineError> {
        let label = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        self.session_with(&label, self.config.provider, self.config.fallback, |b| {
            b.commit_from_file(path)
        })
    }

    /// Builds a session for an in-memory graph on `provider`, never falling back.
    pub fn session_from_memory(
        &self,
        label: &str,
        provider: Provider,
        bytes: &[u8],
    ) -> Result<GraphSession, EngineError> {
        self.session_with(label, provider, None, |b| b.commit_from_memory(bytes))
    }

    fn session_with(
        &self,
        label: &str,
        provider: Provider,
        fallback: Option<Fallback>,
        commit: impl Fn(&mut ort::session::builder::SessionBuilder) -> ort::Result<Session>,
    ) -> Result<GraphSession, EngineError> {
        match self.try_session(label, provider, &commit) {
            Ok(session) => Ok(GraphSession {
                session,
                provider,
                fallback_reason: None,
                profiling: self.config.ort_profile_dir.is_some(),
            }),
            Err(Failure::Provider(reason)) => match fallback {
                Some(Fallback::Cpu) if provider != Provider::Cpu => {
                    tracing::warn!(
                        graph = label,
                        "PROVIDER FALLBACK: {provider} cannot run ({reason}); running {label} on the CPU because --fallback cpu was given"
                    );
                    let session = self
                        .try_session(label, Provider::Cpu, &commit)
                        .map_err(|f| f.into_error(label, Provider::Cpu))?;
                    Ok(GraphSession {
                        session,
                        provider: Provider::Cpu,
                        fallback_reason: Some(reason),
                        profiling: self.config.ort_profile_dir.is_some(),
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
        let other = |e: ort::Error| Failure::Other(e.to_string());
        let mut builder = Session::builder(&self.env)
            .map_err(other)?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| Failure::Other(e.to_string()))?;
        if let Some(n) = self.config.intra_threads {
            builder = builder
                .with_intra_threads(n)
                .map_err(|e| Failure::Other(e.to_string()))?;
        }
        if let Some(n) = self.config.inter_threads {
            builder = builder
                .with_inter_threads(n)
                .map_err(|e| Failure::Other(e.to_string()))?;
        }
        if let Some(dir) = &self.config.ort_profile_dir {
            let stem = label.trim_end_matches(".onnx");
            builder = builder
                .with_profiling(dir.join(format!("ort-{stem}")))
                .map_err(|e| Failure::Other(e.to_string()))?;
        }
        let mut builder = provider::register(builder, provider, self.config.device_id)
            .map_err(Failure::Provider)?;
        commit(&mut builder).map_err(|e| {
            let msg = e.to_string();
            // With CPU fallback disabled, ONNX Runtime reports a provider that cannot take the
            // graph at commit time; anything else is a problem with the graph itself.
            if provider != Provider::Cpu {
                Failure::Provider(format!("{label}: {msg}"))
            } else {
                Failure::Other(msg)
            }
        })
    }
}

enum Failure {
    Provider(String),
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
    /// `Ok` when a one-node graph was built and run on it; otherwise why not.
    pub works: Result<(), String>,
}

impl Engine {
    /// Builds and runs a one-node graph on each provider, with no fallback.
    pub fn probe_providers(&self) -> Vec<ProviderProbe> {
        let model = crate::bundle::identity_model_bytes();
        Provider::ALL
            .iter()
            .map(|&provider| {
                let compiled_in = provider
                    .required_in_library()
                    .iter()
                    .all(|n| self.library.providers.iter().any(|p| p == n));
                let works = self
                    .session_from_memory("probe", provider, &model)
                    .map_err(|e| match e {
                        EngineError::ProviderUnavailable { reason, .. } => reason,
                        other => other.to_string(),
                    })
                    .and_then(|mut s| {
                        let x = ort::value::Tensor::from_array(([3usize], vec![1.0f32, 2.0, 3.0]))
                            .map_err(|e| e.to_string())?;
                        let out = s
                            .session
                            .run(ort::inputs!["x" => x])
                            .map_err(|e| e.to_string())?;
                        let (_, y) = out["y"]
                            .try_extract_tensor::<f32>()
                            .map_err(|e| e.to_string())?;
                        if y == [1.0, 2.0, 3.0] {
                            Ok(())
                        } else {
                            Err(format!("ran but returned {y:?} for an identity graph"))
                        }
                    });
                ProviderProbe {
                    provider,
                    compiled_in,
                    works,
                }
            })
            .collect()
    }
}
