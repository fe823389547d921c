//! Chrome / Perfetto trace files (`--trace FILE.json`) of the profiled stages.
//!
//! The JSON object format: complete (`"ph": "X"`) events with microsecond `ts`/`dur`, one
//! `tid` per thread and `thread_name` metadata, loadable in ui.perfetto.dev and
//! chrome://tracing.

use std::path::Path;

use serde_json::{json, Value};

use super::{ProfilingError, Sample};

/// The trace document for `samples`.
pub fn chrome_trace(samples: &[Sample], threads: &[(u32, String)], dropped: u64) -> Value {
    let mut events: Vec<Value> = threads
        .iter()
        .map(|(tid, name)| {
            json!({"name": "thread_name", "ph": "M", "pid": 1, "tid": tid, "args": {"name": name}})
        })
        .collect();
    events
        .push(json!({"name": "process_name", "ph": "M", "pid": 1, "args": {"name": "mowam-run"}}));
    events.extend(samples.iter().map(|s| {
        json!({
            "name": s.stage.name(),
            "cat": if s.stage.in_runtime() { "onnxruntime" } else { "mowam" },
            "ph": "X",
            "pid": 1,
            "tid": s.thread,
            "ts": s.start_ns as f64 / 1e3,
            "dur": s.dur_ns as f64 / 1e3,
        })
    }));
    json!({
        "traceEvents": events,
        "displayTimeUnit": "ms",
        "otherData": {"producer": "mowam-run", "version": env!("CARGO_PKG_VERSION"), "dropped_samples": dropped},
    })
}

/// Writes the trace of `samples` to `path`.
pub fn write_chrome_trace(
    path: &Path,
    samples: &[Sample],
    threads: &[(u32, String)],
    dropped: u64,
) -> Result<(), ProfilingError> {
    let doc = chrome_trace(samples, threads, dropped);
    let bytes = serde_json::to_vec(&doc).map_err(|e| ProfilingError::Write {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    })?;
    // Whole or not at all: a full disk must not leave a truncated trace.
    crate::output::write_atomic("--trace", path, &bytes).map_err(ProfilingError::Output)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profiling::Stage;

    #[test]
    fn events_carry_microseconds_and_thread_names() {
        let s = [Sample {
            stage: Stage::Encoder,
            thread: 3,
            start_ns: 1_500,
            dur_ns: 2_000_000,
        }];
        let doc = chrome_trace(&s, &[(3, "mowam-infer".into())], 0);
        let ev = doc["traceEvents"].as_array().unwrap();
        let x = ev.iter().find(|e| e["ph"] == "X").unwrap();
        assert_eq!(x["name"], "encoder");
        assert_eq!(x["ts"], 1.5);
        assert_eq!(x["dur"], 2000.0);
        assert_eq!(x["cat"], "onnxruntime");
        let m = ev.iter().find(|e| e["name"] == "thread_name").unwrap();
        assert_eq!(m["args"]["name"], "mowam-infer");
    }
}
