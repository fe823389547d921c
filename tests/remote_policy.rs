//! The remote policy end to end (docs/remote-policy.md): `mowam-run serve` as a real process,
//! driven by the Python client of `models/mowam_ref/openpi_wire.py`, by `mowam-run run
//! --policy remote:…`, and by raw sockets and tungstenite clients in the test; and `run`
//! against the Python actions-only openpi server. Every wait is for an event (a printed line,
//! an exit, a condition polled with a generous deadline), so the tests hold on a loaded
//! machine; no assertion is about how fast anything is.

mod common;

use std::{
    io::{BufRead, BufReader, Read, Write},
    net::{Shutdown, SocketAddr, TcpListener, TcpStream},
    path::{Path, PathBuf},
    process::{Child, Command, Stdio},
    sync::{
        atomic::{AtomicBool, Ordering},
        mpsc, Arc, Mutex,
    },
    time::{Duration, Instant},
};

use common::*;
use mowam::remote::{protocol, wire};
use ndarray::ArrayD;
use rmpv::Value;
use tungstenite::{Message, WebSocket};

/// Longest wait for any one event (a server up, a line, an exit): only a deadline to fail a
/// test that would otherwise hang, far beyond what a loaded debug build needs.
const EVENT: Duration = Duration::from_secs(120);
const INSTRUCTION: &str = "pick up the red cube";

fn mini() -> PathBuf {
    repo().join("models/mowam-mini")
}

// ---------------------------------------------------------------------------------------------
// processes

/// A child process whose stdout lines arrive on a channel and whose stderr collects in a
/// shared string; killed in Drop.
struct Proc {
    child: Child,
    name: String,
    lines: mpsc::Receiver<String>,
    stdout: String,
    stderr: Arc<Mutex<String>>,
    stderr_done: Option<std::thread::JoinHandle<()>>,
}

impl Proc {
    fn spawn(mut cmd: Command, name: &str) -> Self {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {name}: {e}"));
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let stderr = Arc::new(Mutex::new(String::new()));
        let sink = stderr.clone();
        let stderr_done = std::thread::spawn(move || {
            let mut r = BufReader::new(err);
            let mut line = String::new();
            while r.read_line(&mut line).is_ok_and(|n| n > 0) {
                sink.lock().unwrap().push_str(&line);
                line.clear();
            }
        });
        Self {
            child,
            name: name.to_string(),
            lines,
            stdout: String::new(),
            stderr,
            stderr_done: Some(stderr_done),
        }
    }

    fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Reads stdout lines until one contains `needle`; returns it.
    fn wait_line(&mut self, needle: &str) -> String {
        let deadline = Instant::now() + EVENT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.stdout.push_str(&line);
                    self.stdout.push('\n');
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => panic!(
                    "{} never printed {needle:?} (exit {:?})\nstdout:\n{}\nstderr:\n{}",
                    self.name,
                    self.child.try_wait().ok().flatten(),
                    self.stdout,
                    self.stderr()
                ),
            }
        }
    }

    /// Waits until the stderr collected so far satisfies `cond`; fails at once if the process
    /// ends first.
    fn wait_stderr(&mut self, what: &str, cond: impl Fn(&str) -> bool) -> String {
        let mut last = String::new();
        let mut exited = None;
        let ok = wait_until(EVENT, || {
            last = self.stderr();
            exited = self.child.try_wait().ok().flatten();
            cond(&last) || exited.is_some()
        });
        if !(ok && cond(&self.stderr())) {
            let stdout = self.drain_stdout();
            panic!(
                "{}: never saw {what} (exit {exited:?}); stdout so far:\n{stdout}\nstderr:\n{}",
                self.name,
                self.stderr()
            );
        }
        last
    }

    /// The stdout lines that have arrived, without waiting.
    fn drain_stdout(&mut self) -> String {
        while let Ok(line) = self.lines.try_recv() {
            self.stdout.push_str(&line);
            self.stdout.push('\n');
        }
        self.stdout.clone()
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    /// Waits for the exit (killing it past the deadline) and returns (code, stdout, stderr).
    fn finish(mut self) -> (i32, String, String) {
        let mut status = None;
        let ended = wait_until(EVENT, || {
            status = self.child.try_wait().unwrap();
            status.is_some()
        });
        if !ended {
            let _ = self.child.kill();
            status = self.child.wait().ok();
        }
        // Both readers end at EOF, which follows the exit.
        while let Ok(line) = self.lines.recv_timeout(EVENT) {
            self.stdout.push_str(&line);
            self.stdout.push('\n');
        }
        if let Some(h) = self.stderr_done.take() {
            let _ = h.join();
        }
        let stderr = self.stderr();
        assert!(
            ended,
            "{} did not exit in {EVENT:?}:\n{}\n{stderr}",
            self.name, self.stdout
        );
        let code = status.and_then(|s| s.code()).unwrap_or(-1);
        assert!(
            code != 101 && !stderr.contains("panicked"),
            "{} panicked (exit {code}):\n{stderr}",
            self.name
        );
        (code, std::mem::take(&mut self.stdout), stderr)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `host:port` out of a "listening on ws://HOST:PORT …" line.
fn ws_authority(line: &str) -> String {
    line.split("ws://")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("no ws:// address in {line:?}"))
        .trim_end_matches('/')
        .to_string()
}

/// A running policy server (`mowam-run serve` or the Python actions-only one).
struct Server {
    proc: Proc,
    addr: String,
}

impl Server {
    /// `mowam-run serve --model BUNDLE --listen LISTEN …`, once it says it listens.
    fn mowam_on(bundle: &Path, listen: &str, extra: &[&str]) -> Self {
        let mut cmd = mowam_run();
        cmd.arg("serve")
            .arg("--model")
            .arg(bundle)
            .args(["--listen", listen])
            .args(extra);
        let mut proc = Proc::spawn(cmd, "mowam-run serve");
        let line = proc.wait_line("listening on ws://");
        let addr = ws_authority(&line);
        Self { proc, addr }
    }

    fn mowam(bundle: &Path, extra: &[&str]) -> Self {
        Self::mowam_on(bundle, "127.0.0.1:0", extra)
    }

    /// `python -m mowam_ref.openpi_wire serve-actions --port 0`.
    fn openpi_actions() -> Self {
        let mut cmd = Command::new(python());
        cmd.current_dir(repo().join("models")).args([
            "-m",
            "mowam_ref.openpi_wire",
            "serve-actions",
            "--port",
            "0",
        ]);
        let mut proc = Proc::spawn(cmd, "openpi_wire serve-actions");
        let line = proc.wait_line("listening on ws://");
        let addr = ws_authority(&line);
        Self { proc, addr }
    }

    fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    fn port(&self) -> u16 {
        self.addr.rsplit(':').next().unwrap().parse().unwrap()
    }

    fn socket(&self) -> SocketAddr {
        self.addr.parse().unwrap()
    }

    /// SIGTERM, then the exit: (code, stdout with the summary, stderr).
    fn stop(self) -> (i32, String, String) {
        self.proc.signal(libc::SIGTERM);
        self.proc.finish()
    }

    /// SIGKILL, and waits until the process is gone (the port free).
    fn kill(mut self) {
        let _ = self.proc.child.kill();
        let _ = self.proc.child.wait();
    }
}

/// `mowam-run run --model BUNDLE --policy remote:URL ARGS…` as a child.
fn spawn_run(bundle: &Path, policy: &str, args: &[&str]) -> Proc {
    let mut cmd = mowam_run();
    cmd.arg("run")
        .arg("--model")
        .arg(bundle)
        .args(["--policy", policy])
        .args(args);
    Proc::spawn(cmd, "mowam-run run")
}

/// A config for real-time runs of the tiny bundle that are about the link to the server, not
/// the arm: its untrained policy can ask for more than the arm follows, which would end the
/// run as a tracking fault on a loaded machine.
fn untracked_config(dir: &Path) -> String {
    let path = dir.join("untracked.toml");
    std::fs::write(&path, "[safety]\nmax_tracking_error = 1000.0\n").unwrap();
    path.display().to_string()
}

/// `mowam-run run …` to the end: (code, stdout, stderr).
fn run_remote(bundle: &Path, policy: &str, args: &[&str]) -> (i32, String, String) {
    spawn_run(bundle, policy, args).finish()
}

/// The fields of the last progress line ("step N/M  chunks C  holds H") in `stderr`.
fn last_progress(stderr: &str) -> Option<(u64, u64, u64)> {
    stderr.lines().rev().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 6 || f[0] != "step" || f[2] != "chunks" || f[4] != "holds" {
            return None;
        }
        let step = f[1].split('/').next()?.parse().ok()?;
        Some((step, f[3].parse().ok()?, f[5].parse().ok()?))
    })
}

// ---------------------------------------------------------------------------------------------
// summaries

/// The line of `text` whose trimmed start is `label`.
fn line<'a>(text: &'a str, label: &str) -> &'a str {
    text.lines()
        .map(str::trim)
        .find(|l| l.starts_with(label))
        .unwrap_or_else(|| panic!("no {label:?} line in:\n{text}"))
}

/// The number just before `suffix` in `line` ("7 produced" → 7 for " produced").
fn before(line: &str, suffix: &str) -> u64 {
    let i = line
        .find(suffix)
        .unwrap_or_else(|| panic!("no {suffix:?} in {line:?}"));
    line[..i]
        .split_whitespace()
        .last()
        .and_then(|t| t.trim_start_matches('(').parse().ok())
        .unwrap_or_else(|| panic!("no number before {suffix:?} in {line:?}"))
}

/// The number just after `prefix` in `line` ("reconnects 1" → 1 for "reconnects ").
fn after(line: &str, prefix: &str) -> f64 {
    let i = line
        .find(prefix)
        .unwrap_or_else(|| panic!("no {prefix:?} in {line:?}"));
    line[i + prefix.len()..]
        .split_whitespace()
        .next()
        .and_then(|t| t.trim_end_matches([',', ';', ')']).parse().ok())
        .unwrap_or_else(|| panic!("no number after {prefix:?} in {line:?}"))
}

/// The per-episode task lines of a run's summary.
fn task_lines(out: &str) -> Vec<String> {
    out.lines()
        .map(str::trim)
        .filter(|l| l.starts_with("task "))
        .map(str::to_string)
        .collect()
}

/// (served, clients, failed, refused) from a server's closing summary.
fn served(summary: &str) -> (u64, u64, u64, u64) {
    let l = line(summary, "served ");
    (
        before(l, " chunks"),
        before(l, " clients"),
        before(l, " requests failed"),
        before(l, " connections refused"),
    )
}

// ---------------------------------------------------------------------------------------------
// npz outputs

/// The two files hold the same arrays: same names and shapes, `chosen` equal, the rest within
/// `tol`.
fn assert_same_arrays(remote: &Path, local: &Path, tol: f64, want: &[&str]) {
    let (r, l) = (npz_arrays(remote), npz_arrays(local));
    let names = |v: &[(String, ArrayD<f64>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(
        names(&r),
        names(&l),
        "the two outputs hold different arrays"
    );
    for w in want {
        assert!(
            names(&r).iter().any(|n| n == w),
            "no {w} in {:?}",
            names(&r)
        );
    }
    for ((name, a), (_, b)) in r.iter().zip(&l) {
        assert_eq!(a.shape(), b.shape(), "{name}");
        let diff = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        if name == "chosen" {
            assert_eq!(a, b, "chosen differs");
        } else {
            assert!(diff <= tol, "{name}: max abs diff {diff:e} > {tol:e}");
        }
    }
}

fn python_infer(url: &str, out: &Path, extra: &[&str]) {
    let o = Command::new(python())
        .current_dir(repo().join("models"))
        .args([
            "-m",
            "mowam_ref.openpi_wire",
            "infer",
            "--url",
            url,
            "--obs",
        ])
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", INSTRUCTION, "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "python infer failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn local_infer(out: &Path, extra: &[&str]) {
    let (code, _, err) = run(mowam_run()
        .args(["infer", "--model"])
        .arg(tiny())
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", INSTRUCTION, "--out"])
        .arg(out)
        .args(extra));
    assert_eq!(code, 0, "{err}");
}

// ---------------------------------------------------------------------------------------------
// raw clients

type Ws = WebSocket<TcpStream>;

/// A websocket connection to `addr` (with `Authorization: Api-Key KEY` when given), before the
/// metadata is read. Reads time out after [`EVENT`] so that a silent server fails the test.
fn ws_open(addr: SocketAddr, key: Option<&str>) -> Result<(Ws, u16), tungstenite::Error> {
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(EVENT)).unwrap();
    let mut req =
        tungstenite::client::IntoClientRequest::into_client_request(format!("ws://{addr}/"))
            .unwrap();
    if let Some(k) = key {
        req.headers_mut()
            .insert("Authorization", format!("Api-Key {k}").parse().unwrap());
    }
    match tungstenite::client::client(req, stream) {
        Ok((ws, resp)) => Ok((ws, resp.status().as_u16())),
        Err(tungstenite::HandshakeError::Failure(e)) => Err(e),
        Err(tungstenite::HandshakeError::Interrupted(_)) => {
            panic!("blocking handshake interrupted")
        }
    }
}

/// A connected client that has read the metadata.
fn ws_client(addr: SocketAddr, key: Option<&str>) -> (Ws, Value) {
    let (mut ws, status) = ws_open(addr, key).expect("websocket upgrade");
    assert_eq!(status, 101);
    match ws.read().expect("metadata") {
        Message::Binary(b) => {
            let meta = wire::unpack(&b).expect("metadata is msgpack");
            (ws, meta)
        }
        other => panic!("expected the binary metadata first, got {other:?}"),
    }
}

/// The HTTP status and body of a refused upgrade.
fn refusal(e: tungstenite::Error) -> (u16, String) {
    match e {
        tungstenite::Error::Http(resp) => (
            resp.status().as_u16(),
            resp.body()
                .as_deref()
                .map(|b| String::from_utf8_lossy(b).into_owned())
                .unwrap_or_default(),
        ),
        other => panic!("expected an HTTP refusal, got {other}"),
    }
}

/// The tiny sample observation as a request map for the tiny bundle (K = 1, a seed).
fn tiny_request() -> Value {
    let bundle = mowam::bundle::Bundle::open(tiny()).unwrap();
    let obs = mowam::npz::read_observation(&sample("mowam-tiny-obs.npz")).unwrap();
    let bytes =
        protocol::encode_request(&obs, &bundle.manifest.observation.views, INSTRUCTION, None);
    wire::unpack(&bytes).unwrap()
}

fn with_entry(req: &Value, key: &str, value: Option<Value>) -> Value {
    let mut m: Vec<(Value, Value)> = req
        .as_map()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.as_str() != Some(key))
        .cloned()
        .collect();
    if let Some(v) = value {
        m.push((Value::from(key), v));
    }
    Value::Map(m)
}

fn u8_image(h: usize, w: usize) -> Value {
    wire::NdArray {
        dtype: wire::Dtype::U8,
        shape: vec![h, w, 3],
        data: vec![7; h * w * 3],
    }
    .to_value()
}

/// `depth` arrays, each holding the next.
fn nested(depth: usize) -> Value {
    (0..depth).fold(Value::from(1), |v, _| Value::Array(vec![v]))
}

/// A state of the tiny bundle (8 numbers, the first `first`), float32 in either byte order.
fn state_value(first: f32, big_endian: bool) -> Value {
    let mut values = [0.1f32; 8];
    values[0] = first;
    let data: Vec<u8> = values
        .iter()
        .flat_map(|v| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        })
        .collect();
    let dtype = if big_endian { ">f4" } else { "<f4" };
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::from(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![Value::from(8)]),
        ),
    ])
}

/// `v` with every bin map key written as str (what other openpi codecs send).
fn str_keys(v: &Value) -> Value {
    match v {
        Value::Map(m) => Value::Map(
            m.iter()
                .map(|(k, v)| {
                    let k = match k {
                        Value::Binary(b) => Value::from(String::from_utf8(b.clone()).unwrap()),
                        k => k.clone(),
                    };
                    (k, str_keys(v))
                })
                .collect(),
        ),
        other => other.clone(),
    }
}

/// Sends `req` on a fresh connection and returns the reply map.
fn reply_to(addr: SocketAddr, req: &Value) -> Vec<(Value, Value)> {
    let (mut ws, _) = ws_client(addr, None);
    ws.send(Message::Binary(wire::pack(req).into())).unwrap();
    match ws.read() {
        Ok(Message::Binary(b)) => match wire::unpack(&b).unwrap() {
            Value::Map(m) => m,
            other => panic!("reply {other:?}"),
        },
        other => panic!("expected a reply, got {other:?}"),
    }
}

/// Sends one well-formed request on a fresh connection and checks the reply: the server
/// still serves.
fn assert_serves(addr: SocketAddr, key: Option<&str>, after: &str) {
    let (mut ws, _) = ws_client(addr, key);
    ws.send(Message::Binary(wire::pack(&tiny_request()).into()))
        .unwrap();
    match ws.read() {
        Ok(Message::Binary(b)) => {
            let v = wire::unpack(&b).unwrap();
            let actions = wire::get(v.as_map().unwrap(), "actions").expect("actions");
            let a = wire::NdArray::from_value(actions, "actions").unwrap();
            assert_eq!(a.shape, vec![32, 7], "after {after}");
        }
        other => panic!("after {after}: a well-formed request got {other:?}"),
    }
    let _ = ws.close(None);
}

/// Reads until the server's error: (its text message, the close code and reason).
fn read_refusal(ws: &mut Ws) -> (String, Option<(u16, String)>) {
    let mut text = None;
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => {
                assert!(text.is_none(), "two text messages");
                text = Some(t.as_str().to_string());
            }
            Ok(Message::Close(f)) => {
                let close = f.map(|f| (u16::from(f.code), f.reason.as_str().to_string()));
                return (text.unwrap_or_default(), close);
            }
            Ok(Message::Binary(b)) => {
                panic!("expected an error, got a {}-byte binary reply", b.len())
            }
            Ok(_) => {}
            Err(e) => {
                // The close frame must come before the connection ends.
                panic!("the connection ended without a close frame ({e}); text: {text:?}")
            }
        }
    }
}

/// One plain HTTP request on a raw socket: (status, body).
fn http(addr: SocketAddr, head: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(EVENT)).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    let status = resp
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("not an HTTP response: {resp:?}"));
    let body = resp
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (status, body)
}

fn key_file(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

// ---------------------------------------------------------------------------------------------
// a. parity

/// openpi's protocol adds nothing to the numbers: the Python client's chunk from `serve` is
/// the chunk of `mowam-run infer` here, from the same observation and noise (K = 4, noise
/// file; and K = 1 from a seed). The summary on SIGTERM counts both.
#[test]
fn python_client_gets_the_local_chunk() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::mowam(&tiny(), &[]);
    let url = server.url();
    let noise = sample("mowam-tiny-noise-k4.npz");
    let noise = noise.to_str().unwrap();

    let (remote, local) = (tmp.path().join("r4.npz"), tmp.path().join("l4.npz"));
    python_infer(&url, &remote, &["--noise", noise]);
    local_infer(&local, &["--noise", noise]);
    assert_same_arrays(
        &remote,
        &local,
        1e-6,
        &["action", "candidates_action", "chosen", "motion", "scores"],
    );

    let (remote, local) = (tmp.path().join("r1.npz"), tmp.path().join("l1.npz"));
    let seeded = ["--seed", "7", "--candidates", "1"];
    python_infer(&url, &remote, &seeded);
    local_infer(&local, &seeded);
    assert_same_arrays(&remote, &local, 1e-6, &["action", "chosen", "motion"]);
    // Another seed gives another chunk: the seed travelled.
    let other = tmp.path().join("r8.npz");
    python_infer(&url, &other, &["--seed", "8", "--candidates", "1"]);
    let (a, b) = (npz_arrays(&remote), npz_arrays(&other));
    assert!(a
        .iter()
        .zip(&b)
        .any(|((n, x), (_, y))| n == "action" && x != y));

    let (code, out, err) = server.stop();
    assert_eq!(code, 0, "serve on SIGTERM:\n{out}\n{err}");
    assert_eq!(served(&out), (3, 3, 0, 0), "{out}");
    assert!(line(&out, "inference").contains("queue p50"), "{out}");
}

// ---------------------------------------------------------------------------------------------
// b. closed loop

/// In virtual time a served bundle steers the simulated arm exactly as the local one does:
/// same noise seeds, same chunks, so the same success step in every episode.
#[test]
fn closed_loop_over_the_server_matches_the_local_run() {
    let args = ["--fast", "--episodes", "3", "--quiet"];
    let mut local_cmd = mowam_run();
    local_cmd.arg("run").arg("--model").arg(mini()).args(args);
    let local = Proc::spawn(local_cmd, "local run");
    let server = Server::mowam(&mini(), &[]);
    let (code, remote, err) = run_remote(&mini(), &format!("remote:{}", server.url()), &args);
    assert_eq!(code, 0, "remote run:\n{remote}\n{err}");
    let (code, local, lerr) = local.finish();
    assert_eq!(code, 0, "local run:\n{local}\n{lerr}");

    let (r, l) = (task_lines(&remote), task_lines(&local));
    assert_eq!(l.len(), 3, "{local}");
    assert!(l.iter().all(|t| t.contains("SUCCESS at step")), "{local}");
    assert_eq!(r, l, "remote:\n{remote}\nlocal:\n{local}");
    let all = format!("{remote}{err}");
    assert!(line(&all, "policy ").contains(": mowam "), "{all}");
    let remotes: Vec<&str> = remote
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("remote "))
        .collect();
    assert_eq!(remotes.len(), 3, "one remote line per episode:\n{remote}");
    for l in remotes {
        assert!(l.contains("round trip p50"), "{l}");
        assert_eq!(after(l, "failures "), 0.0, "{l}");
        assert_eq!(after(l, "reconnects "), 0.0, "{l}");
        assert!(before(l, " round trips") > 0, "{l}");
    }
}

// ---------------------------------------------------------------------------------------------
// c. an openpi server that is not mowam

/// The Python actions-only server (openpi metadata, `actions` only) drives the arm in real
/// time: the start-up line says it is not mowam and K = 1, chunks are produced and played.
/// A requested K > 1 is reported as not applying.
#[test]
fn openpi_actions_only_server_drives_the_arm() {
    let server = Server::openpi_actions();
    let policy = format!("remote:{}", server.url());
    let (code, out, err) = run_remote(&mini(), &policy, &["--duration", "3", "--quiet"]);
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let all = format!("{out}{err}");
    let startup = line(&all, "policy ");
    assert!(
        startup.contains("not a mowam server") && startup.contains("K = 1"),
        "{startup}"
    );
    assert!(
        startup.contains("policy, action_horizon"),
        "the server's keys: {startup}"
    );
    let chunks = line(&out, "chunks ");
    assert!(before(chunks, " produced") > 0, "{chunks}");
    assert!(
        before(chunks, " started") > 0,
        "played on the arm: {chunks}"
    );
    assert!(before(line(&out, "remote "), " round trips") > 0, "{out}");

    let (code, out, err) = run_remote(
        &mini(),
        &policy,
        &["--fast", "--duration", "1", "--quiet", "-k", "4"],
    );
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let all = format!("{out}{err}");
    assert!(
        line(&all, "policy ").contains("--candidates 4 does not apply"),
        "{all}"
    );
    assert!(line(&out, "run ").contains("1 candidates"), "{out}");
    let (code, _, err) = server.stop();
    assert_eq!(code, 0, "{err}");
}

// ---------------------------------------------------------------------------------------------
// d. a lost server

/// The server dies mid-run (SIGKILL) and a new one comes up on the same port: the run holds
/// while it is away, reconnects, and completes.
#[test]
fn server_killed_mid_run_and_restarted_is_reconnected() {
    let server = Server::mowam(&tiny(), &[]);
    let port = server.port();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = untracked_config(tmp.path());
    let mut run = spawn_run(
        &tiny(),
        &format!("remote:{}?reconnect_ms=20000", server.url()),
        &["--duration", "12", "--config", &cfg],
    );
    // Chunks flow: the progress line (every 2 s) reports steps and chunks started.
    let seen = run.wait_stderr("chunks started", |e| {
        last_progress(e).is_some_and(|(step, chunks, _)| step >= 20 && chunks >= 1)
    });
    let (_, _, holds) = last_progress(&seen).unwrap();
    server.kill();
    // The chunk runs out and the arm holds (holds beyond those of start-up): only then does
    // the server come back, so the summary must count the holds.
    run.wait_stderr("holds while the server is away", |e| {
        last_progress(e).is_some_and(|(_, _, h)| h > holds)
    });
    let server = Server::mowam_on(&tiny(), &format!("127.0.0.1:{port}"), &[]);
    let (code, out, err) = run.finish();
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let remote = line(&out, "remote ");
    assert!(after(remote, "reconnects ") >= 1.0, "{remote}");
    assert!(after(remote, "failures ") >= 1.0, "{remote}");
    assert!(after(remote, "longest outage ") > 0.0, "{remote}");
    assert!(
        after(line(&out, "holds "), "start-up, ") > 0.0,
        "starved: {out}"
    );
    let (code, summary, _) = server.stop();
    assert_eq!(code, 0);
    assert!(
        served(&summary).0 > 0,
        "the new server served the run: {summary}"
    );
}

/// The server dies and does not come back: past reconnect_ms the run stops, exit 6, naming it.
#[test]
fn server_killed_for_good_stops_the_run() {
    let server = Server::mowam(&tiny(), &[]);
    let url = server.url();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = untracked_config(tmp.path());
    let mut run = spawn_run(
        &tiny(),
        &format!("remote:{url}?reconnect_ms=1500"),
        &["--duration", "60", "--config", &cfg],
    );
    run.wait_stderr("chunks started", |e| {
        last_progress(e).is_some_and(|(step, chunks, _)| step >= 20 && chunks >= 1)
    });
    server.kill();
    let (code, out, err) = run.finish();
    assert_eq!(code, 6, "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("lost the policy server") && err.contains(&url),
        "{err}"
    );
    assert!(err.contains("reconnect_ms 1500"), "{err}");
}

/// Nothing listens at start-up: after reconnect_ms of trying, exit 6.
#[test]
fn no_server_at_start_up_is_exit_6() {
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let (code, out, err) = run_remote(
        &tiny(),
        &format!("remote:ws://127.0.0.1:{port}?reconnect_ms=500"),
        &["--duration", "1", "--quiet"],
    );
    assert_eq!(code, 6, "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("no policy server answered") && err.contains(&format!("127.0.0.1:{port}")),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// e. added latency

/// A TCP proxy that delays every byte by `delay` in each direction (a slow network with
/// unlimited bandwidth), until dropped.
struct DelayProxy {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
}

impl DelayProxy {
    fn start(target: SocketAddr, delay: Duration) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                if s.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(client) = conn else { continue };
                let Ok(server) = TcpStream::connect(target) else {
                    continue;
                };
                let _ = client.set_nodelay(true);
                let _ = server.set_nodelay(true);
                pump(
                    client.try_clone().unwrap(),
                    server.try_clone().unwrap(),
                    delay,
                );
                pump(server, client, delay);
            }
        });
        Self { addr, stop }
    }
}

impl Drop for DelayProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = TcpStream::connect(self.addr); // wakes the accept
    }
}

/// Copies `from` to `to`, each read delivered `delay` after it arrived, in order.
fn pump(mut from: TcpStream, mut to: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 64 << 10];
        while let Ok(n) = from.read(&mut buf) {
            if n == 0 || tx.send((Instant::now(), buf[..n].to_vec())).is_err() {
                break;
            }
        }
    });
    std::thread::spawn(move || {
        for (at, bytes) in rx {
            // The simulated network, not a wait for an event.
            let due = at + delay;
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            if to.write_all(&bytes).is_err() {
                return;
            }
        }
        let _ = to.shutdown(Shutdown::Write);
    });
}

/// 200 ms of extra round trip (100 ms each way) between the robot and the server, K = 1, in
/// real time at 20 Hz (50 ms a step). Every reply then arrives at least 4 control steps after
/// the observation it answers, and latency compensation must play each chunk from action
/// `now − obs_step`, skipping the actions whose time has already passed (the executor's
/// "stale actions skipped", src/pipeline/executor.rs `accept`). So:
/// - the measured inference delay p95 is ≥ 4 steps;
/// - every chunk that took over skipped ≥ 4 actions (without compensation it would skip none
///   and play its first action 4+ steps late); the first chunk is allowed fewer, as start-up
///   holds may hide its delay;
/// - chunks still overlap (horizon 32, a new one every ~10 steps), so the arm is hardly ever
///   starved despite the delay.
#[test]
fn added_network_latency_is_compensated() {
    let server = Server::mowam(&mini(), &[]);
    let proxy = DelayProxy::start(server.socket(), Duration::from_millis(100));
    let (code, out, err) = run_remote(
        &mini(),
        &format!("remote:ws://{}?timeout_ms=10000", proxy.addr),
        &["--duration", "6", "-k", "1", "--quiet"],
    );
    println!("{out}");
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let remote = line(&out, "remote ");
    assert!(
        after(remote, "round trip p50 ") >= 200.0,
        "the proxy is in the path: {remote}"
    );
    let delay = after(line(&out, "inference "), "delay p95 ");
    assert!(delay >= 4.0, "delay p95 {delay} steps:\n{out}");
    let chunks = line(&out, "chunks ");
    let started = before(chunks, " started");
    let skipped = before(chunks, " stale actions skipped");
    assert!(started >= 3, "{chunks}");
    assert!(
        skipped >= 4 * (started - 1),
        "each chunk must start at now − obs_step ≥ 4: {chunks}"
    );
    let steps = before(line(&out, "steps "), " (");
    let starved = after(line(&out, "holds "), "start-up, ");
    assert!(
        starved <= (steps / 10) as f64,
        "starved {starved} of {steps} steps:\n{out}"
    );
    assert_eq!(before(chunks, " late (dropped)"), 0, "{chunks}");
    drop(proxy);
    let (code, _, _) = server.stop();
    assert_eq!(code, 0);
}

// ---------------------------------------------------------------------------------------------
// f. bad input

/// Each bad request gets a text message naming what is wrong, then a close with the code
/// of §6; the server goes on serving fresh clients after each, and counts the failures.
#[test]
fn bad_requests_are_refused_and_the_server_keeps_serving() {
    // 0.08 MiB (83,886 bytes): a tiny request (two 64x64 images, ~25 KB) fits, and so does one
    // with a float32 image (~62 KB) to be refused for its dtype; 100 KB does not.
    let server = Server::mowam(&tiny(), &["--max-message-mb", "0.08"]);
    let addr = server.socket();
    let good = tiny_request();
    let (_, meta) = ws_client(addr, None);
    let max = wire::get(meta.as_map().unwrap(), "max_message_bytes").and_then(wire::unsigned);
    assert_eq!(max, Some((0.08 * 1024.0 * 1024.0) as u64), "{meta:?}");

    let f32_image = wire::NdArray::from_f32(ndarray::Array3::<f32>::zeros((64, 64, 3)).view());
    let bin = |v: &Value| Message::Binary(wire::pack(v).into());
    let cases: Vec<(&str, Message, u16, Vec<&str>)> = vec![
        (
            "malformed msgpack",
            Message::Binary(vec![0x82, 0xc1].into()),
            1008,
            vec!["msgpack"],
        ),
        (
            "trailing bytes",
            Message::Binary([wire::pack(&good), vec![0xc0]].concat().into()),
            1008,
            vec!["msgpack"],
        ),
        (
            "a text request",
            Message::text("{\"prompt\": \"x\"}"),
            1008,
            vec!["binary"],
        ),
        ("not a map", bin(&Value::from(3)), 1008, vec!["map"]),
        (
            "missing view",
            bin(&with_entry(&good, "observation/wrist", None)),
            1008,
            vec!["observation/wrist"],
        ),
        (
            "float images",
            bin(&with_entry(
                &good,
                "observation/agentview",
                Some(f32_image.to_value()),
            )),
            1008,
            vec!["observation/agentview"],
        ),
        (
            "wrong shape",
            bin(&with_entry(
                &good,
                "observation/agentview",
                Some(u8_image(32, 32)),
            )),
            1008,
            vec!["observation/agentview", "32"],
        ),
        (
            "missing state",
            bin(&with_entry(&good, "observation/state", None)),
            1008,
            vec!["observation/state"],
        ),
        (
            "unknown prompt",
            bin(&with_entry(&good, "prompt", Some(Value::from("dance")))),
            1008,
            vec![
                "dance",
                "pick up the red cube",
                "push the blue block to the left",
                "reach the green ball",
            ],
        ),
        (
            "unknown key",
            bin(&with_entry(
                &good,
                "observation/depth",
                Some(Value::from(1)),
            )),
            1008,
            vec!["observation/depth", "observation/state"],
        ),
        (
            "a compressed array",
            bin(&with_entry(
                &good,
                "observation/agentview",
                Some(with_entry(
                    &u8_image(64, 64),
                    "zlib",
                    Some(Value::from(true)),
                )),
            )),
            1008,
            vec!["compressed"],
        ),
        (
            "nesting too deep",
            bin(&with_entry(&good, "mowam/step", Some(nested(20)))),
            1008,
            vec!["msgpack"],
        ),
        (
            "too many values",
            // Alone: with the images it would be over the size limit.
            bin(&Value::Map(vec![(
                Value::from("prompt"),
                Value::Array(vec![Value::Nil; 70_000]),
            )])),
            1008,
            vec!["msgpack"],
        ),
        (
            "a non-finite state",
            bin(&with_entry(
                &good,
                "observation/state",
                Some(state_value(f32::NAN, false)),
            )),
            1008,
            // The reason says "observation state", not the key (§6 asks for the key).
            vec!["state", "NaN"],
        ),
        (
            "a state of the wrong size",
            bin(&with_entry(
                &good,
                "observation/state",
                Some(wire::NdArray::from_f32(ndarray::Array1::<f32>::zeros(7).view()).to_value()),
            )),
            1008,
            vec!["observation/state", "7"],
        ),
        (
            "too many candidates",
            bin(&with_entry(
                &good,
                "mowam/candidates",
                Some(Value::from(100_000)),
            )),
            1008,
            vec!["candidates"],
        ),
    ];
    let bad = cases.len() as u64 + 1;
    for (name, msg, code, needles) in cases {
        let (mut ws, _) = ws_client(addr, None);
        ws.send(msg).unwrap();
        let (text, close) = read_refusal(&mut ws);
        let (got, reason) = close.unwrap_or_else(|| panic!("{name}: close without a code"));
        assert_eq!(got, code, "{name}: {text}");
        for n in needles {
            assert!(
                text.contains(n),
                "{name}: the reason {text:?} does not name {n:?}"
            );
        }
        // The close reason is the text cut to what a close frame carries (possibly empty).
        assert!(
            reason.len() <= 123 && text.starts_with(&reason),
            "{name}: close reason {reason:?} is not the start of {text:?}"
        );
        assert_serves(addr, None, name);
    }

    // Too big: 1009, with or without the text message (§6). (Over 128 KiB, tungstenite's read
    // buffer, see `an_oversized_message_does_not_panic_the_server`.)
    {
        let (mut ws, _) = ws_client(addr, None);
        ws.send(Message::Binary(vec![0u8; 100_000].into())).unwrap();
        let (text, close) = read_refusal(&mut ws);
        assert_eq!(close.map(|c| c.0), Some(1009), "oversized: {text}");
        assert!(text.is_empty() || text.contains("too big"), "{text}");
        assert_serves(addr, None, "an oversized message");
    }

    // Half an HTTP head, then silence (the connection stays open meanwhile).
    let mut half = TcpStream::connect(addr).unwrap();
    half.write_all(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n")
        .unwrap();
    assert_serves(addr, None, "half an HTTP head");

    // Gone mid-request: half a frame (the header promises 20000 bytes), then the socket closes.
    {
        let (mut ws, _) = ws_client(addr, None);
        let mut frame = vec![0x82, 0x80 | 126];
        frame.extend_from_slice(&20_000u16.to_be_bytes());
        frame.extend_from_slice(&[1, 2, 3, 4]); // mask
        frame.extend_from_slice(&[0u8; 500]);
        ws.get_mut().write_all(&frame).unwrap();
        ws.get_mut().shutdown(Shutdown::Both).unwrap();
    }
    assert_serves(addr, None, "a client that left mid-frame");
    // Gone while its request is served: the reply has nowhere to go.
    {
        let (mut ws, _) = ws_client(addr, None);
        ws.send(bin(&good)).unwrap();
        ws.get_mut().shutdown(Shutdown::Both).unwrap();
    }
    assert_serves(addr, None, "a client that left before its reply");
    drop(half);

    let (code, out, err) = server.stop();
    assert_eq!(code, 0, "{err}");
    // Every bad request counted as failed; every assert_serves served (the client that left
    // before its reply may or may not count, as the write of its reply may still succeed).
    let (ok, _, failed, _) = served(&out);
    assert_eq!(failed, bad, "{out}");
    let checks = bad + 3;
    assert!(
        ok == checks || ok == checks + 1,
        "{ok} served, {checks} checks:\n{out}"
    );
}

/// §3: the mowam server reads a connection's next message only after it has written the
/// reply to the previous one, so an observation sent early is answered after it, in order
/// (each reply echoes its `mowam/step`).
#[test]
fn an_early_second_observation_is_answered_in_order() {
    let server = Server::mowam(&tiny(), &[]);
    let addr = server.socket();
    let (mut ws, _) = ws_client(addr, None);
    let req = |step: u64| {
        let v = with_entry(&tiny_request(), "mowam/step", Some(Value::from(step)));
        Message::Binary(wire::pack(&v).into())
    };
    // Both are on the wire before the server can have answered the first.
    ws.write(req(1)).unwrap();
    ws.write(req(2)).unwrap();
    ws.flush().unwrap();
    let mut steps = vec![];
    while steps.len() < 2 {
        match ws.read() {
            Ok(Message::Binary(b)) => {
                let v = wire::unpack(&b).unwrap();
                steps.push(wire::get(v.as_map().unwrap(), "mowam/step").and_then(wire::unsigned));
            }
            Ok(Message::Ping(_) | Message::Pong(_)) => {}
            other => panic!("after {steps:?}: {other:?}"),
        }
    }
    assert_eq!(steps, [Some(1), Some(2)]);
    let (code, out, _) = server.stop();
    assert_eq!(code, 0);
    assert_eq!(served(&out), (2, 1, 0, 0), "{out}");
}

/// Decoders take what other openpi codecs write (§4.1): marker keys as str, a big-endian
/// float32 state; the chunk is the one of the same request in mowam's own encoding.
#[test]
fn other_encodings_of_the_same_request_get_the_same_chunk() {
    let server = Server::mowam(&tiny(), &[]);
    let addr = server.socket();
    let seeded = with_entry(&tiny_request(), "mowam/seed", Some(Value::from(3)));
    let ours = with_entry(&seeded, "observation/state", Some(state_value(0.2, false)));
    let theirs = str_keys(&with_entry(
        &seeded,
        "observation/state",
        Some(state_value(0.2, true)),
    ));
    let actions = |m: &[(Value, Value)]| {
        wire::NdArray::from_value(wire::get(m, "actions").unwrap(), "actions")
            .unwrap()
            .data
    };
    let (a, b) = (reply_to(addr, &ours), reply_to(addr, &theirs));
    assert_eq!(actions(&a), actions(&b));
    let other = with_entry(&ours, "mowam/seed", Some(Value::from(4)));
    assert_ne!(
        actions(&a),
        actions(&reply_to(addr, &other)),
        "the seed is used"
    );
}

/// A message far over the limit (1 MB against 0.08 MiB; beyond tungstenite's 128 KiB read
/// buffer) is closed with 1009 like a small excess, and the server thread that refused it
/// does not panic.
#[test]
fn an_oversized_message_does_not_panic_the_server() {
    let server = Server::mowam(&tiny(), &["--max-message-mb", "0.08"]);
    let addr = server.socket();
    let (mut ws, _) = ws_client(addr, None);
    // The server may close before it has read it all: a failed write is fine.
    let _ = ws.send(Message::Binary(vec![0u8; 1_000_000].into()));
    let (text, close) = read_refusal(&mut ws);
    assert_eq!(close.map(|c| c.0), Some(1009), "{text}");
    assert_serves(addr, None, "a 1 MB message");
    let (code, out, err) = server.stop();
    assert_eq!(code, 0, "{out}{err}");
    assert_eq!(served(&out).2, 1, "{out}");
}

/// Plain HTTP: /healthz answers OK, the websocket path says it is one (400), other paths 404,
/// a broken upgrade 400.
#[test]
fn plain_http_requests_get_their_answers() {
    let server = Server::mowam(&tiny(), &[]);
    let addr = server.socket();
    let (status, body) = http(addr, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    assert_eq!((status, body.as_str()), (200, "OK\n"));
    let (status, body) = http(addr, "GET / HTTP/1.1\r\nHost: x\r\n\r\n");
    assert_eq!(status, 400, "{body}");
    assert!(
        body.ends_with('\n') && body.contains("websocket"),
        "{body:?}"
    );
    let (status, _) = http(addr, "GET /nothing HTTP/1.1\r\nHost: x\r\n\r\n");
    assert_eq!(status, 404);
    let (status, body) = http(
        addr,
        "GET / HTTP/1.1\r\nHost: x\r\nConnection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\n\r\n",
    );
    assert_eq!(status, 400, "no Sec-WebSocket-Key: {body}");
    assert_serves(addr, None, "plain HTTP requests");
    let (code, out, _) = server.stop();
    assert_eq!(code, 0);
    assert_eq!(served(&out).0, 1, "{out}");
}

// ---------------------------------------------------------------------------------------------
// g. API key

/// The body of a refused upgrade, read to its end on a raw socket (whatever the segments).
fn upgrade_refusal(addr: SocketAddr, authorization: Option<&str>) -> (u16, String) {
    let auth = authorization.map_or(String::new(), |a| format!("Authorization: {a}\r\n"));
    http(
        addr,
        &format!(
            "GET / HTTP/1.1\r\nHost: x\r\nConnection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n{auth}\r\n"
        ),
    )
}

/// With --api-key-file, an upgrade without the key or with a wrong one is refused with 401
/// before any inference; /healthz needs no key; the right key is served. The summary counts
/// the one chunk served and the refusals.
#[test]
fn api_key_is_required_before_any_inference() {
    let tmp = tempfile::tempdir().unwrap();
    let key = key_file(tmp.path(), "key", "s3cret-key\n");
    let wrong = key_file(tmp.path(), "wrong", "s3cret-kez\n");
    let server = Server::mowam(&tiny(), &["--api-key-file", key.to_str().unwrap()]);
    let addr = server.socket();

    // What a websocket client sees: the status (its body is checked below, read whole).
    for k in [None, Some("s3cret-kez"), Some("S3CRET-KEY")] {
        let (status, _) = refusal(ws_open(addr, k).unwrap_err());
        assert_eq!(status, 401, "key {k:?}");
    }
    let (status, body) = upgrade_refusal(addr, None);
    assert_eq!(status, 401, "{body}");
    assert!(body.contains("missing") && body.ends_with('\n'), "{body:?}");
    let (status, body) = upgrade_refusal(addr, Some("Api-Key s3cret-kez"));
    assert_eq!(status, 401, "{body}");
    assert!(body.contains("wrong"), "{body}");
    assert_eq!(
        http(addr, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"),
        (200, "OK\n".to_string())
    );

    // The run is refused at start-up: exit 2, naming the refusal.
    let (code, out, err) = run_remote(
        &tiny(),
        &format!("remote:{}?api_key_file={}", server.url(), wrong.display()),
        &["--fast", "--duration", "1", "--quiet"],
    );
    assert_eq!(code, 2, "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("refused the connection") && err.contains("HTTP 401"),
        "{err}"
    );

    assert_serves(addr, Some("s3cret-key"), "the right key");
    let (code, out, err) = server.stop();
    assert_eq!(code, 0, "{err}");
    // One chunk, to the one client let in; six refusals, none of them served.
    assert_eq!(served(&out), (1, 1, 0, 6), "{out}");
}

/// A refused client learns why: the 401's body ("wrong API key") reaches a websocket client
/// that reads the response as tungstenite does (the head and what arrived with it), and so
/// the message of `run`. Repeated, since whether the body arrives with the head is a matter of
/// TCP segments.
#[test]
fn the_refusal_reason_reaches_the_client() {
    let tmp = tempfile::tempdir().unwrap();
    let key = key_file(tmp.path(), "key", "s3cret-key\n");
    let wrong = key_file(tmp.path(), "wrong", "s3cret-kez\n");
    let server = Server::mowam(&tiny(), &["--api-key-file", key.to_str().unwrap()]);
    let addr = server.socket();
    let bodies: Vec<String> = (0..200)
        .map(|_| refusal(ws_open(addr, Some("s3cret-kez")).unwrap_err()).1)
        .collect();
    let missing = bodies
        .iter()
        .filter(|b| !b.contains("wrong API key"))
        .count();
    let (code, _, err) = run_remote(
        &tiny(),
        &format!("remote:{}?api_key_file={}", server.url(), wrong.display()),
        &["--fast", "--duration", "1", "--quiet"],
    );
    assert_eq!(code, 2, "{err}");
    assert_eq!(
        missing, 0,
        "{missing} of 200 refusals reached the client without their reason"
    );
    assert!(err.contains("HTTP 401: wrong API key"), "{err}");
}

/// `run` with the right key file drives the arm through a server that requires it.
#[test]
fn run_with_the_right_api_key_is_served() {
    let tmp = tempfile::tempdir().unwrap();
    let key = key_file(tmp.path(), "key", "  another-key  \n");
    let server = Server::mowam(&tiny(), &["--api-key-file", key.to_str().unwrap()]);
    let (code, out, err) = run_remote(
        &tiny(),
        &format!("remote:{}?api_key_file={}", server.url(), key.display()),
        &["--fast", "--duration", "1", "--quiet"],
    );
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let chunks = line(&out, "chunks ");
    assert!(before(chunks, " produced") > 0, "{chunks}");
    let round_trips = before(line(&out, "remote "), " round trips");
    let (code, summary, _) = server.stop();
    assert_eq!(code, 0);
    let (n, _, failed, refused) = served(&summary);
    assert_eq!(
        (n, failed, refused),
        (round_trips, 0, 0),
        "{summary}\n{out}"
    );
}

// ---------------------------------------------------------------------------------------------
// h. client limit

/// --max-clients 1: a second websocket client gets 503 with a reason while the first is
/// connected, and gets in once the first has left.
#[test]
fn max_clients_refuses_the_next_with_503() {
    let server = Server::mowam(&tiny(), &["--max-clients", "1"]);
    let addr = server.socket();
    let (mut first, _) = ws_client(addr, None);
    let (status, body) = refusal(ws_open(addr, None).unwrap_err());
    assert_eq!(status, 503, "{body}");
    assert!(
        body.contains("--max-clients") && body.contains('1'),
        "{body}"
    );
    // /healthz whatever the load.
    assert_eq!(http(addr, "GET /healthz HTTP/1.1\r\n\r\n").0, 200);
    first.close(None).unwrap();
    while first.read().is_ok() {}
    // The slot frees once the server has seen the close.
    let mut second = None;
    assert!(
        wait_until(EVENT, || {
            second = ws_open(addr, None).ok();
            second.is_some()
        }),
        "the slot never freed"
    );
    let (mut ws, _) = second.unwrap();
    assert!(matches!(ws.read(), Ok(Message::Binary(_))), "metadata");
    ws.send(Message::Binary(wire::pack(&tiny_request()).into()))
        .unwrap();
    assert!(matches!(ws.read(), Ok(Message::Binary(_))), "a reply");
    ws.close(None).unwrap();
    while ws.read().is_ok() {}
    let (code, out, _) = server.stop();
    assert_eq!(code, 0);
    let (_, _, _, refused) = served(&out);
    assert!(refused >= 1, "{out}");
}
