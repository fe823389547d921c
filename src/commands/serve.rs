//! `mowam-run serve`: a bundle behind openpi's websocket protocol (docs/remote-policy.md).

use std::{
    path::PathBuf,
    sync::{atomic::AtomicBool, Arc},
};

use crate::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    policy::Policy,
    remote::{
        server::{self, ServeOptions},
        RemoteError,
    },
};

/// Largest `--max-message-mb`: a request is a few images; beyond this the cap protects nothing.
const MAX_MESSAGE_MB: f64 = 4096.0;

/// What `serve` was asked for.
#[derive(Debug, Clone)]
pub struct ServeRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// Address to listen on.
    pub listen: String,
    /// API key file.
    pub api_key_file: Option<PathBuf>,
    /// K for requests that do not say.
    pub candidates: usize,
    /// Noise seed base.
    pub seed: u64,
    /// Clients at once.
    pub max_clients: usize,
    /// Message cap (MiB).
    pub max_message_mb: f64,
}

/// Serves until `stop` (Ctrl-C / SIGTERM); `announce` gets the "listening on" line as soon
/// as clients can connect. Returns the closing summary.
pub fn run(
    req: &ServeRequest,
    engine_config: EngineConfig,
    stop: Arc<AtomicBool>,
    mut announce: impl FnMut(&str) -> std::io::Result<()>,
) -> Result<String, crate::Error> {
    // Flags first: a typo must not cost a bundle check or a session build.
    if engine_config.encoder_reuse != crate::policy::EncoderReuse::Off {
        return Err(RemoteError::Config(format!(
            "--encoder-reuse {} cannot be served: one policy answers every client, so a chunk could be denoised against another client's observation; serve with it off",
            engine_config.encoder_reuse
        ))
        .into());
    }
    if req.max_clients == 0 || req.max_clients > 1024 {
        return Err(RemoteError::Config(format!(
            "--max-clients {}: give 1 to 1024",
            req.max_clients
        ))
        .into());
    }
    if !(req.max_message_mb.is_finite()
        && req.max_message_mb >= 0.001
        && req.max_message_mb <= MAX_MESSAGE_MB)
    {
        return Err(RemoteError::Config(format!(
            "--max-message-mb {:?}: give 0.001 to {MAX_MESSAGE_MB} MiB",
            req.max_message_mb
        ))
        .into());
    }
    let api_key = req
        .api_key_file
        .as_deref()
        .map(|p| crate::remote::read_api_key(p, "--api-key-file"))
        .transpose()?;
    let bundle = Bundle::open(&req.model)?;
    let engine = Engine::load(engine_config)?;
    // On a GPU provider: every node where it may run, before anything is served.
    for line in super::placement::gpu_check(&bundle, &engine, req.candidates)?.lines() {
        announce(line).map_err(crate::Error::Output)?;
    }
    let options = ServeOptions {
        listen: req.listen.clone(),
        api_key,
        max_clients: req.max_clients,
        max_message_bytes: (req.max_message_mb * 1024.0 * 1024.0) as usize,
        candidates: req.candidates,
        seed: req.seed,
        provider: engine.config().provider.to_string(),
    };
    let name = bundle.manifest.name.clone();
    let b = bundle.clone();
    let mut announced = Ok(());
    let report = server::serve(
        bundle,
        move || Policy::load(b, &engine),
        options,
        stop,
        |addr| {
            announced = announce(&format!(
                "listening on ws://{addr} (bundle {name}; GET /healthz answers OK; Ctrl-C stops)"
            ));
        },
    )?;
    announced.map_err(crate::Error::Output)?;
    Ok(report.render())
}
