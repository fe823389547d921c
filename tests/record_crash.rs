//! A killed or interrupted run: what survives on disk.
//!
//! Each test re-runs this test binary as a child process, selecting a child routine with the
//! `MOWAM_RECORD_CHILD` environment variable; the child records to the file named by
//! `MOWAM_RECORD_PATH` and is then killed, aborts, or is interrupted. The `child` test is the
//! entry point and does nothing when the variable is unset.

use std::{
    io::{BufRead, BufReader, Write},
    path::{Path, PathBuf},
    process::{Command, Stdio},
    sync::atomic::Ordering,
    time::{Duration, Instant},
};

use mowam::record::{
    install_interrupt_flag, read_recording, topics, ActionSource, Images, Record, RecordOptions,
    Recorder,
};
use signal_hook::consts::signal::SIGINT;

const FLUSH: Duration = Duration::from_millis(200);
/// Steps recorded before the child waits out the flush interval.
const BEFORE: u64 = 300;
/// First step recorded after it.
const AFTER: u64 = 1_000_000;

fn options() -> RecordOptions {
    RecordOptions {
        image_every: 5,
        flush_interval: FLUSH,
        ..RecordOptions::default()
    }
}

fn action(step: u64) -> Record {
    Record::action(step, step * 1_000, &[step as f32; 7], ActionSource::Hold).unwrap()
}

/// Records `BEFORE` steps (actions plus observations with images), then waits past two flush
/// intervals and says so on stdout.
fn record_before(recorder: &Recorder) {
    let sender = recorder.sender();
    for step in 0..BEFORE {
        sender.try_record(action(step)).unwrap();
        sender
            .record_observation(step, step * 1_000, &[1.0; 8], vec![], vec![], || {
                Some(Images {
                    views: vec!["front".into()],
                    height: 16,
                    width: 16,
                    data: vec![step as u8; 16 * 16 * 3],
                })
            })
            .unwrap();
    }
    std::thread::sleep(FLUSH * 3);
    println!("FLUSHED");
    std::io::stdout().flush().unwrap();
}

#[test]
fn child() {
    let Ok(mode) = std::env::var("MOWAM_RECORD_CHILD") else {
        return;
    };
    let path = PathBuf::from(std::env::var("MOWAM_RECORD_PATH").unwrap());
    match mode.as_str() {
        "kill" => {
            let recorder = Recorder::create(&path, options()).unwrap();
            record_before(&recorder);
            // Keep writing until the parent kills us (bounded, in case it never does).
            let deadline = Instant::now() + Duration::from_secs(20);
            let mut step = AFTER;
            while Instant::now() < deadline {
                let _ = recorder.sender().try_record(action(step));
                step += 1;
                std::thread::sleep(Duration::from_micros(200));
            }
            std::process::exit(3);
        }
        "abort" => {
            let recorder = Recorder::create(&path, options()).unwrap();
            record_before(&recorder);
            for step in AFTER..AFTER + 50 {
                recorder.sender().try_record(action(step)).unwrap();
            }
            std::process::abort();
        }
        "interrupt" => {
            let flag = install_interrupt_flag().unwrap();
            let recorder = Recorder::create(&path, options()).unwrap();
            let mut step = 0;
            let deadline = Instant::now() + Duration::from_secs(20);
            while !flag.load(Ordering::Relaxed) && Instant::now() < deadline {
                recorder.sender().try_record(action(step)).unwrap();
                if step == 100 {
                    signal_hook::low_level::raise(SIGINT).unwrap();
                }
                step += 1;
            }
            assert!(flag.load(Ordering::Relaxed), "SIGINT set the flag");
            recorder.finish().unwrap();
        }
        "double-interrupt" => {
            let _flag = install_interrupt_flag().unwrap();
            signal_hook::low_level::raise(SIGINT).unwrap();
            // The second one exits at once with 130.
            signal_hook::low_level::raise(SIGINT).unwrap();
            std::process::exit(4);
        }
        other => panic!("unknown child mode {other}"),
    }
}

fn spawn_child(mode: &str, path: &Path) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["child", "--exact", "--nocapture", "--test-threads=1"])
        .env("MOWAM_RECORD_CHILD", mode)
        .env("MOWAM_RECORD_PATH", path)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

fn wait_for_flushed(child: &mut std::process::Child) {
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    let saw = lines.any(|l| l.map(|l| l.contains("FLUSHED")).unwrap_or(false));
    assert!(saw, "child never reported its flush");
}

/// Steps of the actions in a recording, in file order.
fn action_steps(path: &Path) -> (Vec<u64>, usize, bool) {
    let recording = read_recording(path).unwrap();
    let steps = recording
        .messages
        .iter()
        .filter(|m| m.topic == topics::ACTION)
        .map(|m| m.data["step"].as_u64().unwrap())
        .collect();
    let images = recording
        .messages
        .iter()
        .filter(|m| m.topic == "/mowam/camera/front")
        .count();
    (steps, images, recording.complete)
}

#[test]
fn kill_9_keeps_everything_before_the_last_flush() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let mut child = spawn_child("kill", &path);
    wait_for_flushed(&mut child);
    // Let it write for a while after the flush, then SIGKILL it mid-stream.
    std::thread::sleep(FLUSH * 3);
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success());

    let (steps, images, complete) = action_steps(&path);
    assert!(!complete, "a killed run has no footer");
    let (before, after): (Vec<u64>, Vec<u64>) = steps.iter().partition(|&&s| s < AFTER);
    assert_eq!(
        before,
        (0..BEFORE).collect::<Vec<_>>(),
        "every step before the flush"
    );
    assert_eq!(
        images,
        (BEFORE as usize).div_ceil(5),
        "every 5th observation's image"
    );
    // What made it after the flush is a gap-free run of steps from the first one.
    assert!(
        after.iter().zip(AFTER..).all(|(&s, want)| s == want),
        "no holes: {after:?}"
    );
    // Flushes kept going while it wrote: more than the first 200 ms is lost only if flushing
    // stopped.
    assert!(
        !after.is_empty(),
        "the flush after FLUSHED reached the disk too"
    );
}

#[test]
fn abort_keeps_everything_before_the_last_flush() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("aborted.mcap");
    let mut child = spawn_child("abort", &path);
    wait_for_flushed(&mut child);
    let status = child.wait().unwrap();
    assert!(!status.success());
    let (steps, _, complete) = action_steps(&path);
    assert!(!complete);
    let before: Vec<u64> = steps.iter().copied().filter(|&s| s < AFTER).collect();
    assert_eq!(before, (0..BEFORE).collect::<Vec<_>>());
}

#[test]
fn sigint_sets_the_flag_and_the_run_finishes_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("interrupted.mcap");
    let status = spawn_child("interrupt", &path).wait().unwrap();
    assert!(status.success(), "child: {status}");
    let (steps, _, complete) = action_steps(&path);
    assert!(complete, "finish() wrote the footer after Ctrl-C");
    assert!(steps.len() > 100);
    assert!(steps.iter().zip(0..).all(|(&s, want)| s == want));
}

#[test]
fn a_second_sigint_exits_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unused.mcap");
    let status = spawn_child("double-interrupt", &path).wait().unwrap();
    assert_eq!(status.code(), Some(130));
}
