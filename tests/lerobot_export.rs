//! `export-lerobot` and `collect --format lerobot`: the LeRobot v3.0 layout, its metadata and
//! row counts, the values against the source episodes, and bad inputs (an existing output,
//! foreign and truncated files, a directory of neither format, a recording without its
//! instruction, no ffmpeg). The round trip through LeRobot's own reader is
//! models/tests/test_lerobot_export.py.

mod common;

use std::{
    fs::File,
    path::{Path, PathBuf},
};

use common::{mowam_run, run, tiny};
use mowam::{
    commands::collect::{CollectFormat, CollectRequest},
    dataset::{export, DatasetError, ExportRequest},
    tasks::Task,
};
use parquet::{
    file::reader::{FileReader, SerializedFileReader},
    record::{Field, Row},
};
use serde_json::Value;

/// Frames per reach episode (docs/dataset.md: 100 steps).
const STEPS: usize = 100;

fn collect(out: &Path, format: CollectFormat) -> String {
    mowam::commands::collect::run(&CollectRequest {
        tasks: vec![Task::ReachRedCube],
        episodes: 2,
        seed: 7,
        out: out.to_path_buf(),
        size: 16,
        random_start: 0.0,
        format,
    })
    .unwrap()
}

fn request(input: &Path, out: &Path) -> ExportRequest {
    ExportRequest {
        input: input.to_path_buf(),
        out: out.to_path_buf(),
        force: false,
        fps: None,
        task: None,
    }
}

fn rows(path: &Path) -> Vec<Row> {
    let reader = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
    reader
        .get_row_iter(None)
        .unwrap()
        .map(|r| r.unwrap())
        .collect()
}

fn field<'a>(row: &'a Row, name: &str) -> &'a Field {
    row.get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .map(|(_, f)| f)
        .unwrap_or_else(|| panic!("no column {name} in {row:?}"))
}

fn int(row: &Row, name: &str) -> i64 {
    match field(row, name) {
        Field::Long(v) => *v,
        f => panic!("{name} is {f:?}"),
    }
}

fn floats(row: &Row, name: &str) -> Vec<f32> {
    match field(row, name) {
        Field::ListInternal(l) => l
            .elements()
            .iter()
            .map(|f| match f {
                Field::Float(v) => *v,
                f => panic!("{name} holds {f:?}"),
            })
            .collect(),
        f => panic!("{name} is {f:?}"),
    }
}

fn column_names(path: &Path) -> Vec<String> {
    let reader = SerializedFileReader::new(File::open(path).unwrap()).unwrap();
    reader
        .metadata()
        .file_metadata()
        .schema()
        .get_fields()
        .iter()
        .map(|f| f.name().to_string())
        .collect()
}

fn info(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("meta/info.json")).unwrap()).unwrap()
}

/// Nothing but `keep` in `dir` (no temporary directories left behind).
fn only(dir: &Path, keep: &[&str]) {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let mut want: Vec<String> = keep.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(names, want, "files in {}", dir.display());
}

/// A collect directory of 2 episodes, shared by the tests (made once).
fn source() -> &'static Path {
    static DIR: std::sync::OnceLock<(tempfile::TempDir, PathBuf)> = std::sync::OnceLock::new();
    let (_, p) = DIR.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("demos");
        collect(&p, CollectFormat::Npz);
        (tmp, p)
    });
    p
}

#[test]
fn a_collect_directory_exports_to_the_v3_layout_with_its_values() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("lerobot");
    let report = export(&request(source(), &out)).unwrap();
    assert_eq!(report.summary.episodes, 2);
    assert_eq!(report.summary.frames, 2 * STEPS);
    only(tmp.path(), &["lerobot"]);
    for f in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.images.agentview/chunk-000/file-000.mp4",
        "videos/observation.images.wrist/chunk-000/file-000.mp4",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    only(&out, &["data", "meta", "videos"]);
    let mp4 =
        std::fs::read(out.join("videos/observation.images.wrist/chunk-000/file-000.mp4")).unwrap();
    assert_eq!(&mp4[4..8], b"ftyp", "an MP4 file");

    let info = info(&out);
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["fps"], 20);
    assert_eq!(info["total_episodes"], 2);
    assert_eq!(info["total_frames"], 2 * STEPS);
    assert_eq!(info["total_tasks"], 1);
    assert_eq!(info["chunks_size"], 1000);
    assert_eq!(info["splits"]["train"], "0:2");
    assert_eq!(info["robot_type"], "mowam_sim_panda");
    assert_eq!(
        info["data_path"],
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    );
    assert_eq!(
        info["video_path"],
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    );
    let f = &info["features"];
    assert_eq!(f["observation.state"]["dtype"], "float32");
    assert_eq!(f["observation.state"]["shape"], serde_json::json!([8]));
    assert_eq!(f["observation.state"]["names"][0], "tcp_x");
    assert_eq!(f["action"]["shape"], serde_json::json!([7]));
    assert_eq!(f["action"]["names"][6], "gripper");
    for view in ["agentview", "wrist"] {
        let v = &f[format!("observation.images.{view}")];
        assert_eq!(v["dtype"], "video");
        assert_eq!(v["shape"], serde_json::json!([16, 16, 3]));
        assert_eq!(v["info"]["video.codec"], "h264");
    }
    for k in [
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        assert_eq!(f[k]["shape"], serde_json::json!([1]), "{k}");
    }

    // Frame rows: the same columns as the non-video features, the npz values.
    let data = out.join("data/chunk-000/file-000.parquet");
    assert_eq!(
        column_names(&data),
        [
            "observation.state",
            "action",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index"
        ]
    );
    let frames = rows(&data);
    assert_eq!(frames.len(), 2 * STEPS);
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(source().join("meta.json")).unwrap())
            .unwrap();
    for (e, ep) in meta["episodes"].as_array().unwrap().iter().enumerate() {
        let npz = source().join(ep["file"].as_str().unwrap());
        let mut z = ndarray_npy::NpzReader::new(File::open(&npz).unwrap()).unwrap();
        let state: ndarray::Array2<f32> = z.by_name("state").unwrap();
        let action: ndarray::Array2<f32> = z.by_name("action").unwrap();
        for t in [0, 1, STEPS / 2, STEPS - 1] {
            let row = &frames[e * STEPS + t];
            assert_eq!(int(row, "episode_index"), e as i64);
            assert_eq!(int(row, "frame_index"), t as i64);
            assert_eq!(int(row, "index"), (e * STEPS + t) as i64);
            assert_eq!(int(row, "task_index"), 0);
            assert_eq!(floats(row, "observation.state"), state.row(t).to_vec());
            assert_eq!(floats(row, "action"), action.row(t).to_vec());
            match field(row, "timestamp") {
                Field::Float(ts) => assert!((ts - t as f32 / 20.0).abs() < 1e-6),
                f => panic!("timestamp {f:?}"),
            }
        }
    }

    // Episode rows: lengths, frame ranges and video time ranges.
    let episodes = rows(&out.join("meta/episodes/chunk-000/file-000.parquet"));
    assert_eq!(episodes.len(), 2);
    for (e, row) in episodes.iter().enumerate() {
        assert_eq!(int(row, "episode_index"), e as i64);
        assert_eq!(int(row, "length"), STEPS as i64);
        assert_eq!(int(row, "dataset_from_index"), (e * STEPS) as i64);
        assert_eq!(int(row, "dataset_to_index"), ((e + 1) * STEPS) as i64);
        assert_eq!(int(row, "data/chunk_index"), 0);
        assert_eq!(
            int(row, "videos/observation.images.agentview/file_index"),
            0
        );
        match field(row, "videos/observation.images.agentview/from_timestamp") {
            Field::Double(v) => assert!((v - (e * STEPS) as f64 / 20.0).abs() < 1e-9),
            f => panic!("from_timestamp {f:?}"),
        }
        match field(row, "tasks") {
            Field::ListInternal(l) => {
                assert_eq!(l.elements(), &[Field::Str("reach the red cube".into())])
            }
            f => panic!("tasks {f:?}"),
        }
    }
    let tasks = rows(&out.join("meta/tasks.parquet"));
    assert_eq!(tasks.len(), 1);
    assert_eq!(
        field(&tasks[0], "task"),
        &Field::Str("reach the red cube".into())
    );

    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["action"]["mean"].as_array().unwrap().len(), 7);
    assert_eq!(stats["observation.state"]["count"][0], 2 * STEPS);
    assert_eq!(
        stats["observation.images.agentview"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
}

#[test]
fn an_existing_output_is_refused_without_force_and_replaced_whole_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"mine").unwrap();
    let err = export(&request(source(), &out)).unwrap_err();
    assert!(matches!(err, DatasetError::Request(_)), "{err:?}");
    assert!(err.to_string().contains("--force"), "{err}");
    assert_eq!(std::fs::read(out.join("keep.txt")).unwrap(), b"mine");
    only(tmp.path(), &["ds"]);

    // Through the binary: exit 2, the message, nothing touched.
    let (code, _, stderr) = run(mowam_run().arg("export-lerobot").arg(source()).arg(&out));
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("exists") && stderr.contains("--force"),
        "{stderr}"
    );
    assert!(out.join("keep.txt").is_file());

    let (code, stdout, stderr) = run(mowam_run()
        .arg("export-lerobot")
        .arg(source())
        .arg(&out)
        .arg("--force"));
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(
        stdout.contains("2 episodes, 200 frames at 20 fps"),
        "{stdout}"
    );
    assert!(!out.join("keep.txt").exists(), "replaced whole");
    assert_eq!(info(&out)["total_frames"], 2 * STEPS);
    only(tmp.path(), &["ds"]);

    // An output that is the input (or holds it) is refused even with --force.
    let mut req = request(source(), source());
    req.force = true;
    let err = export(&req).unwrap_err();
    assert!(err.to_string().contains("destroy the input"), "{err}");
    assert!(source().join("meta.json").is_file());
}

#[test]
fn bad_inputs_are_clear_errors_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let check = |input: &Path, want: &[&str]| {
        let err = export(&request(input, &out)).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, DatasetError::Input { .. }),
            "{input:?}: {err:?}"
        );
        for w in want {
            assert!(text.contains(w), "{input:?}: {text:?} lacks {w:?}");
        }
        assert!(!out.exists(), "nothing written for {input:?}");
    };
    // Neither format.
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    check(&empty, &["empty", "neither", "meta.json"]);
    // A foreign file.
    let text = tmp.path().join("notes.mcap");
    std::fs::write(&text, "hello, not a recording\n").unwrap();
    check(&text, &["notes.mcap", "not an MCAP file"]);
    // A recording cut short before its first message.
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, b"\x89MCAP0\r\n").unwrap();
    check(&cut, &["cut.mcap", "no messages"]);
    // Missing input.
    check(&tmp.path().join("nope"), &["nope", "cannot be read"]);
    // A collect directory whose episode file is damaged.
    let broken = tmp.path().join("broken");
    common::copy_dir(source(), &broken);
    std::fs::write(broken.join("episode_00001.npz"), b"PK\x03\x04 truncated").unwrap();
    check(&broken, &["episode_00001.npz"]);
    only(tmp.path(), &["empty", "notes.mcap", "cut.mcap", "broken"]);
    // A meta.json of another format.
    let other = tmp.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("meta.json"), r#"{"format": 7}"#).unwrap();
    check(&other, &["meta.json", "format 7"]);
    // --fps 0 and --task on a collect directory are refused as requests.
    let mut req = request(source(), &out);
    req.fps = Some(0);
    assert!(matches!(export(&req), Err(DatasetError::Request(_))));
    let mut req = request(source(), &out);
    req.task = Some("reach the red cube".into());
    assert!(matches!(export(&req), Err(DatasetError::Request(_))));
}

#[test]
fn without_ffmpeg_the_error_names_the_package_and_nothing_is_left() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    let (code, _, stderr) = run(mowam_run()
        .env("MOWAM_FFMPEG", tmp.path().join("no-such-ffmpeg"))
        .arg("export-lerobot")
        .arg(source())
        .arg(&out));
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("ffmpeg") && stderr.contains("apt-get install ffmpeg"),
        "{stderr}"
    );
    only(tmp.path(), &[]);
}

#[test]
fn collect_writes_the_lerobot_layout_directly() {
    let tmp = tempfile::tempdir().unwrap();
    let direct = tmp.path().join("direct");
    let report = collect(&direct, CollectFormat::Lerobot);
    assert!(
        report.contains("wrote 2 episodes (200 frames) as a LeRobot v3.0 dataset"),
        "{report}"
    );
    only(tmp.path(), &["direct"]);
    let exported = tmp.path().join("exported");
    export(&request(source(), &exported)).unwrap();
    // The same episodes (same seeds) give the same metadata and frame rows either way.
    assert_eq!(info(&direct), info(&exported));
    let data = "data/chunk-000/file-000.parquet";
    assert_eq!(rows(&direct.join(data)), rows(&exported.join(data)));
    // And the videos decode to the same frames: the encoder is deterministic.
    let video = "videos/observation.images.agentview/chunk-000/file-000.mp4";
    assert_eq!(
        std::fs::read(direct.join(video)).unwrap(),
        std::fs::read(exported.join(video)).unwrap()
    );
}

/// Records two short episodes of the tiny bundle in virtual time (an observation per chunk,
/// every 10 steps) with images every other observation.
fn recording(dir: &Path) -> PathBuf {
    let cfg = dir.join("mowam.toml");
    std::fs::write(
        &cfg,
        "[record]\nimage_every = 2\n[safety]\nmax_tracking_error = 1000.0\n",
    )
    .unwrap();
    let path = dir.join("run.mcap");
    let (code, stdout, stderr) = run(mowam_run()
        .args([
            "run",
            "--quiet",
            "--fast",
            "--duration",
            "4",
            "--episodes",
            "2",
        ])
        .arg("--model")
        .arg(tiny())
        .arg("--config")
        .arg(&cfg)
        .arg("--record")
        .arg(&path));
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    path
}

#[test]
fn a_recording_exports_its_observations_with_images_and_needs_its_instruction() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = recording(tmp.path());
    let out = tmp.path().join("ds");
    // The run's instruction (the tiny bundle's first) is in the recording (format 2): no
    // --task needed, and it becomes the dataset's task.
    let recording = mowam::record::read_recording(&rec).unwrap();
    assert_eq!(
        recording.metadata["mowam.policy"]["instruction"],
        "pick up the red cube"
    );
    let (code, stdout, stderr) = run(mowam_run().arg("export-lerobot").arg(&rec).arg(&out));
    assert_eq!(code, 0, "{stdout}{stderr}");
    let tasks = rows(&out.join("meta/tasks.parquet"));
    assert_eq!(
        field(&tasks[0], "task"),
        &Field::Str("pick up the red cube".into())
    );
    let info = info(&out);
    assert_eq!(info["total_episodes"], 2, "{stdout}");
    // Observations with images 20 control steps apart at 20 Hz.
    assert_eq!(info["fps"], 1, "{stdout}");
    let frames = rows(&out.join("data/chunk-000/file-000.parquet"));
    assert_eq!(info["total_frames"], frames.len());
    assert!(!frames.is_empty());

    // Every row is an observation with images whose executed action is the recorded one.
    let mut with_images = std::collections::BTreeSet::new();
    let mut actions = std::collections::BTreeMap::new();
    let mut episode = 0i64;
    let (mut last_obs, mut last_act) = (None, None);
    let mut act_episode = 0i64;
    let mut states = std::collections::BTreeMap::new();
    let mut pending: Option<(i64, u64, u64)> = None;
    for m in &recording.messages {
        if m.topic == mowam::record::topics::OBSERVATION_STATE {
            let step = m.data["step"].as_u64().unwrap();
            if last_obs.is_some_and(|l| step <= l) {
                episode += 1;
            }
            last_obs = Some(step);
            states.insert((episode, step), m.data["state"].clone());
            pending = Some((episode, step, m.log_time));
        } else if m.topic.starts_with(mowam::record::topics::CAMERA_PREFIX) {
            if let Some((e, s, t)) = pending {
                if t == m.log_time {
                    with_images.insert((e, s));
                }
            }
        } else if m.topic == mowam::record::topics::ACTION {
            let step = m.data["step"].as_u64().unwrap();
            if last_act.is_some_and(|l| step <= l) {
                act_episode += 1;
            }
            last_act = Some(step);
            if m.data["source"] == "chunk" {
                actions.insert((act_episode, step), m.data["action"].clone());
            }
        }
    }
    let expected: Vec<_> = with_images
        .iter()
        .filter(|k| actions.contains_key(k))
        .collect();
    assert_eq!(frames.len(), expected.len(), "{stdout}");
    for (row, key) in frames.iter().zip(&expected) {
        assert_eq!(int(row, "episode_index"), key.0);
        let want: Vec<f32> = actions[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(floats(row, "action"), want);
        let want: Vec<f32> = states[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(floats(row, "observation.state"), want);
    }
}
