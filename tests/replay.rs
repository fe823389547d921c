//! `mowam-run replay`: a recorded run computed again from its recorded observations is bit
//! for bit the recorded one (virtual and real time, inpainting, several episodes); another
//! bundle's differences are measured; recordings replay cannot use are refused clearly.

mod common;

use std::{collections::BTreeMap, path::Path};

use common::*;
use mowam::record::{ChunkInput, Images, Record, RecordOptions, Recorder};
use serde_json::Value;

/// Records a run of `model` (K = 2, inpainting) and returns the file.
fn record(dir: &Path, model: &Path, extra: &[&str]) -> std::path::PathBuf {
    let out = dir.join("run.mcap");
    let (code, stdout, stderr) = run(mowam_run()
        .args([
            "run",
            "--quiet",
            "--candidates",
            "2",
            "--transition",
            "inpaint",
        ])
        .args(extra)
        .arg("--model")
        .arg(model)
        .arg("--record")
        .arg(&out));
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    out
}

/// Replays `rec` (with `model`, if given) and returns the JSON report.
fn replay(dir: &Path, rec: &Path, model: Option<&Path>) -> (Value, String) {
    let json = dir.join(format!("report-{}.json", model.is_some()));
    let _ = std::fs::remove_file(&json);
    let mut cmd = mowam_run();
    cmd.arg("replay").arg(rec).arg("--json").arg(&json);
    if let Some(m) = model {
        cmd.arg("--model").arg(m);
    }
    let (code, stdout, stderr) = run(&mut cmd);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (report, stdout)
}

#[test]
fn a_virtual_time_run_of_two_episodes_replays_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = record(
        tmp.path(),
        &tiny(),
        &["--fast", "--duration", "3", "--episodes", "2"],
    );
    let (r, stdout) = replay(tmp.path(), &rec, None);
    let chunks = r["chunks"].as_u64().unwrap();
    assert!(chunks >= 4, "{stdout}");
    assert_eq!(r["compared"], chunks);
    assert_eq!(r["identical"], chunks, "{stdout}");
    assert_eq!(r["same_choice"], chunks);
    assert_eq!(r["same_bundle"], true);
    assert_eq!(r["max_action_diff"], 0.0);
    assert!(
        stdout.contains(&format!("identical  {chunks}/{chunks}")),
        "{stdout}"
    );
}

#[test]
fn a_real_time_run_replays_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = record(tmp.path(), &tiny(), &["--duration", "2"]);
    let (r, stdout) = replay(tmp.path(), &rec, None);
    let chunks = r["chunks"].as_u64().unwrap();
    assert!(chunks >= 1, "{stdout}");
    assert_eq!(r["identical"], chunks, "{stdout}");
}

#[test]
fn another_bundle_is_compared_not_required_to_match() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = record(tmp.path(), &tiny(), &["--fast", "--duration", "2"]);
    // The same graphs with other weights: the tiny bundle with its denoiser's bias nudged is
    // too much work here; a bundle whose manifest differs (its digest) with the same graphs
    // must replay identically yet be reported as another bundle, and a perturbed noise seed
    // is what makes chunks differ.
    let (_keep, copy) = copy_tiny();
    edit_manifest(&copy, |m| {
        m.replacen("name = ", "name = \"renamed\"\n# was: ", 1)
    });
    let (r, stdout) = replay(tmp.path(), &rec, Some(&copy));
    assert_eq!(r["same_bundle"], false, "{stdout}");
    assert_eq!(r["identical"], r["compared"], "same graphs: {stdout}");
    assert!(stdout.contains("another bundle"), "{stdout}");

    // A recording whose noise seeds were changed: every chunk differs, and by how much is
    // measured (action ADE, choice agreement).
    let bumped = tmp.path().join("bumped.mcap");
    rewrite_chunks(&rec, &bumped, |c| {
        if let Record::Chunk { noise_seed, .. } = c {
            *noise_seed += 1000;
        }
    });
    let (r, stdout) = replay(tmp.path(), &bumped, None);
    assert_eq!(r["identical"], 0, "{stdout}");
    assert!(r["action_ade"].as_f64().unwrap() > 0.0, "{stdout}");
    assert!(r["motion_ade"].as_f64().unwrap() > 0.0, "{stdout}");
}

/// Copies a recording, changing every chunk record with `edit` (replay then computes the
/// chunks the edited record describes; `noise_seed` is read from the record).
fn rewrite_chunks(src: &Path, dst: &Path, edit: impl Fn(&mut Record)) {
    let recording = mowam::record::read_recording(src).unwrap();
    let recorder = Recorder::create(
        dst,
        RecordOptions {
            metadata: recording
                .metadata
                .iter()
                .filter(|(k, _)| k.as_str() != "mowam.run")
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
            channel_capacity: 1 << 16,
            ..RecordOptions::default()
        },
    )
    .unwrap();
    let sender = recorder.sender();
    let by_time: BTreeMap<(String, u64), &Value> = recording
        .messages
        .iter()
        .map(|m| ((m.topic.clone(), m.log_time), &m.data))
        .collect();
    for m in &recording.messages {
        if m.topic != mowam::record::topics::CHUNK {
            continue;
        }
        let mut rec = chunk_record(&m.data, m.log_time, &by_time);
        edit(&mut rec);
        sender.try_record(rec).unwrap();
    }
    recorder.finish().unwrap();
}

fn floats(v: &Value) -> Vec<f32> {
    let mut out = Vec::new();
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            x => out.push(x.as_f64().map_or(f32::NAN, |f| f as f32)),
        }
    }
    walk(v, &mut out);
    out
}

/// A chunk record rebuilt from its JSON view and its input images.
fn chunk_record(c: &Value, time_ns: u64, by_time: &BTreeMap<(String, u64), &Value>) -> Record {
    use base64::Engine as _;
    let views: Vec<String> = ["agentview", "wrist"]
        .iter()
        .filter(|v| by_time.contains_key(&(format!("/mowam/chunk/input/{v}"), time_ns)))
        .map(|v| v.to_string())
        .collect();
    let mut data = Vec::new();
    let (mut h, mut w) = (0, 0);
    for v in &views {
        let img = by_time[&(format!("/mowam/chunk/input/{v}"), time_ns)];
        h = img["height"].as_u64().unwrap() as u32;
        w = img["width"].as_u64().unwrap() as u32;
        data.extend(
            base64::engine::general_purpose::STANDARD
                .decode(img["data"].as_str().unwrap())
                .unwrap(),
        );
    }
    let u = |k: &str| c[k].as_u64().unwrap();
    Record::Chunk {
        chunk_id: u("chunk_id"),
        obs_step: u("obs_step"),
        time_ns,
        candidates: u("candidates") as u32,
        chosen: u("chosen") as u32,
        scores: floats(&c["scores"]),
        action: floats(&c["action"]),
        motion: floats(&c["motion"]),
        horizon: u("horizon") as u32,
        action_dim: u("action_dim") as u32,
        motion_views: c["motion_views"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect(),
        latency_ms: 1.0,
        candidates_action: floats(&c["candidates_action"]),
        candidates_motion: floats(&c["candidates_motion"]),
        noise_seed: u("noise_seed"),
        delay_steps: u("delay_steps") as u32,
        input: Some(ChunkInput {
            state: floats(&c["input_state"]),
            frames: vec![],
            images: Images {
                views,
                height: h,
                width: w,
                data,
            },
        }),
    }
}

#[test]
fn recordings_replay_cannot_use_are_refused_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = record(tmp.path(), &tiny(), &["--fast", "--duration", "2"]);
    let expect_refusal = |path: &Path, model: Option<&Path>, needle: &str| {
        let mut cmd = mowam_run();
        cmd.arg("replay").arg(path);
        if let Some(m) = model {
            cmd.arg("--model").arg(m);
        }
        let (code, stdout, stderr) = run(&mut cmd);
        assert_eq!(code, 2, "{path:?}: {stdout}\n{stderr}");
        assert!(
            stderr.contains(needle),
            "{path:?}: wanted {needle:?} in:\n{stderr}"
        );
    };

    // Recorded with a bundle of other dims: a state of another size.
    let other_dims = tmp.path().join("dims.mcap");
    rewrite_chunks(&rec, &other_dims, |c| {
        if let Record::Chunk { input: Some(i), .. } = c {
            i.state.push(0.0);
        }
    });
    expect_refusal(&other_dims, None, "state_dim");
    // ... and images of another size.
    let other_size = tmp.path().join("size.mcap");
    rewrite_chunks(&rec, &other_size, |c| {
        if let Record::Chunk { input: Some(i), .. } = c {
            i.images.height *= 2;
            i.images.data.extend(i.images.data.clone());
        }
    });
    expect_refusal(&other_size, None, "the bundle takes");

    // Not MCAP; an MCAP file from another program; one without the policy metadata.
    let foreign = tmp.path().join("foreign.mcap");
    std::fs::write(&foreign, b"not an mcap file at all").unwrap();
    expect_refusal(&foreign, None, "not an MCAP file");
    let other_program = tmp.path().join("other.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&other_program).unwrap(),
        ))
        .unwrap();
        let schema = w
            .add_schema("other.Thing", "protobuf", b"\x0a\x00")
            .unwrap();
        let ch = w
            .add_channel(schema, "/thing", "protobuf", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            b"\x08\x01",
        )
        .unwrap();
        w.finish().unwrap();
    }
    expect_refusal(&other_program, None, "other.Thing");
    let bare = tmp.path().join("bare.mcap");
    Recorder::create(&bare, RecordOptions::default())
        .unwrap()
        .finish()
        .unwrap();
    expect_refusal(&bare, None, "mowam.policy");
    // A recording made before format 2 (JSON messages, chunks without their inputs).
    expect_refusal(
        &repo().join("tests/data/record/format1-tiny.mcap"),
        None,
        "recording format 2",
    );
}

#[test]
fn a_recording_cut_short_replays_what_it_holds_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = record(tmp.path(), &tiny(), &["--fast", "--duration", "3"]);
    let bytes = std::fs::read(&rec).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (r, stdout) = replay(tmp.path(), &cut, None);
    assert!(r["stopped_early"].is_string(), "{stdout}");
    assert!(stdout.contains("incomplete"), "{stdout}");
    assert_eq!(r["identical"], r["compared"], "{stdout}");
}
