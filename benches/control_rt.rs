//! Real time under load, every episode: 100 Hz control on the simulated arm while inference
//! (K = 2, and a CPU hog pinned to the same cores) keeps every non-control core busy, three episodes
//! in one run. Per episode it prints the control period error (wake-up lateness) p50/p99/max
//! and the deadline misses, against a baseline run in the same process (same bundle and rate,
//! K = 1, no hog), and checks the targets: p99 ≤ 1 ms and no deadline miss in any episode.
//!
//!     cargo bench --bench control_rt
//!
//! Without `--bench` (as `cargo test --all-targets` runs it) one short episode of each kind
//! checks that the bench still works, with no targets.

use std::{
    path::PathBuf,
    sync::{atomic::AtomicBool, Arc},
    time::Duration,
};

use mowam::{
    commands::run::{run_with_reports, RunRequest},
    config::Config,
    engine::EngineConfig,
    pipeline::RunReport,
    rt::CorePlan,
};

#[path = "support/hog.rs"]
mod hog;
use hog::Hog;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn episodes(k: usize, count: u32, seconds: f64, rate_hz: f64) -> Vec<RunReport> {
    let mut config = Config::default();
    config.robot.rate_hz = Some(rate_hz);
    // The tiny policy asks for more motion than the arm can follow (the tracking check would
    // rightly stop it); what is measured here is the control loop's timing, not the policy.
    config.safety.max_tracking_error = 1e3;
    let req = RunRequest {
        candidates: k,
        episodes: count,
        duration_s: seconds,
        config,
        ..RunRequest::new(repo().join("models/mowam-tiny"))
    };
    run_with_reports(
        &req,
        EngineConfig::default(),
        Arc::new(AtomicBool::new(false)),
    )
    .expect("run (ONNX Runtime from scripts/setup.sh)")
    .reports
}

/// Time the hypervisor gave this VM's CPUs to someone else so far (ms; 0 on bare metal).
fn steal_ms() -> f64 {
    std::fs::read_to_string("/proc/stat")
        .ok()
        .and_then(|s| {
            let cpu = s.lines().find(|l| l.starts_with("cpu "))?.to_string();
            cpu.split_whitespace().nth(8)?.parse::<f64>().ok()
        })
        // USER_HZ is 100 on Linux: ticks of 10 ms.
        .map_or(0.0, |ticks| ticks * 10.0)
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    // The smoke run under `cargo test` is a debug build beside other tests: a chunk there can
    // take longer than 10 steps at 100 Hz (the start-up check then refuses the run), so it
    // checks that the bench works at 25 Hz; the figures come from the release bench at 100 Hz.
    let (count, seconds, rate_hz) = if full {
        (3, 10.0, 100.0)
    } else {
        (1, 1.0, 25.0)
    };
    println!(
        "control_rt: {rate_hz} Hz on the simulated arm, mowam-tiny, {count} episode(s) x {seconds} s (machine: {})",
        mowam::profiling::sweep::machine_description()
    );
    let steal0 = steal_ms();
    let baseline = episodes(1, count, seconds, rate_hz);
    let steal1 = steal_ms();
    let loaded = {
        let _hog = Hog::start(Some(CorePlan::of_process()));
        // The hog keeps the inference cores saturated whatever K costs; K = 2 also runs the
        // verifier. (A debug build in test mode is too slow for more than one candidate.)
        episodes(if full { 2 } else { 1 }, count, seconds, rate_hz)
    };
    let steal2 = steal_ms();
    let p99_base: Vec<Duration> = baseline.iter().map(|r| r.jitter.quantile(0.99)).collect();
    let mut ok = true;
    println!(
        "episode  kind      p50 µs   p99 µs   max µs  misses  chunk p50 ms  p99 / baseline p99"
    );
    for (kind, reports) in [("baseline", &baseline), ("loaded", &loaded)] {
        for (i, r) in reports.iter().enumerate() {
            let p99 = r.jitter.quantile(0.99);
            let mut lat = r.latencies_ms.clone();
            lat.sort_by(f64::total_cmp);
            let ratio = us(p99) / us(p99_base[i.min(p99_base.len() - 1)]).max(1.0);
            println!(
                "{i:>7}  {kind:<8} {:>7.0}  {:>7.0}  {:>7.0}  {:>6}  {:>12.1}  {ratio:>8.2}x",
                us(r.jitter.quantile(0.5)),
                us(p99),
                us(r.jitter.max()),
                r.deadline_misses,
                mowam::rt::stats::percentile(&lat, 0.5),
            );
            if kind == "loaded" && (p99 > Duration::from_millis(1) || r.deadline_misses > 0) {
                ok = false;
            }
        }
    }
    println!(
        "CPU time stolen by the hypervisor: {:.0} ms during the baseline, {:.0} ms during the loaded run",
        steal1 - steal0,
        steal2 - steal1
    );
    if full {
        println!(
            "targets (every loaded episode: p99 period error <= 1 ms, 0 deadline misses): {}",
            if ok { "MET" } else { "NOT MET" }
        );
    }
}
