//! The server side: a bundle served over openpi's websocket protocol (`mowam-run serve`).
//!
//! ```text
//!  listener ──► one thread per client: HTTP head (healthz, key), websocket, decode + check
//!                 │ job (bounded by --max-clients: one outstanding request per client)
//!                 ▼
//!            inference thread: owns the sessions, runs chunks in arrival order
//!                 │ chunk + timing
//!                 ▼
//!            the client's thread encodes and writes the reply (a slow client blocks only itself)
//! ```

use std::{
    io::{ErrorKind, Read, Write},
    net::{SocketAddr, TcpListener, TcpStream},
    sync::{
        atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering},
        Arc, Mutex,
    },
    time::{Duration, Instant},
};

use crossbeam_channel::{bounded, Receiver, Sender};
use tungstenite::{
    protocol::{frame::coding::CloseCode, CloseFrame, Role, WebSocketConfig},
    Message, WebSocket,
};

use super::{
    protocol::{self, Request, ServerTiming},
    RemoteError,
};
use crate::{
    bundle::Bundle,
    policy::{Chunk, Noise, Observation, Policy, PolicyError},
    rt::stats,
};

/// Longest HTTP request head a client may send before the upgrade.
const MAX_HEAD_BYTES: usize = 16 << 10;
/// How long a client may take to send its HTTP request head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a reply may take to write before the client counts as gone (a slow reader).
const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// Connections beyond `--max-clients` that may be opening (sending their HTTP head, or
/// about to be refused) at once.
const MAX_PENDING: usize = 32;
/// How often waiting threads look at the stop flag.
const POLL: Duration = Duration::from_millis(100);

/// How `serve` runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Address to listen on.
    pub listen: String,
    /// The API key clients must send, when one is set.
    pub api_key: Option<String>,
    /// Clients connected at once; more are refused with 503.
    pub max_clients: usize,
    /// Largest message a client may send.
    pub max_message_bytes: usize,
    /// K for requests that do not say.
    pub candidates: usize,
    /// Noise seed base for requests that give none: request n uses `seed + n`.
    pub seed: u64,
    /// Where the graphs run, for the metadata.
    pub provider: String,
}

/// What a server did, for its closing summary.
#[derive(Debug, Clone, Default)]
pub struct ServeReport {
    /// Chunks served.
    pub served: u64,
    /// Requests answered with an error.
    pub errors: u64,
    /// Connections refused (busy, key, not a websocket).
    pub refused: u64,
    /// Clients that connected.
    pub clients: u64,
    /// `infer_ms` per chunk.
    pub infer_ms: Vec<f64>,
    /// `queue_ms` per chunk.
    pub queue_ms: Vec<f64>,
}

impl ServeReport {
    /// The summary text.
    pub fn render(&self) -> String {
        let pct = stats::percentile_of;
        format!(
            "served     {} chunks to {} clients ({} requests failed, {} connections refused)\ninference  p50 {:.1} ms  p99 {:.1} ms; queue p50 {:.1} ms  p99 {:.1} ms\n",
            self.served,
            self.clients,
            self.errors,
            self.refused,
            pct(&self.infer_ms, 0.5),
            pct(&self.infer_ms, 0.99),
            pct(&self.queue_ms, 0.5),
            pct(&self.queue_ms, 0.99),
        )
    }
}

/// One request for the inference thread.
struct Job {
    obs: Observation,
    instruction: usize,
    candidates: usize,
    noise: Noise,
    guidance: Option<crate::policy::Guidance>,
    received: Instant,
    reply: Sender<Result<(Chunk, ServerTiming), PolicyError>>,
}

/// What the threads share.
struct Shared {
    bundle: Bundle,
    options: ServeOptions,
    metadata: Vec<u8>,
    stop: Arc<AtomicBool>,
    clients: AtomicUsize,
    requests: AtomicU64,
    report: Mutex<ServeReport>,
}

impl Shared {
    fn count(&self, f: impl FnOnce(&mut ServeReport)) {
        if let Ok(mut r) = self.report.lock() {
            f(&mut r);
        }
    }
}

/// Serves `bundle` until `stop`: loads the policy with `load` on the inference thread,
/// runs one chunk to warm it up, then listens; `on_listening` gets the bound address
/// once clients can connect.
pub fn serve(
    bundle: Bundle,
    load: impl FnOnce() -> Result<Policy, PolicyError> + Send + 'static,
    options: ServeOptions,
    stop: Arc<AtomicBool>,
    on_listening: impl FnOnce(SocketAddr),
) -> Result<ServeReport, crate::Error> {
    let listener = TcpListener::bind(&options.listen).map_err(|e| {
        RemoteError::Config(format!(
            "--listen {}: cannot listen there: {e}",
            options.listen
        ))
    })?;
    let addr = listener
        .local_addr()
        .map_err(|e| RemoteError::Config(format!("--listen {}: {e}", options.listen)))?;
    listener
        .set_nonblocking(true)
        .map_err(|e| RemoteError::Config(format!("--listen {}: {e}", options.listen)))?;
    let metadata = super::wire::pack(&protocol::metadata(
        &bundle,
        &options.provider,
        options.candidates,
        crate::policy::MAX_CANDIDATES,
        options.max_message_bytes,
    ));
    let shared = Arc::new(Shared {
        bundle,
        options,
        metadata,
        stop,
        clients: AtomicUsize::new(0),
        requests: AtomicU64::new(0),
        report: Mutex::new(ServeReport::default()),
    });

    // The inference thread: the only owner of the sessions.
    let (jobs_tx, jobs_rx) = bounded::<Job>(shared.options.max_clients.max(1));
    let (ready_tx, ready_rx) = bounded::<Result<(), PolicyError>>(1);
    let inference = {
        let s = shared.clone();
        crate::rt::threads::spawn(
            "mowam-serve-infer",
            crate::rt::ThreadRole::Worker,
            crate::rt::CorePlan::of_process(),
            move || inference(&s, load, &ready_tx, &jobs_rx),
        )
        .map_err(|e| RemoteError::Config(format!("cannot start the inference thread: {e}")))?
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            let _ = inference.join();
            return Err(e.into());
        }
        Err(_) => {
            let _ = inference.join();
            return Err(RemoteError::Config("the inference thread stopped".into()).into());
        }
    }
    on_listening(addr);

    let mut handles: Vec<std::thread::JoinHandle<()>> = Vec::new();
    while !shared.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((mut stream, peer)) => {
                handles.retain(|h| !h.is_finished());
                // Connections still sending their HTTP head hold a thread each: bounded, so
                // a flood of half-open connections cannot exhaust threads.
                if handles.len() >= shared.options.max_clients + MAX_PENDING {
                    shared.count(|r| r.refused += 1);
                    respond(
                        &mut stream,
                        503,
                        &format!(
                            "server busy: {} connections are open or opening; try again later",
                            handles.len()
                        ),
                    );
                    continue;
                }
                let s = shared.clone();
                let tx = jobs_tx.clone();
                let spawned = std::thread::Builder::new()
                    .name("mowam-serve-client".into())
                    .spawn(move || client(&s, stream, peer, &tx));
                match spawned {
                    Ok(h) => handles.push(h),
                    Err(e) => tracing::warn!("cannot start a client thread for {peer}: {e}"),
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(POLL / 10),
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => tracing::warn!("accept failed: {e}"),
        }
    }
    drop(jobs_tx);
    for h in handles {
        let _ = h.join();
    }
    let _ = inference.join();
    let report = shared.report.lock().map(|r| r.clone()).unwrap_or_default();
    Ok(report)
}

fn inference(
    s: &Shared,
    load: impl FnOnce() -> Result<Policy, PolicyError>,
    ready: &Sender<Result<(), PolicyError>>,
    jobs: &Receiver<Job>,
) {
    let warm = |policy: &mut Policy| -> Result<(), PolicyError> {
        let d = s.bundle.dims;
        let obs = Observation {
            images: ndarray::Array4::zeros((d.views, d.height, d.width, 3)),
            state: ndarray::Array1::from(s.bundle.manifest.observation.state_offset.clone()),
        };
        let lang = &s.bundle.instructions.first().ok_or_else(|| {
            PolicyError::Request("the bundle lists no instructions to serve".into())
        })?;
        policy.check_candidates(s.options.candidates)?;
        policy.infer(
            &obs,
            &lang.language,
            s.options.candidates,
            &Noise::Seeded(0),
        )?;
        Ok(())
    };
    let mut policy = match load().and_then(|mut p| warm(&mut p).map(|()| p)) {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let _ = ready.send(Ok(()));
    // Ends when every sender is gone: the listener's at the stop, each client's with it.
    for job in jobs.iter() {
        let queue_ms = job.received.elapsed().as_secs_f64() * 1e3;
        let started = Instant::now();
        let lang = &s.bundle.instructions[job.instruction].language;
        let result = policy
            .check_candidates(job.candidates)
            .and_then(|()| {
                policy.infer_guided(
                    &job.obs,
                    lang,
                    job.candidates,
                    &job.noise,
                    job.guidance.as_ref(),
                )
            })
            .map(|chunk| {
                let timing = ServerTiming {
                    infer_ms: started.elapsed().as_secs_f64() * 1e3,
                    queue_ms,
                };
                (chunk, timing)
            });
        // A client that went away meanwhile drops its receiver; nothing to do then.
        let _ = job.reply.send(result);
    }
}

/// Decrements the client count when a client thread ends, however it ends.
struct ClientSlot<'a>(&'a AtomicUsize);

impl Drop for ClientSlot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn client(s: &Shared, mut stream: TcpStream, peer: SocketAddr, jobs: &Sender<Job>) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_nodelay(true);
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let _ = stream.set_read_timeout(Some(HEAD_TIMEOUT));
    let (head, rest) = match read_head(&mut stream) {
        Ok(h) => h,
        Err(why) => {
            s.count(|r| r.refused += 1);
            respond(&mut stream, 400, &why);
            return;
        }
    };
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    if !matches!(req.parse(&head), Ok(httparse::Status::Complete(_))) {
        s.count(|r| r.refused += 1);
        respond(&mut stream, 400, "not an HTTP request");
        return;
    }
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
    };
    let upgrade = header("Upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    let path = req.path.unwrap_or("/");
    if !upgrade {
        let route = path.split('?').next();
        if req.method == Some("GET") && route == Some("/healthz") {
            respond(&mut stream, 200, "OK\n");
        } else if route == Some("/") {
            s.count(|r| r.refused += 1);
            respond(
                &mut stream,
                400,
                "this path is a websocket endpoint (openpi's policy protocol): send an upgrade request",
            );
        } else {
            s.count(|r| r.refused += 1);
            respond(
                &mut stream,
                404,
                "this server answers websocket connections (openpi's policy protocol) and GET /healthz",
            );
        }
        return;
    }
    if let Some(key) = &s.options.api_key {
        let given = header("Authorization").and_then(|v| v.strip_prefix("Api-Key "));
        let why = match given {
            None => Some("missing API key: send the header `Authorization: Api-Key <key>`"),
            Some(g) if !same_secret(g.trim().as_bytes(), key.as_bytes()) => Some("wrong API key"),
            Some(_) => None,
        };
        if let Some(why) = why {
            s.count(|r| r.refused += 1);
            tracing::warn!("refused {peer}: {why}");
            respond(&mut stream, 401, why);
            return;
        }
    }
    // The slot is taken before the upgrade so that a busy server refuses with HTTP.
    let taken = s.clients.fetch_add(1, Ordering::SeqCst);
    let _slot = ClientSlot(&s.clients);
    if taken >= s.options.max_clients {
        s.count(|r| r.refused += 1);
        respond(
            &mut stream,
            503,
            &format!(
                "server busy: {} clients are connected, the most it takes (--max-clients); try again later",
                s.options.max_clients
            ),
        );
        return;
    }
    let mut builder = tungstenite::http::Request::builder()
        .method("GET")
        .uri(path)
        .version(tungstenite::http::Version::HTTP_11);
    for h in req.headers.iter() {
        builder = builder.header(h.name, h.value);
    }
    let response = builder.body(()).map_err(|e| e.to_string()).and_then(|r| {
        tungstenite::handshake::server::create_response(&r).map_err(|e| e.to_string())
    });
    let response = match response {
        Ok(r) => r,
        Err(why) => {
            s.count(|r| r.refused += 1);
            respond(&mut stream, 400, &format!("bad websocket upgrade: {why}"));
            return;
        }
    };
    if tungstenite::handshake::server::write_response(&mut stream, &response).is_err() {
        return;
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(s.options.max_message_bytes))
        .max_frame_size(Some(s.options.max_message_bytes));
    let mut ws = WebSocket::from_partially_read(stream, rest, Role::Server, Some(config));
    let _ = ws.get_ref().set_read_timeout(Some(POLL));
    s.count(|r| r.clients += 1);
    tracing::info!("client {peer} connected");
    if ws.send(Message::Binary(s.metadata.clone().into())).is_err() {
        return;
    }
    let why = session(s, &mut ws, jobs);
    tracing::info!("client {peer} left: {why}");
}

/// Serves one connected client until it leaves, fails a request, or the server stops.
fn session(s: &Shared, ws: &mut WebSocket<TcpStream>, jobs: &Sender<Job>) -> String {
    loop {
        if s.stop.load(Ordering::Relaxed) {
            let _ = ws.close(Some(CloseFrame {
                code: CloseCode::Away,
                reason: "server stopping".into(),
            }));
            let _ = ws.flush();
            return "server stopping".into();
        }
        let bytes = match ws.read() {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Text(_)) => {
                return fail(s, ws, CloseCode::Policy, "requests are binary msgpack frames, not text".into())
            }
            Ok(Message::Close(_)) => {
                // Sends the close reply tungstenite queued.
                let _ = ws.flush();
                return "closed the connection".into();
            }
            Ok(_) => continue,
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) =>
            {
                continue
            }
            Err(tungstenite::Error::Capacity(e)) => {
                return finish(
                    s,
                    ws,
                    CloseCode::Size,
                    format!(
                        "message too big ({e}); this server takes messages up to {} bytes (--max-message-mb)",
                        s.options.max_message_bytes
                    ),
                    false,
                )
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return "closed the connection".into()
            }
            Err(e) => return format!("connection failed: {e}"),
        };
        let received = Instant::now();
        let req: Request = match protocol::decode_request(&bytes, &s.bundle) {
            Ok(r) => r,
            Err(why) => return fail(s, ws, CloseCode::Policy, format!("bad request: {why}")),
        };
        let n = s.requests.fetch_add(1, Ordering::Relaxed);
        let candidates = match &req.noise {
            Some(noise) => noise.candidates().unwrap_or(s.options.candidates),
            None => req.candidates.unwrap_or(s.options.candidates),
        };
        let noise = req.noise.clone().unwrap_or_else(|| {
            Noise::Seeded(req.seed.unwrap_or_else(|| s.options.seed.wrapping_add(n)))
        });
        let (tx, rx) = bounded(1);
        let job = Job {
            obs: req.obs.clone(),
            instruction: req.instruction,
            candidates,
            noise,
            guidance: req.guidance.clone(),
            received,
            reply: tx,
        };
        if jobs.send(job).is_err() {
            return fail(s, ws, CloseCode::Away, "server stopping".into());
        }
        let result = loop {
            match rx.recv_timeout(POLL) {
                Ok(r) => break r,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                    return fail(s, ws, CloseCode::Away, "server stopping".into())
                }
            }
        };
        match result {
            Ok((chunk, timing)) => {
                let reply = protocol::encode_reply(&chunk, timing, &req);
                if let Err(e) = ws.send(Message::Binary(reply.into())) {
                    return format!("the reply could not be written: {e}");
                }
                s.count(|r| {
                    r.served += 1;
                    r.infer_ms.push(timing.infer_ms);
                    r.queue_ms.push(timing.queue_ms);
                });
            }
            Err(e) => {
                let code = match e {
                    PolicyError::Input { .. } | PolicyError::Request(_) => CloseCode::Policy,
                    _ => CloseCode::Error,
                };
                return fail(s, ws, code, format!("inference failed: {e}"));
            }
        }
    }
}

/// The protocol's error: the reason as a text frame, then a close.
fn fail(s: &Shared, ws: &mut WebSocket<TcpStream>, code: CloseCode, why: String) -> String {
    finish(s, ws, code, why, true)
}

/// Like [`fail`]; `drain` waits for the client's close reply, which is only safe while the
/// websocket's read side is sound (not after a message over the size limit).
fn finish(
    s: &Shared,
    ws: &mut WebSocket<TcpStream>,
    code: CloseCode,
    why: String,
    drain: bool,
) -> String {
    s.count(|r| r.errors += 1);
    let _ = ws.send(Message::text(why.clone()));
    // The close reason must fit a control frame: 125 bytes less the 2 of the code.
    let mut cut = why.len().min(123);
    while !why.is_char_boundary(cut) {
        cut -= 1;
    }
    let reason = why[..cut].to_string();
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }));
    let _ = ws.flush();
    if !drain {
        let _ = ws.get_ref().shutdown(std::net::Shutdown::Write);
        return why;
    }
    // Let the close handshake finish so the client reads both frames.
    let until = Instant::now() + Duration::from_secs(1);
    while Instant::now() < until {
        match ws.read() {
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(_) => break,
            Ok(_) => {}
        }
    }
    why
}

/// Reads the HTTP request head (to the blank line); returns it and any bytes after it.
fn read_head(stream: &mut TcpStream) -> Result<(Vec<u8>, Vec<u8>), String> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((buf, rest));
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(format!(
                "the HTTP request head is longer than {MAX_HEAD_BYTES} bytes"
            ));
        }
        match stream.read(&mut chunk) {
            Ok(0) => return Err("the connection closed before the HTTP request head ended".into()),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => {
                return Err(format!(
                    "no complete HTTP request head within {} s: {e}",
                    HEAD_TIMEOUT.as_secs()
                ))
            }
        }
    }
}

/// A plain HTTP response with a text body, then the connection closes.
fn respond(stream: &mut TcpStream, status: u16, body: &str) {
    let reason = match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        404 => "Not Found",
        503 => "Service Unavailable",
        _ => "Error",
    };
    let body = if body.ends_with('\n') {
        body.to_string()
    } else {
        format!("{body}\n")
    };
    // One write: a client may read the body only from the segment the status line came in.
    let response = format!(
        "HTTP/1.1 {status} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(response.as_bytes());
    let _ = stream.flush();
    let _ = stream.shutdown(std::net::Shutdown::Write);
}

/// Compares secrets in time that does not depend on where they differ.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}
