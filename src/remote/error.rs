//! Errors of the remote policy, client and server side.

/// Why a remote policy could not be used, or a server could not serve.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum RemoteError {
    /// A setting that cannot work (`--policy remote:…` options, `serve` flags, a key file).
    #[error("{0}")]
    Config(String),
    /// No policy server answered at start-up within the reconnect window.
    #[error("no policy server answered at {url} within {waited_ms} ms: {why}. Start `mowam-run serve` (or the openpi server) there, check the address and any SSH tunnel, or raise ?reconnect_ms=")]
    Unreachable {
        /// The server.
        url: String,
        /// How long the client kept trying.
        waited_ms: u64,
        /// The last attempt's failure.
        why: String,
    },
    /// The server refused the connection at the HTTP handshake.
    #[error("the policy server at {url} refused the connection: HTTP {status}{}", if .body.is_empty() { String::new() } else { format!(": {}", .body.trim()) })]
    Refused {
        /// The server.
        url: String,
        /// HTTP status.
        status: u16,
        /// The server's reason.
        body: String,
    },
    /// The server does not serve what this run needs (another bundle's interface, an
    /// instruction it does not know, a K it cannot give).
    #[error("policy server {url}: {why}")]
    Mismatch {
        /// The server.
        url: String,
        /// What differs.
        why: String,
    },
    /// The server said the request failed (its text frame).
    #[error("the policy server at {url} failed the request: {message}")]
    Server {
        /// The server.
        url: String,
        /// Its reason.
        message: String,
    },
    /// The server's reply breaks the protocol.
    #[error("the policy server at {url} sent a reply that breaks the protocol: {why}; the chunk is discarded")]
    Protocol {
        /// The server.
        url: String,
        /// What is wrong.
        why: String,
    },
    /// The connection failed; the client reconnects (the arm holds meanwhile). Transient:
    /// the pipeline asks again with a fresh observation.
    #[error("the policy server at {url} is unavailable ({why}); reconnecting")]
    Unavailable {
        /// The server.
        url: String,
        /// What happened.
        why: String,
    },
    /// The server stayed away longer than the reconnect window: the run stops.
    #[error("lost the policy server at {url}: no chunk for {away_ms} ms (reconnect_ms {limit_ms}), last failure: {why}; the arm was left holding. Check the server and the network, then restart")]
    Lost {
        /// The server.
        url: String,
        /// How long it was away.
        away_ms: u64,
        /// The window.
        limit_ms: u64,
        /// The last failure.
        why: String,
    },
}

impl RemoteError {
    /// Exit code: 2 for settings and mismatches (and a refused API key), 5 for a request
    /// the server failed or answered wrongly, 6 when the server cannot be reached or was
    /// lost (like a controller that does not answer: the arm was left holding).
    pub fn exit_code(&self) -> i32 {
        match self {
            RemoteError::Config(_) | RemoteError::Mismatch { .. } => 2,
            RemoteError::Refused { status, .. } if (400..500).contains(status) => 2,
            RemoteError::Server { .. } | RemoteError::Protocol { .. } => 5,
            RemoteError::Refused { .. }
            | RemoteError::Unreachable { .. }
            | RemoteError::Unavailable { .. }
            | RemoteError::Lost { .. } => 6,
        }
    }

    /// Whether the pipeline should ask again (the client is reconnecting).
    pub fn is_transient(&self) -> bool {
        matches!(self, RemoteError::Unavailable { .. })
    }
}
