//! Per-chunk latency of the MoWAM sampler through ONNX Runtime, K = 1..32, on the committed
//! tiny bundle, the committed mini bundle (mowam-mini-v3) and a medium bundle (hidden 512, 8
//! layers per branch) exported at bench time.
//!
//! Besides criterion's own report, the same run times the same chunks — same bundle,
//! observation, instruction and noise file — through the Python reference sampler
//! (onnxruntime + numpy) and, where the exporter env with torch exists, the PyTorch eager
//! reference model (K in MOWAM_BENCH_TORCH_K, default 1 and 8; not for the trained mini bundle,
//! which no preset rebuilds), and prints mowam / each as a ratio, with the runtime overhead
//! (chunk wall time minus time inside ONNX Runtime's `run`) and the machine. With the exporter
//! env it also writes each bundle's optimised variants (`MOWAM_BENCH_VARIANTS`, default
//! `int8,ort-cpu`; models/mowam_ref/optimize_bundle.py) and times mowam on them against the
//! same references on the plain export.
//!
//!     cargo bench --bench chunk_latency                 # everything
//!     MOWAM_BENCH_K=1,8 cargo bench --bench chunk_latency
//!     MOWAM_BENCH_BUNDLES=tiny,mini MOWAM_BENCH_VARIANTS=int8 cargo bench --bench chunk_latency
//!
//! The medium bundle and the variants need the exporter env (`scripts/setup.sh --export`);
//! without it the bench says so and measures the committed bundles only.

use std::{
    path::{Path, PathBuf},
    process::Command,
    time::Duration,
};

use criterion::{BenchmarkId, Criterion};
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    npz,
    policy::{Noise, Policy},
};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn list_env<T: std::str::FromStr + Clone>(name: &str, default: &[T]) -> Vec<T> {
    std::env::var(name)
        .ok()
        .map(|v| v.split(',').filter_map(|s| s.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}

/// Exports the medium bundle once into target/bench-bundles; `None` if the exporter env is absent.
fn medium_bundle() -> Option<PathBuf> {
    let dir = repo().join("target/bench-bundles/mowam-medium");
    if dir.join("mowam.toml").is_file() {
        return Some(dir);
    }
    let py = repo().join(".venv-export/bin/python");
    if !py.exists() {
        eprintln!("medium bundle skipped: it is exported at bench time with torch; run scripts/setup.sh --export first");
        return None;
    }
    eprintln!(
        "exporting the medium bundle (hidden 512, 8+8 layers) into {} ...",
        dir.display()
    );
    let status = Command::new(py)
        .current_dir(repo().join("models"))
        .args([
            "-m",
            "mowam_ref.export",
            "--preset",
            "medium",
            "--threads",
            "2",
            "--out",
        ])
        .arg(&dir)
        .status()
        .expect("run exporter");
    assert!(status.success(), "medium export failed");
    Some(dir)
}

struct Case {
    name: &'static str,
    dir: PathBuf,
}

/// Writes the optimised variant `variant` of `case` (models/mowam_ref/optimize_bundle.py)
/// into target/bench-bundles; `None` without the exporter env.
fn variant_bundle(case: &Case, variant: &str) -> Option<PathBuf> {
    let py = repo().join(".venv-export/bin/python");
    if !py.exists() {
        return None;
    }
    let out = repo().join(format!("target/bench-bundles/{}-{variant}", case.name));
    let status = Command::new(py)
        .current_dir(repo().join("models"))
        .args(["-m", "mowam_ref.optimize_bundle", "--bundle"])
        .arg(&case.dir)
        .arg("--out")
        .arg(&out)
        .args(["--variant", variant, "--force"])
        .stdout(std::process::Stdio::null())
        .status()
        .expect("run optimize_bundle");
    assert!(
        status.success(),
        "{variant} variant of {} failed",
        case.name
    );
    Some(out)
}

/// Times `iters` chunks of `policy`: ((p50, min) ms, p50 overhead ms).
fn time_chunks(
    policy: &mut Policy,
    obs: &mowam::policy::Observation,
    lang: &mowam::bundle::Language,
    k: usize,
    noise: &Noise,
    iters: usize,
) -> ((f64, f64), f64) {
    for _ in 0..2 {
        let _ = policy.infer(obs, lang, k, noise).unwrap();
    }
    let mut total = vec![];
    let mut overhead = vec![];
    for _ in 0..iters {
        let chunk = policy.infer(obs, lang, k, noise).unwrap();
        total.push(chunk.timing.total.as_secs_f64() * 1e3);
        overhead.push(chunk.timing.overhead().as_secs_f64() * 1e3);
    }
    total.sort_by(f64::total_cmp);
    overhead.sort_by(f64::total_cmp);
    (
        (percentile(&total, 0.5), total[0]),
        percentile(&overhead, 0.5),
    )
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// Python onnxruntime reference: per-chunk (p50, min) in ms over `iters` chunks.
fn python_times(dir: &Path, iters: usize, obs: &Path, noise: &Path) -> Option<(f64, f64)> {
    let json = tempfile_path("ref.json");
    let mut cmd = Command::new(repo().join(".venv/bin/python"));
    cmd.args(["-m", "mowam_ref.reference_sampler", "--model"])
        .arg(dir)
        .args(["--time", &iters.to_string()]);
    reference_times(cmd, obs, noise, &json, "python reference")
}

/// PyTorch eager reference model (rebuilt from the export preset and seed): (p50, min) ms.
fn torch_times(
    dir: &Path,
    preset: &str,
    iters: usize,
    obs: &Path,
    noise: &Path,
) -> Option<(f64, f64)> {
    let py = repo().join(".venv-export/bin/python");
    if !py.exists() {
        return None;
    }
    let json = tempfile_path("eager.json");
    let mut cmd = Command::new(py);
    cmd.args([
        "-m",
        "mowam_ref.eager_sampler",
        "--preset",
        preset,
        "--seed",
        "0",
        "--model",
    ])
    .arg(dir)
    .args(["--time", &iters.to_string()]);
    reference_times(cmd, obs, noise, &json, "torch eager reference")
}

fn reference_times(
    mut cmd: Command,
    obs: &Path,
    noise: &Path,
    json: &Path,
    what: &str,
) -> Option<(f64, f64)> {
    let out = cmd
        .current_dir(repo().join("models"))
        .arg("--obs")
        .arg(obs)
        .args(["--instruction", "pick up the red cube", "--noise"])
        .arg(noise)
        .args(["--warmup", "2", "--json"])
        .arg(json)
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!("{what} failed: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let text = std::fs::read_to_string(json).ok()?;
    Some((json_number(&text, "p50_ms")?, json_number(&text, "min_ms")?))
}

/// The noise all three implementations start from, as a NOISE.npz.
fn write_noise(path: &Path, action: &ndarray::Array3<f32>, motion: &ndarray::Array4<f32>) {
    let mut w = ndarray_npy::NpzWriter::new(std::fs::File::create(path).unwrap());
    w.add_array("action", action).unwrap();
    w.add_array("motion", motion).unwrap();
    w.finish().unwrap();
}

fn json_number(text: &str, key: &str) -> Option<f64> {
    let key = format!("\"{key}\":");
    let start = text.find(&key)? + key.len();
    let rest = text[start..].trim_start();
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    rest[..end].trim().parse().ok()
}

fn tempfile_path(name: &str) -> PathBuf {
    let dir = repo().join("target/bench-bundles");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn machine() -> String {
    mowam::profiling::sweep::machine_description()
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let mut criterion = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5))
        .configure_from_args();
    let ks: Vec<usize> = list_env("MOWAM_BENCH_K", &[1, 4, 8, 16, 32]);
    let torch_ks: Vec<usize> = list_env("MOWAM_BENCH_TORCH_K", &[1, 8]);
    let which: Vec<String> = list_env(
        "MOWAM_BENCH_BUNDLES",
        &["tiny".to_string(), "mini".to_string(), "medium".to_string()],
    );
    let variants: Vec<String> = list_env(
        "MOWAM_BENCH_VARIANTS",
        &["int8".to_string(), "ort-cpu".to_string()],
    );
    let mut cases = vec![];
    if which.iter().any(|w| w == "tiny") {
        cases.push(Case {
            name: "tiny",
            dir: repo().join("models/mowam-tiny"),
        });
    }
    if which.iter().any(|w| w == "mini") {
        cases.push(Case {
            name: "mini",
            dir: repo().join("models/mowam-mini-v3"),
        });
    }
    if full && which.iter().any(|w| w == "medium") {
        if let Some(dir) = medium_bundle() {
            cases.push(Case {
                name: "medium",
                dir,
            });
        }
    }

    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime: run scripts/setup.sh");
    let obs_path = repo().join("models/samples/mowam-tiny-obs.npz");
    let obs = npz::read_observation(&obs_path).unwrap();
    let mut table = vec![];
    for case in &cases {
        let bundle = Bundle::open(&case.dir).unwrap();
        let lang = bundle
            .instruction("pick up the red cube")
            .unwrap()
            .language
            .clone();
        let dims = bundle.dims;
        let mut policy = Policy::load(bundle, &engine).unwrap();
        // The optimised variants of the same bundle, timed on the same chunks.
        let mut variant_policies: Vec<(String, Policy)> = Vec::new();
        if full {
            for v in &variants {
                if let Some(dir) = variant_bundle(case, v) {
                    let b = Bundle::open(&dir).unwrap();
                    variant_policies.push((
                        format!("{}+{v}", case.name),
                        Policy::load(b, &engine).unwrap(),
                    ));
                }
            }
        }
        let mut group = criterion.benchmark_group(format!("chunk/{}", case.name));
        for &k in &ks {
            group.bench_with_input(BenchmarkId::from_parameter(k), &k, |b, &k| {
                b.iter(|| policy.infer(&obs, &lang, k, &Noise::Seeded(1)).unwrap())
            });
        }
        group.finish();
        if !full {
            continue;
        }
        // Same chunks, own stopwatch, for the side-by-side ratio and the overhead split.
        for &k in &ks {
            let iters = if case.name == "tiny" { 20 } else { 5 };
            let (action, motion) = Noise::Seeded(1).draw(k, &dims).unwrap();
            let noise_path = tempfile_path(&format!("noise-{}-k{k}.npz", case.name));
            write_noise(&noise_path, &action, &motion);
            let noise = Noise::Given { action, motion };
            let (ours, ovh) = time_chunks(&mut policy, &obs, &lang, k, &noise, iters);
            let theirs = python_times(&case.dir, iters, &obs_path, &noise_path);
            // Eager torch rebuilds the exporter's model from its preset; a trained bundle has none.
            let eager = if torch_ks.contains(&k) && case.name != "mini" {
                torch_times(&case.dir, case.name, iters, &obs_path, &noise_path)
            } else {
                None
            };
            table.push((case.name.to_string(), k, ours, ovh, theirs, eager));
            // Variants against the same references on the plain export (the target's terms).
            for (name, vp) in &mut variant_policies {
                let (v, vovh) = time_chunks(vp, &obs, &lang, k, &noise, iters);
                table.push((name.clone(), k, v, vovh, theirs, eager));
            }
        }
    }
    criterion.final_summary();
    if full {
        println!(
            "\nper-chunk latency in ms, p50 and min over the same iterations (machine: {})",
            machine()
        );
        println!(
            "{:<14} {:>3} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>8} {:>8} {:>8} {:>8} {:>16}",
            "bundle",
            "K",
            "mowam p50",
            "ort-py p50",
            "torch p50",
            "mowam min",
            "ort-py min",
            "torch min",
            "/py p50",
            "/py min",
            "/pt p50",
            "/pt min",
            "overhead ms (%)"
        );
        for (name, k, (p50, min), ovh, theirs, eager) in table {
            let (pp50, pmin) = theirs.unwrap_or((f64::NAN, f64::NAN));
            let (tp50, tmin) = eager.unwrap_or((f64::NAN, f64::NAN));
            println!(
                "{name:<14} {k:>3} {p50:>10.2} {pp50:>10.2} {tp50:>10.2} {min:>10.2} {pmin:>10.2} {tmin:>10.2} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>9.3} ({:.2}%)",
                p50 / pp50,
                min / pmin,
                p50 / tp50,
                min / tmin,
                ovh,
                100.0 * ovh / p50
            );
        }
        println!("/py = mowam / Python onnxruntime reference sampler, /pt = mowam / PyTorch eager reference model (below 1: mowam is faster; NaN: not run); overhead = chunk time outside ONNX Runtime's run calls");
        println!("BUNDLE+VARIANT rows: mowam on the optimised variant (mowam_ref.optimize_bundle), against the references on the plain export");
    }
}
