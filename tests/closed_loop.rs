//! The closed loop on the simulated arm with the tiny bundle, in virtual time (deterministic):
//! latency compensation, and smoother chunk boundaries with `blend` and `inpaint` than `switch`.

mod common;

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{run_fast, PipelineConfig, Play, Producer, SafetyConfig, Timing, Transition},
    policy::Policy,
    robot::{sim::sim_pair, Command},
    sim::SimConfig,
};
use std::time::Duration;

fn setup(transition: Transition) -> (Producer, SimConfig, Timing) {
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    let lang = bundle.instructions[0].language.clone();
    let m = bundle.manifest.clone();
    let policy = Policy::load(bundle, &engine).unwrap();
    let producer = Producer::new(policy, lang, 2, transition, 11).unwrap();
    let sim = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz: m.control.rate_hz,
        ..SimConfig::default()
    };
    let timing = Timing {
        period: Duration::from_secs_f64(1.0 / m.control.rate_hz),
        execute: m.control.execute,
        horizon: m.action.horizon,
    };
    (producer, sim, timing)
}

/// Limits wide enough that the safety layer passes actions through unchanged, so the test sees
/// what the executor played.
fn permissive() -> SafetyConfig {
    SafetyConfig {
        max_step_translation: 1e3,
        max_step_rotation: 1e3,
        workspace_min: [-1e3; 3],
        workspace_max: [1e3; 3],
        gripper_min: -1e3,
        gripper_max: 1e3,
    }
}

/// Runs `steps` in virtual time; returns (step, chunk, index, action) for played steps.
fn played(transition: Transition, delay: u32, steps: u64) -> Vec<(u64, u64, usize, Vec<f32>)> {
    let (mut producer, sim, timing) = setup(transition);
    let (mut arm, mut cams) = sim_pair(sim, 3).unwrap();
    let config = PipelineConfig {
        transition,
        blend_steps: 4,
        ..PipelineConfig::default()
    };
    let mut out = vec![];
    let report = run_fast(
        &mut producer,
        &mut arm,
        &mut cams,
        &config,
        &permissive(),
        timing,
        delay,
        steps,
        None,
        |step, play, cmd, _| {
            if let (Play::Action { chunk, index, .. }, Command::Action { values, len }) =
                (play, cmd)
            {
                out.push((step, *chunk, *index, values[..*len].to_vec()));
            }
        },
    )
    .unwrap();
    assert_eq!(report.executor.starvations, 0, "{report:?}");
    out
}

#[test]
fn each_chunk_starts_at_its_inference_delay() {
    let delay = 3;
    let rows = played(Transition::Switch, delay, 60);
    let mut firsts = std::collections::BTreeMap::new();
    for (step, chunk, index, _) in &rows {
        firsts.entry(*chunk).or_insert((*step, *index));
    }
    assert!(firsts.len() >= 5, "{firsts:?}");
    for (chunk, (step, index)) in &firsts {
        // Observed at `step - delay`, arrived at `step`: the first `delay` actions were in the
        // past and are skipped, so the first one played is index `delay`.
        assert_eq!(
            *index, delay as usize,
            "chunk {chunk} first played at step {step}"
        );
    }
    // And every chunk plays exactly `execute` (10) actions before the next takes over.
    let counts: Vec<usize> = firsts
        .keys()
        .map(|c| rows.iter().filter(|r| r.1 == *c).count())
        .collect();
    assert!(
        counts[..counts.len() - 1].iter().all(|n| *n == 10),
        "{counts:?}"
    );
}

fn boundary_jump(rows: &[(u64, u64, usize, Vec<f32>)]) -> f32 {
    let mut worst = 0.0f32;
    for w in rows.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        // The first step of a new chunk, against the last of the old one.
        if b.1 != a.1 && b.0 == a.0 + 1 {
            let d: f32 =
                a.3.iter()
                    .zip(&b.3)
                    .map(|(x, y)| (x - y).powi(2))
                    .sum::<f32>()
                    .sqrt();
            worst = worst.max(d);
        }
    }
    worst
}

#[test]
fn blend_and_inpaint_smooth_chunk_boundaries() {
    let switch = boundary_jump(&played(Transition::Switch, 3, 120));
    let blend = boundary_jump(&played(Transition::Blend, 3, 120));
    let inpaint = boundary_jump(&played(Transition::Inpaint, 3, 120));
    eprintln!("largest action jump at a chunk boundary: switch {switch:.4}, blend {blend:.4}, inpaint {inpaint:.4}");
    assert!(switch > 0.0);
    assert!(blend < switch, "blend {blend} vs switch {switch}");
    assert!(inpaint < switch, "inpaint {inpaint} vs switch {switch}");
}

#[test]
fn a_delay_longer_than_execute_is_refused() {
    let (mut producer, sim, timing) = setup(Transition::Switch);
    let (mut arm, mut cams) = sim_pair(sim, 0).unwrap();
    let e = run_fast(
        &mut producer,
        &mut arm,
        &mut cams,
        &PipelineConfig::default(),
        &SafetyConfig::default(),
        timing,
        11,
        10,
        None,
        |_, _, _, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("inference takes 11 control steps but the chunk executes only 10"),
        "{e}"
    );
}

#[test]
fn the_run_command_drives_the_sim_and_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("run.mcap");
    let (code, out, err) = run(mowam_run()
        .args([
            "run",
            "--fast",
            "--quiet",
            "--duration",
            "4",
            "--candidates",
            "2",
            "--transition",
            "blend",
            "--record",
        ])
        .arg(&rec));
    assert_eq!(code, 0, "{err}");
    for needle in [
        "steps            80",
        "chunks",
        "inference        p50",
        "holds",
        "safety events",
        "recorded",
    ] {
        assert!(out.contains(needle), "{needle:?} missing from:\n{out}");
    }
    let messages = mowam::record::read_back(&rec).unwrap();
    let count = |topic: &str| messages.iter().filter(|(t, _, _)| t == topic).count();
    assert_eq!(
        count("/mowam/action"),
        80,
        "one executed action (or hold) per step"
    );
    assert!(count("/mowam/chunk") >= 7);
    assert!(count("/mowam/observation/state") >= 7);
    assert!(messages
        .iter()
        .any(|(t, _, _)| t.starts_with("/mowam/camera/")));
}

#[test]
fn serial_robots_and_bad_settings_are_clear_errors() {
    let (code, _, err) =
        run(mowam_run().args(["run", "--robot", "serial:/dev/ttyUSB0", "--quiet"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("serial"), "{err}");
    let (code, _, err) = run(mowam_run().args(["run", "--duration", "0", "--quiet"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--duration"), "{err}");
    let (code, _, err) = run(mowam_run().args(["run", "--fast", "--duration", "forever"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("virtual time"), "{err}");
    let (code, _, err) = run(mowam_run().args(["run", "--duration", "soon"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("`forever`"), "{err}");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("robot.toml");
    std::fs::write(&cfg, "[cameras]\nagentview_fovy_deg = 500.0\n").unwrap();
    let (code, _, err) = run(mowam_run()
        .arg("--config")
        .arg(&cfg)
        .args(["run", "--fast", "--quiet"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cameras.agentview_fovy_deg"), "{err}");
}

#[test]
fn ctrl_c_stops_the_run_holding_and_keeps_the_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("interrupted.mcap");
    let child = mowam_run()
        .args(["run", "--quiet", "--duration", "forever", "--record"])
        .arg(&rec)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Let it get going (bundle, sessions, warm-up, a few seconds of control).
    std::thread::sleep(Duration::from_secs(4));
    // SAFETY: sending a signal to our own child process.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("stopped    by interrupt"), "{stdout}");
    let recording = mowam::record::read_recording(&rec).unwrap();
    assert!(recording.complete, "finished cleanly, with its index");
    let actions = recording
        .messages
        .iter()
        .filter(|m| m.topic == "/mowam/action")
        .count();
    assert!(actions > 10, "{actions} actions recorded");
}
