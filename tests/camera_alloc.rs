//! The capture path does not allocate per frame, with a real source (a replayed recording):
//! a counting global allocator counts the allocations made on this test's thread while it does
//! the grabber's work (`ViewSource::next_frame`) and the observation thread's work
//! (`CameraRig::capture` through `pipeline::observe`, with the rig's grabber threads running).

use std::{sync::Arc, time::Duration};

use mowam::{
    bundle::Bundle,
    camera::{
        convert::ResizeMode, replay::ReplaySource, CameraRig, Cameras, FrameStamp, RigInput,
        RigSettings, ViewSource,
    },
    pipeline::{observation_buffer, observe},
    robot::ArmState,
    rt::{Clock, CorePlan, ManualClock, RealClock},
};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{allocations, frees};
#[path = "support/frames_mcap.rs"]
mod frames_mcap;
use frames_mcap::frames_mcap;

const PERIOD_NS: u64 = 50_000_000;

/// A recording of `n` observations of two 64×64 views, every 50 ms, each frame different.
fn recording(dir: &std::path::Path, n: u64) -> std::path::PathBuf {
    frames_mcap(
        dir,
        "frames.mcap",
        &["agentview", "wrist"],
        64,
        (1_000_000_000, PERIOD_NS, n),
        |i, p| (p as u64 * 7 + i * 13) as u8,
    )
}

fn tiny() -> Bundle {
    Bundle::open(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mowam-tiny"))
        .unwrap()
}

#[test]
fn a_replay_source_delivers_frames_without_allocating() {
    let tmp = tempfile::tempdir().unwrap();
    let path = recording(tmp.path(), 60);
    let mut source = ReplaySource::open("agentview", &path, 64, 64, ResizeMode::Stretch).unwrap();
    let manual = ManualClock::new();
    let clock: Arc<dyn Clock> = Arc::new(manual.clone());
    source.attach(&clock).unwrap();
    let mut out = vec![0u8; 64 * 64 * 3];
    // The first frame (and anything lazily set up) outside the count.
    assert!(source
        .next_frame(&mut out, Duration::ZERO)
        .unwrap()
        .is_some());
    let before = allocations() + frees();
    let mut delivered = 0;
    for i in 1..50u64 {
        manual.set(Duration::from_nanos(i * PERIOD_NS));
        let stamp = source
            .next_frame(&mut out, Duration::ZERO)
            .unwrap()
            .unwrap();
        assert_eq!(stamp.sequence, i);
        assert_eq!(stamp.exposure, Duration::from_nanos(i * PERIOD_NS));
        assert_eq!(out[0], (i * 13) as u8, "frame {i}'s pixels");
        delivered += 1;
    }
    let made = allocations() + frees() - before;
    assert_eq!(delivered, 49);
    assert_eq!(
        made, 0,
        "{made} allocations or frees for {delivered} frames"
    );
}

#[test]
fn capturing_observations_from_a_rig_does_not_allocate() {
    let tmp = tempfile::tempdir().unwrap();
    // 10 s of frames: enough for the warm-up and the counted sets on a loaded machine.
    let path = recording(tmp.path(), 200);
    let bundle = tiny();
    let views = ["agentview", "wrist"];
    let inputs = views
        .iter()
        .map(|v| RigInput {
            view: v.to_string(),
            source: Box::new(ReplaySource::open(v, &path, 64, 64, ResizeMode::Stretch).unwrap())
                as Box<dyn ViewSource>,
            reopen: None,
        })
        .collect();
    let mut rig = CameraRig::start(
        inputs,
        64 * 64 * 3,
        RigSettings::default(),
        Duration::from_secs(3600),
        CorePlan::of_process(),
    )
    .unwrap();
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    rig.attach(&clock).unwrap();
    let mut obs = observation_buffer(&bundle.dims);
    let mut stamps = vec![FrameStamp::default(); 2];
    let state = ArmState {
        vector: [0.5; 16],
        len: 8,
        ee_position: [0.0; 3],
        delivering: true,
    };
    let mut sets = 0;
    let take = |rig: &mut CameraRig, obs: &mut _, stamps: &mut [FrameStamp]| loop {
        if let Some(t) = observe(rig, clock.now(), &state, obs, stamps).unwrap() {
            return t;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    for _ in 0..3 {
        take(&mut rig, &mut obs, &mut stamps);
    }
    let before = allocations() + frees();
    let mut last = Duration::ZERO;
    while sets < 20 {
        let t = take(&mut rig, &mut obs, &mut stamps);
        assert!(t > last, "each set is newer than the one before");
        assert_eq!(
            stamps[0].sequence, stamps[1].sequence,
            "both views' frames of one moment"
        );
        last = t;
        sets += 1;
    }
    let made = allocations() + frees() - before;
    assert_eq!(
        made, 0,
        "{made} allocations or frees for {sets} observations"
    );
    assert_eq!(obs.state[0], 0.5);
}
