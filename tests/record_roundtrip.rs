//! Every record kind through a real MCAP file and back; schemas; drops; Drop; bad paths.

use std::{collections::BTreeMap, path::Path, time::Duration};

use mowam::record::{
    read_back, read_recording, topics, ActionSource, ChunkInput, Images, LinkEvent, LogLevel,
    Record, RecordError, RecordOptions, Recorder, SafetyKind,
};
use serde_json::{json, Value};

fn options() -> RecordOptions {
    RecordOptions {
        image_every: 1,
        flush_interval: Duration::from_millis(100),
        ..RecordOptions::default()
    }
}

fn images(views: &[&str], height: u32, width: u32) -> Images {
    let n = views.len() * (height * width * 3) as usize;
    Images {
        views: views.iter().map(|v| v.to_string()).collect(),
        height,
        width,
        data: (0..n).map(|i| (i % 251) as u8).collect(),
    }
}

fn chunk(chunk_id: u64, time_ns: u64) -> Record {
    Record::Chunk {
        chunk_id,
        obs_step: 4,
        time_ns,
        candidates: 3,
        chosen: 2,
        scores: vec![0.25, 0.5, 0.75],
        action: (0..8).map(|i| i as f32).collect(),
        motion: vec![0.5; 2 * 2 * 10],
        horizon: 2,
        action_dim: 4,
        motion_views: vec!["front".into(), "wrist".into()],
        latency_ms: 31.5,
        candidates_action: (0..24).map(|i| i as f32 * 0.5).collect(),
        candidates_motion: vec![0.25; 3 * 2 * 2 * 10],
        noise_seed: 42,
        delay_steps: 2,
        input: Some(ChunkInput {
            state: vec![0.5, 0.25],
            frames: vec![(2_900, 21), (2_950, 22)],
            images: images(&["front", "wrist"], 2, 2),
        }),
    }
}

/// One record of every kind, in time order.
fn one_of_each() -> Vec<Record> {
    vec![
        Record::Link {
            time_ns: 1_000,
            kind: LinkEvent::Connected,
            counter: 0,
        },
        Record::Observation {
            step: 4,
            time_ns: 2_000,
            state: vec![0.1, -0.2, f32::NAN],
            frames: vec![(1_900, 11), (1_950, 12)],
            images: Some(images(&["front", "wrist"], 3, 4)),
            keypoints: vec![],
        },
        Record::Observation {
            step: 5,
            time_ns: 2_500,
            state: vec![0.3],
            frames: vec![],
            images: None,
            keypoints: vec![("front".into(), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])],
        },
        chunk(7, 3_000),
        Record::action(
            4,
            4_000,
            &[1.0, 2.0, 3.0],
            ActionSource::Chunk {
                chunk_id: 7,
                index: 0,
            },
        )
        .unwrap(),
        Record::action(5, 5_000, &[1.5], ActionSource::Hold).unwrap(),
        Record::Safety {
            step: 5,
            time_ns: 5_500,
            kind: SafetyKind::DeltaClipped,
            detail: [0.2, 0.05, 0.0, 0.0],
        },
        Record::Link {
            time_ns: 6_000,
            kind: LinkEvent::FrameRejected,
            counter: 3,
        },
        Record::Log {
            time_ns: 7_000,
            level: LogLevel::Warn,
            text: "chunk 7 was late".into(),
        },
        Record::Summary {
            time_ns: 8_000,
            summary: json!({"steps": 6, "chunks": 1}),
        },
    ]
}

fn messages_on<'a>(msgs: &'a [(String, u64, Value)], topic: &str) -> Vec<&'a (String, u64, Value)> {
    msgs.iter().filter(|m| m.0 == topic).collect()
}

#[test]
fn every_record_kind_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    let sender = recorder.sender();
    for r in one_of_each() {
        sender.try_record(r).unwrap();
    }
    assert!(recorder.is_writing());
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    assert_eq!(stats.malformed, 0);
    assert_eq!(stats.bytes, std::fs::metadata(&path).unwrap().len());
    let expected_counts: BTreeMap<String, u64> = [
        (topics::LINK, 2),
        (topics::OBSERVATION_STATE, 2),
        ("/mowam/camera/front", 1),
        ("/mowam/camera/wrist", 1),
        ("/mowam/camera/front/annotations", 1),
        ("/mowam/camera/wrist/annotations", 1),
        ("/mowam/chunk/input/front", 1),
        ("/mowam/chunk/input/wrist", 1),
        (topics::TCP, 0),
        (topics::CHUNK, 1),
        (topics::ACTION, 2),
        (topics::SAFETY, 1),
        (topics::EVENTS, 3),
        (topics::LOG, 1),
        (topics::SUMMARY, 1),
    ]
    .into_iter()
    .filter(|(_, n)| *n > 0)
    .map(|(t, n)| (t.to_string(), n))
    .collect();
    assert_eq!(stats.messages_per_topic, expected_counts);
    assert!(stats.writer_cpu_ns > 0);
    assert_eq!(recording_format(&path), 2);

    let recording = read_recording(&path).unwrap();
    assert!(recording.complete);
    assert_eq!(recording.stopped_early, None);
    let msgs = read_back(&path).unwrap();
    assert_eq!(msgs.len(), 19);
    let times: Vec<u64> = msgs.iter().map(|m| m.1).collect();
    assert!(
        times.windows(2).all(|w| w[0] <= w[1]),
        "log times follow the records: {times:?}"
    );

    let state = messages_on(&msgs, topics::OBSERVATION_STATE);
    assert_eq!(state[0].1, 2_000);
    assert_eq!(
        state[0].2,
        json!({"step": 4, "state": [0.1f32 as f64, -0.2f32 as f64, null], "frames": [
            {"exposure_ns": 1_900, "sequence": 11},
            {"exposure_ns": 1_950, "sequence": 12},
        ]})
    );

    let wrist = messages_on(&msgs, "/mowam/camera/wrist")[0];
    assert_eq!(wrist.2["encoding"], "rgb8");
    assert_eq!(
        (wrist.2["width"].as_u64(), wrist.2["height"].as_u64()),
        (Some(4), Some(3))
    );
    assert_eq!(wrist.2["step"], 12);
    assert_eq!(wrist.2["frame_id"], "wrist");
    // Each view's image carries its own exposure time; the message's log time is the
    // observation's.
    assert_eq!(wrist.2["timestamp"], json!({"sec": 0, "nsec": 1_950}));
    let data = wrist.2["data"].as_str().unwrap();
    // 36 bytes -> 48 base64 characters; the second view starts at byte 36 of the batch.
    assert_eq!(data.len(), 48);
    assert!(
        data.starts_with("JCUm"),
        "bytes 36, 37, 38 encode as JCUm: {data}"
    );

    let chunk = &messages_on(&msgs, topics::CHUNK)[0].2;
    assert_eq!(chunk["chunk_id"], 7);
    assert_eq!(
        chunk["action"],
        json!([[0.0, 1.0, 2.0, 3.0], [4.0, 5.0, 6.0, 7.0]])
    );
    assert_eq!(chunk["motion"][1][1].as_array().unwrap().len(), 10);
    assert_eq!(chunk["latency_ms"], 31.5);
    // Every candidate, nested [K][H][A] and [K][H][Vm][D], and what replay needs.
    assert_eq!(
        chunk["candidates_action"][2][1],
        json!([10.0, 10.5, 11.0, 11.5])
    );
    assert_eq!(
        chunk["candidates_motion"][2][1][1]
            .as_array()
            .unwrap()
            .len(),
        10
    );
    assert_eq!(chunk["noise_seed"], 42);
    assert_eq!(chunk["delay_steps"], 2);
    assert_eq!(chunk["input_state"], json!([0.5, 0.25]));
    assert_eq!(
        chunk["input_frames"][1],
        json!({"exposure_ns": 2_950, "sequence": 22})
    );
    let input = messages_on(&msgs, "/mowam/chunk/input/wrist")[0];
    assert_eq!(input.1, 3_000, "an input image has its chunk's log time");
    assert_eq!(input.2["timestamp"], json!({"sec": 0, "nsec": 2_950}));
    assert_eq!(input.2["width"], 2);
    // The keypoints of step 5, and the TCP pose only for a state with six values or more.
    assert_eq!(
        state[1].2["keypoints"],
        json!([{"view": "front", "xy": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]}])
    );
    let events = messages_on(&msgs, topics::EVENTS);
    assert!(events[1].2["message"]
        .as_str()
        .unwrap()
        .contains("delta_clipped"));

    let actions = messages_on(&msgs, topics::ACTION);
    assert_eq!(
        actions[0].2,
        json!({"step": 4, "action": [1.0, 2.0, 3.0], "source": "chunk", "chunk_id": 7, "index": 0})
    );
    assert_eq!(
        actions[1].2,
        json!({"step": 5, "action": [1.5], "source": "hold"})
    );

    let safety = &messages_on(&msgs, topics::SAFETY)[0].2;
    assert_eq!(safety["kind"], "delta_clipped");
    let link = messages_on(&msgs, topics::LINK);
    assert_eq!(link[1].2, json!({"kind": "frame_rejected", "counter": 3}));
    let log = &messages_on(&msgs, topics::LOG)[0].2;
    assert_eq!(
        (log["level"].as_u64(), log["message"].as_str()),
        (Some(3), Some("chunk 7 was late"))
    );
    assert_eq!(
        messages_on(&msgs, topics::SUMMARY)[0].2,
        json!({"steps": 6, "chunks": 1})
    );
}

fn recording_format(path: &Path) -> u32 {
    read_recording(path).unwrap().format()
}

#[test]
fn every_channel_is_protobuf_with_a_descriptor_and_its_messages_decode() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("schemas.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    for r in one_of_each() {
        recorder.sender().try_record(r).unwrap();
    }
    recorder.finish().unwrap();
    let recording = read_recording(&path).unwrap();
    // 10 fixed topics, 2 cameras, their annotations, 2 chunk-input topics.
    assert_eq!(
        recording.channels.len(),
        16,
        "{:?}",
        recording.channels.keys()
    );
    for (topic, ch) in &recording.channels {
        assert_eq!(ch.message_encoding, "protobuf", "{topic}");
        assert_eq!(ch.schema_encoding, "protobuf", "{topic}");
        // A FileDescriptorSet that defines the schema's message.
        let set = <prost_types::FileDescriptorSet as prost::Message>::decode(ch.schema.as_slice())
            .unwrap_or_else(|e| panic!("{topic}: schema is not a FileDescriptorSet: {e}"));
        let (package, name) = ch.schema_name.rsplit_once('.').unwrap();
        assert!(
            set.file
                .iter()
                .any(|f| f.package() == package && f.message_type.iter().any(|m| m.name() == name)),
            "{topic}: {} is not in its descriptor",
            ch.schema_name
        );
    }
    assert_eq!(
        recording.channels["/mowam/camera/front"].schema_name,
        "foxglove.RawImage"
    );
    assert_eq!(
        recording.channels["/mowam/camera/front/annotations"].schema_name,
        "foxglove.ImageAnnotations"
    );
    assert_eq!(
        recording.channels[topics::TCP].schema_name,
        "foxglove.FrameTransform"
    );
    assert_eq!(recording.channels[topics::LOG].schema_name, "foxglove.Log");
    assert_eq!(recording.channels[topics::CHUNK].schema_name, "mowam.Chunk");
    assert_eq!(recording.messages.len(), 19);
}

#[test]
fn a_full_channel_drops_and_counts_instead_of_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drops.mcap");
    let opts = RecordOptions {
        channel_capacity: 4,
        ..options()
    };
    let recorder = Recorder::create(&path, opts).unwrap();
    let sender = recorder.sender();
    let total = 5_000u64;
    let started = std::time::Instant::now();
    let accepted = (0..total)
        .filter(|&i| {
            let r = Record::action(i, i, &[0.0; 7], ActionSource::Hold).unwrap();
            sender.try_record(r).is_ok()
        })
        .count() as u64;
    // Never blocked: a burst of 5000 sends into a 4-slot channel takes far less than a second.
    assert!(started.elapsed() < Duration::from_secs(1));
    let dropped = sender.dropped();
    assert!(dropped > 0, "a 5000-record burst into 4 slots drops some");
    assert_eq!(accepted + dropped, total);
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.dropped, dropped);
    assert_eq!(stats.messages_per_topic[topics::ACTION], accepted);
    let msgs = read_back(&path).unwrap();
    let warning = messages_on(&msgs, topics::LOG);
    assert_eq!(warning.len(), 1);
    assert!(warning[0].2["message"]
        .as_str()
        .unwrap()
        .contains(&format!("dropped {dropped}")));
}

fn fails_half_way(path: &Path) -> Result<(), RecordError> {
    let recorder = Recorder::create(path, options())?;
    for r in one_of_each() {
        let _ = recorder.sender().try_record(r);
    }
    // An error path: `recorder` is dropped here without finish().
    Record::action(0, 0, &[0.0; 40], ActionSource::Hold)?;
    unreachable!("the action above is too wide");
}

#[test]
fn dropping_the_recorder_on_an_error_path_still_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dropped.mcap");
    assert!(matches!(
        fails_half_way(&path),
        Err(RecordError::ActionTooWide { .. })
    ));
    let recording = read_recording(&path).unwrap();
    assert!(recording.complete, "summary and footer written by Drop");
    assert_eq!(
        recording.messages.len(),
        19,
        "{:?}",
        recording
            .messages
            .iter()
            .map(|m| &m.topic)
            .collect::<Vec<_>>()
    );
    // A strict reader that needs the footer agrees.
    let buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    assert_eq!(summary.stats.unwrap().message_count, 19);
}

#[test]
fn a_malformed_record_is_skipped_and_logged() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("malformed.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    let mut bad = chunk(1, 10);
    if let Record::Chunk { action, .. } = &mut bad {
        action.pop();
    }
    recorder.sender().try_record(bad).unwrap();
    recorder.sender().try_record(chunk(2, 20)).unwrap();
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.malformed, 1);
    let msgs = read_back(&path).unwrap();
    assert_eq!(messages_on(&msgs, topics::CHUNK).len(), 1);
    let log = &messages_on(&msgs, topics::LOG)[0].2;
    assert!(log["message"]
        .as_str()
        .unwrap()
        .contains("chunk 1: action has 7 values"));
}

#[test]
fn a_missing_directory_is_a_clear_error_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no-such-dir").join("run.mcap");
    let err = Recorder::create(&path, RecordOptions::default()).unwrap_err();
    assert!(matches!(&err, RecordError::Create { path: p, .. } if *p == path));
    let text = err.to_string();
    assert!(text.contains(&path.display().to_string()), "{text}");
    assert!(text.contains("directory exists"), "{text}");
}

#[test]
fn reading_junk_or_nothing_is_an_error_or_empty_never_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    assert!(matches!(read_back(&junk), Err(RecordError::NotMcap { .. })));
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let r = read_recording(&empty).unwrap();
    assert!(r.messages.is_empty() && !r.complete);
    let missing = dir.path().join("missing.mcap");
    assert!(matches!(read_back(&missing), Err(RecordError::Open { .. })));

    // Every prefix of a real recording reads without panicking, and longer prefixes hold at
    // least as many messages.
    let path = dir.path().join("full.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    for r in one_of_each() {
        recorder.sender().try_record(r).unwrap();
    }
    recorder.finish().unwrap();
    let full = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    let mut last = 0;
    for len in (0..full.len()).step_by(7) {
        std::fs::write(&cut, &full[..len]).unwrap();
        let r = read_recording(&cut).unwrap();
        assert!(!r.complete);
        assert!(r.messages.len() >= last, "prefix {len}");
        last = r.messages.len();
    }
}

#[test]
fn episodes_follow_one_another_on_the_recordings_clock() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("episodes.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    let sender = recorder.sender();
    for episode in 0..2u32 {
        sender
            .begin_episode(episode, 100 + u64::from(episode))
            .unwrap();
        // Each episode's clock starts at 0 again.
        for step in 0..3u64 {
            let t = 1_000 + step * 500;
            sender
                .record_observation(step, t, &[0.0], vec![(t - 100, step)], vec![], || None)
                .unwrap();
        }
    }
    recorder.finish().unwrap();
    let msgs = read_back(&path).unwrap();
    let times: Vec<u64> = msgs.iter().map(|m| m.1).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
    let episodes = messages_on(&msgs, topics::EPISODE);
    assert_eq!(episodes.len(), 2);
    assert_eq!(episodes[1].2, json!({"index": 1, "seed": 101}));
    // The second episode starts 1 ms after the first one's last record.
    assert_eq!(episodes[1].1, 2_000 + 1_000_000);
    let states = messages_on(&msgs, topics::OBSERVATION_STATE);
    assert_eq!(states[3].1, 1_001_000 + 2_000);
    assert_eq!(
        states[3].2["frames"][0]["exposure_ns"],
        1_001_000 + 2_000 - 100,
        "exposures move with the episode"
    );
}

/// A recording made before format 2 (`tests/data/record/format1-tiny.mcap`: one second of
/// the tiny bundle, JSON messages) reads into the same JSON view.
#[test]
fn format_1_json_recordings_still_read() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/record/format1-tiny.mcap");
    let recording = read_recording(&path).unwrap();
    assert!(recording.complete);
    assert_eq!(recording.format(), 1);
    assert_eq!(recording.channels[topics::CHUNK].message_encoding, "json");
    let msgs = &recording.messages;
    let image = msgs
        .iter()
        .find(|m| m.topic == "/mowam/camera/agentview")
        .unwrap();
    use base64::Engine as _;
    let pixels = base64::engine::general_purpose::STANDARD
        .decode(image.data["data"].as_str().unwrap())
        .unwrap();
    let (w, h) = (
        image.data["width"].as_u64().unwrap(),
        image.data["height"].as_u64().unwrap(),
    );
    assert_eq!(pixels.len() as u64, w * h * 3);
    let chunk = msgs.iter().find(|m| m.topic == topics::CHUNK).unwrap();
    assert_eq!(chunk.data["chunk_id"], 1);
    assert!(chunk.data["action"][0].is_array(), "[H][A]");
    let actions = msgs.iter().filter(|m| m.topic == topics::ACTION).count();
    assert_eq!(actions, 20);
}

/// The committed Foxglove layout shows topics and fields recordings have: the MoWAM-mini
/// bundles' cameras with their annotations, and chunk fields for the plots.
#[test]
fn the_foxglove_layout_names_recorded_topics_and_fields() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let layout: Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("docs/foxglove-layout.json")).unwrap(),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("layout.mcap");
    let recorder = Recorder::create(&path, options()).unwrap();
    recorder.sender().try_record(chunk(1, 10)).unwrap();
    recorder.finish().unwrap();
    let chunk_view = &read_back(&path).unwrap()[0].2;
    let manifest = std::fs::read_to_string(root.join("models/mowam-mini-v3/mowam.toml")).unwrap();
    let mut panels = 0;
    for (id, panel) in layout["configById"].as_object().unwrap() {
        if let Some(topic) = panel["imageMode"]["imageTopic"].as_str() {
            let view = topic.strip_prefix(topics::CAMERA_PREFIX).unwrap();
            assert!(
                manifest.contains(&format!("\"{view}\"")),
                "{id}: {view} is not a view"
            );
            let ann = format!("{topic}{}", topics::ANNOTATIONS_SUFFIX);
            assert_eq!(
                panel["imageMode"]["annotations"][&ann]["visible"], true,
                "{id}"
            );
            panels += 1;
        }
        for p in panel["paths"].as_array().into_iter().flatten() {
            let value = p["value"].as_str().unwrap();
            let (topic, field) = value.split_once('.').unwrap();
            assert_eq!(topic, topics::CHUNK, "{id}");
            let field = field.split('[').next().unwrap();
            assert!(chunk_view.get(field).is_some(), "{id}: no field {field}");
            panels += 1;
        }
    }
    assert!(panels >= 4);
    let order = layout["layout"].to_string();
    for id in layout["configById"].as_object().unwrap().keys() {
        assert!(order.contains(id), "{id} is not placed in the layout");
    }
}

/// A JPEG camera's images are recorded as JPEG (`foxglove.CompressedImage`) and read back
/// decoded, like raw ones; chunk inputs stay raw.
#[test]
fn images_of_jpeg_sources_are_recorded_as_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jpeg.mcap");
    let (w, h) = (32u32, 24u32);
    let smooth: Vec<u8> = (0..2 * w * h)
        .flat_map(|i| {
            let (x, y) = (i % w, (i / w) % h);
            [(x * 7) as u8, (y * 9) as u8, 128]
        })
        .collect();
    let recorder = Recorder::create(
        &path,
        RecordOptions {
            jpeg_views: vec!["front".into()],
            ..options()
        },
    )
    .unwrap();
    recorder
        .sender()
        .try_record(Record::Observation {
            step: 0,
            time_ns: 5,
            state: vec![0.0],
            frames: vec![(5, 1), (5, 1)],
            images: Some(Images {
                views: vec!["front".into(), "wrist".into()],
                height: h,
                width: w,
                data: smooth.clone(),
            }),
            keypoints: vec![],
        })
        .unwrap();
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.malformed, 0);
    let recording = read_recording(&path).unwrap();
    assert_eq!(
        recording.channels["/mowam/camera/front"].schema_name,
        "foxglove.CompressedImage"
    );
    assert_eq!(
        recording.channels["/mowam/camera/wrist"].schema_name,
        "foxglove.RawImage"
    );
    use base64::Engine as _;
    let front = recording
        .messages
        .iter()
        .find(|m| m.topic == "/mowam/camera/front")
        .unwrap();
    assert_eq!(front.data["format"], "jpeg");
    assert_eq!(
        (front.data["width"].as_u64(), front.data["height"].as_u64()),
        (Some(32), Some(24))
    );
    let pixels = base64::engine::general_purpose::STANDARD
        .decode(front.data["data"].as_str().unwrap())
        .unwrap();
    let per_view = (w * h * 3) as usize;
    let worst = pixels
        .iter()
        .zip(&smooth[..per_view])
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert!(worst <= 24, "JPEG at quality 90 changed a pixel by {worst}");
}
