//! The live view (`run --live [ADDR]`): the recording's channels served over the Foxglove
//! WebSocket protocol (the `foxglove` crate's server), so Foxglove shows the run as it happens.
//!
//! ```text
//!  writer thread ──encoded message (the bytes the file gets)──► bounded queue ──► mowam-live
//!                 full: the message is dropped and counted           thread: RawChannel::log
//!                                                                     │
//!                                          tokio runtime, one worker ─┴─► WebSocket clients
//! ```
//!
//! The writer never waits on the live view: it hands each message over with `try_send`, and
//! a viewer that cannot keep up loses live messages, never recorded ones. Two queues drop:
//! ours (counted: [`LiveSink::dropped`]) when the live thread is behind, and the server's
//! per-client queue (1024 messages, oldest dropped first, not counted: the server does not
//! say) when one viewer's socket is. The live thread and the runtime's worker are workers
//! like the recorder: never on the control core. At the end the server gets half a second to
//! close its connections, so a stalled viewer cannot hold the run's end.

use std::{
    collections::HashMap,
    net::{SocketAddr, TcpListener, ToSocketAddrs},
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc,
    },
    thread::JoinHandle,
    time::Duration,
};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use foxglove::{bytes::Bytes, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};

use super::{
    encode::{OutTopic, SchemaKind},
    RecordError,
};

/// The default address of `--live`.
pub const DEFAULT_LIVE_ADDR: &str = "127.0.0.1:8765";

/// Messages queued for the live thread before new ones are dropped (about a second of a busy
/// run's messages; an image set is a handful of them).
const QUEUE: usize = 512;

/// One message for the live view.
struct LiveMsg {
    topic: String,
    schema: SchemaKind,
    log_time: u64,
    body: Bytes,
}

/// The live server and the queue to it.
pub(crate) struct LiveSink {
    tx: Option<Sender<LiveMsg>>,
    dropped: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
    addr: SocketAddr,
    clients: Arc<AtomicU64>,
}

impl std::fmt::Debug for LiveSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveSink")
            .field("addr", &self.addr)
            .finish()
    }
}

/// Resolves `addr` (`HOST:PORT`, or a bare port for 127.0.0.1) to one socket address.
pub(crate) fn parse_addr(addr: &str) -> Result<SocketAddr, RecordError> {
    let err = |reason: String| RecordError::Live {
        addr: addr.into(),
        reason,
    };
    let full = if addr.parse::<u16>().is_ok() {
        format!("127.0.0.1:{addr}")
    } else {
        addr.to_owned()
    };
    full.to_socket_addrs()
        .map_err(|e| {
            err(format!(
                "not a HOST:PORT address ({e}); e.g. {DEFAULT_LIVE_ADDR}"
            ))
        })?
        .next()
        .ok_or_else(|| err("the host resolves to no address".into()))
}

impl LiveSink {
    /// Starts the server on `addr`; fails at once (the run does not start) when the port is in
    /// use or the address is not this machine's.
    /// `declared` channels are advertised from the start (the foxglove server mishandles a
    /// subscription to a channel created while the client is connected: it can answer
    /// "unknown channel"); others are created when their first message comes.
    pub(crate) fn start(addr: &str, declared: Vec<OutTopic>) -> Result<Self, RecordError> {
        let sock = parse_addr(addr)?;
        let err = |reason: String| RecordError::Live {
            addr: addr.into(),
            reason,
        };
        // Bind once ourselves first: the server's own bind error does not say "in use".
        match TcpListener::bind(sock) {
            Ok(l) => drop(l),
            Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => {
                return Err(err(format!(
                    "port {} is in use (another mowam-run --live, or a Foxglove bridge?); pick \
                     another with --live HOST:PORT",
                    sock.port()
                )))
            }
            Err(e) => {
                return Err(err(format!(
                    "cannot listen there ({e}); use an address of this machine, e.g. \
                     {DEFAULT_LIVE_ADDR} or 0.0.0.0:8765 for every interface"
                )))
            }
        }
        let (tx, rx) = crossbeam_channel::bounded::<LiveMsg>(QUEUE);
        let (started_tx, started_rx) = crossbeam_channel::bounded(1);
        let dropped = Arc::new(AtomicU64::new(0));
        let clients = Arc::new(AtomicU64::new(0));
        let thread_clients = clients.clone();
        let thread = crate::rt::threads::spawn(
            "mowam-live",
            crate::rt::ThreadRole::Worker,
            crate::rt::CorePlan::of_process(),
            move || serve(sock, rx, started_tx, thread_clients, declared),
        )
        .map_err(|e| err(format!("cannot start its thread: {e}")))?;
        let addr = match started_rx.recv() {
            Ok(Ok(a)) => a,
            Ok(Err(reason)) => return Err(err(reason)),
            Err(_) => return Err(err("the live thread ended before the server started".into())),
        };
        Ok(Self {
            tx: Some(tx),
            dropped,
            thread: Some(thread),
            addr,
            clients,
        })
    }

    /// The address the server listens on (the port chosen when 0 was asked).
    pub(crate) fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Hands a message to the live thread, or drops and counts it when the queue is full.
    /// Never blocks.
    pub(crate) fn offer(&self, topic: &OutTopic, log_time: u64, body: &[u8]) {
        let Some(tx) = &self.tx else { return };
        let msg = LiveMsg {
            topic: topic.name(),
            schema: topic.schema(),
            log_time,
            body: Bytes::copy_from_slice(body),
        };
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = tx.try_send(msg) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Live messages dropped so far because the live thread was behind.
    pub(crate) fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Viewers connected at some point.
    pub(crate) fn clients_seen(&self) -> u64 {
        self.clients.load(Ordering::Relaxed)
    }

    /// Stops the server and its thread.
    pub(crate) fn stop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LiveSink {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Counts clients as they connect (for the run report).
struct Listener(Arc<AtomicU64>);

impl foxglove::websocket::ServerListener for Listener {
    fn on_client_connect(&self) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
}

/// The live thread: runs the server on its own one-worker runtime and logs what arrives.
fn serve(
    sock: SocketAddr,
    rx: Receiver<LiveMsg>,
    started: Sender<Result<SocketAddr, String>>,
    clients: Arc<AtomicU64>,
    declared: Vec<OutTopic>,
) {
    // Built here so that its worker thread inherits this thread's (non-control) CPU mask.
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("mowam-live-io")
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            let _ = started.send(Err(format!("cannot build its runtime: {e}")));
            return;
        }
    };
    let ctx = Context::new();
    let mut channels: HashMap<String, Arc<RawChannel>> = HashMap::new();
    for topic in declared {
        let name = topic.name();
        if let Some(c) = build_channel(&ctx, &name, topic.schema()) {
            channels.insert(name, c);
        }
    }
    let server = WebSocketServer::new()
        .name("mowam")
        .bind(sock.ip().to_string(), sock.port())
        .context(&ctx)
        .listener(Arc::new(Listener(clients)))
        .tokio_runtime(runtime.handle());
    let handle = match server.start_blocking() {
        Ok(h) => h,
        Err(e) => {
            let _ = started.send(Err(e.to_string()));
            return;
        }
    };
    let _ = started.send(Ok(SocketAddr::new(sock.ip(), handle.port())));
    for msg in rx.iter() {
        let channel = match channels.get(&msg.topic) {
            Some(c) => c.clone(),
            None => match build_channel(&ctx, &msg.topic, msg.schema) {
                Some(c) => {
                    channels.insert(msg.topic.clone(), c.clone());
                    c
                }
                None => continue,
            },
        };
        channel.log_with_meta(
            &msg.body,
            PartialMetadata {
                log_time: Some(msg.log_time),
            },
        );
    }
    // A viewer that stopped reading must not hold the end of the run: the server's close
    // waits for each client's socket, so it gets half a second, then its tasks are dropped.
    let stop = handle.stop();
    runtime.block_on(async {
        let _ = tokio::time::timeout(Duration::from_millis(500), stop.wait()).await;
    });
    runtime.shutdown_timeout(Duration::from_millis(100));
}

fn build_channel(ctx: &Arc<Context>, topic: &str, schema: SchemaKind) -> Option<Arc<RawChannel>> {
    let spec = schema.spec();
    ctx.channel_builder(topic.to_owned())
        .message_encoding("protobuf")
        .schema(Schema::new(spec.name, "protobuf", spec.data))
        .build_raw()
        .map_err(|e| tracing::warn!("live view: no channel for {topic}: {e}"))
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_port_in_use_is_a_clear_error() {
        let taken = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = taken.local_addr().unwrap().port();
        let e = LiveSink::start(&format!("127.0.0.1:{port}"), Vec::new()).unwrap_err();
        assert!(e.to_string().contains("in use"), "{e}");
        assert!(parse_addr("not an address").is_err());
        assert_eq!(parse_addr("9000").unwrap().port(), 9000);
    }
}
