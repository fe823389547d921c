//! `replay:FILE.mcap` through the real binary and the whole closed loop: a replayed run sees
//! the recorded frames byte for byte at their recorded times; a camera that stops holds the
//! arm and ends the run as a robot fault naming it; bad camera settings are clear start-up
//! errors; `cameras check` measures a source.

mod common;

use std::{collections::BTreeMap, path::Path};

use common::*;
use mowam::record::{read_back, read_recording, topics};

/// Writes a config that records every observation's images, with `extra` appended.
fn config(dir: &Path, extra: &str) -> std::path::PathBuf {
    let path = dir.join("mowam.toml");
    // Tracking out of the way: the tiny bundle's untrained policy can outrun the arm in real
    // time (a tracking fault is exit 6 too), and these tests are about the cameras.
    std::fs::write(
        &path,
        format!("[record]\nimage_every = 1\n[safety]\nmax_tracking_error = 1000.0\n{extra}"),
    )
    .unwrap();
    path
}

/// Records `seconds` of the tiny bundle on the simulated arm with every observation's images
/// (virtual time when `fast`: then only the observations chunks were computed from).
fn record(dir: &Path, name: &str, seconds: &str, fast: bool) -> std::path::PathBuf {
    let out = dir.join(name);
    let cfg = config(dir, "");
    let mut cmd = mowam_run();
    cmd.args(["run", "--quiet", "--duration", seconds, "--record"])
        .arg(&out)
        .arg("--model")
        .arg(tiny())
        .arg("--config")
        .arg(&cfg);
    if fast {
        cmd.arg("--fast");
    }
    let (code, stdout, stderr) = run(&mut cmd);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    out
}

/// `(view → [(exposure ns, base64 pixels)])` of a recording's camera messages.
fn frames(path: &Path) -> BTreeMap<String, Vec<(u64, String)>> {
    let mut out: BTreeMap<String, Vec<(u64, String)>> = BTreeMap::new();
    for (topic, _, body) in read_back(path).unwrap() {
        // `/mowam/camera/<view>`, not its `/annotations`.
        if let Some(view) = topic
            .strip_prefix(topics::CAMERA_PREFIX)
            .filter(|v| !v.contains('/'))
        {
            let t = &body["timestamp"];
            let ns = t["sec"].as_u64().unwrap() * 1_000_000_000 + t["nsec"].as_u64().unwrap();
            let data = body["data"].as_str().unwrap().to_string();
            out.entry(view.to_string()).or_default().push((ns, data));
        }
    }
    out
}

#[test]
fn a_replayed_run_sees_the_recorded_frames_byte_for_byte_at_their_times() {
    let tmp = tempfile::tempdir().unwrap();
    let original = record(tmp.path(), "original.mcap", "2", false);
    let recorded = frames(&original);
    assert_eq!(
        recorded.keys().collect::<Vec<_>>(),
        ["agentview", "wrist"],
        "both views recorded"
    );
    assert!(
        recorded["agentview"].len() >= 20,
        "every observation's images recorded"
    );
    let t0 = recorded.values().flatten().map(|f| f.0).min().unwrap();

    let replayed_path = tmp.path().join("replayed.mcap");
    let cfg = config(tmp.path(), "");
    let (code, stdout, stderr) = run(mowam_run()
        .args(["run", "--quiet", "--duration", "1.5", "--model"])
        .arg(tiny())
        .arg("--cameras")
        .arg(format!("replay:{}", original.display()))
        .arg("--record")
        .arg(&replayed_path)
        .arg("--config")
        .arg(&cfg));
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("camera     agentview: replay:") && stdout.contains("camera agentview"),
        "the header names the source and the summary has the view's line:\n{stdout}"
    );
    let replayed = frames(&replayed_path);
    let mut checked = 0;
    for (view, got) in &replayed {
        let want = &recorded[view];
        assert!(
            got.len() >= 10,
            "{view}: {} observations replayed",
            got.len()
        );
        for (ns, data) in got {
            // The same pixels, exposed at the recorded time relative to the recording's
            // first frame (the replay's clock starts at the episode's zero).
            assert!(
                want.iter().any(|(t, d)| d == data && t - t0 == *ns),
                "{view}: replayed frame at {ns} ns is not a recorded frame at that offset"
            );
            checked += 1;
        }
    }
    assert!(checked >= 20, "{checked} frames checked");
    // The views of each replayed observation keep their recorded spread (here: the same
    // exposure, the simulator renders both views at once).
    let state: Vec<_> = read_back(&replayed_path)
        .unwrap()
        .into_iter()
        .filter(|m| m.0 == topics::OBSERVATION_STATE)
        .collect();
    assert!(!state.is_empty());
    for (_, _, body) in &state {
        let f = body["frames"].as_array().unwrap();
        assert_eq!(f.len(), 2);
        assert_eq!(f[0]["exposure_ns"], f[1]["exposure_ns"], "{body}");
    }
}

#[test]
fn a_camera_that_stops_holds_the_arm_and_ends_the_run_as_a_robot_fault_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let short = record(tmp.path(), "short.mcap", "1", false);
    let cfg = config(
        tmp.path(),
        "[cameras]\nstall_after_ms = 200\nstall_timeout_ms = 1000\n",
    );
    let out = tmp.path().join("stalled.mcap");
    let started = std::time::Instant::now();
    let (code, stdout, stderr) = run(mowam_run()
        .args(["run", "--quiet", "--duration", "30", "--model"])
        .arg(tiny())
        .arg("--cameras")
        .arg(format!("replay:{}", short.display()))
        .arg("--record")
        .arg(&out)
        .arg("--config")
        .arg(&cfg));
    assert_eq!(
        code, 6,
        "a camera that stays away is a robot fault:\n{stdout}\n{stderr}"
    );
    assert!(
        started.elapsed() < std::time::Duration::from_secs(25),
        "the run ended on the stall, not at its duration"
    );
    assert!(
        stderr.contains("camera agentview") || stderr.contains("camera wrist"),
        "{stderr}"
    );
    assert!(
        stderr.contains("no frame for") && stderr.contains("stall_timeout_ms"),
        "{stderr}"
    );
    assert!(
        stderr.contains("stopped delivering"),
        "the stall is reported as it happens:\n{stderr}"
    );
    // Nothing recorded is lost on the fault: the recording is whole and has the episode's
    // actions, the last ones holds.
    let rec = read_recording(&out).unwrap();
    assert!(rec.complete, "the recording was finished");
    let actions = rec
        .messages
        .iter()
        .filter(|m| m.topic == topics::ACTION)
        .count();
    assert!(actions > 10, "{actions} actions recorded");
}

#[test]
fn bad_camera_settings_are_start_up_errors_naming_the_view_and_source() {
    let tmp = tempfile::tempdir().unwrap();
    let check = |extra: &str, args: &[&str], code_wanted: i32, named: &[&str]| {
        let cfg = config(tmp.path(), extra);
        let (code, stdout, stderr) = run(mowam_run()
            .args(["run", "--quiet", "--duration", "1", "--model"])
            .arg(tiny())
            .arg("--config")
            .arg(&cfg)
            .args(args));
        assert_eq!(code, code_wanted, "{extra} {args:?}\n{stdout}\n{stderr}");
        for n in named {
            assert!(
                stderr.contains(n),
                "{extra} {args:?}: {n:?} not in\n{stderr}"
            );
        }
    };
    check(
        "[cameras.front]\nsource = \"replay:x.mcap\"\n",
        &[],
        2,
        &["[cameras.front]", "agentview"],
    );
    check(
        "[cameras.agentview]\nsource = \"replay:x.mcap\"\n",
        &[],
        2,
        &["wrist", "[cameras.wrist]"],
    );
    let missing = tmp.path().join("missing.mcap");
    check(
        "",
        &["--cameras", &format!("replay:{}", missing.display())],
        2,
        &["camera agentview", "missing.mcap"],
    );
    check(
        "",
        &["--fast", "--cameras", "replay:x.mcap"],
        2,
        &["--fast", "real cameras"],
    );
    check("", &["--cameras", "usb:0"], 2, &["usb:0", "v4l2:"]);
    // Not a file: refused at once, not read for ever.
    check(
        "",
        &["--cameras", "replay:/dev/zero"],
        2,
        &["camera agentview", "/dev/zero", "not a regular file"],
    );
    // A V4L2 device that is not there names the view and the path.
    let (code, _, stderr) = run(mowam_run()
        .args(["run", "--quiet", "--duration", "1", "--model"])
        .arg(tiny())
        .args(["--cameras", "v4l2:/dev/video-mowam-none"]));
    assert_ne!(code, 0);
    assert!(
        stderr.contains("camera agentview") && stderr.contains("/dev/video-mowam-none"),
        "{stderr}"
    );
    // A recording without images cannot be replayed, and says how to make one.
    let no_images = tmp.path().join("no-images.mcap");
    let bare = tmp.path().join("bare.toml");
    std::fs::write(&bare, "[record]\nimage_every = 0\n").unwrap();
    let (code, _, stderr) = run(mowam_run()
        .args(["run", "--quiet", "--fast", "--duration", "0.5", "--model"])
        .arg(tiny())
        .arg("--record")
        .arg(&no_images)
        .arg("--config")
        .arg(&bare));
    assert_eq!(code, 0, "{stderr}");
    check(
        "",
        &["--cameras", &format!("replay:{}", no_images.display())],
        2,
        &["camera agentview", "image_every = 1"],
    );
}

#[test]
fn cameras_check_measures_the_rate_and_the_sync_of_a_source() {
    let tmp = tempfile::tempdir().unwrap();
    // Real time: every control period's observation is recorded (virtual time records only
    // the observations chunks were computed from).
    let rec = record(tmp.path(), "check.mcap", "3", false);
    let (code, stdout, stderr) = run(mowam_run()
        .args(["cameras", "check", "--seconds", "1.5", "--model"])
        .arg(tiny())
        .arg("--cameras")
        .arg(format!("replay:{}", rec.display())));
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    for view in ["agentview", "wrist"] {
        let line = stdout
            .lines()
            .skip_while(|l| !l.trim_start().starts_with(view))
            .nth(1)
            .unwrap_or_else(|| panic!("no {view} line:\n{stdout}"));
        // The recording is at the bundle's 20 Hz: the measured rate is near it even on a
        // loaded machine (frames are due by the clock; a late check still counts them).
        let fps: f64 = line
            .split(" fps")
            .next()
            .and_then(|s| s.rsplit(", ").next())
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or_else(|| panic!("no fps in {line:?}"));
        assert!((10.0..=25.0).contains(&fps), "{view}: {fps} fps\n{stdout}");
    }
    assert!(stdout.contains("frame sets"), "{stdout}");
    // The list command works with or without devices.
    let (code, stdout, _) = run(mowam_run().args(["cameras"]));
    assert_eq!(code, 0);
    assert!(!stdout.is_empty());
}
