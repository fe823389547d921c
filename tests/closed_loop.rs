//! The closed loop on the simulated arm with the tiny bundle, in virtual time (deterministic):
//! latency compensation, and smoother chunk boundaries with `blend` and `inpaint` than `switch`.

mod common;

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{run_fast, PipelineConfig, PipelineSpec, Play, Producer, SafetyConfig, Transition},
    policy::Policy,
    robot::{sim::sim_pair, Command},
    sim::SimConfig,
};

fn setup(transition: Transition) -> (Producer, SimConfig, Bundle) {
    setup_with(&tiny(), transition)
}

fn setup_with(dir: &std::path::Path, transition: Transition) -> (Producer, SimConfig, Bundle) {
    setup_seeded(dir, transition, 11)
}

fn setup_seeded(
    dir: &std::path::Path,
    transition: Transition,
    seed: u64,
) -> (Producer, SimConfig, Bundle) {
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(dir).unwrap();
    let lang = bundle.instructions[0].language.clone();
    let m = bundle.manifest.clone();
    let policy = Policy::load(bundle.clone(), &engine).unwrap();
    let producer = Producer::new(policy, lang, 2, transition, seed).unwrap();
    let sim = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz: m.control.rate_hz,
        ..SimConfig::default()
    };
    (producer, sim, bundle)
}

fn spec(bundle: &Bundle, config: PipelineConfig, safety: SafetyConfig) -> PipelineSpec {
    mowam::plan::pipeline_spec(bundle, bundle.manifest.control.rate_hz, config, safety).unwrap()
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
        // The tiny policy asks for more than the arm can follow; this test is not about that.
        max_tracking_error: 1e3,
        ..SafetyConfig::default()
    }
}

/// Runs `steps` in virtual time; returns (step, chunk, index, action) for played steps.
fn played(transition: Transition, delay: u32, steps: u64) -> Vec<(u64, u64, usize, Vec<f32>)> {
    played_with(&tiny(), transition, delay, steps, (11, 3))
}

/// Like [`played`] with bundle `dir` and (noise seed, scene seed).
fn played_with(
    dir: &std::path::Path,
    transition: Transition,
    delay: u32,
    steps: u64,
    (seed, scene): (u64, u64),
) -> Vec<(u64, u64, usize, Vec<f32>)> {
    let (mut producer, sim, bundle) = setup_seeded(dir, transition, seed);
    let (mut arm, mut cams) = sim_pair(sim, scene).unwrap();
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
        &spec(&bundle, config, permissive()),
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
        || false,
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

/// Mean step-to-step action change at chunk boundaries (the first step of a new chunk against
/// the last of the old one): the mean, because the largest single jump of a closed loop is
/// dominated by the odd boundary where the policy changed its mind, whatever the hand-over.
fn boundary_jump(rows: &[(u64, u64, usize, Vec<f32>)]) -> f32 {
    let (mut sum, mut n) = (0.0f32, 0u32);
    for w in rows.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        if b.1 != a.1 && b.0 == a.0 + 1 {
            let d: f32 =
                a.3.iter()
                    .zip(&b.3)
                    .map(|(x, y)| (x - y).powi(2))
                    .sum::<f32>()
                    .sqrt();
            sum += d;
            n += 1;
        }
    }
    assert!(n >= 5, "only {n} chunk boundaries");
    sum / n as f32
}

#[test]
fn blend_and_inpaint_smooth_chunk_boundaries() {
    // The trained mini policy: an untrained one's actions jump from step to step inside a
    // chunk as much as between chunks, so its boundaries say nothing about the hand-over.
    // Several scenes: on one scene a closed loop can take another path under blend and meet
    // a boundary where the policy changes its mind.
    let mini = repo().join("models/mowam-mini");
    let (mut switch_sum, mut blend_sum) = (0.0, 0.0);
    for seed in 1..=3 {
        let jump = |t| boundary_jump(&played_with(&mini, t, 3, 120, (seed, seed)));
        let (switch, blend, inpaint) = (
            jump(Transition::Switch),
            jump(Transition::Blend),
            jump(Transition::Inpaint),
        );
        eprintln!("scene {seed}: mean action jump at a chunk boundary: switch {switch:.4}, blend {blend:.4}, inpaint {inpaint:.4}");
        assert!(switch > 0.0);
        assert!(
            inpaint < switch,
            "scene {seed}: inpaint {inpaint} vs switch {switch}"
        );
        switch_sum += switch;
        blend_sum += blend;
    }
    assert!(
        blend_sum < switch_sum,
        "blend {blend_sum} vs switch {switch_sum} over 3 scenes"
    );
}

#[test]
fn a_delay_longer_than_execute_is_refused() {
    let (mut producer, sim, bundle) = setup(Transition::Switch);
    let (mut arm, mut cams) = sim_pair(sim, 0).unwrap();
    let e = run_fast(
        &mut producer,
        &mut arm,
        &mut cams,
        &spec(&bundle, PipelineConfig::default(), SafetyConfig::default()),
        11,
        10,
        None,
        |_, _, _, _| {},
        || false,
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
    // No controller on the device: a robot fault, as a controller lost mid-run is.
    let (code, _, err) = run(mowam_run().args([
        "run",
        "--robot",
        "serial:/dev/ttyUSB0?give_up_ms=300",
        "--quiet",
    ]));
    assert_eq!(code, 6, "{err}");
    assert!(err.contains("no controller answered"), "{err}");
    // A serial setting that cannot work: bad input.
    let (code, _, err) = run(mowam_run().args(["run", "--robot", "serial:/dev/ttyUSB0?baud=0"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("baud"), "{err}");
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
    use std::io::Read;
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("interrupted.mcap");
    let mut child = mowam_run()
        .args(["run", "--duration", "forever", "--record"])
        .arg(&rec)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the run's own progress line to say the loop is under way (however long
    // start-up takes on this machine), not for a fixed time.
    let (mut stderr, seen) = wait_for_progress(&mut child, 10);
    assert!(seen.contains("/until stopped"), "{seen}");
    // SAFETY: sending a signal to our own child process.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let mut rest = String::new();
    stderr.read_to_string(&mut rest).unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{seen}{rest}");
    assert!(stdout.contains("stopped    by interrupt"), "{stdout}");
    let recording = mowam::record::read_recording(&rec).unwrap();
    assert!(recording.complete, "finished cleanly, with its index");
    let actions = recording
        .messages
        .iter()
        .filter(|m| m.topic == "/mowam/action")
        .count();
    assert!(actions >= 10, "{actions} actions recorded");
}

#[test]
fn the_progress_line_counts_the_episodes_steps() {
    let (code, _, err) = run(mowam_run()
        .args(["run", "--fast", "--duration", "3", "--model"])
        .arg(tiny()));
    assert_eq!(code, 0, "{err}");
    // Virtual time may finish before a progress line is due; any line printed is in range.
    for line in err.lines().filter(|l| l.trim_start().starts_with("step")) {
        let (done, total) = line.trim()[4..].split_once('/').unwrap();
        let total: u64 = total.split_whitespace().next().unwrap().parse().unwrap();
        assert!(done.trim().parse::<u64>().unwrap() <= total, "{line}");
    }
}

#[test]
fn run_options_work_without_the_word_run() {
    let (code, out, err) = run(mowam_run()
        .args(["--fast", "--quiet", "--duration", "1", "--model"])
        .arg(tiny()));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("mowam-tiny on the simulated arm"), "{out}");
    assert!(out.contains("steps            20"), "{out}");
}

/// The messages of a recording with the measured wall-clock latency taken out.
fn comparable(path: &std::path::Path) -> Vec<(String, u64, serde_json::Value)> {
    mowam::record::read_back(path)
        .unwrap()
        .into_iter()
        .map(|(topic, time, mut v)| {
            if let Some(o) = v.as_object_mut() {
                o.remove("latency_ms");
            }
            (topic, time, v)
        })
        .collect()
}

#[test]
fn fast_runs_repeat_exactly_on_a_loaded_machine() {
    let tmp = tempfile::tempdir().unwrap();
    let record = |name: &str| {
        let path = tmp.path().join(name);
        let (code, out, err) = run(mowam_run()
            .args(["run", "--fast", "--quiet", "--duration", "3", "-k", "2"])
            .arg("--record")
            .arg(&path));
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("inference delay fixed at 2 steps"), "{out}");
        path
    };
    let quiet = record("quiet.mcap");
    // Both cores busy while the second run goes: its inference is slower, its result is not.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hogs: Vec<_> = (0..2)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    let loaded = record("loaded.mcap");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    let (a, b) = (comparable(&quiet), comparable(&loaded));
    assert!(a.iter().filter(|(t, _, _)| t == "/mowam/action").count() == 60);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y);
    }
}

#[test]
fn a_graph_that_fails_mid_run_exits_5_holding_and_keeps_the_recording() {
    let (_t, bundle) = mutated("nan-denoiser-late");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("nan.mcap");
    let (code, _, err) = run(mowam_run()
        .args(["run", "--quiet", "--duration", "30", "--model"])
        .arg(&bundle)
        .arg("--record")
        .arg(&rec));
    assert_eq!(code, 5, "inference failed, not a robot fault: {err}");
    assert!(err.contains("non-finite value in v_action"), "{err}");
    let recording = mowam::record::read_recording(&rec).unwrap();
    assert!(recording.complete, "the recording was finished");
    let actions: Vec<_> = recording
        .messages
        .iter()
        .filter(|m| m.topic == "/mowam/action")
        .collect();
    assert!(actions.len() > 5, "it failed mid-run, after chunks played");
}

/// The simulated arm with its joints locked: it takes commands and never moves (a collision,
/// or a controller that stopped following).
struct StuckArm(mowam::robot::sim::SimArmIo);

impl mowam::robot::Arm for StuckArm {
    fn apply(&mut self, _: &Command) -> Result<(), mowam::robot::RobotError> {
        self.0.apply(&Command::Hold)
    }
    fn state(&self) -> mowam::robot::ArmState {
        self.0.state()
    }
}

#[test]
fn an_arm_that_does_not_follow_is_held_and_reported() {
    let (mut producer, sim, bundle) = setup(Transition::Switch);
    let (arm, mut cams) = sim_pair(sim.clone(), 0).unwrap();
    // The default limits: 0.1 m for 10 ticks.
    let spec = spec(&bundle, PipelineConfig::default(), SafetyConfig::default());
    let mut sent_after_fault = 0;
    let mut stuck = StuckArm(arm);
    let e = run_fast(
        &mut producer,
        &mut stuck,
        &mut cams,
        &spec,
        2,
        200,
        None,
        |_, _, cmd, _| {
            if matches!(cmd, Command::Action { .. }) {
                sent_after_fault += 1;
            }
        },
        || false,
    )
    .unwrap_err();
    assert!(
        matches!(e, mowam::pipeline::PipelineError::Tracking(f) if f.ticks == 10 && f.error_m > 0.1),
        "{e}"
    );
    assert!(e.to_string().contains("left holding"), "{e}");
    assert!(sent_after_fault > 0, "actions were sent before the fault");
    // The same limits with an arm that follows (the trained mini policy asks for motion the
    // arm can make; the tiny one drives it into its joint limits): no fault.
    let (mut producer, sim, bundle) =
        setup_with(&repo().join("models/mowam-mini"), Transition::Inpaint);
    let spec = self::spec(&bundle, PipelineConfig::default(), SafetyConfig::default());
    let (mut free, mut cams) = sim_pair(sim, 0).unwrap();
    let report = run_fast(
        &mut producer,
        &mut free,
        &mut cams,
        &spec,
        2,
        200,
        None,
        |_, _, _, _| {},
        || false,
    )
    .unwrap();
    assert!(report.tracking_error_m < 0.01, "{report:?}");
}

/// With inpainting, the new chunk's frozen rows hold the executing chunk's actions AND its
/// motion for the same steps, so the verifier scores the motion of what will run.
#[test]
fn inpainting_holds_the_committed_motion_rows_with_the_actions() {
    let (mut producer, _, _) = setup(Transition::Inpaint);
    let obs = mowam::npz::read_observation(&sample("mowam-tiny-obs.npz")).unwrap();
    let first = producer.produce(&obs, 0, 3, None).unwrap().chunk;
    let (offset, delay) = (4usize, 3usize);
    let next = producer
        .produce(&obs, offset as u64, delay as u32, None)
        .unwrap()
        .chunk;
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * (1.0 + b.abs());
    for j in 0..delay {
        for (a, b) in next.action.row(j).iter().zip(first.action.row(j + offset)) {
            assert!(close(*a, *b), "action row {j}: {a} vs {b}");
        }
        let (m_next, m_first) = (
            next.motion.index_axis(ndarray::Axis(0), j),
            first.motion.index_axis(ndarray::Axis(0), j + offset),
        );
        for (a, b) in m_next.iter().zip(m_first.iter()) {
            assert!(close(*a, *b), "motion row {j}: {a} vs {b}");
        }
    }
    // Past the overlap the model is free: the motion there is its own.
    let h = first.motion.shape()[0];
    let free = next.motion.index_axis(ndarray::Axis(0), h - 1);
    let same = free
        .iter()
        .zip(first.motion.index_axis(ndarray::Axis(0), h - 1).iter())
        .all(|(a, b)| a == b);
    assert!(!same, "the last row is not a copy");
}
