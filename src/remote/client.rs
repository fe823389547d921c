//! The robot side: a [`ChunkPolicy`] whose chunks come from a policy server (a `mowam-run
//! serve`, or any server of openpi's protocol).
//!
//! A lost connection is not an error of the run at once: the request fails as
//! [`RemoteError::Unavailable`], the pipeline asks again with a fresh observation (the arm
//! holds when the chunk runs out), and the client reconnects with backoff. Only when the
//! server stays away for longer than `reconnect_ms` does the run stop ([`RemoteError::Lost`],
//! exit code 6).

use std::{
    io::ErrorKind,
    net::{TcpStream, ToSocketAddrs},
    path::PathBuf,
    sync::{Arc, Mutex},
    time::{Duration, Instant, SystemTime},
};

use ndarray::{Array2, Array3, Axis};
use tungstenite::{protocol::WebSocketConfig, Message, WebSocket};

use super::{
    protocol::{self, Extensions, ServerInfo},
    RemoteError,
};
use crate::{
    bundle::{Bundle, MOTION_COMPONENTS},
    policy::{Chunk, ChunkPolicy, ChunkRequest, ChunkTiming, PolicyError},
    rt::stats,
};

/// Longest reply the client takes (a reply is a few KiB; this only bounds a broken server).
const MAX_REPLY_BYTES: usize = 64 << 20;

/// Default `timeout_ms`: the longest wait for one reply.
pub const DEFAULT_TIMEOUT_MS: u64 = 2_000;
/// Default `reconnect_ms`: how long a lost server may stay away.
pub const DEFAULT_RECONNECT_MS: u64 = 5_000;

/// `remote:ws://HOST:PORT[/PATH][?api_key_file=F&timeout_ms=T&reconnect_ms=R]`, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoteSpec {
    /// `ws://HOST:PORT/PATH`, without the options.
    pub url: String,
    /// `host:port` to connect to.
    pub authority: String,
    /// File whose first line is the API key.
    pub api_key_file: Option<PathBuf>,
    /// Longest wait for one reply (and for connecting).
    pub timeout: Duration,
    /// How long the server may stay away before the run stops.
    pub reconnect: Duration,
}

impl std::str::FromStr for RemoteSpec {
    type Err = RemoteError;

    /// Parses the URL after `remote:`.
    fn from_str(s: &str) -> Result<Self, RemoteError> {
        let cfg = |why: String| RemoteError::Config(format!("--policy remote:{s}: {why}"));
        if s.starts_with("wss://") {
            return Err(cfg(
                "TLS (wss://) is not supported; use ws:// over an SSH tunnel or WireGuard off a lab network (docs/remote-policy.md)".into(),
            ));
        }
        let rest = s
            .strip_prefix("ws://")
            .ok_or_else(|| cfg("give a websocket URL, ws://HOST:PORT".into()))?;
        let (base, query) = rest.split_once('?').unwrap_or((rest, ""));
        let (authority, path) = match base.find('/') {
            Some(i) => (&base[..i], &base[i..]),
            None => (base, "/"),
        };
        let port_ok = authority
            .rsplit_once(':')
            .is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok_and(|p| p > 0));
        if !port_ok {
            return Err(cfg(format!(
                "{authority:?} is not HOST:PORT (e.g. 127.0.0.1:8000)"
            )));
        }
        let mut spec = RemoteSpec {
            url: format!("ws://{authority}{path}"),
            authority: authority.to_string(),
            api_key_file: None,
            timeout: Duration::from_millis(DEFAULT_TIMEOUT_MS),
            reconnect: Duration::from_millis(DEFAULT_RECONNECT_MS),
        };
        for pair in query.split('&').filter(|p| !p.is_empty()) {
            let (k, v) = pair
                .split_once('=')
                .ok_or_else(|| cfg(format!("option {pair:?} has no value (key=value)")))?;
            let ms = |max: u64| {
                v.parse::<u64>()
                    .ok()
                    .filter(|&n| (1..=max).contains(&n))
                    .map(Duration::from_millis)
                    .ok_or_else(|| cfg(format!("{k}={v:?}: give milliseconds from 1 to {max}")))
            };
            match k {
                "api_key_file" => spec.api_key_file = Some(PathBuf::from(v)),
                "timeout_ms" => spec.timeout = ms(60_000)?,
                "reconnect_ms" => spec.reconnect = ms(3_600_000)?,
                other => {
                    return Err(cfg(format!(
                        "unknown option {other:?}; the options are api_key_file, timeout_ms, reconnect_ms"
                    )))
                }
            }
        }
        Ok(spec)
    }
}

/// Reads an API key file: its first line, trimmed; an empty or unreadable file is an error.
pub fn read_api_key(path: &std::path::Path, flag: &str) -> Result<String, RemoteError> {
    use std::io::Read;
    let fail = |why: String| RemoteError::Config(format!("{flag} {}: {why}", path.display()));
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(64 << 10).read_to_end(&mut bytes))
        .map_err(|e| fail(format!("cannot read it: {e}")))?;
    let text = String::from_utf8(bytes).map_err(|_| fail("is not text".into()))?;
    let key = text.lines().next().unwrap_or("").trim().to_string();
    let printable = key.bytes().all(|b| b.is_ascii_graphic());
    if key.is_empty() || !printable {
        return Err(RemoteError::Config(format!(
            "{flag} {}: the first line must hold the key (printable ASCII, no spaces)",
            path.display()
        )));
    }
    Ok(key)
}

/// Round trips of a remote policy, shared with whoever reports them (the run summary).
#[derive(Debug, Default)]
pub struct RemoteMonitor {
    inner: Mutex<RemoteCounts>,
}

/// What a [`RemoteMonitor`] has counted since it was last taken.
#[derive(Debug, Clone, Default)]
pub struct RemoteCounts {
    /// Round trip per chunk (ms): sending the observation to having the reply decoded.
    pub round_trip_ms: Vec<f64>,
    /// The server's `infer_ms` per chunk.
    pub server_infer_ms: Vec<f64>,
    /// The server's `queue_ms` per chunk.
    pub server_queue_ms: Vec<f64>,
    /// Requests that failed on the connection (each followed by a reconnect).
    pub failures: u64,
    /// Connections opened after the first.
    pub reconnects: u64,
    /// Longest time without a connection (ms).
    pub longest_outage_ms: f64,
}

impl RemoteMonitor {
    /// A new monitor.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    fn with(&self, f: impl FnOnce(&mut RemoteCounts)) {
        if let Ok(mut c) = self.inner.lock() {
            f(&mut c);
        }
    }

    /// What was counted, and starts counting afresh (one episode's worth).
    pub fn take(&self) -> RemoteCounts {
        self.inner
            .lock()
            .map(|mut c| std::mem::take(&mut *c))
            .unwrap_or_default()
    }
}

impl RemoteCounts {
    /// The summary line: round trip percentiles, the server's share, failures.
    pub fn render(&self) -> String {
        let pct = stats::percentile_of;
        format!(
            "round trip p50 {:.1} ms  p99 {:.1} ms  (server infer p50 {:.1} ms, queue p50 {:.1} ms; {} round trips)  failures {}  reconnects {}  longest outage {:.0} ms",
            pct(&self.round_trip_ms, 0.5),
            pct(&self.round_trip_ms, 0.99),
            pct(&self.server_infer_ms, 0.5),
            pct(&self.server_queue_ms, 0.5),
            self.round_trip_ms.len(),
            self.failures,
            self.reconnects,
            self.longest_outage_ms
        )
    }
}

/// A policy served elsewhere, for the producer.
pub struct RemotePolicy {
    spec: RemoteSpec,
    key: Option<String>,
    bundle: Bundle,
    prompt: String,
    info: ServerInfo,
    ws: Option<WebSocket<TcpStream>>,
    /// When the connection was lost, while it is.
    lost_since: Option<Instant>,
    /// The last connection failure, for the message when the window runs out.
    last_failure: String,
    /// Wait before the next reconnect attempt.
    backoff: Duration,
    monitor: Arc<RemoteMonitor>,
}

impl std::fmt::Debug for RemotePolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemotePolicy")
            .field("url", &self.spec.url)
            .finish_non_exhaustive()
    }
}

/// First wait between reconnect attempts; doubles up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(50);
const MAX_BACKOFF: Duration = Duration::from_millis(1_000);

impl RemotePolicy {
    /// Connects to the server (retrying for up to `reconnect_ms`), reads its metadata and
    /// checks that it serves the interface of `bundle` with the instruction `prompt`.
    pub fn connect(
        spec: &RemoteSpec,
        bundle: &Bundle,
        prompt: &str,
        monitor: Arc<RemoteMonitor>,
    ) -> Result<Self, PolicyError> {
        let key = spec
            .api_key_file
            .as_deref()
            .map(|p| read_api_key(p, "api_key_file"))
            .transpose()?;
        let started = Instant::now();
        let mut backoff = FIRST_BACKOFF;
        loop {
            match open(spec, key.as_deref(), bundle, prompt) {
                Ok((ws, info)) => {
                    return Ok(Self {
                        spec: spec.clone(),
                        key,
                        bundle: bundle.clone(),
                        prompt: prompt.to_string(),
                        info,
                        ws: Some(ws),
                        lost_since: None,
                        last_failure: String::new(),
                        backoff: FIRST_BACKOFF,
                        monitor,
                    })
                }
                Err(Attempt::Fatal(e)) => return Err(e.into()),
                Err(Attempt::Retry(why)) => {
                    if started.elapsed() >= spec.reconnect {
                        return Err(RemoteError::Unreachable {
                            url: spec.url.clone(),
                            waited_ms: started.elapsed().as_millis() as u64,
                            why,
                        }
                        .into());
                    }
                    nap(backoff)?;
                    backoff = (backoff * 2).min(MAX_BACKOFF);
                }
            }
        }
    }

    /// What the server said about itself.
    pub fn info(&self) -> &ServerInfo {
        &self.info
    }

    /// The server's URL.
    pub fn url(&self) -> &str {
        &self.spec.url
    }

    fn lose(&mut self, why: String) -> PolicyError {
        self.ws = None;
        self.lost_since.get_or_insert_with(Instant::now);
        self.monitor.with(|c| c.failures += 1);
        self.last_failure = why.clone();
        RemoteError::Unavailable {
            url: self.spec.url.clone(),
            why,
        }
        .into()
    }

    /// Reconnects after a loss, waiting the backoff first; `Lost` once the window is over.
    fn reconnect(&mut self) -> Result<(), PolicyError> {
        let since = *self.lost_since.get_or_insert_with(Instant::now);
        let lost = |s: &Self| -> PolicyError {
            RemoteError::Lost {
                url: s.spec.url.clone(),
                away_ms: since.elapsed().as_millis() as u64,
                limit_ms: s.spec.reconnect.as_millis() as u64,
                why: s.last_failure.clone(),
            }
            .into()
        };
        if since.elapsed() >= self.spec.reconnect {
            return Err(lost(self));
        }
        nap(self
            .backoff
            .min(self.spec.reconnect.saturating_sub(since.elapsed())))?;
        self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
        match open(&self.spec, self.key.as_deref(), &self.bundle, &self.prompt) {
            Ok((ws, info)) => {
                if info.mowam.is_some() != self.info.mowam.is_some() {
                    return Err(RemoteError::Mismatch {
                        url: self.spec.url.clone(),
                        why: "after reconnecting, the server is another kind of server (mowam or not) than at start-up".into(),
                    }
                    .into());
                }
                let outage = since.elapsed().as_secs_f64() * 1e3;
                self.monitor.with(|c| {
                    c.reconnects += 1;
                    c.longest_outage_ms = c.longest_outage_ms.max(outage);
                });
                tracing::warn!(
                    "policy server {} is back after {outage:.0} ms",
                    self.spec.url
                );
                self.ws = Some(ws);
                self.lost_since = None;
                self.backoff = FIRST_BACKOFF;
                Ok(())
            }
            Err(Attempt::Fatal(e)) => Err(e.into()),
            Err(Attempt::Retry(why)) => {
                self.last_failure = why.clone();
                if since.elapsed() >= self.spec.reconnect {
                    return Err(lost(self));
                }
                Err(RemoteError::Unavailable {
                    url: self.spec.url.clone(),
                    why,
                }
                .into())
            }
        }
    }

    /// Sends `bytes` and waits for the reply until the timeout.
    fn round_trip(&mut self, bytes: Vec<u8>) -> Result<Vec<u8>, PolicyError> {
        let deadline = Instant::now() + self.spec.timeout;
        let url = self.spec.url.clone();
        let Some(ws) = self.ws.as_mut() else {
            return Err(self.lose("not connected".into()));
        };
        if let Err(e) = ws.send(Message::Binary(bytes.into())) {
            return Err(self.lose(format!("sending the observation failed: {e}")));
        }
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(self.lose(format!(
                    "no reply within timeout_ms {}",
                    self.spec.timeout.as_millis()
                )));
            }
            let Some(ws) = self.ws.as_mut() else {
                return Err(self.lose("not connected".into()));
            };
            let _ = ws.get_ref().set_read_timeout(Some(left));
            match ws.read() {
                Ok(Message::Binary(b)) => return Ok(b.to_vec()),
                Ok(Message::Text(t)) => {
                    // The server's reason, then its close: the connection is done.
                    self.ws = None;
                    self.lost_since.get_or_insert_with(Instant::now);
                    return Err(RemoteError::Server {
                        url,
                        message: t.as_str().trim().to_string(),
                    }
                    .into());
                }
                Ok(Message::Close(frame)) => {
                    let why = frame.map_or_else(
                        || "the server closed the connection".to_string(),
                        |f| {
                            format!(
                                "the server closed the connection: {} {}",
                                u16::from(f.code),
                                f.reason
                            )
                        },
                    );
                    return Err(self.lose(why));
                }
                Ok(_) => {} // ping/pong: tungstenite answers pings itself
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(e) => return Err(self.lose(format!("the connection failed: {e}"))),
            }
        }
    }
}

/// One connection attempt's failure: worth retrying (nothing listening, a reset) or not
/// (refused, another interface).
enum Attempt {
    Retry(String),
    Fatal(RemoteError),
}

/// Sleeps `d` in short naps, ending early with `Interrupted` on Ctrl-C.
fn nap(d: Duration) -> Result<(), PolicyError> {
    let until = Instant::now() + d;
    loop {
        if crate::record::interrupted() {
            return Err(PolicyError::Interrupted);
        }
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(());
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

impl From<PolicyError> for Attempt {
    fn from(e: PolicyError) -> Self {
        match e {
            PolicyError::Remote(r) => Attempt::Fatal(r),
            other => Attempt::Retry(other.to_string()),
        }
    }
}

/// One connection: TCP, the websocket handshake (with the key), the metadata.
fn open(
    spec: &RemoteSpec,
    key: Option<&str>,
    bundle: &Bundle,
    prompt: &str,
) -> Result<(WebSocket<TcpStream>, ServerInfo), Attempt> {
    let addrs: Vec<_> = spec
        .authority
        .to_socket_addrs()
        .map_err(|e| Attempt::Retry(format!("cannot resolve {}: {e}", spec.authority)))?
        .collect();
    let mut last = format!("{} resolves to no address", spec.authority);
    let stream = addrs
        .iter()
        .find_map(|a| match TcpStream::connect_timeout(a, spec.timeout) {
            Ok(s) => Some(s),
            Err(e) => {
                last = format!("cannot connect to {a}: {e}");
                None
            }
        })
        .ok_or(Attempt::Retry(last))?;
    let io = |e: std::io::Error| Attempt::Retry(e.to_string());
    stream.set_nodelay(true).map_err(io)?;
    stream.set_read_timeout(Some(spec.timeout)).map_err(io)?;
    stream.set_write_timeout(Some(spec.timeout)).map_err(io)?;
    let mut request =
        tungstenite::client::IntoClientRequest::into_client_request(spec.url.as_str())
            .map_err(|e| Attempt::Fatal(RemoteError::Config(format!("{}: {e}", spec.url))))?;
    if let Some(k) = key {
        let value = format!("Api-Key {k}").parse().map_err(|_| {
            Attempt::Fatal(RemoteError::Config(
                "the API key is not a valid header value".into(),
            ))
        })?;
        request.headers_mut().insert("Authorization", value);
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_REPLY_BYTES))
        .max_frame_size(Some(MAX_REPLY_BYTES));
    let (mut ws, _) = match tungstenite::client::client_with_config(request, stream, Some(config)) {
        Ok(ok) => ok,
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(resp))) => {
            let status = resp.status().as_u16();
            let body = resp
                .body()
                .as_deref()
                .map(|b| String::from_utf8_lossy(b).into_owned())
                .unwrap_or_default();
            // A busy server may free up; anything else is a refusal to report.
            if status == 503 {
                return Err(Attempt::Retry(format!("HTTP 503: {}", body.trim())));
            }
            return Err(Attempt::Fatal(RemoteError::Refused {
                url: spec.url.clone(),
                status,
                body,
            }));
        }
        Err(e) => return Err(Attempt::Retry(format!("websocket handshake failed: {e}"))),
    };
    let meta = loop {
        match ws.read() {
            Ok(Message::Binary(b)) => break b,
            Ok(Message::Text(t)) => {
                return Err(Attempt::Fatal(RemoteError::Server {
                    url: spec.url.clone(),
                    message: t.as_str().trim().to_string(),
                }))
            }
            Ok(Message::Close(_)) => {
                return Err(Attempt::Retry("closed before sending its metadata".into()))
            }
            Ok(_) => {}
            Err(e) => return Err(Attempt::Retry(format!("no metadata: {e}"))),
        }
    };
    let value = super::wire::unpack(&meta).map_err(|e| {
        Attempt::Fatal(RemoteError::Protocol {
            url: spec.url.clone(),
            why: format!("metadata: {e}"),
        })
    })?;
    let info = protocol::check_metadata(&value, bundle, prompt).map_err(|why| {
        Attempt::Fatal(RemoteError::Mismatch {
            url: spec.url.clone(),
            why,
        })
    })?;
    Ok((ws, info))
}

impl ChunkPolicy for RemotePolicy {
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        let why = match &self.info.mowam {
            None if k != 1 => Some(format!(
                "{k} candidates requested, but the server is not mowam (it returns actions only); use --candidates 1"
            )),
            Some(m) if k > 1 && !m.verifier => Some(format!(
                "{k} candidates requested, but the server's bundle has no verifier to choose among them; use --candidates 1"
            )),
            Some(m) if k > m.candidates_max => Some(format!(
                "{k} candidates requested, but the server takes at most {}",
                m.candidates_max
            )),
            _ => None,
        };
        match why {
            Some(why) => Err(RemoteError::Mismatch {
                url: self.spec.url.clone(),
                why,
            }
            .into()),
            None if k == 0 || k > crate::policy::MAX_CANDIDATES => {
                Err(PolicyError::Request(format!(
                    "candidates is {k}; it must be between 1 and {}",
                    crate::policy::MAX_CANDIDATES
                )))
            }
            None => Ok(()),
        }
    }

    fn chunk(&mut self, r: &ChunkRequest<'_>) -> Result<Chunk, PolicyError> {
        let started = Instant::now();
        let _span = crate::stage_span!("chunk", k = r.candidates).entered();
        r.obs.check(&self.bundle.dims)?;
        if self.ws.is_none() {
            self.reconnect()?;
        }
        let mowam = self.info.mowam.is_some();
        let time_ns = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let bytes = protocol::encode_request(
            r.obs,
            &self.bundle.manifest.observation.views,
            &self.prompt,
            mowam.then_some(Extensions {
                candidates: r.candidates,
                noise: r.noise,
                guidance: r.guidance,
                step: r.step,
                time_ns,
            }),
        );
        let sent = Instant::now();
        let reply = {
            let _rt = crate::stage_span!("remote_round_trip").entered();
            self.round_trip(bytes)?
        };
        let round_trip = sent.elapsed();
        let reply = protocol::decode_reply(&reply, &self.bundle, mowam).map_err(|why| {
            RemoteError::Protocol {
                url: self.spec.url.clone(),
                why,
            }
        })?;
        if mowam && reply.step != Some(r.step) {
            // A reply to another request would put the wrong actions at this step.
            return Err(self.lose(format!(
                "the reply is for step {:?}, the request for step {}",
                reply.step, r.step
            )));
        }
        self.monitor.with(|c| {
            c.round_trip_ms.push(round_trip.as_secs_f64() * 1e3);
            c.server_infer_ms.push(reply.timing.infer_ms);
            c.server_queue_ms.push(reply.timing.queue_ms);
        });
        let d = self.bundle.dims;
        let motion = reply
            .motion
            .unwrap_or_else(|| Array3::zeros((d.horizon, 0, MOTION_COMPONENTS)));
        let candidates_action = reply
            .candidates_action
            .unwrap_or_else(|| reply.action.clone().insert_axis(Axis(0)));
        let candidates_motion = reply.candidates_motion.unwrap_or_else(|| {
            ndarray::Array4::zeros((
                candidates_action.shape()[0],
                d.horizon,
                0,
                MOTION_COMPONENTS,
            ))
        });
        Ok(Chunk {
            action: reply.action,
            motion,
            scores: reply.scores,
            chosen: reply.chosen,
            candidates_action,
            candidates_motion,
            timing: ChunkTiming {
                total: started.elapsed(),
                ..ChunkTiming::default()
            },
        })
    }

    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32> {
        crate::policy::actions_to_model(&self.bundle.manifest, raw)
    }

    fn motion_to_model(&self, pixels: ndarray::ArrayView3<'_, f32>) -> Option<Array3<f32>> {
        // Only a mowam server takes motion guidance (`mowam/guidance_motion`).
        self.info.mowam.as_ref()?;
        crate::policy::motion_to_model(&self.bundle.manifest, pixels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_with_their_options() {
        let s: RemoteSpec = "ws://10.0.0.2:8000?api_key_file=/k&timeout_ms=500&reconnect_ms=9000"
            .parse()
            .unwrap();
        assert_eq!(s.url, "ws://10.0.0.2:8000/");
        assert_eq!(s.authority, "10.0.0.2:8000");
        assert_eq!(s.timeout, Duration::from_millis(500));
        assert_eq!(s.reconnect, Duration::from_millis(9000));
        assert_eq!(s.api_key_file.as_deref(), Some(std::path::Path::new("/k")));
        let p: RemoteSpec = "ws://gpu:9000/policy".parse().unwrap();
        assert_eq!(p.url, "ws://gpu:9000/policy");
        for bad in [
            "wss://a:1",
            "http://a:1",
            "ws://a",
            "ws://:80",
            "ws://a:0",
            "ws://a:1?timeout_ms=0",
            "ws://a:1?timeout=5",
            "ws://a:1?api_key_file",
        ] {
            let e = bad.parse::<RemoteSpec>().unwrap_err();
            assert!(e.to_string().contains(bad), "{bad}: {e}");
        }
    }
}
