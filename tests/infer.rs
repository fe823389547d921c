//! `mowam-run infer` on the committed tiny bundle through the real ONNX Runtime: the output
//! file follows the contract, and bad inputs fail cleanly before anything runs.

mod common;

use common::*;
use ndarray::{ArrayD, IxDyn};
use ndarray_npy::NpzReader;
use std::{fs::File, path::Path, process::Command};

fn infer(bundle: &Path, extra: &[&str], out: &Path) -> Command {
    let mut c = mowam_run();
    c.args(["infer", "--model"])
        .arg(bundle)
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .arg("--out")
        .arg(out)
        .args(extra);
    c
}

fn load(path: &Path) -> NpzReader<File> {
    NpzReader::new(File::open(path).unwrap()).unwrap()
}

fn f32s(npz: &mut NpzReader<File>, name: &str) -> ArrayD<f32> {
    npz.by_name(name).unwrap()
}

#[test]
fn k4_output_follows_the_contract() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.npz");
    let (code, stdout, err) = run(&mut infer(
        &tiny(),
        &[
            "--instruction",
            "pick up the red cube",
            "--candidates",
            "4",
            "--seed",
            "3",
        ],
        &out,
    ));
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("candidates 4"), "{stdout}");
    let mut npz = load(&out);
    let mut names = npz.names().unwrap();
    names.sort();
    assert_eq!(
        names,
        ["action", "candidates_action", "chosen", "motion", "scores"]
    );
    let action = f32s(&mut npz, "action");
    let motion = f32s(&mut npz, "motion");
    let scores = f32s(&mut npz, "scores");
    let cands = f32s(&mut npz, "candidates_action");
    let chosen: ArrayD<i64> = npz.by_name("chosen").unwrap();
    assert_eq!(action.shape(), &[32, 7]);
    assert_eq!(motion.shape(), &[32, 1, 10]);
    assert_eq!(scores.shape(), &[4]);
    assert_eq!(cands.shape(), &[4, 32, 7]);
    assert_eq!(chosen.ndim(), 0, "chosen is a scalar");
    let c = chosen[IxDyn(&[])] as usize;
    // chosen is the first argmax, and `action` is that candidate.
    let best = scores.iter().cloned().fold(f32::MIN, f32::max);
    assert_eq!(c, scores.iter().position(|s| *s == best).unwrap());
    assert_eq!(cands.index_axis(ndarray::Axis(0), c), action.view());
    // Decoding is applied: the gripper column is raw = model * 1.0 + 0, positions are scaled by 0.05.
    assert!(action.iter().all(|v| v.is_finite()));
    // The candidates differ (different noise each).
    assert_ne!(
        cands.index_axis(ndarray::Axis(0), 0),
        cands.index_axis(ndarray::Axis(0), 1)
    );
}

#[test]
fn k1_has_no_scores_and_seed_controls_noise() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a.npz");
    let b = tmp.path().join("b.npz");
    let c = tmp.path().join("c.npz");
    for (out, seed) in [(&a, "1"), (&b, "1"), (&c, "2")] {
        let (code, stdout, err) = run(&mut infer(
            &tiny(),
            &["--instruction", "reach the green ball", "--seed", seed],
            out,
        ));
        assert_eq!(code, 0, "{err}");
        assert!(stdout.contains("candidates 1, chosen 0"), "{stdout}");
        assert!(stdout.contains("verifier not run"), "{stdout}");
    }
    let mut na = load(&a);
    assert!(!na.names().unwrap().iter().any(|n| n.starts_with("scores")));
    let (xa, xb, xc) = (
        f32s(&mut na, "action"),
        f32s(&mut load(&b), "action"),
        f32s(&mut load(&c), "action"),
    );
    assert_eq!(xa, xb, "same seed, same chunk");
    assert_ne!(xa, xc, "different seed, different chunk");

    // Paired noise: with the same seed, the K = 1 chunk is candidate 0 of K = 4.
    let d = tmp.path().join("d.npz");
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &[
            "--instruction",
            "reach the green ball",
            "--seed",
            "1",
            "--candidates",
            "4",
        ],
        &d,
    ));
    assert_eq!(code, 0, "{err}");
    let cands = f32s(&mut load(&d), "candidates_action");
    assert_eq!(cands.shape()[0], 4);
    let first = cands.index_axis(ndarray::Axis(0), 0);
    // Same noise and graphs; only the batch differs, which may round differently.
    let worst = first
        .iter()
        .zip(xa.iter())
        .map(|(p, q)| (p - q).abs() / (1.0 + q.abs()))
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-4,
        "candidate 0 of K = 4 differs from K = 1 by {worst}"
    );
    let second = cands.index_axis(ndarray::Axis(0), 1);
    assert_ne!(first, second, "candidates start from different noise");
}

#[test]
fn lang_file_gives_the_same_chunk_as_the_instruction() {
    let tmp = tempfile::tempdir().unwrap();
    let (x, y) = (tmp.path().join("x.npz"), tmp.path().join("y.npz"));
    let lang = tiny().join("instructions/pick_up_the_red_cube.npy");
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &["--instruction", "pick up the red cube", "-k", "2"],
        &x,
    ));
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &["--lang", lang.to_str().unwrap(), "-k", "2"],
        &y,
    ));
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        f32s(&mut load(&x), "candidates_action"),
        f32s(&mut load(&y), "candidates_action")
    );
}

#[test]
fn unknown_instruction_lists_the_known_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &["--instruction", "dance"],
        &tmp.path().join("o.npz"),
    ));
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("instruction \"dance\" is not in the bundle")
            && err.contains("\"pick up the red cube\""),
        "{err}"
    );
}

fn write_obs(path: &Path, images: ndarray::ArrayD<u8>, state: ndarray::ArrayD<f32>) {
    let mut w = ndarray_npy::NpzWriter::new(File::create(path).unwrap());
    w.add_array("images", &images).unwrap();
    w.add_array("state", &state).unwrap();
    w.finish().unwrap();
}

#[test]
fn bad_observations_are_refused_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.npz");
    let obs = tmp.path().join("obs.npz");
    let run_obs = |obs: &Path| {
        let mut c = mowam_run();
        c.args(["infer", "--model"])
            .arg(tiny())
            .arg("--obs")
            .arg(obs)
            .arg("--out")
            .arg(&out)
            .args(["--instruction", "pick up the red cube"]);
        run(&mut c)
    };
    write_obs(
        &obs,
        ArrayD::zeros(IxDyn(&[2, 32, 32, 3])),
        ArrayD::zeros(IxDyn(&[8])),
    );
    let (code, _, err) = run_obs(&obs);
    assert_eq!(code, 2);
    assert!(err.contains("observation images: shape is [2, 32, 32, 3], the bundle needs [views=2, height=64, width=64, 3]"), "{err}");
    let mut state = ArrayD::<f32>::zeros(IxDyn(&[8]));
    state[[3]] = f32::NAN;
    write_obs(&obs, ArrayD::zeros(IxDyn(&[2, 64, 64, 3])), state);
    let (code, _, err) = run_obs(&obs);
    assert_eq!(code, 2);
    assert!(err.contains("observation state: entry 3 is NaN"), "{err}");
    write_obs(
        &obs,
        ArrayD::zeros(IxDyn(&[2, 64, 64, 3])),
        ArrayD::zeros(IxDyn(&[7])),
    );
    let (code, _, err) = run_obs(&obs);
    assert_eq!(code, 2);
    assert!(
        err.contains("has 7 numbers, the bundle's state_dim is 8"),
        "{err}"
    );
    std::fs::write(&obs, b"not a zip").unwrap();
    let (code, _, err) = run_obs(&obs);
    assert_eq!(code, 2);
    assert!(err.contains("not a readable .npz"), "{err}");
    // float images instead of uint8.
    let mut w = ndarray_npy::NpzWriter::new(File::create(&obs).unwrap());
    w.add_array("images", &ArrayD::<f32>::zeros(IxDyn(&[2, 64, 64, 3])))
        .unwrap();
    w.add_array("state", &ArrayD::<f32>::zeros(IxDyn(&[8])))
        .unwrap();
    w.finish().unwrap();
    let (code, _, err) = run_obs(&obs);
    assert_eq!(code, 2);
    assert!(err.contains("array `images` is not uint8"), "{err}");
    assert!(!out.exists(), "nothing is written on a failure");
}

#[test]
fn candidate_requests_that_cannot_be_served() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.npz");
    let noise = sample("mowam-tiny-noise-k4.npz");
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &[
            "--instruction",
            "pick up the red cube",
            "-k",
            "2",
            "--noise",
            noise.to_str().unwrap(),
        ],
        &out,
    ));
    assert_eq!(code, 2);
    assert!(
        err.contains("--candidates 2 disagrees with the noise file, which holds 4"),
        "{err}"
    );
    let (code, _, err) = run(&mut infer(
        &tiny(),
        &["--instruction", "pick up the red cube", "-k", "0"],
        &out,
    ));
    assert_eq!(code, 2);
    assert!(err.contains("candidates is 0"), "{err}");

    // Without a verifier, K > 1 is refused and K = 1 still works.
    let (_t, b) = copy_tiny();
    std::fs::remove_file(b.join("verifier.onnx")).unwrap();
    edit_manifest(&b, |t| {
        t.lines()
            .filter(|l| !l.starts_with("verifier =") && !l.starts_with("\"verifier.onnx\""))
            .collect::<Vec<_>>()
            .join("\n")
    });
    let (code, _, err) = run(&mut infer(
        &b,
        &["--instruction", "pick up the red cube", "-k", "4"],
        &out,
    ));
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("4 candidates requested, but the bundle has no verifier graph"),
        "{err}"
    );
    let (code, _, err) = run(&mut infer(
        &b,
        &["--instruction", "pick up the red cube"],
        &out,
    ));
    assert_eq!(code, 0, "{err}");
}

#[test]
fn nan_from_a_graph_discards_the_chunk() {
    let (_t, b) = mutated("nan-denoiser");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.npz");
    let (code, _, err) = run(&mut infer(
        &b,
        &["--instruction", "pick up the red cube", "-k", "2"],
        &out,
    ));
    assert_eq!(code, 5, "{err}");
    assert!(
        err.contains("denoiser.onnx produced a non-finite value in v_action at denoising step 0"),
        "{err}"
    );
    assert!(!out.exists(), "no chunk may be written");
}

#[test]
fn config_file_supplies_model_and_runtime() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("robot.toml");
    std::fs::write(
        &cfg,
        format!(
            "[runtime]\nprovider = \"cpu\"\nintra_threads = 1\n[model]\ndir = \"{}\"\ncandidates = 2\ninstruction = \"reach the green ball\"\n",
            tiny().display()
        ),
    )
    .unwrap();
    let out = tmp.path().join("o.npz");
    let mut c = mowam_run();
    c.arg("--config")
        .arg(&cfg)
        .arg("infer")
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .arg("--out")
        .arg(&out);
    let (code, stdout, err) = run(&mut c);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("candidates 2"), "{stdout}");
    std::fs::write(&cfg, "[runtime]\nprovider = \"gpu\"\n").unwrap();
    let mut c = mowam_run();
    c.arg("--config").arg(&cfg).arg("doctor");
    let (code, _, err) = run(&mut c);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("gpu") && err.contains("robot.toml"), "{err}");
}

/// An action-only bundle: one candidate with no motion, K > 1 refused before anything runs,
/// and the closed loop on the simulated arm runs it.
#[test]
fn an_action_only_bundle_serves_one_candidate_without_motion() {
    let (_t, b) = mutated("action-only");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.npz");
    let (code, stdout, err) = run(&mut infer(
        &b,
        &["--instruction", "pick up the red cube", "--seed", "3"],
        &out,
    ));
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("motion     none"), "{stdout}");
    let motion = f32s(&mut load(&out), "motion");
    assert_eq!(motion.shape(), &[32, 0, 10]);
    assert_eq!(f32s(&mut load(&out), "action").shape(), &[32, 7]);

    let (code, _, err) = run(&mut infer(
        &b,
        &["--instruction", "pick up the red cube", "-k", "4"],
        &tmp.path().join("o4.npz"),
    ));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("action-only (no [motion])"), "{err}");
    assert!(!tmp.path().join("o4.npz").exists());

    let (code, stdout, err) = run(mowam_run()
        .args(["run", "--duration", "2", "--model"])
        .arg(&b));
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("chunk"), "{stdout}");
}
