//! `mowam-run profile` and the profiling of `run`: the numbers come from real measurements,
//! the files are well-formed, and the latency budget picks K as documented.

mod common;

use std::{path::Path, time::Duration};

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    policy::Policy,
    profiling::{
        sweep::{sweep, SweepConfig},
        Profiler, Sample, Stage,
    },
};
use serde_json::Value;

const STAGE_NAMES: [&str; 11] = [
    "capture",
    "observation_wait",
    "preprocess",
    "encoder",
    "denoise_step",
    "verifier",
    "decode",
    "chunk",
    "handoff_wait",
    "safety",
    "robot_io",
];

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap())
        .unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

fn stage<'a>(result: &'a Value, name: &str) -> Option<&'a Value> {
    result["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == name)
}

/// Settings that keep closed-loop runs valid on a loaded machine: a slow control rate for
/// real time, a fixed inference delay for virtual time.
fn loaded_machine_config(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("slow.toml");
    std::fs::write(
        &path,
        "[robot]\nrate_hz = 2.0\n[pipeline]\nsimulated_delay_steps = 2\nmax_observation_age = 5000.0\n",
    )
    .unwrap();
    path
}

fn steps() -> u64 {
    Bundle::open(tiny()).unwrap().manifest.sampler.steps as u64
}

#[test]
fn profile_writes_the_curve_as_json_svg_and_a_trace() {
    let tmp = tempfile::tempdir().unwrap();
    let (json, plot, trace) = (
        tmp.path().join("p.json"),
        tmp.path().join("p.svg"),
        tmp.path().join("t.json"),
    );
    let (code, out, err) = run(mowam_run()
        .args([
            "profile", "-k", "1,2", "--iters", "3", "--warmup", "1", "--quiet",
        ])
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&plot)
        .arg("--trace")
        .arg(&trace));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(
        out.contains("peak MiB") && out.contains("overhead"),
        "{out}"
    );

    let doc = read_json(&json);
    let results = doc["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    for (r, k) in results.iter().zip([1u64, 2]) {
        assert_eq!(r["k"], k);
        let chunk = stage(r, "chunk").unwrap();
        assert_eq!(chunk["count"], 3);
        assert_eq!(stage(r, "capture").unwrap()["count"], 3);
        assert_eq!(stage(r, "encoder").unwrap()["count"], 3);
        assert_eq!(stage(r, "denoise_step").unwrap()["count"], 3 * steps());
        assert_eq!(stage(r, "decode").unwrap()["count"], 3);
        // One verifier call per chunk, and only when there is something to choose from.
        assert_eq!(
            stage(r, "verifier").map(|v| v["count"].as_u64().unwrap()),
            (k > 1).then_some(3),
            "K = {k}"
        );
        let c = |v: &Value| v.as_f64().unwrap();
        let enc = stage(r, "encoder").unwrap();
        assert!(c(&chunk["p50_ms"]) > 0.0 && c(&chunk["max_ms"]) >= c(&chunk["p50_ms"]));
        assert!(
            c(&enc["mean_ms"]) < c(&chunk["mean_ms"]),
            "encoder inside the chunk"
        );
        assert!(c(&r["in_runtime"]["mean_ms"]) <= c(&chunk["mean_ms"]));
        assert!(c(&r["overhead"]["mean_ms"]) >= 0.0);
        assert!(c(&r["peak_rss_mib"]) > 10.0, "{r}");
    }

    let t = read_json(&trace);
    let events = t["traceEvents"].as_array().unwrap();
    let spans: Vec<&Value> = events.iter().filter(|e| e["ph"] == "X").collect();
    assert!(!spans.is_empty());
    for e in &spans {
        let name = e["name"].as_str().unwrap();
        assert!(STAGE_NAMES.contains(&name), "unexpected span {name}");
        assert!(e["ts"].as_f64().is_some() && e["dur"].as_f64().unwrap() >= 0.0);
    }
    for want in ["capture", "encoder", "denoise_step", "verifier", "chunk"] {
        assert!(spans.iter().any(|e| e["name"] == want), "no {want} span");
    }
    assert!(events
        .iter()
        .any(|e| e["ph"] == "M" && e["name"] == "thread_name"));

    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert_eq!(
        svg.matches("class=\"series\"").count(),
        3,
        "p50, p99, memory"
    );
    // Well-formed XML, read by a real parser.
    let (code, _, err) = run(std::process::Command::new(python())
        .args([
            "-c",
            "import sys, xml.etree.ElementTree as E; E.parse(sys.argv[1])",
        ])
        .arg(&plot));
    assert_eq!(code, 0, "{err}");
}

/// Stage samples of a K = 1 sweep whose capture sleeps `extra`.
fn sweep_with_slow_capture(policy: &mut Policy, extra: Duration) -> Vec<Sample> {
    use tracing_subscriber::layer::SubscriberExt;
    let bundle = Bundle::open(tiny()).unwrap();
    let lang = bundle.instructions[0].language.clone();
    let obs = mowam::npz::read_observation(&sample("mowam-tiny-obs.npz")).unwrap();
    let profiler = Profiler::new();
    let subscriber = tracing_subscriber::registry().with(profiler.layer());
    tracing::subscriber::with_default(subscriber, || {
        let mut capture = || {
            std::thread::sleep(extra);
            Ok(obs.clone())
        };
        let cfg = SweepConfig {
            candidates: vec![1],
            iters: 4,
            warmup: 1,
            seed: 0,
        };
        sweep(policy, &lang, &cfg, &profiler, &mut capture, &mut |_, _| {})
            .unwrap()
            .1
    })
}

fn min_ms(samples: &[Sample], stage: Stage) -> f64 {
    samples
        .iter()
        .filter(|s| s.stage == stage)
        .map(|s| s.dur_ns as f64 / 1e6)
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn an_injected_slow_stage_shows_up_in_that_stage_and_nowhere_else() {
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let mut policy = Policy::load(Bundle::open(tiny()).unwrap(), &engine).unwrap();
    let base = sweep_with_slow_capture(&mut policy, Duration::ZERO);
    let slow = sweep_with_slow_capture(&mut policy, Duration::from_millis(300));
    // Minimums: a loaded machine only ever adds time, so they compare like with like.
    assert!(min_ms(&slow, Stage::Capture) >= 300.0);
    assert!(min_ms(&base, Stage::Capture) < 100.0);
    for s in [
        Stage::Preprocess,
        Stage::Encoder,
        Stage::DenoiseStep,
        Stage::Decode,
        Stage::Chunk,
    ] {
        let (b, w) = (min_ms(&base, s), min_ms(&slow, s));
        assert!(
            w < b + 150.0,
            "{}: {b:.2} ms without, {w:.2} ms with a slow capture",
            s.name()
        );
    }
}

#[test]
fn the_budget_picks_the_largest_fitting_k_or_says_none_fits() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("p.json");
    let (code, out, err) = run(mowam_run()
        .args([
            "profile", "-k", "1,2", "--iters", "2", "--warmup", "0", "--quiet",
        ])
        .args(["--latency-budget", "1000000", "--json"])
        .arg(&json));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("K = 2 is the largest that fits"), "{out}");
    assert_eq!(read_json(&json)["budget"]["k"], 2);

    let (code, out, err) = run(mowam_run()
        .args([
            "profile", "-k", "1", "--iters", "2", "--warmup", "0", "--quiet",
        ])
        .args(["--latency-budget", "0.001"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("no candidate count fits the latency budget of 0.001 ms"),
        "{out}"
    );
}

#[test]
fn bad_profile_requests_fail_before_any_work() {
    for (args, want) in [
        (vec!["-k", "4,2"], "increasing"),
        (vec!["-k", "1,x"], "\"x\""),
        (vec!["--plot", "out.png"], "SVG"),
        (vec!["--iters", "0"], "--iters"),
    ] {
        let (code, out, err) = run(mowam_run().arg("profile").args(&args));
        assert_eq!(code, 2, "{args:?}: {out}{err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn run_prints_every_stage_and_traces_every_thread() {
    let tmp = tempfile::tempdir().unwrap();
    let trace = tmp.path().join("run.json");
    let (code, out, err) = run(mowam_run()
        .arg("--config")
        .arg(loaded_machine_config(tmp.path()))
        .args(["run", "--duration", "8", "--quiet", "--trace"])
        .arg(&trace));
    assert_eq!(code, 0, "{out}\n{err}");
    let table = out
        .split("stages (all episodes")
        .nth(1)
        .unwrap_or_else(|| panic!("{out}"));
    for s in [
        "capture",
        "observation_wait",
        "encoder",
        "denoise_step",
        "chunk",
        "handoff_wait",
        "safety",
        "robot_io",
    ] {
        assert!(table.contains(s), "no {s} row:\n{table}");
    }
    let t = read_json(&trace);
    let names: Vec<&str> = t["traceEvents"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["name"] == "thread_name")
        .map(|e| e["args"]["name"].as_str().unwrap())
        .collect();
    for thread in ["mowam-infer", "mowam-observe", "mowam-robot"] {
        assert!(names.contains(&thread), "{names:?}");
    }
}

#[test]
fn run_summarises_onnx_runtimes_operator_profile() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ort");
    let (code, out, err) = run(mowam_run()
        .arg("--config")
        .arg(loaded_machine_config(tmp.path()))
        .args([
            "run",
            "--fast",
            "--duration",
            "5",
            "--quiet",
            "--ort-profile",
        ])
        .arg(&dir));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("ONNX Runtime per-operator profile"), "{out}");
    for graph in ["encoder.onnx:", "denoiser.onnx:"] {
        assert!(out.contains(graph), "{out}");
    }
    assert!(out.contains("CPUExecutionProvider"), "{out}");
    let files = std::fs::read_dir(&dir).unwrap().count();
    assert!(files >= 2, "{files} profile files");
}

#[test]
fn run_picks_k_from_a_latency_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let config = loaded_machine_config(tmp.path());
    let (code, out, err) = run(mowam_run().arg("--config").arg(&config).args([
        "run",
        "--fast",
        "--duration",
        "5",
        "--quiet",
        "--latency-budget",
        "100000000",
    ]));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("K = 32 (K=1 p99"), "{out}");
    assert!(out.contains("32 candidates"), "{out}");

    let (code, _, err) = run(mowam_run().arg("--config").arg(&config).args([
        "run",
        "--fast",
        "--duration",
        "5",
        "--latency-budget",
        "0.001",
    ]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no candidate count fits"), "{err}");
}

/// The cost curve: several bundles in one run, side by side, one line each; an action-only
/// bundle's K > 1 is timed only when asked, as sampling K candidates.
#[test]
fn profile_compares_bundles_in_one_run() {
    let (_t, action_only) = mutated("action-only");
    let tmp = tempfile::tempdir().unwrap();
    let (json, plot) = (tmp.path().join("c.json"), tmp.path().join("c.svg"));
    let base = |c: &mut std::process::Command| {
        c.args([
            "profile", "-k", "1,2", "--iters", "2", "--warmup", "1", "--quiet",
        ])
        .arg("--model")
        .arg(tiny())
        .arg("--compare")
        .arg(&action_only);
    };
    let mut refused = mowam_run();
    base(&mut refused);
    let (code, _, err) = run(&mut refused);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("action-only") && err.contains("--unverified"),
        "{err}"
    );

    let mut cmd = mowam_run();
    base(&mut cmd);
    let (code, out, err) = run(cmd
        .arg("--unverified")
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&plot));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("compared in one run"), "{out}");
    assert!(
        out.contains("K > 1 is timed as sampling K candidates"),
        "{out}"
    );
    let doc = read_json(&json);
    let bundles = doc["bundles"].as_array().unwrap();
    assert_eq!(bundles.len(), 2);
    assert_eq!(bundles[0]["unverified"], false);
    assert_eq!(bundles[1]["unverified"], true);
    for b in bundles {
        let results = b["results"].as_array().unwrap();
        assert_eq!(results.len(), 2);
        // The action-only bundle runs no verifier even at K = 2.
        let verifier = stage(&results[1], "verifier").is_some();
        assert_eq!(verifier, b["unverified"] == false, "{b}");
    }
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert_eq!(
        svg.matches("class=\"series\"").count(),
        4,
        "latency and memory, one line per bundle"
    );
    // The same name twice: the directory tells them apart.
    assert!(
        svg.contains(&format!("({})", action_only.display())),
        "{svg}"
    );

    // --compare is for local bundles measured one after another.
    let mut remote = mowam_run();
    base(&mut remote);
    let (code, _, err) = run(remote.args(["--policy", "remote:ws://127.0.0.1:9"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--compare"), "{err}");
}
