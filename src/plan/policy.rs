//! Where a run's chunks come from: the bundle's graphs here, or a policy server.

use std::sync::Arc;

use crate::{
    bundle::Bundle,
    engine::Engine,
    policy::{ChunkPolicy, Policy, PolicyError},
    remote::{RemoteMonitor, RemotePolicy, RemoteSpec},
};

/// `--policy`: `local` (the bundle's graphs under ONNX Runtime, the default) or
/// `remote:ws://HOST:PORT[?…]` (a policy server; the bundle still describes the interface).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum PolicySpec {
    /// The bundle's graphs, here.
    #[default]
    Local,
    /// A policy server.
    Remote(RemoteSpec),
}

impl std::str::FromStr for PolicySpec {
    type Err = crate::remote::RemoteError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "local" => Ok(PolicySpec::Local),
            _ => match s.strip_prefix("remote:") {
                Some(url) => Ok(PolicySpec::Remote(url.parse()?)),
                None => Err(crate::remote::RemoteError::Config(format!(
                    "--policy {s:?}: give `local`, or `remote:ws://HOST:PORT[?api_key_file=F&timeout_ms=T&reconnect_ms=R]`"
                ))),
            },
        }
    }
}

impl PolicySpec {
    /// Refuses, for a remote policy, settings only a local one uses (rather than ignoring them).
    pub fn check_engine(
        &self,
        engine: &crate::engine::EngineConfig,
    ) -> Result<(), crate::remote::RemoteError> {
        if matches!(self, PolicySpec::Remote(_))
            && engine.encoder_reuse != crate::policy::EncoderReuse::Off
        {
            return Err(crate::remote::RemoteError::Config(format!(
                "--encoder-reuse {} needs the local policy: with --policy remote: the server runs the encoder",
                engine.encoder_reuse
            )));
        }
        Ok(())
    }

    /// For the run line: nothing for the local graphs, ` via URL` for a server.
    pub fn describe(&self) -> String {
        match self {
            PolicySpec::Local => String::new(),
            PolicySpec::Remote(r) => format!(" via {}", r.url),
        }
    }
}

/// What opens the run's policy on whichever thread produces chunks: cloned into each
/// episode's inference thread.
#[derive(Clone)]
pub struct PolicySource {
    bundle: Bundle,
    engine: Option<Engine>,
    remote: Option<(RemoteSpec, Arc<RemoteMonitor>)>,
}

impl std::fmt::Debug for PolicySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicySource")
            .field("bundle", &self.bundle.dir)
            .field("remote", &self.remote.as_ref().map(|(r, _)| &r.url))
            .finish_non_exhaustive()
    }
}

impl PolicySource {
    /// The bundle's graphs on `engine`.
    pub fn local(bundle: Bundle, engine: Engine) -> Self {
        Self {
            bundle,
            engine: Some(engine),
            remote: None,
        }
    }

    /// A policy server serving `bundle`'s interface; round trips are counted in `monitor`.
    pub fn remote(bundle: Bundle, spec: RemoteSpec, monitor: Arc<RemoteMonitor>) -> Self {
        Self {
            bundle,
            engine: None,
            remote: Some((spec, monitor)),
        }
    }

    /// The round trips of a remote policy.
    pub fn monitor(&self) -> Option<&Arc<RemoteMonitor>> {
        self.remote.as_ref().map(|(_, m)| m)
    }

    /// Opens the policy for instruction `prompt` (a server is sent the text; here its
    /// embedding comes from the bundle).
    pub fn open(&self, prompt: &str) -> Result<Box<dyn ChunkPolicy>, PolicyError> {
        match (&self.remote, &self.engine) {
            (Some((spec, monitor)), _) => Ok(Box::new(RemotePolicy::connect(
                spec,
                &self.bundle,
                prompt,
                monitor.clone(),
            )?)),
            (None, Some(engine)) => Ok(Box::new(Policy::load(self.bundle.clone(), engine)?)),
            (None, None) => Err(PolicyError::Request(
                "no ONNX Runtime loaded for a local policy".into(),
            )),
        }
    }
}
