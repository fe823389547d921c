//! ONNX Runtime's threads stay off the control core: the inference worker pins itself before it
//! builds the sessions, so the thread pool ONNX Runtime creates inherits that mask.

mod common;

use std::{sync::Arc, time::Duration};

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{
        rt, Clock, MakeProducer, Pipeline, PipelineConfig, Producer, RealClock, SafetyConfig,
        Timing, Transition,
    },
    policy::Policy,
    robot::sim::sim_pair,
    sim::SimConfig,
};

/// (thread name, allowed cores) for every thread of this process.
fn threads() -> Vec<(String, String)> {
    let mut out = vec![];
    for task in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let status = std::fs::read_to_string(task.path().join("status")).unwrap_or_default();
        let field = |k: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(k))
                .map(|v| v.trim().to_string())
                .unwrap_or_default()
        };
        out.push((field("Name:"), field("Cpus_allowed_list:")));
    }
    out
}

#[test]
fn inference_threads_never_share_the_control_core() {
    let (control, others) = rt::plan_cores();
    let Some(control) = control else {
        eprintln!("one core only: nothing to separate (the pipeline warns about it)");
        return;
    };
    // Two intra-op threads, so ONNX Runtime really creates a pool.
    let engine = Engine::load(EngineConfig {
        intra_threads: Some(2),
        ..EngineConfig::default()
    })
    .expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    let m = bundle.manifest.clone();
    let dims = bundle.dims;
    let lang = bundle.instructions[0].language.clone();
    let make: MakeProducer = Box::new(move || {
        Producer::new(
            Policy::load(bundle, &engine)?,
            lang,
            2,
            Transition::Switch,
            0,
        )
    });
    let (arm, cams) = sim_pair(
        SimConfig {
            views: m.observation.views.clone(),
            ..SimConfig::default()
        },
        0,
    )
    .unwrap();
    // A long period, so the start-up delay check passes even on a loaded machine.
    let timing = Timing {
        period: Duration::from_millis(200),
        execute: 10,
        horizon: m.action.horizon,
    };
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    let p = Pipeline::start(
        make,
        Box::new(arm),
        Box::new(cams),
        clock,
        timing,
        PipelineConfig::default(),
        SafetyConfig::default(),
        dims,
        None,
        m.observation.views.clone(),
        m.motion.views.clone(),
    )
    .unwrap();
    let all = threads();
    let infer: Vec<_> = all
        .iter()
        .filter(|(n, _)| n.starts_with("mowam-infer"))
        .collect();
    // The worker plus ONNX Runtime's pool threads, which inherit the worker's name.
    assert!(
        infer.len() >= 2,
        "expected ONNX Runtime pool threads beside the worker: {all:?}"
    );
    let expected = if others.len() == 1 {
        others[0].to_string()
    } else {
        format!("{}-{}", others[0], others[others.len() - 1])
    };
    for (name, cores) in &infer {
        assert_eq!(
            cores, &expected,
            "{name} may run on {cores}, the control core is {control}"
        );
    }
    for (name, cores) in all
        .iter()
        .filter(|(n, _)| n.starts_with("mowam-robot") || n.starts_with("mowam-observe"))
    {
        assert_eq!(cores, &expected, "{name} may run on {cores}");
    }
    // This thread became the control thread: pinned to the control core alone.
    assert_eq!(p.rt.control_core, Some(control));
    let me = std::fs::read_to_string("/proc/thread-self/status").unwrap();
    let mine = me
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string();
    assert_eq!(mine, control.to_string());
    p.finish(0, Duration::ZERO).unwrap();
}
