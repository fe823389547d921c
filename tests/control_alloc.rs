//! The control thread must not allocate in steady state: a counting global allocator counts
//! allocations made on this test's thread while it runs the real pipeline's control ticks
//! (inference worker, observation and robot threads running, recording on, the stage
//! profiler installed as `mowam-run` installs it), and the same with the live view on (`run
//! --live`), without a viewer and with `models/tests/live_client.py` subscribed to everything.

mod common;

use std::{sync::Arc, time::Duration};

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{
        MakeProducer, Pipeline, PipelineConfig, PipelineSpec, Producer, SafetyConfig, Timing,
        Transition,
    },
    policy::Policy,
    profiling::{self, Profiler, Stage},
    record::{topics, RecordOptions, Recorder},
    robot::sim::sim_pair,
    rt::{Clock, ManualClock},
    sim::SimConfig,
};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{allocations, frees};

#[path = "support/live_client.rs"]
mod live_client;
use live_client::LiveClient;

/// Whether the recorder also serves the live view, and who watches it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Live {
    /// File only (`--record`).
    Off,
    /// `--live 127.0.0.1:0` as well, nobody connected.
    NoViewer,
    /// `--live`, with `live_client.py` connected and subscribed to every channel.
    Viewer,
}

/// The process's profiler and its `tracing` layer, as the binary sets them up.
fn profiler() -> &'static Profiler {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use tracing_subscriber::layer::SubscriberExt;
        let p = Profiler::new();
        assert!(profiling::install_global(p.clone()));
        tracing::subscriber::set_global_default(tracing_subscriber::registry().with(p.layer()))
            .unwrap();
    });
    profiling::global().unwrap()
}

fn pipeline(
    transition: Transition,
    live: Live,
) -> (Pipeline, ManualClock, Timing, Recorder, tempfile::TempDir) {
    profiler();
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    let m = bundle.manifest.clone();
    let lang = bundle.instructions[0].language.clone();
    let b = bundle.clone();
    let make: MakeProducer =
        Box::new(move || Producer::new(Policy::load(b, &engine)?, lang, 1, transition, 1));
    let sim = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz: 10.0,
        ..SimConfig::default()
    };
    let (arm, cams) = sim_pair(sim, 0).unwrap();
    // Virtual time (the test moves it): a 100 ms period keeps the start-up delay check clear
    // of a loaded machine, while ticks run every 5 ms of real time for many hand-overs.
    let timing = Timing {
        period: Duration::from_millis(100),
        execute: 16,
        horizon: m.action.horizon,
    };
    let tmp = tempfile::tempdir().unwrap();
    let options = RecordOptions {
        live: (live != Live::Off).then(|| "127.0.0.1:0".to_string()),
        ..RecordOptions::default()
    };
    let recorder = Recorder::create(&tmp.path().join("alloc.mcap"), options).unwrap();
    let clock = ManualClock::new();
    let p = Pipeline::start(
        PipelineSpec {
            timing,
            ..mowam::plan::pipeline_spec(
                &bundle,
                m.control.rate_hz,
                PipelineConfig {
                    transition,
                    // Virtual time outruns the camera thread here; freshness is not under test.
                    max_observation_age: Duration::from_secs(3600),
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
        Box::new(cams),
        Arc::new(clock.clone()),
        Some(recorder.sender()),
    )
    .unwrap();
    (p, clock, timing, recorder, tmp)
}

/// Holds virtual time still until inference has delivered what the last tick asked for,
/// however slow this machine is: a chunk that took longer than its horizon of ticks would
/// arrive too late to start, and the warm-up would never end. Reads atomics only: the
/// control thread (this one) allocates nothing while it waits.
fn let_inference_deliver(progress: &mowam::pipeline::Progress) {
    let delivered = wait_until(Duration::from_secs(120), || {
        progress.chunks_waiting() > 0 || !progress.inference_pending()
    });
    assert!(delivered, "inference never delivered");
}

fn steady_state_allocations(transition: Transition, live: Live) -> (u64, u64) {
    let (mut p, clock, timing, recorder, _tmp) = pipeline(transition, live);
    let mut viewer = (live == Live::Viewer).then(|| {
        let addr = recorder.live_addr().expect("the live view is on");
        let mut c = LiveClient::spawn(&python(), &repo(), addr, &["--interval", "0.2"]);
        c.wait_for("connection", Duration::from_secs(120), |v| {
            v["event"] == "connected"
        });
        c
    });
    let mut step = timing.step_at(clock.now()) + 1;
    // Warm up until a few chunks have taken over (buffers exist, queues have cycled) and, with
    // a viewer, until it has subscribed to the channels (advertised as their first messages
    // arrive) and receives the control thread's actions.
    let mut subscribed = viewer.is_none();
    while p.progress.read().1 < 3 || !subscribed {
        clock.set(timing.deadline(step));
        p.control.tick(step);
        std::thread::sleep(Duration::from_millis(5));
        let_inference_deliver(&p.progress);
        step += 1;
        assert!(
            step < 100_000,
            "no chunk arrived, or the viewer never subscribed"
        );
        if let Some(v) = viewer.as_mut() {
            v.drain();
            subscribed = [topics::ACTION, topics::OBSERVATION_STATE, topics::CHUNK]
                .iter()
                .all(|t| {
                    v.seen
                        .iter()
                        .any(|e| e["event"] == "subscribed" && e["topic"] == *t)
                })
                && v.last_counts()
                    .is_some_and(|c| c.get(topics::ACTION).and_then(|n| n.as_u64()) > Some(0));
        }
    }
    let chunks_before = p.progress.read().1;
    profiler().take();
    let before = allocations() + frees();
    // At least 250 ticks and 10 hand-overs, however slow inference is on this machine.
    let mut ticks = 0;
    while ticks < 250 || (p.progress.read().1 - chunks_before < 10 && ticks < 20_000) {
        clock.set(timing.deadline(step));
        p.control.tick(step);
        std::thread::sleep(Duration::from_millis(5));
        let_inference_deliver(&p.progress);
        step += 1;
        ticks += 1;
    }
    let made = allocations() + frees() - before;
    // The control thread's stages were recorded while it was counted.
    let samples = profiler().take();
    for stage in [Stage::Safety, Stage::HandoffWait] {
        assert!(
            samples.iter().any(|s| s.stage == stage),
            "{transition}: no {} samples",
            stage.name()
        );
    }
    let chunks = p.progress.read().1 - chunks_before;
    // Still connected through the counted ticks (it exits once the server closes, below).
    if let Some(v) = viewer.as_mut() {
        assert!(v.is_running(), "the viewer failed:\n{}", v.stderr());
    }
    let report = p.finish(ticks, Duration::ZERO).unwrap();
    let stats = recorder.finish().unwrap();
    assert!(report.executor.ticks > 250);
    if let Some(mut v) = viewer {
        v.drain();
        let errors = v.events("error");
        assert!(errors.is_empty(), "the viewer could not decode: {errors:?}");
        assert!(stats.live_clients >= 1, "{stats:?}");
    }
    (made, chunks)
}

fn assert_no_allocations(live: Live) {
    // One pipeline at a time: they share the global profiler (each takes its samples) and the
    // cores.
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for transition in [Transition::Inpaint, Transition::Blend] {
        let (allocations, chunks) = steady_state_allocations(transition, live);
        assert!(
            chunks >= 10,
            "{transition}, live {live:?}: the window must cover many hand-overs, saw {chunks}"
        );
        assert_eq!(
            allocations, 0,
            "{transition}, live {live:?}: {allocations} allocations on the control thread in \
             steady state"
        );
    }
}

#[test]
fn control_ticks_do_not_allocate_in_steady_state() {
    assert_no_allocations(Live::Off);
}

#[test]
fn control_ticks_do_not_allocate_with_the_live_view_on() {
    assert_no_allocations(Live::NoViewer);
}

#[test]
fn control_ticks_do_not_allocate_with_a_viewer_subscribed() {
    assert_no_allocations(Live::Viewer);
}

#[test]
fn the_counter_does_count_on_this_thread() {
    let (a, f) = (allocations(), frees());
    let v = std::hint::black_box(vec![1u8; 32]);
    drop(v);
    assert_eq!(
        (allocations() - a, frees() - f),
        (1, 1),
        "one alloc and one free"
    );
}
