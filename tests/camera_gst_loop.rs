//! The whole closed loop on real GStreamer cameras: two `videotestsrc` views of different sizes,
//! formats and rates feed the tiny bundle on the simulated arm through the real binary; the run
//! summary reports each view's exposure → observation latency, and the recorded observations
//! show what the test patterns must look like after the bundle's resize.
#![cfg(feature = "gstreamer")]

mod common;

use base64::Engine as _;
use common::*;
use mowam::record::{read_back, topics};

#[path = "support/smpte.rs"]
mod smpte;
use smpte::SMPTE_TOP;

#[test]
fn two_gstreamer_cameras_drive_the_closed_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("cameras.toml");
    // agentview: RGB 320x240 at 30 fps, SMPTE bars; wrist: YUY2 160x120 at 15 fps, one colour.
    std::fs::write(
        &cfg,
        r#"[record]
image_every = 1

# The tiny policy, shown test patterns, asks for more than the arm follows; not under test.
[safety]
max_tracking_error = 1000.0

[cameras.agentview]
source = "gst:videotestsrc is-live=true pattern=smpte ! video/x-raw,format=RGB,width=320,height=240,framerate=30/1 ! appsink name=mowam"

[cameras.wrist]
source = "gst:videotestsrc is-live=true pattern=solid-color foreground-color=0xff2080c0 ! video/x-raw,format=YUY2,width=160,height=120,framerate=15/1 ! appsink name=mowam"
"#,
    )
    .unwrap();
    let out = tmp.path().join("gst.mcap");
    let (code, stdout, stderr) = run(mowam_run()
        .args(["run", "--quiet", "--duration", "3", "--model"])
        .arg(tiny())
        .arg("--config")
        .arg(&cfg)
        .arg("--record")
        .arg(&out));
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("camera     agentview: gst:"), "{stdout}");
    for view in ["agentview", "wrist"] {
        let line = stdout
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("camera {view}")))
            .unwrap_or_else(|| panic!("no summary line for {view}:\n{stdout}"));
        assert!(line.contains("exposure -> observation p50"), "{line}");
        let observations: u64 = line
            .split(" observations")
            .next()
            .and_then(|s| s.rsplit(' ').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{line}"));
        assert!(observations >= 10, "{view}: {line}");
    }
    assert!(stdout.contains("chunks"), "the policy ran:\n{stdout}");

    // What the policy saw: the patterns, fitted to 64x64.
    let msgs = read_back(&out).unwrap();
    let image = |view: &str| {
        let m = msgs
            .iter()
            .rev()
            .find(|m| m.0 == format!("{}{view}", topics::CAMERA_PREFIX))
            .unwrap_or_else(|| panic!("no {view} image recorded"));
        assert_eq!(
            (m.2["width"].as_u64(), m.2["height"].as_u64()),
            (Some(64), Some(64))
        );
        base64::engine::general_purpose::STANDARD
            .decode(m.2["data"].as_str().unwrap())
            .unwrap()
    };
    let px = |img: &[u8], x: usize, y: usize| {
        let i = (y * 64 + x) * 3;
        [img[i], img[i + 1], img[i + 2]]
    };
    let near = |got: [u8; 3], want: [u8; 3], tol: u8| {
        got.iter().zip(want).all(|(&g, w)| g.abs_diff(w) <= tol)
    };
    let bars = image("agentview");
    for (b, want) in SMPTE_TOP.iter().enumerate() {
        // The centre of bar b (each 64/7 px wide after the stretch), in the top third.
        let x = (b * 64 + 32) / 7;
        let got = px(&bars, x, 10);
        assert!(
            near(got, *want, 2),
            "bar {b} at x={x}: {got:?}, want {want:?}"
        );
    }
    // YUY2 (BT.601 limited range) back to RGB: within 3 grey levels of 0x2080c0.
    let wrist = image("wrist");
    for (x, y) in [(0, 0), (32, 32), (63, 63)] {
        let got = px(&wrist, x, y);
        assert!(near(got, [0x20, 0x80, 0xc0], 3), "wrist ({x},{y}): {got:?}");
    }
    // Each view carries its own exposure time: different rates, so not always equal, and
    // within the sync tolerance (half of 1/30 s) of each other.
    let mut spreads = Vec::new();
    for m in msgs.iter().filter(|m| m.0 == topics::OBSERVATION_STATE) {
        let f = m.2["frames"].as_array().unwrap();
        let t = |i: usize| f[i]["exposure_ns"].as_u64().unwrap() as i64;
        spreads.push((t(0) - t(1)).abs());
    }
    assert!(spreads.len() >= 10);
    assert!(
        spreads.iter().all(|&s| s <= 16_666_667),
        "every set within half a frame: {spreads:?}"
    );
}
