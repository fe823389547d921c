//! Garbage in every file the binary reads: always a clean error with a message, never a panic.

mod common;

use common::*;

/// Deterministic pseudo-random bytes (xorshift), so a failure is reproducible.
fn garbage(seed: u64, len: usize) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

#[test]
fn garbage_inputs_never_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let junk = tmp.path().join("junk");
    let out = tmp.path().join("o.npz");
    // A zip header followed by noise, and plain noise, and an empty file.
    let mut zipish = b"PK\x03\x04".to_vec();
    zipish.extend(garbage(1, 300));
    let payloads = [Vec::new(), garbage(2, 17), garbage(3, 4096), zipish];
    for (i, bytes) in payloads.iter().enumerate() {
        std::fs::write(&junk, bytes).unwrap();
        for role in ["--obs", "--noise", "--lang"] {
            let mut c = mowam_run();
            c.args(["infer", "--model"])
                .arg(tiny())
                .arg("--out")
                .arg(&out);
            if role != "--obs" {
                c.arg("--obs").arg(sample("mowam-tiny-obs.npz"));
            }
            if role != "--lang" {
                c.args(["--instruction", "pick up the red cube"]);
            }
            c.arg(role).arg(&junk);
            let (code, _, err) = run(&mut c);
            assert_eq!(code, 2, "payload {i} as {role}: exit {code}\n{err}");
            assert!(
                err.starts_with("error: ") && err.contains("junk"),
                "payload {i} as {role}: the message names the file:\n{err}"
            );
        }
        // As a manifest, and as each graph.
        for target in [
            "mowam.toml",
            "encoder.onnx",
            "denoiser.onnx",
            "verifier.onnx",
        ] {
            let (_t, b) = copy_tiny();
            std::fs::write(b.join(target), bytes).unwrap();
            if target != "mowam.toml" {
                refresh_checksum(&b, target);
            }
            let (code, _, err) = run(mowam_run().arg("inspect").arg("--model").arg(&b));
            assert_eq!(code, 3, "payload {i} as {target}: exit {code}\n{err}");
            assert!(
                err.contains(target),
                "payload {i} as {target}: the message names the file:\n{err}"
            );
        }
    }
    assert!(!out.exists());
}

#[test]
fn usage_errors_are_clap_errors_not_panics() {
    let (code, _, err) = run(mowam_run().args(["infer", "--model", "x"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--obs"), "{err}");
    let (code, _, err) = run(mowam_run().args(["--provider", "tpu", "doctor"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("tpu"), "{err}");
}
