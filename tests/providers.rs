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
    // "yes" only once a profiled run showed the node on the CPU provider.
    assert!(
        cpu.ends_with("yes (profiled: 1 on CPUExecutionProvider)"),
        "{cpu}"
    );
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
