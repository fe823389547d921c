//! The TensorRT engine cache on this CPU-only machine: `engines build` refuses without the
//! provider and leaves nothing that claims engines exist (also when `--fallback cpu` is
//! given), and the TensorRT version for the cache key is read through ONNX Runtime's loaded
//! libraries without harm when the library has no TensorRT provider.

mod common;

use common::*;

#[test]
fn engines_build_with_fallback_still_builds_nothing_and_marks_nothing() {
    let cache = tempfile::tempdir().unwrap();
    let (code, out, err) = run(mowam_run()
        .args(["--fallback", "cpu", "engines", "build", "--model"])
        .arg(tiny())
        .arg("--engine-cache")
        .arg(cache.path()));
    // A fallback would build no engine, so the build ignores it and says TensorRT is missing.
    assert_eq!(code, 4, "{out}{err}");
    assert!(
        err.contains("execution provider tensorrt is unavailable")
            && err.contains("no engines to build"),
        "{err}"
    );
    assert!(out.is_empty(), "{out}");
    assert_eq!(std::fs::read_dir(cache.path()).unwrap().count(), 0);
}

#[test]
fn the_tensorrt_version_comes_from_loaded_libraries_and_a_cpu_library_is_harmless() {
    use mowam::engine::{
        tensorrt::{loaded_tensorrt, mapped_libraries, Platform},
        Engine, EngineConfig,
    };
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    // The parser finds the ONNX Runtime this process really mapped, from the real maps file.
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    let want = std::fs::canonicalize(&engine.library().path).unwrap();
    let mapped = mapped_libraries(&maps, |p| std::fs::canonicalize(p).is_ok_and(|c| c == want));
    assert_eq!(mapped.len(), 1, "{} not in:\n{maps}", want.display());

    // Asking this CPU-only library to load its TensorRT provider fails inside ONNX Runtime
    // ("not enabled in this build"), which detection must absorb.
    let p = Platform::detect(&engine.library().version, 0);
    assert_eq!(p.ort_version, engine.library().version);
    assert!(!p.tensorrt_source.is_empty());
    if loaded_tensorrt().is_none() && mowam::engine::tensorrt::tensorrt_version().is_none() {
        assert_eq!(p.tensorrt_version, "unknown");
        assert_eq!(p.tensorrt_source, "no libnvinfer found");
    }
    // Detection is repeatable (the key must not change between `engines build` and `run`).
    assert_eq!(Platform::detect(&engine.library().version, 0), p);
}
