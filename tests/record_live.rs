//! The live view (`run --live`): a Foxglove WebSocket client (`models/tests/live_client.py`,
//! Python `websockets` + protobuf, in `.venv`) decodes what the recorder serves, with and
//! without a file; a stalled viewer loses live messages, never recorded ones, and holds
//! nothing up; a port in use fails at start-up before the file is touched.

mod common;

#[path = "support/live_client.rs"]
mod live_client;

use std::{
    collections::BTreeMap,
    path::Path,
    time::{Duration, Instant},
};

use common::{python, repo};
use live_client::{json_u64, LiveClient};
use mowam::record::{
    read_back, read_recording, topics, ActionSource, ChunkInput, Images, LinkEvent, LogLevel,
    Record, RecordOptions, Recorder, SafetyKind,
};
use serde_json::json;

/// Long enough for a loaded machine; every wait ends at its event.
const WAIT: Duration = Duration::from_secs(60);

const VIEWS: [&str; 2] = ["front", "wrist"];
const H: u32 = 4;
const A: u32 = 3;
const K: u32 = 2;
const D: usize = 10;

fn options(live: &str) -> RecordOptions {
    RecordOptions {
        image_every: 1,
        flush_interval: Duration::from_millis(100),
        live: Some(live.into()),
        ..RecordOptions::default()
    }
}

fn images(height: u32, width: u32, seed: u8) -> Images {
    let n = VIEWS.len() * (height * width * 3) as usize;
    Images {
        views: VIEWS.iter().map(|v| v.to_string()).collect(),
        height,
        width,
        data: (0..n).map(|i| (i as u8).wrapping_add(seed)).collect(),
    }
}

fn observation(step: u64, with_images: bool) -> Record {
    Record::Observation {
        step,
        time_ns: step * 50_000_000,
        // TCP position, rotation vector, two finger positions.
        state: vec![0.4, 0.0, 0.3, 3.1, 0.0, 0.0, 0.04, -0.04],
        frames: vec![(step * 50_000_000, step), (step * 50_000_000 + 1, step)],
        images: with_images.then(|| images(8, 12, step as u8)),
        keypoints: VIEWS
            .iter()
            .map(|v| (v.to_string(), [2.0, 3.0, 6.0, 3.0, 4.0, 1.0]))
            .collect(),
    }
}

fn chunk(chunk_id: u64, obs_step: u64) -> Record {
    let (h, a, k, vm) = (H as usize, A as usize, K as usize, VIEWS.len());
    Record::Chunk {
        chunk_id,
        obs_step,
        time_ns: obs_step * 50_000_000 + 1_000,
        candidates: K,
        chosen: 1,
        scores: vec![0.25, 0.75],
        action: (0..h * a).map(|i| i as f32).collect(),
        motion: vec![0.5; h * vm * D],
        horizon: H,
        action_dim: A,
        motion_views: VIEWS.iter().map(|v| v.to_string()).collect(),
        latency_ms: 12.5,
        candidates_action: (0..k * h * a).map(|i| i as f32 * 0.5).collect(),
        candidates_motion: vec![0.25; k * h * vm * D],
        noise_seed: 4242 + chunk_id,
        delay_steps: 2,
        input: Some(ChunkInput {
            state: vec![0.4, 0.0, 0.3, 3.1, 0.0, 0.0, 0.04, -0.04],
            frames: vec![(7, 1), (8, 1)],
            images: images(8, 12, 9),
        }),
    }
}

/// One record of each kind (chunk `chunk_id` computed from `step`, an action playing its
/// row 1 at step + 1).
fn one_of_each(step: u64, chunk_id: u64) -> Vec<Record> {
    vec![
        observation(step, true),
        chunk(chunk_id, step),
        Record::action(
            step + 1,
            (step + 1) * 50_000_000,
            &[0.1, 0.2, 0.3],
            ActionSource::Chunk { chunk_id, index: 1 },
        )
        .unwrap(),
        Record::action(
            step + 2,
            (step + 2) * 50_000_000,
            &[0.0; 3],
            ActionSource::Hold,
        )
        .unwrap(),
        Record::Safety {
            step: step + 2,
            time_ns: (step + 2) * 50_000_000,
            kind: SafetyKind::GripperClipped,
            detail: [1.2, 1.0, 0.0, 0.0],
        },
        Record::Link {
            time_ns: (step + 2) * 50_000_000,
            kind: LinkEvent::FrameRejected,
            counter: chunk_id,
        },
        Record::Log {
            time_ns: (step + 2) * 50_000_000,
            level: LogLevel::Info,
            text: format!("log line {chunk_id}"),
        },
    ]
}

/// Every topic [`one_of_each`] produces.
fn all_topics() -> Vec<String> {
    let mut t: Vec<String> = [
        topics::OBSERVATION_STATE,
        topics::TCP,
        topics::CHUNK,
        topics::ACTION,
        topics::SAFETY,
        topics::LINK,
        topics::EVENTS,
        topics::LOG,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for v in VIEWS {
        t.push(format!("{}{v}", topics::CAMERA_PREFIX));
        t.push(format!(
            "{}{v}{}",
            topics::CAMERA_PREFIX,
            topics::ANNOTATIONS_SUFFIX
        ));
        t.push(format!("{}{v}", topics::CHUNK_INPUT_PREFIX));
    }
    t
}

fn send_all(rec: &Recorder, records: Vec<Record>) {
    let sender = rec.sender();
    for r in records {
        sender.try_record(r).expect("the channel has room");
    }
}

/// Channels are advertised when their first message arrives: sends one record of each kind,
/// waits for the client's subscriptions, then sends chunks until the client has decoded one
/// (its subscription has reached the server): from then on it sees what is sent.
fn connect_viewer(rec: &Recorder, client: &mut LiveClient) {
    client.wait_for("connection", WAIT, |v| v["event"] == "connected");
    send_all(rec, one_of_each(0, 1));
    client.wait_subscribed(&all_topics(), WAIT);
    let deadline = Instant::now() + WAIT;
    for id in 10.. {
        send_all(rec, vec![chunk(id, 0)]);
        let got = client.try_wait_for("a chunk", Duration::from_millis(200), |v| {
            v["event"] == "message" && v["topic"] == topics::CHUNK
        });
        if got.is_some() {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "the client never got a chunk:\n{:?}",
            client.seen
        );
    }
}

fn viewer_decodes_what_is_recorded(path: Option<&Path>) {
    let rec = Recorder::open(path, options("127.0.0.1:0")).unwrap();
    let addr = rec.live_addr().expect("a live address");
    assert_ne!(addr.port(), 0, "port 0 picks a free port and reports it");
    let mut client = LiveClient::spawn(
        &python(),
        &repo(),
        addr,
        &[
            "--show",
            topics::CHUNK,
            "--show",
            topics::ACTION,
            "--interval",
            "0.1",
        ],
    );
    connect_viewer(&rec, &mut client);

    send_all(&rec, one_of_each(20, 777));
    let chunk = client.wait_for("chunk 777", WAIT, |v| {
        v["event"] == "message"
            && v["topic"] == topics::CHUNK
            && json_u64(&v["message"]["chunk_id"]) == 777
    })["message"]
        .clone();
    assert_eq!(json_u64(&chunk["obs_step"]), 20);
    assert_eq!(json_u64(&chunk["candidates"]), u64::from(K));
    assert_eq!(json_u64(&chunk["chosen"]), 1);
    assert_eq!(json_u64(&chunk["noise_seed"]), 4242 + 777);
    assert_eq!(json_u64(&chunk["delay_steps"]), 2);
    assert_eq!(chunk["scores"], json!([0.25, 0.75]));
    assert_eq!(chunk["action"].as_array().unwrap().len(), (H * A) as usize);
    assert_eq!(
        chunk["candidates_action"].as_array().unwrap().len(),
        (K * H * A) as usize
    );
    assert_eq!(
        chunk["candidates_motion"].as_array().unwrap().len(),
        K as usize * H as usize * VIEWS.len() * D
    );
    assert_eq!(chunk["motion_views"], json!(VIEWS));
    assert_eq!(chunk["input_state"].as_array().unwrap().len(), 8);
    assert_eq!(chunk["input_frames"].as_array().unwrap().len(), 2);
    let action = client.wait_for("the action of chunk 777", WAIT, |v| {
        v["event"] == "message"
            && v["topic"] == topics::ACTION
            && json_u64(&v["message"]["chunk_id"]) == 777
    });
    assert_eq!(action["message"]["source"], "chunk");
    assert_eq!(json_u64(&action["message"]["index"]), 1);
    assert_eq!(json_u64(&action["message"]["step"]), 21);
    // The images and their annotations arrive too (counted, decoded without error).
    for v in VIEWS {
        let cam = format!("{}{v}", topics::CAMERA_PREFIX);
        let ann = format!("{cam}{}", topics::ANNOTATIONS_SUFFIX);
        client.wait_for(&format!("messages on {cam} and {ann}"), WAIT, |e| {
            e["event"] == "counts"
                && e["counts"][&cam].as_u64().unwrap_or(0) >= 1
                && e["counts"][&ann].as_u64().unwrap_or(0) >= 1
        });
    }
    assert!(client.is_running(), "stderr:\n{}", client.stderr());
    let errors: Vec<_> = client.events("error");
    assert!(errors.is_empty(), "the client could not decode: {errors:?}");

    let stats = rec.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    assert_eq!(stats.malformed, 0);
    assert!(stats.live_clients >= 1, "{stats:?}");
    let sent_chunks = stats.messages_per_topic[topics::CHUNK];
    match path {
        Some(path) => {
            let recording = read_recording(path).unwrap();
            assert!(recording.complete);
            let msgs = read_back(path).unwrap();
            let mut counts = BTreeMap::new();
            for m in &msgs {
                *counts.entry(m.0.clone()).or_insert(0u64) += 1;
            }
            assert_eq!(
                counts, stats.messages_per_topic,
                "the file holds every message"
            );
            for t in all_topics() {
                assert!(counts.get(&t).copied().unwrap_or(0) >= 2, "{t}: {counts:?}");
            }
            assert!(msgs
                .iter()
                .any(|m| m.0 == topics::CHUNK && m.2["chunk_id"] == 777));
            assert_eq!(stats.bytes, std::fs::metadata(path).unwrap().len());
        }
        None => {
            assert_eq!(stats.bytes, 0);
            assert!(sent_chunks >= 3, "{stats:?}");
        }
    }
}

#[test]
fn a_viewer_decodes_what_the_file_holds() {
    let dir = tempfile::tempdir().unwrap();
    viewer_decodes_what_is_recorded(Some(&dir.path().join("run.mcap")));
}

#[test]
fn a_live_only_recorder_serves_without_a_file() {
    viewer_decodes_what_is_recorded(None);
}

#[test]
fn a_stalled_viewer_loses_live_messages_never_recorded_ones() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flood.mcap");
    let rec = Recorder::open(
        Some(&path),
        RecordOptions {
            channel_capacity: 200_000,
            ..options("127.0.0.1:0")
        },
    )
    .unwrap();
    let addr = rec.live_addr().unwrap();
    let mut client = LiveClient::spawn(
        &python(),
        &repo(),
        addr,
        &["--slow", "0.2", "--interval", "0.1"],
    );
    client.wait_for("connection", WAIT, |v| v["event"] == "connected");
    send_all(&rec, one_of_each(0, 1));
    client.wait_subscribed(&all_topics(), WAIT);

    // A flood: 2000 observations with 2 images of 48×64 each (18 KB per image), 20 chunks,
    // 20 000 actions, in much less than a second of sending.
    let mut records = Vec::new();
    let mut sent_images = 0u64;
    for step in 1..=20_000u64 {
        if step % 10 == 0 {
            let mut obs = observation(step, false);
            if let Record::Observation { images: i, .. } = &mut obs {
                *i = Some(images(48, 64, step as u8));
            }
            records.push(obs);
            sent_images += 1;
        }
        if step % 1000 == 0 {
            records.push(chunk(step, step));
        }
        let source = ActionSource::Chunk {
            chunk_id: step / 1000 * 1000,
            index: (step % 4) as u32,
        };
        records.push(Record::action(step, step * 50_000_000, &[0.0, 0.1, 0.2], source).unwrap());
    }
    let sent = records.len();
    let t0 = Instant::now();
    send_all(&rec, records);
    let send_time = t0.elapsed();
    // The viewer is still stalled (connected, reading one frame per 0.2 s) when the run ends.
    assert!(client.is_running(), "stderr:\n{}", client.stderr());
    let t1 = Instant::now();
    let stats = rec.finish().unwrap();
    let finish_time = t1.elapsed();
    client.drain();
    let received: u64 = client
        .last_counts()
        .map(|c| c.values().filter_map(|v| v.as_u64()).sum())
        .unwrap_or(0);
    eprintln!(
        "flood: {sent} records sent in {send_time:?}; finish() took {finish_time:?}; \
         {} messages written; writer CPU {:.2} s; live_dropped {}; the stalled viewer got \
         {received} messages",
        stats.messages_per_topic.values().sum::<u64>(),
        stats.writer_cpu_ns as f64 * 1e-9,
        stats.live_dropped
    );
    // The writer never waited on the viewer: everything is in the file.
    assert_eq!(stats.dropped, 0, "{stats:?}");
    assert_eq!(stats.malformed, 0);
    let camera = format!("{}front", topics::CAMERA_PREFIX);
    assert_eq!(stats.messages_per_topic[&camera], sent_images + 1);
    assert_eq!(stats.messages_per_topic[topics::ACTION], 20_000 + 2);
    let msgs = read_back(&path).unwrap();
    assert_eq!(
        msgs.len() as u64,
        stats.messages_per_topic.values().sum::<u64>()
    );
    assert_eq!(
        msgs.iter().filter(|m| m.0 == camera).count() as u64,
        sent_images + 1
    );
    assert!(read_recording(&path).unwrap().complete);
    // finish() does not wait for the stalled viewer to catch up (it would take minutes at a
    // frame per 0.2 s).
    assert!(
        finish_time < Duration::from_secs(20),
        "finish() took {finish_time:?} with a stalled viewer connected"
    );
    // The live view lost messages (in mowam's queue, counted, or in the server's per-client
    // queue) rather than holding anything up.
    let written = stats.messages_per_topic.values().sum::<u64>();
    assert!(
        stats.live_dropped > 0 || received < written,
        "the stalled viewer got all {written} messages?"
    );
}

#[test]
fn a_port_in_use_is_a_clear_error_and_touches_no_file() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let fresh = dir.path().join("new.mcap");
    let e = Recorder::open(Some(&fresh), options(&format!("127.0.0.1:{port}"))).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("in use"), "{msg}");
    assert!(
        msg.contains(&port.to_string()),
        "the message names the port: {msg}"
    );
    assert!(!fresh.exists(), "nothing is created at the path");
    // An existing file is not truncated either.
    let old = dir.path().join("old.mcap");
    std::fs::write(&old, b"keep me").unwrap();
    assert!(Recorder::open(Some(&old), options(&format!("127.0.0.1:{port}"))).is_err());
    assert_eq!(std::fs::read(&old).unwrap(), b"keep me");
    // A live-only recorder fails the same way.
    let e = Recorder::open(None, options(&format!("127.0.0.1:{port}"))).unwrap_err();
    assert!(e.to_string().contains("in use"), "{e}");
    drop(taken);
}

#[test]
fn mowam_run_live_serves_a_viewer_end_to_end() {
    use std::io::BufRead;
    let mut child = common::mowam_run()
        .current_dir(repo())
        .args(["run", "--model"])
        .arg(common::tiny())
        .args(["--duration", "6", "--live", "127.0.0.1:0"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start mowam-run");
    // With progress on, the address is printed to stderr at start.
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    let addr: std::net::SocketAddr = loop {
        let mut line = String::new();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "the run ended before printing its live address:\n{seen}"
        );
        seen.push_str(&line);
        if let Some(rest) = line.trim().strip_prefix("live") {
            let url = rest.split_whitespace().next().unwrap_or("");
            break url
                .trim_start_matches("ws://")
                .parse()
                .unwrap_or_else(|e| panic!("not an address in {line:?}: {e}"));
        }
    };
    // Keep draining stderr (the progress line) so the run never blocks on it.
    std::thread::spawn(move || {
        let mut sink = String::new();
        while stderr.read_line(&mut sink).unwrap_or(0) > 0 {
            sink.clear();
        }
    });
    let mut client = LiveClient::spawn(
        &python(),
        &repo(),
        addr,
        &[
            "--count",
            "2",
            "--topic",
            topics::CHUNK,
            "--show",
            topics::CHUNK,
        ],
    );
    client.wait_for("two chunks from the run", WAIT, |v| v["event"] == "done");
    let chunk = &client.messages(topics::CHUNK)[0];
    assert!(json_u64(&chunk["horizon"]) > 0 && json_u64(&chunk["candidates"]) >= 1);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "mowam-run failed:\n{stdout}");
    assert!(
        stdout.contains("viewer(s) connected") && !stdout.contains(" 0 viewer(s)"),
        "the report counts the viewer:\n{stdout}"
    );
}
