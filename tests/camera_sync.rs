//! Multi-view sync with real sources at different rates: two replayed cameras (30 and 15 fps,
//! free-running, offset) form frame sets within half the faster frame period; a camera that
//! lags by more than that has its sets rejected and counted against it, and none reaches the
//! policy.

use std::{path::Path, sync::Arc, time::Duration};

#[path = "support/frames_mcap.rs"]
mod frames_mcap;
use frames_mcap::frames_mcap;
use mowam::{
    camera::{
        convert::ResizeMode, replay::ReplaySource, CameraRig, Cameras, FrameStamp, RigInput,
        RigSettings, ViewSource,
    },
    rt::{Clock, CorePlan, RealClock},
};

/// A recording of one view: `n` 16×16 frames every `period`, the first at `first` (ns), each
/// frame's first byte its index.
fn one_view(dir: &Path, view: &str, first: u64, period: u64, n: u64) -> std::path::PathBuf {
    frames_mcap(
        dir,
        &format!("{view}.mcap"),
        &[view],
        16,
        (first, period, n),
        |i, p| if p == 0 { i as u8 } else { 0 },
    )
}

fn rig(sources: &[(&str, &Path)]) -> CameraRig {
    let inputs = sources
        .iter()
        .map(|(view, path)| RigInput {
            view: view.to_string(),
            source: Box::new(ReplaySource::open(view, path, 16, 16, ResizeMode::Stretch).unwrap())
                as Box<dyn ViewSource>,
            reopen: None,
        })
        .collect();
    CameraRig::start(
        inputs,
        16 * 16 * 3,
        RigSettings::default(),
        Duration::from_secs(3600),
        CorePlan::of_process(),
    )
    .unwrap()
}

/// Captures every 5 ms for `watch`, returning each accepted set's stamps.
fn sets(rig: &mut CameraRig, watch: Duration) -> Vec<Vec<FrameStamp>> {
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    rig.attach(&clock).unwrap();
    let mut out = vec![0u8; 2 * 16 * 16 * 3];
    let mut stamps = vec![FrameStamp::default(); 2];
    let mut taken = Vec::new();
    while clock.now() < watch {
        if rig.capture(clock.now(), &mut out, &mut stamps).unwrap() {
            // The pixels are the stamped frames'.
            assert_eq!(out[0] as u64, stamps[0].sequence % 256);
            assert_eq!(out[16 * 16 * 3] as u64, stamps[1].sequence % 256);
            taken.push(stamps.clone());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    taken
}

#[test]
fn two_free_running_cameras_at_different_rates_form_sets_within_half_a_frame() {
    let tmp = tempfile::tempdir().unwrap();
    // 30 fps from t = 1 s; 15 fps from t = 1 s + 10 ms: never exposed together.
    let fast = one_view(tmp.path(), "agentview", 1_000_000_000, 33_333_333, 90);
    let slow = one_view(tmp.path(), "wrist", 1_010_000_000, 66_666_667, 45);
    let mut rig = rig(&[("agentview", &fast), ("wrist", &slow)]);
    let tolerance = rig.tolerance();
    assert_eq!(
        tolerance,
        Duration::from_nanos(33_333_333 / 2),
        "half the faster period"
    );
    let taken = sets(&mut rig, Duration::from_millis(2500));
    assert!(taken.len() >= 10, "{} sets in 2.5 s", taken.len());
    for s in &taken {
        let spread = s[0].exposure.abs_diff(s[1].exposure);
        assert!(spread <= tolerance, "{s:?}: spread {spread:?}");
    }
    // Sets follow the slower camera: each new set has a new wrist frame.
    assert!(taken
        .windows(2)
        .all(|w| w[1][1].sequence > w[0][1].sequence));
    let c = rig.counters();
    assert_eq!(c[0].sync_rejections + c[1].sync_rejections, 0, "{c:?}");
}

#[test]
fn a_lagging_camera_has_its_sets_rejected_and_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let front = one_view(tmp.path(), "agentview", 1_000_000_000, 33_333_333, 60);
    let wrist = one_view(tmp.path(), "wrist", 1_000_000_000, 33_333_333, 60);
    // The wrist camera's frames reach us 200 ms after their exposure: older than anything the
    // other view still holds (its last four frames span 100 ms), so no set lines up.
    let inputs = [("agentview", &front), ("wrist", &wrist)]
        .iter()
        .map(|(view, path)| {
            let mut src = ReplaySource::open(view, path, 16, 16, ResizeMode::Stretch).unwrap();
            if *view == "wrist" {
                src.set_transport_delay(Duration::from_millis(200));
            }
            RigInput {
                view: view.to_string(),
                source: Box::new(src) as Box<dyn ViewSource>,
                reopen: None,
            }
        })
        .collect();
    let mut rig = CameraRig::start(
        inputs,
        16 * 16 * 3,
        RigSettings::default(),
        Duration::from_secs(3600),
        CorePlan::of_process(),
    )
    .unwrap();
    let taken = sets(&mut rig, Duration::from_millis(1500));
    assert!(
        taken.is_empty(),
        "no set of frames 0.1 s apart reaches the policy: {taken:?}"
    );
    let c = rig.counters();
    assert!(
        c[1].sync_rejections > 0,
        "counted against the lagging view: {c:?}"
    );
    assert_eq!(c[0].sync_rejections, 0, "{c:?}");
}
