//! Parity: `mowam-run infer` against the Python reference sampler (onnxruntime + numpy, written
//! from the contract) on the committed bundle with the same noise. Same `chosen`, and every
//! array within 1e-5.

mod common;

use common::*;
use ndarray::ArrayD;

fn parity(k: usize, instruction: &str) {
    let noise = sample(&format!("mowam-tiny-noise-k{k}.npz"));
    parity_of(&tiny(), &noise, k, instruction);
}

fn parity_of(bundle: &std::path::Path, noise: &std::path::Path, k: usize, instruction: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let ours = tmp.path().join("ours.npz");
    let theirs = tmp.path().join("ref.npz");
    let (code, _, err) = run(mowam_run()
        .args(["infer", "--model"])
        .arg(bundle)
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", instruction, "--noise"])
        .arg(noise)
        .arg("--out")
        .arg(&ours));
    assert_eq!(code, 0, "{err}");
    let status = std::process::Command::new(python())
        .current_dir(repo().join("models"))
        .args(["-m", "mowam_ref.reference_sampler", "--model"])
        .arg(bundle)
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", instruction, "--noise"])
        .arg(noise)
        .arg("--out")
        .arg(&theirs)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "reference sampler failed:\n{}",
        String::from_utf8_lossy(&status.stderr)
    );

    let (a, b) = (npz_arrays(&ours), npz_arrays(&theirs));
    let names = |v: &[(String, ArrayD<f64>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b), "same set of arrays");
    if k == 1 {
        assert!(!names(&a).contains(&"scores".to_string()));
    }
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert_eq!(x.shape(), y.shape(), "{name}");
        let diff = x
            .iter()
            .zip(y.iter())
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        if name == "chosen" {
            assert_eq!(x, y, "chosen differs");
        } else {
            assert!(diff <= 1e-5, "{name}: max abs diff {diff}");
        }
        eprintln!("K={k} {name}: max abs diff {diff:e}");
    }
}

#[test]
fn parity_k1() {
    parity(1, "pick up the red cube");
}

#[test]
fn parity_k4() {
    parity(4, "push the blue block to the left");
}

/// An action-only bundle (no [motion], no verifier), made from the tiny bundle's graphs:
/// both implementations run its denoiser without motion and agree.
#[test]
fn parity_action_only() {
    let (_dir, bundle) = mutated("action-only");
    let tmp = tempfile::tempdir().unwrap();
    let noise = tmp.path().join("noise.npz");
    let mut given = ndarray_npy::NpzReader::new(
        std::fs::File::open(sample("mowam-tiny-noise-k1.npz")).unwrap(),
    )
    .unwrap();
    let action: ndarray::Array3<f32> = given.by_name("action").unwrap();
    let mut w = ndarray_npy::NpzWriter::new(std::fs::File::create(&noise).unwrap());
    w.add_array("action", &action).unwrap();
    w.add_array("motion", &ndarray::Array4::<f32>::zeros((1, 32, 0, 10)))
        .unwrap();
    w.finish().unwrap();
    parity_of(&bundle, &noise, 1, "pick up the red cube");
}

/// Two motion views with per-view motion scales (20 numbers each): both implementations
/// decode each view with its own ten, and agree.
#[test]
fn parity_two_motion_views_with_per_view_scales() {
    let (_dir, bundle) = mutated("two-motion-views");
    let tmp = tempfile::tempdir().unwrap();
    let noise = tmp.path().join("noise.npz");
    let mut given = ndarray_npy::NpzReader::new(
        std::fs::File::open(sample("mowam-tiny-noise-k4.npz")).unwrap(),
    )
    .unwrap();
    let action: ndarray::Array3<f32> = given.by_name("action").unwrap();
    let motion: ndarray::Array4<f32> = given.by_name("motion").unwrap();
    let second = motion.mapv(|v| -0.7 * v);
    let both = ndarray::concatenate(ndarray::Axis(2), &[motion.view(), second.view()]).unwrap();
    let mut w = ndarray_npy::NpzWriter::new(std::fs::File::create(&noise).unwrap());
    w.add_array("action", &action).unwrap();
    w.add_array("motion", &both).unwrap();
    w.finish().unwrap();
    parity_of(&bundle, &noise, 4, "push the blue block to the left");
}
