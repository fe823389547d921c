//! `models/tests/live_client.py` (a Foxglove WebSocket client) as a child process whose JSON
//! lines the test waits on. Included by the live-view tests:
//! `#[path = "support/live_client.rs"] mod live_client;` (after `mod common;`).
#![allow(dead_code)]

use std::{
    io::{BufRead, BufReader, Read},
    net::SocketAddr,
    process::{Child, Command, Stdio},
    sync::{
        mpsc::{self, Receiver, RecvTimeoutError},
        Arc, Mutex,
    },
    time::{Duration, Instant},
};

use serde_json::Value;

/// A running `live_client.py` and every line it printed so far.
pub struct LiveClient {
    child: Child,
    lines: Receiver<Value>,
    /// Every event read so far, in order.
    pub seen: Vec<Value>,
    stderr: Arc<Mutex<String>>,
}

impl LiveClient {
    /// Starts the client on the live view at `addr` with extra options (`--slow 0.5`, `--show
    /// TOPIC`, ...). `python` is the project's `.venv` Python (`common::python()`, which fails
    /// with "run scripts/setup.sh" when it is missing).
    pub fn spawn(
        python: &std::path::Path,
        repo: &std::path::Path,
        addr: SocketAddr,
        args: &[&str],
    ) -> Self {
        let script = repo.join("models/tests/live_client.py");
        assert!(script.exists(), "{} is missing", script.display());
        let mut child = Command::new(python)
            .arg(&script)
            .arg(format!("ws://{addr}"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start live_client.py");
        let (tx, lines) = mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let v = serde_json::from_str(&line)
                    .unwrap_or_else(|_| serde_json::json!({"event": "unparsed", "line": line}));
                if tx.send(v).is_err() {
                    break;
                }
            }
        });
        let stderr = Arc::new(Mutex::new(String::new()));
        let sink = stderr.clone();
        let mut err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        Self {
            child,
            lines,
            seen: Vec::new(),
            stderr,
        }
    }

    /// What the client printed on stderr (a traceback, when it failed).
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Reads events until one satisfies `pred` (checking those already seen first), or fails
    /// the test after `timeout` naming `what` and what the client printed.
    pub fn wait_for(
        &mut self,
        what: &str,
        timeout: Duration,
        pred: impl FnMut(&Value) -> bool,
    ) -> Value {
        match self.try_wait_for(what, timeout, pred) {
            Some(v) => v,
            None => panic!(
                "live client: no {what} within {timeout:?}; it printed:\n{}\nstderr:\n{}",
                self.dump(),
                self.stderr()
            ),
        }
    }

    /// As [`wait_for`](Self::wait_for), but `None` after `timeout`; fails the test when the
    /// client has ended.
    pub fn try_wait_for(
        &mut self,
        what: &str,
        timeout: Duration,
        mut pred: impl FnMut(&Value) -> bool,
    ) -> Option<Value> {
        if let Some(v) = self.seen.iter().find(|v| pred(v)) {
            return Some(v.clone());
        }
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(v) => {
                    self.seen.push(v.clone());
                    if pred(&v) {
                        return Some(v);
                    }
                }
                Err(RecvTimeoutError::Timeout) => return None,
                Err(RecvTimeoutError::Disconnected) => panic!(
                    "live client ended before {what} ({:?}); it printed:\n{}\nstderr:\n{}",
                    self.child.try_wait(),
                    self.dump(),
                    self.stderr()
                ),
            }
        }
    }

    /// Reads what has arrived without waiting.
    pub fn drain(&mut self) {
        while let Ok(v) = self.lines.try_recv() {
            self.seen.push(v);
        }
    }

    /// Waits until the client has sent a subscription for every topic in `topics`.
    pub fn wait_subscribed(&mut self, topics: &[String], timeout: Duration) {
        for t in topics {
            self.wait_for(&format!("subscription to {t}"), timeout, |v| {
                v["event"] == "subscribed" && v["topic"] == t.as_str()
            });
        }
    }

    /// Events of kind `event` seen so far.
    pub fn events(&self, event: &str) -> Vec<&Value> {
        self.seen.iter().filter(|v| v["event"] == event).collect()
    }

    /// Messages of `topic` printed so far (`--show TOPIC`).
    pub fn messages(&self, topic: &str) -> Vec<&Value> {
        self.seen
            .iter()
            .filter(|v| v["event"] == "message" && v["topic"] == topic)
            .map(|v| &v["message"])
            .collect()
    }

    /// The latest per-topic counts line, topic → messages received.
    pub fn last_counts(&self) -> Option<&serde_json::Map<String, Value>> {
        self.seen
            .iter()
            .rev()
            .find(|v| v["event"] == "counts")
            .and_then(|v| v["counts"].as_object())
    }

    /// Whether the process is still running.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    fn dump(&self) -> String {
        self.seen
            .iter()
            .map(|v| {
                let s = v.to_string();
                if s.chars().count() > 300 {
                    format!("{}…", s.chars().take(300).collect::<String>())
                } else {
                    s
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for LiveClient {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A protobuf JSON number: uint64 fields come as strings (proto3's JSON mapping), fields at
/// their default value are absent (0).
pub fn json_u64(v: &Value) -> u64 {
    match v {
        Value::Null => 0,
        Value::String(s) => s.parse().unwrap_or_else(|_| panic!("not a number: {s}")),
        other => other
            .as_u64()
            .unwrap_or_else(|| panic!("not a u64: {other}")),
    }
}
