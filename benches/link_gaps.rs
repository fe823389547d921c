//! The controller link keeps time under load: `run --robot serial:…` against the emulated
//! controller on a pseudo-terminal (in this process), MoWAM-mini at K = 4 inferring, and a
//! CPU hog thread per core (SCHED_OTHER, both cores), for 60 s. It prints the largest gap
//! between frames the host sent while the link was up (what the controller's watchdog must
//! tolerate) against the emulator's watchdog hold time, the link's losses, and the control
//! loop's deadline misses. A baseline run without the hog comes first, in the same process.
//!
//!     cargo bench --bench link_gaps
//!
//! Without `--bench` (as `cargo test --all-targets` runs it) a 2 s smoke run of each kind.

use std::{
    path::PathBuf,
    sync::{atomic::AtomicBool, Arc},
};

use mowam::{
    commands::run::{run_with_reports, RunRequest},
    engine::EngineConfig,
    plan::RobotSpec,
    robot::{
        emulator::{panda_hard_limits, ControllerEmulator, EmulatorConfig, EmulatorPort},
        serial::SerialConfig,
    },
};

#[path = "support/hog.rs"]
mod hog;
use hog::Hog;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// One run; returns (largest send gap ms, losses, deadline misses, the link line).
fn run(seconds: f64, k: usize) -> (f64, u64, u64, String) {
    let tmp = tempfile::tempdir().expect("temp dir");
    let path = tmp.path().join("mowam-arm");
    let emulator = ControllerEmulator::start(
        EmulatorConfig::default(),
        EmulatorPort::Pty {
            link: Some(path.clone()),
        },
    )
    .expect("emulator on a pty");
    let req = RunRequest {
        robot: RobotSpec::Serial(Box::new(SerialConfig::new(&path))),
        candidates: k,
        duration_s: seconds,
        ..RunRequest::new(repo().join("models/mowam-mini"))
    };
    let outcome = run_with_reports(
        &req,
        EngineConfig::default(),
        Arc::new(AtomicBool::new(false)),
    )
    .expect("run against the emulator (ONNX Runtime from scripts/setup.sh)");
    drop(emulator);
    let gap = outcome
        .summary
        .split("largest gap between frames sent ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(f64::NAN);
    let losses = outcome
        .summary
        .split("lost ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0);
    let misses = outcome.reports.iter().map(|r| r.deadline_misses).sum();
    let link = outcome
        .summary
        .lines()
        .filter(|l| l.trim_start().starts_with("link") || l.contains("rejected ("))
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(" / ");
    (gap, losses, misses, link)
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let seconds = if full { 60.0 } else { 2.0 };
    let hold_ms = panda_hard_limits().watchdog.hold_after_us as f64 / 1e3;
    // A debug build in test mode is too slow for four candidates on a loaded machine.
    let k = if full { 4 } else { 1 };
    println!(
        "link_gaps: run --robot serial (emulated controller on a pty), mowam-mini K = {k}, {seconds} s each (machine: {})",
        mowam::profiling::sweep::machine_description()
    );
    let quiet = run(seconds, k);
    let loaded = {
        let _hog = Hog::start(None);
        run(seconds, k)
    };
    println!("kind      largest send gap ms  watchdog hold ms  losses  deadline misses");
    for (kind, (gap, losses, misses, _)) in [("baseline", &quiet), ("hog", &loaded)] {
        println!("{kind:<9} {gap:>19.1}  {hold_ms:>16.0}  {losses:>6}  {misses:>15}");
    }
    println!("hog run's link: {}", loaded.3);
    if full {
        let ok = loaded.0 < hold_ms && loaded.1 == 0;
        println!(
            "target (under the hog: largest gap below the watchdog hold time, no loss): {}",
            if ok { "MET" } else { "NOT MET" }
        );
    }
}
