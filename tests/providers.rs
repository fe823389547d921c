//! Execution providers and the ONNX Runtime library: no silent fallback, clear errors.

mod common;

use common::*;

#[test]
fn doctor_reports_the_library_and_what_runs_here() {
    let (code, out, err) = run(mowam_run().arg("doctor"));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("version    1.31.1"), "{out}");
    assert!(out.contains("API level  31"), "{out}");
    assert!(out.contains("CPUExecutionProvider"), "{out}");
    let cpu = out
        .lines()
        .find(|l| l.starts_with("cpu "))
        .expect("cpu row");
    // "yes" only once a profiled run showed every node on the CPU provider and the
    // arithmetic probe gave exactly the expected numbers.
    assert!(
        cpu.contains("yes (profiled: ")
            && cpu.ends_with(
                " on CPUExecutionProvider; computed (a·b + c)·s = [21, -5, 12, 18] exactly)"
            ),
        "{cpu}"
    );
    // Not a Jetson here: doctor says nothing about L4T.
    if !std::path::Path::new("/etc/nv_tegra_release").exists() {
        assert!(
            !out.contains("Jetson ") && !out.contains("WARNING"),
            "{out}"
        );
    }
    // The CPU wheel has no CUDA: doctor must say so rather than claim it works.
    let cuda = out
        .lines()
        .find(|l| l.starts_with("cuda "))
        .expect("cuda row");
    assert!(
        cuda.contains("no: ") && cuda.contains("built without CUDAExecutionProvider"),
        "{cuda}"
    );
}

#[test]
fn the_probe_computes_on_the_cpu_and_its_values_pass_the_check() {
    use mowam::engine::{Engine, EngineConfig, Provider};
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let probes = engine.probe_providers();
    let cpu = probes.iter().find(|p| p.provider == Provider::Cpu).unwrap();
    let placement = cpu.works.as_ref().expect("the probe runs on the CPU");
    // Real kernels ran (MatMul/Add, possibly fused into Gemm, and Mul), all on the CPU.
    assert!(placement.total() >= 2, "{}", placement.summary());
    assert!(
        placement.verify(Provider::Cpu).is_ok(),
        "{}",
        placement.summary()
    );
    for p in probes.iter().filter(|p| p.provider != Provider::Cpu) {
        let e = p.works.as_ref().unwrap_err();
        assert!(e.contains("was built without"), "{}: {e}", p.provider);
    }
}

#[test]
fn the_probe_check_rejects_any_wrong_result() {
    use mowam::bundle::{ARITHMETIC_PROBE_INPUTS, ARITHMETIC_PROBE_OUTPUT};
    use mowam::engine::check_probe_output;
    let want = ARITHMETIC_PROBE_OUTPUT.values;
    assert_eq!(want, [21.0, -5.0, 12.0, 18.0]);
    assert_eq!(check_probe_output(&[2, 2], want), Ok(()));
    let c = ARITHMETIC_PROBE_INPUTS[2].values;
    let one_ulp = f32::from_bits(21f32.to_bits() + 1);
    for (what, got) in [
        ("zeros (a kernel that never ran)", vec![0.0; 4]),
        ("an input copied through", c.to_vec()),
        ("transposed", vec![21.0, 12.0, -5.0, 18.0]),
        ("the Mul skipped", vec![10.5, 5.0, 24.0, 6.0]),
        ("one ulp off", vec![one_ulp, -5.0, 12.0, 18.0]),
        ("NaN", vec![f32::NAN, -5.0, 12.0, 18.0]),
        ("too few values", vec![21.0, -5.0, 12.0]),
    ] {
        let e = check_probe_output(&[2, 2], &got).expect_err(what);
        assert!(
            e.contains("computed (a·b + c)·s = [")
                && e.contains("the exact result is [21, -5, 12, 18]"),
            "{what}: {e}"
        );
    }
    let e = check_probe_output(&[2, 2], &[0.0; 4]).unwrap_err();
    assert!(e.contains("= [0, 0, 0, 0] but"), "says what it got: {e}");
    let e = check_probe_output(&[4], want).unwrap_err();
    assert!(e.contains("returned shape [4], expected [2, 2]"), "{e}");
}

fn infer_with(args: &[&str]) -> (i32, String, String) {
    let tmp = tempfile::tempdir().unwrap();
    let mut c = mowam_run();
    c.args(args)
        .args(["infer", "--model"])
        .arg(tiny())
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", "pick up the red cube", "--out"])
        .arg(tmp.path().join("o.npz"));
    run(&mut c)
}

#[test]
fn a_provider_that_cannot_run_is_an_error() {
    for p in ["cuda", "tensorrt"] {
        let (code, _, err) = infer_with(&["--provider", p]);
        assert_eq!(code, 4, "{err}");
        assert!(
            err.contains(&format!("execution provider {p} is unavailable")),
            "{err}"
        );
        assert!(
            err.contains("--fallback cpu"),
            "the error says how to proceed: {err}"
        );
    }
}

#[test]
fn fallback_cpu_runs_and_says_so_loudly() {
    let (code, out, err) = infer_with(&["--provider", "tensorrt", "--fallback", "cpu"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("PROVIDER FALLBACK: tensorrt cannot run"),
        "a warning on stderr: {err}"
    );
    assert!(
        out.contains("on cpu  (FALLBACK from tensorrt"),
        "and in the report: {out}"
    );
}

#[test]
fn library_search_errors_name_the_place() {
    let (code, _, err) =
        run(mowam_run().args(["--ort-lib", "/nonexistent/libonnxruntime.so", "doctor"]));
    assert_eq!(code, 4);
    assert!(
        err.contains("/nonexistent/libonnxruntime.so (--ort-lib): no such file"),
        "{err}"
    );
    let (code, _, err) = run(mowam_run()
        .env("ORT_DYLIB_PATH", "/nonexistent/x.so")
        .arg("doctor"));
    assert_eq!(code, 4);
    assert!(err.contains("(ORT_DYLIB_PATH): no such file"), "{err}");
    // A real shared library that is not ONNX Runtime.
    let libm = [
        "/lib/x86_64-linux-gnu/libm.so.6",
        "/usr/lib/x86_64-linux-gnu/libm.so.6",
        "/lib/aarch64-linux-gnu/libm.so.6",
    ]
    .into_iter()
    .find(|p| std::path::Path::new(p).exists());
    if let Some(libm) = libm {
        let (code, _, err) = run(mowam_run().args(["--ort-lib", libm, "doctor"]));
        assert_eq!(code, 4);
        assert!(err.contains("does not export OrtGetApiBase"), "{err}");
    }
    // A thread count of 0 is a bad setting (2), not a missing ONNX Runtime.
    let (code, _, err) = run(mowam_run().args(["--intra-threads", "0", "doctor"]));
    assert_eq!(code, 2);
    assert!(
        err.contains("--intra-threads / [runtime] intra_threads is 0"),
        "{err}"
    );
}
