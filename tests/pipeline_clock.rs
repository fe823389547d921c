//! The threaded pipeline under an injected clock: the test moves virtual time tick by tick,
//! so it can make inference arbitrarily slow or observations arbitrarily old without sleeping
//! for real, and check that the arm holds, never plays past a chunk's horizon, and never uses an
//! observation older than the limit.

mod common;

use std::{
    sync::{
        atomic::{AtomicBool, AtomicU64, Ordering},
        Arc,
    },
    time::Duration,
};

use common::*;
use mowam::{
    bundle::Bundle,
    camera::{CameraError, Cameras, FrameStamp, ViewCounters},
    engine::{Engine, EngineConfig},
    pipeline::{
        MakeProducer, Pipeline, PipelineConfig, PipelineSpec, Producer, SafetyConfig, Timing,
        Transition,
    },
    policy::Policy,
    record::{RecordOptions, Recorder},
    robot::sim::{sim_pair, SimCameras},
    rt::{Clock, ManualClock},
    sim::SimConfig,
};

/// Cameras that block while the gate is closed, like a camera driver that stalls.
struct GatedCameras {
    inner: SimCameras,
    open: Arc<AtomicBool>,
    captures: Arc<AtomicU64>,
}

impl Cameras for GatedCameras {
    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        self.inner.attach(clock)
    }

    fn capture(
        &mut self,
        now: Duration,
        out: &mut [u8],
        stamps: &mut [FrameStamp],
    ) -> Result<bool, CameraError> {
        while !self.open.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(1));
        }
        self.captures.fetch_add(1, Ordering::SeqCst);
        self.inner.capture(now, out, stamps)
    }

    fn counters(&self) -> Vec<ViewCounters> {
        self.inner.counters()
    }

    fn describe(&self) -> Vec<String> {
        self.inner.describe()
    }
}

struct Rig {
    pipeline: Pipeline,
    clock: ManualClock,
    timing: Timing,
    open: Arc<AtomicBool>,
    captures: Arc<AtomicU64>,
    recorder: Recorder,
    _tmp: tempfile::TempDir,
}

fn rig(max_observation_age: Duration) -> Rig {
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    let m = bundle.manifest.clone();
    let lang = bundle.instructions[0].language.clone();
    let b = bundle.clone();
    let make: MakeProducer =
        Box::new(move || Producer::new(Policy::load(b, &engine)?, lang, 1, Transition::Switch, 5));
    let sim = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        ..SimConfig::default()
    };
    let (arm, cams) = sim_pair(sim, 0).unwrap();
    let open = Arc::new(AtomicBool::new(true));
    let captures = Arc::new(AtomicU64::new(0));
    let cameras = GatedCameras {
        inner: cams,
        open: open.clone(),
        captures: captures.clone(),
    };
    // Virtual time: a long period costs nothing and keeps the start-up delay check (real
    // inference time against the period) clear of a loaded machine.
    let timing = Timing {
        period: Duration::from_millis(100),
        execute: m.control.execute,
        horizon: m.action.horizon,
    };
    let tmp = tempfile::tempdir().unwrap();
    let recorder =
        Recorder::create(&tmp.path().join("clock.mcap"), RecordOptions::default()).unwrap();
    let clock = ManualClock::new();
    let shared: Arc<dyn Clock> = Arc::new(clock.clone());
    let pipeline = Pipeline::start(
        PipelineSpec {
            timing,
            ..mowam::plan::pipeline_spec(
                &bundle,
                m.control.rate_hz,
                PipelineConfig {
                    max_observation_age,
                    ..PipelineConfig::default()
                },
                // The tiny policy asks for more motion than the arm follows; not under test.
                SafetyConfig {
                    max_tracking_error: 1e3,
                    ..SafetyConfig::default()
                },
            )
            .unwrap()
        },
        make,
        Box::new(arm),
        Box::new(cameras),
        shared,
        Some(recorder.sender()),
    )
    .unwrap();
    Rig {
        pipeline,
        clock,
        timing,
        open,
        captures,
        recorder,
        _tmp: tmp,
    }
}

impl Rig {
    /// Moves virtual time to `step` and runs its tick, giving the other threads `real` of real
    /// time afterwards.
    fn tick(&mut self, step: u64, real: Duration) {
        self.clock.set(self.timing.deadline(step));
        self.pipeline.control.tick(step);
        if !real.is_zero() {
            std::thread::sleep(real);
        }
    }

    /// Runs the tick of `step` and gives the other threads `real` (the camera its frame), then
    /// holds virtual time still until inference has delivered what was asked of it, however
    /// slow this machine is, so a chunk never arrives past its horizon because the test raced
    /// on; a tick that asked for nothing moves on at once.
    fn tick_and_let_inference_deliver(&mut self, step: u64, real: Duration) {
        self.tick(step, real);
        let progress = self.pipeline.progress.clone();
        let delivered = wait_until(Duration::from_secs(120), || {
            progress.chunks_waiting() > 0 || !progress.inference_pending()
        });
        assert!(delivered, "step {step}: inference never delivered");
    }
}

#[test]
fn a_stalled_camera_makes_the_arm_hold_on_stale_observations_then_recovers() {
    let mut r = rig(Duration::from_millis(200));
    let mut step = 1;
    // Steady state: virtual time moves one period per ~15 ms of real time, or slower while
    // inference has not delivered.
    while r.pipeline.progress.read().1 < 3 {
        r.tick_and_let_inference_deliver(step, Duration::from_millis(15));
        step += 1;
        assert!(step < 500, "no chunk arrived");
    }
    // The camera stalls. Its last frame ages while virtual time runs 3 s (60 steps) on.
    r.open.store(false, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(50));
    let frozen = r.captures.load(Ordering::SeqCst);
    let started_at_stall = r.pipeline.progress.read().1;
    for _ in 0..60 {
        r.tick(step, Duration::from_millis(3));
        step += 1;
    }
    assert_eq!(
        r.captures.load(Ordering::SeqCst),
        frozen,
        "the camera really stalled"
    );
    // At most the chunk already in flight may start; nothing computed from the stale frame.
    assert!(r.pipeline.progress.read().1 <= started_at_stall + 1);
    // The camera comes back: fresh frames, chunks flow again.
    r.open.store(true, Ordering::SeqCst);
    let resumed_from = r.pipeline.progress.read().1;
    let deadline = step + 400;
    while r.pipeline.progress.read().1 < resumed_from + 2 {
        r.tick_and_let_inference_deliver(step, Duration::from_millis(15));
        step += 1;
        assert!(
            step < deadline,
            "chunks did not resume after the camera came back"
        );
    }
    let report = r.pipeline.finish(step, Duration::ZERO).unwrap();
    r.recorder.finish().unwrap();
    assert!(report.stale_observations >= 1, "{report:?}");
    assert!(
        report.executor.starvations >= 1,
        "the arm held while starved: {report:?}"
    );
}

#[test]
fn when_inference_falls_behind_the_arm_holds_and_never_plays_past_a_horizon() {
    // Observations may be old here (virtual time races); this test is about the horizon.
    let mut r = rig(Duration::from_secs(3600));
    // Three times: let a chunk start, then race 100 steps of virtual time ahead in well under
    // a millisecond, far faster than any inference: the chunk runs out at its horizon and the
    // arm must hold for the rest.
    let mut step = 1;
    for round in 0..3 {
        let started = r.pipeline.progress.read().1;
        let first = step;
        while r.pipeline.progress.read().1 == started {
            r.tick_and_let_inference_deliver(step, Duration::ZERO);
            step += 1;
            assert!(step < first + 500, "round {round}: no chunk started");
        }
        for _ in 0..100 {
            r.tick(step, Duration::ZERO);
            step += 1;
        }
    }
    let path = r.recorder.path().to_path_buf();
    let report = r.pipeline.finish(step, Duration::ZERO).unwrap();
    r.recorder.finish().unwrap();
    assert!(report.executor.starvations >= 3 * (100 - 32), "{report:?}");
    assert!(report.executor.chunks_started >= 3, "{report:?}");
    let actions: Vec<serde_json::Value> = mowam::record::read_back(&path)
        .unwrap()
        .into_iter()
        .filter(|(t, _, _)| t == "/mowam/action")
        .map(|(_, _, v)| v)
        .collect();
    assert_eq!(actions.len() as u64, step - 1, "one record per tick");
    let mut played = 0;
    for a in &actions {
        match a["source"].as_str() {
            Some("chunk") => {
                played += 1;
                assert!(
                    a["index"].as_u64().unwrap() < 32,
                    "played past the horizon: {a}"
                );
            }
            Some("hold") => {}
            other => panic!("unexpected source {other:?} in {a}"),
        }
    }
    assert!(played > 0, "some chunk actions were played");
}
