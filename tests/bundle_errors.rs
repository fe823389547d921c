//! Every bundle validation failure, through the real binary: a clear message naming the file,
//! key or tensor, exit code 3, and never a panic.

mod common;

use common::*;
use std::path::Path;

/// `inspect` must fail with exit 3 and print every `needle`.
fn inspect_fails(bundle: &Path, needles: &[&str]) -> String {
    let (code, _out, err) = run(mowam_run().arg("inspect").arg("--model").arg(bundle));
    assert_eq!(
        code, 3,
        "expected exit 3 (invalid bundle), got {code}:\n{err}"
    );
    for n in needles {
        assert!(err.contains(n), "expected {n:?} in:\n{err}");
    }
    err
}

#[test]
fn the_committed_bundle_is_valid() {
    let (code, out, err) = run(mowam_run().arg("inspect").arg("--model").arg(tiny()));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("checksums: 6 files verified"), "{out}");
    assert!(
        out.contains("obs_pooled") && out.contains("-> verifier"),
        "{out}"
    );
}

#[test]
fn not_a_bundle() {
    let tmp = tempfile::tempdir().unwrap();
    let (code, _, err) = run(mowam_run()
        .arg("inspect")
        .arg("--model")
        .arg(tmp.path().join("nope")));
    assert_eq!(code, 3);
    assert!(err.contains("no such directory"), "{err}");
    let (code, _, err) = run(mowam_run().arg("inspect").arg("--model").arg(tmp.path()));
    assert_eq!(code, 3);
    assert!(err.contains("mowam.toml is missing"), "{err}");
}

#[test]
fn missing_file() {
    let (_t, b) = copy_tiny();
    std::fs::remove_file(b.join("verifier.onnx")).unwrap();
    inspect_fails(
        &b,
        &["graphs.verifier = \"verifier.onnx\": names a file that is not in the bundle"],
    );
}

#[test]
fn extra_file() {
    let (_t, b) = copy_tiny();
    std::fs::write(b.join("stray.bin"), b"x").unwrap();
    inspect_fails(
        &b,
        &["stray.bin: is in the bundle but the manifest does not name it"],
    );
    // A model card at the top level is allowed.
    std::fs::remove_file(b.join("stray.bin")).unwrap();
    std::fs::write(b.join("README.md"), b"# card").unwrap();
    let (code, _, err) = run(mowam_run().arg("inspect").arg("--model").arg(&b));
    assert_eq!(code, 0, "{err}");
}

#[test]
fn checksum_mismatch_and_missing_checksum() {
    let (_t, b) = mutated("bad-checksum");
    inspect_fails(&b, &["checksums.\"denoiser.onnx\": does not match"]);
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| {
        t.lines()
            .filter(|l| !l.starts_with("\"encoder.onnx\""))
            .collect::<Vec<_>>()
            .join("\n")
    });
    inspect_fails(
        &b,
        &["checksums.\"encoder.onnx\": is missing; add the sha256"],
    );
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| format!("{t}\n\"ghost.onnx\" = \"00\"\n"));
    inspect_fails(
        &b,
        &["checksums.\"ghost.onnx\": is a checksum for a file the manifest does not name"],
    );
}

#[test]
fn corrupted_graph_bytes_fail_the_checksum() {
    let (_t, b) = copy_tiny();
    let path = b.join("encoder.onnx");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&path, bytes).unwrap();
    inspect_fails(
        &b,
        &["checksums.\"encoder.onnx\": does not match", "corrupt"],
    );
}

#[test]
fn a_file_that_is_not_onnx() {
    let (_t, b) = copy_tiny();
    std::fs::write(b.join("verifier.onnx"), [0xffu8; 64]).unwrap();
    refresh_checksum(&b, "verifier.onnx");
    inspect_fails(&b, &["verifier.onnx: not a readable ONNX model"]);
}

#[test]
fn manifest_type_errors_and_unknown_keys() {
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| t.replacen("height = 64", "height = \"64\"", 1));
    inspect_fails(&b, &["mowam.toml", "height"]);
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| {
        t.replacen("rate_hz = 20.0", "rate_hz = 20.0\nrate_Hz = 20.0", 1)
    });
    inspect_fails(&b, &["rate_Hz"]);
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| t.replacen("format = 1", "format = 2", 1));
    inspect_fails(
        &b,
        &["mowam.toml: format: is 2, but this runtime reads format 1 only"],
    );
}

#[test]
fn manifest_fields_that_disagree() {
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| {
        t.replacen(
            "scale = [0.05, 0.05, 0.05, 0.12, 0.12, 0.12, 1.0]",
            "scale = [0.05, 0.05, 0.0, 0.12, 0.12, 0.12]",
            1,
        )
        .replacen("views = [\"agentview\"]", "views = [\"overhead\"]", 1)
    });
    inspect_fails(
        &b,
        &[
            "mowam.toml: action.scale: has 6 numbers, but action.dim needs 7",
            "mowam.toml: action.scale: entry 2 is 0",
            "mowam.toml: motion.views: names \"overhead\", which is not in observation.views",
        ],
    );
}

#[test]
fn action_and_state_longer_than_the_runtime_carries() {
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| {
        let ones = |n: usize| format!("[{}]", vec!["1.0"; n].join(", "));
        let zeros = |n: usize| format!("[{}]", vec!["0.0"; n].join(", "));
        t.replacen("dim = 7", "dim = 17", 1)
            .replacen(
                "offset = [0.002, -0.001, 0.0, 0.0, 0.0, 0.0, 0.0]",
                &format!("offset = {}", zeros(17)),
                1,
            )
            .replacen(
                "scale = [0.05, 0.05, 0.05, 0.12, 0.12, 0.12, 1.0]",
                &format!("scale = {}", ones(17)),
                1,
            )
    });
    inspect_fails(
        &b,
        &["mowam.toml: action.dim: is 17; this runtime carries at most 16 action values per step"],
    );
}

#[test]
fn graph_input_with_a_wrong_dim() {
    let (_t, b) = mutated("wrong-dim");
    inspect_fails(
        &b,
        &["denoiser.onnx: input x_action: axis 2 is 8, but action.dim is 7"],
    );
}

#[test]
fn graph_input_with_a_wrong_dtype() {
    let (_t, b) = mutated("wrong-dtype");
    inspect_fails(
        &b,
        &["denoiser.onnx: input t: is float16 [K], the contract says float32"],
    );
}

#[test]
fn graph_input_nothing_provides() {
    let (_t, b) = mutated("unknown-input");
    inspect_fails(
        &b,
        &["denoiser.onnx: input mystery: is provided by nothing"],
    );
}

#[test]
fn graph_output_missing() {
    let (_t, b) = mutated("missing-output");
    inspect_fails(
        &b,
        &["denoiser.onnx: output v_motion: is missing", "v_motion2"],
    );
}

#[test]
fn encoder_output_with_batch_other_than_one() {
    let (_t, b) = mutated("encoder-batch");
    inspect_fails(&b, &["encoder.onnx: output obs_pooled: declares batch 2"]);
}

#[test]
fn unsupported_ir_version_and_opset() {
    let (_t, b) = mutated("ir-version");
    inspect_fails(
        &b,
        &[
            "encoder.onnx: has ONNX IR version 14",
            "reads IR versions 3 to 13",
        ],
    );
    let (_t, b) = mutated("opset");
    inspect_fails(&b, &["denoiser.onnx: uses opset 27", "opsets up to 26"]);
}

#[test]
fn external_data_outside_the_bundle() {
    let (_t, b) = mutated("external-outside");
    inspect_fails(
        &b,
        &["verifier.onnx: external data \"../outside.bin\": points outside the bundle"],
    );
}

#[test]
fn external_data_inside_the_bundle_is_accepted_and_runs() {
    let (_t, b) = mutated("external-inside");
    let (code, out, err) = run(mowam_run().arg("inspect").arg("--model").arg(&b));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("external data: verifier.data"), "{out}");
    let tmp = tempfile::tempdir().unwrap();
    let (code, _, err) = run(mowam_run()
        .args(["infer", "--model"])
        .arg(&b)
        .arg("--obs")
        .arg(sample("mowam-tiny-obs.npz"))
        .args(["--instruction", "pick up the red cube", "--noise"])
        .arg(sample("mowam-tiny-noise-k4.npz"))
        .arg("--out")
        .arg(tmp.path().join("o.npz")));
    assert_eq!(code, 0, "{err}");
}

#[test]
fn instruction_file_of_the_wrong_shape() {
    let (_t, b) = copy_tiny();
    // Swap in the embedding of a bundle with other sizes: a [4, 3] array.
    let npy = b.join("instructions/pick_up_the_red_cube.npy");
    let arr = ndarray::Array2::<f32>::zeros((4, 3));
    ndarray_npy::write_npy(&npy, &arr).unwrap();
    refresh_checksum(&b, "instructions/pick_up_the_red_cube.npy");
    inspect_fails(&b, &["instructions/pick_up_the_red_cube.npy: embedding is [4, 3], but the manifest's [language] says tokens = 16, dim = 64"]);
}

#[test]
fn several_problems_are_reported_together() {
    let (_t, b) = mutated("wrong-dim");
    std::fs::write(b.join("stray.txt"), b"x").unwrap();
    let err = inspect_fails(&b, &["2 problems", "x_action", "stray.txt"]);
    assert!(!err.contains("panicked"));
}

/// An action-only bundle (no [motion], no verifier) is valid and says so.
#[test]
fn an_action_only_bundle_is_valid_and_serves_one_candidate() {
    let (_t, b) = mutated("action-only");
    let (code, out, err) = run(mowam_run().arg("inspect").arg("--model").arg(&b));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("action-only bundle"), "{out}");
    assert!(out.contains("K = 1 only"), "{out}");
    assert!(!out.contains("x_motion"), "{out}");
}

/// The manifest and the graphs must agree on whether there is motion, in both directions.
#[test]
fn motion_in_the_graphs_but_not_the_manifest_and_back() {
    // The motion denoiser under a manifest without [motion] (and without the verifier).
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| {
        let start = t.find("[motion]").unwrap();
        let end = t.find("[sampler]").unwrap();
        format!("{}{}", &t[..start], &t[end..])
            .replace("verifier = \"verifier.onnx\"\n", "")
            .lines()
            .filter(|l| !l.starts_with("\"verifier.onnx\""))
            .collect::<Vec<_>>()
            .join("\n")
    });
    std::fs::remove_file(b.join("verifier.onnx")).unwrap();
    inspect_fails(
        &b,
        &[
            "denoiser.onnx: input x_motion",
            "denoiser.onnx: output v_motion",
            "no [motion]",
        ],
    );

    // A verifier in a bundle without [motion].
    let (_t2, b) = mutated("action-only");
    std::fs::copy(tiny().join("verifier.onnx"), b.join("verifier.onnx")).unwrap();
    edit_manifest(&b, |t| {
        t.replace(
            "denoiser = \"denoiser.onnx\"",
            "denoiser = \"denoiser.onnx\"\nverifier = \"verifier.onnx\"",
        )
    });
    let digest = mowam::bundle::sha256_file(&b.join("verifier.onnx")).unwrap();
    edit_manifest(&b, |t| format!("{t}\"verifier.onnx\" = \"{digest}\"\n"));
    inspect_fails(&b, &["graphs.verifier", "no [motion]"]);

    // The action-only denoiser under a manifest that still has [motion].
    let (_t3, b) = mutated("action-only");
    let motion = std::fs::read_to_string(tiny().join("mowam.toml")).unwrap();
    let table = &motion[motion.find("[motion]").unwrap()..motion.find("[sampler]").unwrap()];
    edit_manifest(&b, |t| {
        t.replacen("[sampler]", &format!("{table}[sampler]"), 1)
    });
    inspect_fails(&b, &["input x_motion", "is missing", "output v_motion"]);
}
