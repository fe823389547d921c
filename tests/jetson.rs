//! Jetson deployment paths on this CPU-only machine: TensorRT engine building and the
//! prebuilt-engine guard give the clear provider error, `--fallback cpu` runs and says so,
//! the placement check reports every graph, and the IoBinding path gives bit-identical chunks.

mod common;

use common::*;
use ndarray::ArrayD;
use ndarray_npy::NpzReader;
use std::{fs::File, path::Path};

#[test]
fn engines_build_without_tensorrt_is_the_provider_error() {
    let cache = tempfile::tempdir().unwrap();
    let (code, out, err) = run(mowam_run()
        .args(["engines", "build", "--model"])
        .arg(tiny())
        .arg("--engine-cache")
        .arg(cache.path()));
    assert_eq!(code, 4, "{out}{err}");
    assert!(
        err.contains("execution provider tensorrt is unavailable")
            && err.contains("built without TensorrtExecutionProvider")
            && err.contains("no engines to build"),
        "{err}"
    );
    // Nothing was built, so nothing may claim to be.
    assert_eq!(std::fs::read_dir(cache.path()).unwrap().count(), 0);
}

#[test]
fn run_on_tensorrt_or_cuda_without_them_is_the_provider_error() {
    for p in ["tensorrt", "cuda"] {
        let (code, _, err) = run(mowam_run().args([
            "--provider",
            p,
            "run",
            "--fast",
            "--duration",
            "0.5",
            "--quiet",
        ]));
        assert_eq!(code, 4, "{err}");
        assert!(
            err.contains(&format!("execution provider {p} is unavailable"))
                && err.contains("--fallback cpu"),
            "{err}"
        );
    }
}

#[test]
fn fallback_cpu_runs_and_says_so_with_the_placement_of_every_graph() {
    let (code, out, err) = run(mowam_run().args([
        "--provider",
        "tensorrt",
        "--fallback",
        "cpu",
        "run",
        "--fast",
        "--duration",
        "0.5",
        "--quiet",
    ]));
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("PROVIDER FALLBACK: tensorrt cannot run"),
        "{err}"
    );
    for g in ["encoder.onnx", "denoiser.onnx", "verifier.onnx"] {
        let line = out
            .lines()
            .find(|l| l.starts_with("placement") && l.contains(g))
            .unwrap_or_else(|| panic!("no placement line for {g}:\n{out}"));
        assert!(
            line.contains("on CPUExecutionProvider") && line.contains("FALLBACK to cpu"),
            "{line}"
        );
        assert!(!line.contains(" 0 nodes checked"), "{line}");
    }
}

#[test]
fn a_plain_cpu_run_says_why_it_skips_the_placement_check() {
    let (code, out, err) =
        run(mowam_run().args(["run", "--fast", "--duration", "0.5", "--quiet", "-k", "2"]));
    assert_eq!(code, 0, "{err}");
    let lines: Vec<&str> = out.lines().filter(|l| l.starts_with("placement")).collect();
    assert_eq!(lines.len(), 1, "{out}");
    assert!(lines[0].contains("cpu requested"), "{}", lines[0]);
}

/// The check itself on real graphs, through the library: every node of every graph, counted.
#[test]
fn the_placement_check_counts_every_node_of_every_graph() {
    use mowam::{
        bundle::Bundle,
        engine::{Engine, EngineConfig, Provider},
    };
    let bundle = Bundle::open(tiny()).unwrap();
    let engine = Engine::load(EngineConfig::default()).unwrap();
    let rows = mowam::commands::placement::check(&bundle, &engine, 1).unwrap();
    let graphs: Vec<&str> = rows.iter().map(|r| r.graph.as_str()).collect();
    // K = 1 is raised to 2 for the check so the verifier runs too.
    assert_eq!(graphs, ["encoder.onnx", "denoiser.onnx", "verifier.onnx"]);
    for r in &rows {
        assert_eq!(r.provider, Provider::Cpu);
        assert!(r.placement.total() > 10, "{r:?}");
        assert!(r.placement.foreign(Provider::Cpu).is_empty(), "{r:?}");
        assert!(r.placement.verify(Provider::Cuda).is_err());
    }
}

fn infer(extra: &[&str], k: &str, out: &Path) -> String {
    let (code, stdout, err) = run(mowam_run()
        .args(extra)
        .args(["infer", "--model"])
        .arg(tiny())
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args([
            "--instruction",
            "pick up the red cube",
            "--seed",
            "7",
            "-k",
            k,
            "--out",
        ])
        .arg(out));
    assert_eq!(code, 0, "{stdout}{err}");
    stdout
}

fn arrays(path: &Path) -> Vec<(String, ArrayD<f32>)> {
    let mut npz = NpzReader::new(File::open(path).unwrap()).unwrap();
    let mut names = npz.names().unwrap();
    names.sort();
    names
        .into_iter()
        .filter_map(|n| {
            let a: Result<ArrayD<f32>, _> = npz.by_name(&n);
            a.ok().map(|a| (n, a))
        })
        .collect()
}

#[test]
fn io_binding_on_the_cpu_gives_bit_identical_chunks() {
    let tmp = tempfile::tempdir().unwrap();
    for k in ["1", "4"] {
        let plain = tmp.path().join(format!("plain{k}.npz"));
        let bound = tmp.path().join(format!("bound{k}.npz"));
        let said = infer(&["--io-binding", "off"], k, &plain);
        assert!(said.contains("binding    plain run calls"), "{said}");
        // auto is off on the CPU.
        let said = infer(&[], k, &plain);
        assert!(said.contains("binding    plain run calls"), "{said}");
        let said = infer(&["--io-binding", "on"], k, &bound);
        assert!(said.contains("binding    IoBinding"), "{said}");
        let (a, b) = (arrays(&plain), arrays(&bound));
        assert!(a.iter().any(|(n, _)| n.starts_with("action")), "{a:?}");
        assert_eq!(a.len(), b.len());
        for ((na, va), (nb, vb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert_eq!(va.shape(), vb.shape(), "{na}");
            let same = va
                .iter()
                .zip(vb.iter())
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(
                same,
                "{na} differs between the plain and the IoBinding path (K = {k})"
            );
        }
    }
    // A different seed must change the result, or the comparison above proves nothing.
    let other = tmp.path().join("other.npz");
    let (code, _, err) = run(mowam_run()
        .args(["--io-binding", "on", "infer", "--model"])
        .arg(tiny())
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args([
            "--instruction",
            "pick up the red cube",
            "--seed",
            "8",
            "-k",
            "4",
            "--out",
        ])
        .arg(&other));
    assert_eq!(code, 0, "{err}");
    let a = arrays(&tmp.path().join("bound4.npz"));
    let c = arrays(&other);
    assert!(a.iter().zip(&c).any(|((_, x), (_, y))| x != y));
}

#[test]
fn a_tensorrt_config_section_is_read_and_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("mowam.toml");
    std::fs::write(
        &cfg,
        "[runtime]\nprovider = \"cpu\"\nio_binding = \"on\"\n[runtime.tensorrt]\nfp16 = true\ncache_dir = \"engines\"\ncandidates_max = 8\n",
    )
    .unwrap();
    let (code, out, err) = run(mowam_run().arg("--config").arg(&cfg).arg("doctor"));
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains(&format!(
            "engines    {}",
            tmp.path().join("engines").display()
        )),
        "{out}"
    );
    std::fs::write(&cfg, "[runtime.tensorrt]\nfp61 = true\n").unwrap();
    let (code, _, err) = run(mowam_run().arg("--config").arg(&cfg).arg("doctor"));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("fp61"), "{err}");
}

#[test]
fn the_packaged_config_parses_and_keeps_engines_on_persistent_storage() {
    let cfg = repo().join("packaging/mowam.toml");
    let (code, out, err) = run(mowam_run().arg("--config").arg(&cfg).arg("doctor"));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("engines    /var/lib/mowam/engines"), "{out}");
    // The service's provider has no library here: the packaged config must say so clearly.
    let (code, _, err) = run(mowam_run()
        .arg("--config")
        .arg(&cfg)
        .args(["--provider", "tensorrt", "engines", "build", "--model"])
        .arg(tiny()));
    assert_eq!(code, 4, "{err}");
    assert!(err.contains("tensorrt is unavailable"), "{err}");
}

/// Inpainting edits the candidates on the host every step, so the bound path takes its
/// per-step branch there: it must match the plain path bit for bit too.
#[test]
fn io_binding_with_inpainting_guidance_matches_the_plain_path() {
    use mowam::{
        bundle::Bundle,
        engine::{Engine, EngineConfig, IoBindingMode},
        policy::{Guidance, Noise, Policy},
    };
    let bundle = Bundle::open(tiny()).unwrap();
    let obs = mowam::npz::read_observation(&sample("mowam-tiny-obs.npz")).unwrap();
    let lang = bundle.instructions[0].language.clone();
    let (h, a) = (bundle.dims.horizon, bundle.dims.action_dim);
    let committed =
        ndarray::Array2::from_shape_fn((h, a), |(i, j)| 0.01 * (i as f32) - 0.02 * j as f32);
    let guidance = Guidance::ramp(committed, 3, 8);
    let chunk = |mode: IoBindingMode| {
        let engine = Engine::load(EngineConfig {
            io_binding: mode,
            ..EngineConfig::default()
        })
        .unwrap();
        let mut policy = Policy::load(bundle.clone(), &engine).unwrap();
        assert_eq!(policy.uses_io_binding(), mode == IoBindingMode::On);
        policy
            .infer_guided(&obs, &lang, 4, &Noise::Seeded(3), Some(&guidance))
            .unwrap()
    };
    let plain = chunk(IoBindingMode::Off);
    let bound = chunk(IoBindingMode::On);
    let bits = |x: &ndarray::Array3<f32>| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        bits(&plain.candidates_action),
        bits(&bound.candidates_action)
    );
    assert_eq!(
        plain.motion.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        bound.motion.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(plain.scores, bound.scores);
    assert_eq!(plain.chosen, bound.chosen);
    // The frozen prefix really was held, so guidance was in play.
    let unguided = {
        let engine = Engine::load(EngineConfig::default()).unwrap();
        let mut policy = Policy::load(bundle.clone(), &engine).unwrap();
        policy.infer(&obs, &lang, 4, &Noise::Seeded(3)).unwrap()
    };
    assert_ne!(
        bits(&unguided.candidates_action),
        bits(&plain.candidates_action)
    );
}
