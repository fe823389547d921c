//! `mowam-run profile`'s work section: FLOPs and bytes counted from the committed bundles'
//! graphs agree with an independent count from ONNX's own shape inference, and the report
//! carries them with the measured rates and the GEMM peak.

mod common;

use common::*;
use mowam::{
    bundle::Bundle,
    profiling::flops::{count_file, BundleCounter, FlopsError, GraphWork},
};
use serde_json::Value;

/// `(graph, K, matmul_flops, conv_flops, bytes)` of one bundle.
type Expected = [(&'static str, usize, u64, u64, u64); 6];

// Computed once with onnx 1.23.2 (`.venv`), not by this crate: each graph loaded, the `K` of
// its inputs and outputs fixed to k, its value_info deleted and shapes re-inferred with
// `onnx.shape_inference.infer_shapes(proto, data_prop=True)`. matmul_flops is exactly
// `models/mowam_ref/export_videogen.py::matmul_flops(path, k)[1]` (2 × prod(output) × inner
// over MatMul and Gemm; the same numbers from that function itself); conv_flops is
// 2 × prod(output) × prod(W.shape[1:]) over Conv; bytes is Σ over every node except
// Reshape/Squeeze/Unsqueeze/Flatten/Identity/Shape/Size/Constant of prod(shape) × element
// size of each input and output.
const TINY: Expected = [
    ("encoder", 1, 107_139_072, 6_291_456, 24_239_208),
    ("encoder", 4, 107_139_072, 6_291_456, 24_239_208),
    ("denoiser", 1, 60_232_704, 0, 16_573_600),
    ("denoiser", 4, 231_880_704, 0, 57_092_395),
    ("verifier", 1, 27_187_456, 0, 7_134_172),
    ("verifier", 4, 99_607_552, 0, 21_813_991),
];
const MINI: Expected = [
    ("encoder", 1, 28_450_816, 30_801_920, 19_858_948),
    ("encoder", 4, 28_450_816, 30_801_920, 19_858_948),
    ("denoiser", 1, 53_909_504, 0, 14_026_080),
    ("denoiser", 4, 206_587_904, 0, 47_485_995),
    ("verifier", 1, 7_335_040, 0, 3_161_692),
    ("verifier", 4, 26_833_408, 0, 10_503_655),
];

fn check_bundle(dir: &std::path::Path, expected: &Expected) {
    let bundle = Bundle::open(dir).unwrap();
    let counter = BundleCounter::open(&bundle).unwrap();
    for &(graph, k, matmul, conv, bytes) in expected {
        let work = counter.at(k).unwrap();
        let g: &GraphWork = match graph {
            "encoder" => &work.encoder,
            "denoiser" => &work.denoiser,
            _ => work.verifier.as_ref().unwrap(),
        };
        let at = format!("{} {graph} K = {k}", dir.display());
        assert_eq!(g.matmul_flops, matmul, "{at}: MatMul/Gemm FLOPs");
        assert_eq!(g.conv_flops, conv, "{at}: Conv FLOPs");
        assert_eq!(g.flops, matmul + conv, "{at}: total");
        assert_eq!(g.bytes, bytes, "{at}: bytes");
        assert!(g.unknown.is_empty(), "{at}: {:?}", g.unknown);
        assert!(g.flop_nodes > 0 && g.flop_nodes < g.nodes, "{at}");
    }
}

#[test]
fn tiny_counts_match_onnx_shape_inference() {
    check_bundle(&tiny(), &TINY);
}

#[test]
fn mini_counts_match_onnx_shape_inference() {
    check_bundle(&repo().join("models/mowam-mini"), &MINI);
}

#[test]
fn the_denoiser_scales_with_k_and_the_encoder_does_not() {
    let bundle = Bundle::open(tiny()).unwrap();
    let counter = BundleCounter::open(&bundle).unwrap();
    let (one, eight) = (counter.at(1).unwrap(), counter.at(8).unwrap());
    assert_eq!(one.encoder, eight.encoder);
    // Per-candidate work grows K-fold; the shared language/state projections (3 MFLOP a
    // step) do not, so eight candidates cost a little under eight times one.
    let (d1, d8) = (one.denoiser.flops, eight.denoiser.flops);
    assert!(d8 < 8 * d1 && d8 > 7 * d1, "{d1} → {d8}");
    // From export_videogen.matmul_flops at K = 8 (see the constants above).
    assert_eq!(d8, 460_744_704);
    assert_eq!(eight.verifier.unwrap().flops, 196_167_680);
}

#[test]
fn a_feed_that_contradicts_the_declared_shape_is_a_typed_error() {
    let path = tiny().join("denoiser.onnx");
    let err = count_file(&path, &[("x_action", &[2, 32, 7]), ("t", &[3])]).unwrap_err();
    assert!(
        matches!(err, FlopsError::Input { ref tensor, .. } if tensor == "t"),
        "{err}"
    );
    assert!(err.to_string().contains("denoiser.onnx"), "{err}");
    let err = count_file(&path, &[("x_action", &[2, 32, 9])]).unwrap_err();
    assert!(
        err.to_string().contains("axis 2 is declared 7, fed 9"),
        "{err}"
    );
    // Unfed, K stays unbound: the K-dependent nodes are reported, never counted as zero.
    let open = count_file(&path, &[]).unwrap();
    assert!(!open.unknown.is_empty());
    assert!(open
        .unknown
        .iter()
        .any(|u| u.op == "MatMul" && u.missing == "flops"));
    let tmp = tempfile::tempdir().unwrap();
    let garbage = tmp.path().join("g.onnx");
    std::fs::write(&garbage, [0xff, 0xff, 0xff, 0x01, 0x02]).unwrap();
    let err = count_file(&garbage, &[]).unwrap_err();
    assert!(matches!(err, FlopsError::Decode { .. }), "{err}");
    let err = count_file(&tmp.path().join("missing.onnx"), &[]).unwrap_err();
    assert!(matches!(err, FlopsError::Read { .. }), "{err}");
}

#[test]
fn profile_reports_work_rates_and_the_peak() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("p.json");
    let (code, out, err) = run(mowam_run()
        .args([
            "profile", "-k", "1,2", "--iters", "2", "--warmup", "1", "--quiet", "--json",
        ])
        .arg(&json)
        .arg("--model")
        .arg(tiny()));
    assert_eq!(code, 0, "{out}\n{err}");
    for want in [
        "GFLOP/s",
        "% peak",
        "MFLOP",
        "FLOP/B",
        "peak  ",
        "unknown    none",
    ] {
        assert!(out.contains(want), "no {want:?} in\n{out}");
    }
    let doc: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let work = &doc["work"];
    let peak = work["peak"]["gflop_per_s"].as_f64().unwrap();
    assert!(peak > 0.0, "{work}");
    assert!(work["peak"]["method"].as_str().unwrap().contains("MatMul"));
    let results = work["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    let steps = Bundle::open(tiny()).unwrap().manifest.sampler.steps as u64;
    for (r, k) in results.iter().zip([1u64, 2]) {
        assert_eq!(r["k"], k);
        let graphs = r["graphs"].as_array().unwrap();
        let names: Vec<&str> = graphs
            .iter()
            .map(|g| g["graph"].as_str().unwrap())
            .collect();
        // The verifier runs only when there are candidates to choose from.
        let want: &[&str] = if k == 1 {
            &["encoder", "denoise_step"]
        } else {
            &["encoder", "denoise_step", "verifier"]
        };
        assert_eq!(names, want, "K = {k}");
        let mut chunk_flops = 0;
        for g in graphs {
            // Every chunk runs its encoder here (no reuse): whole calls.
            let calls = g["calls_per_chunk"].as_f64().unwrap();
            assert_eq!(calls.fract(), 0.0, "{g}");
            let calls = calls as u64;
            let flops = g["work"]["flops"].as_u64().unwrap();
            let rate = &g["rate"];
            assert_eq!(rate["flops"].as_u64().unwrap(), flops);
            let p50 = rate["p50_ms"].as_f64().unwrap();
            let gflops = rate["gflop_per_s"].as_f64().unwrap();
            assert!((gflops - flops as f64 / (p50 * 1e6)).abs() < 1e-9 * gflops.max(1.0));
            let share = rate["peak_share"].as_f64().unwrap();
            assert!((share - gflops / peak).abs() < 1e-12, "{g}");
            chunk_flops += calls * flops;
        }
        assert_eq!(graphs[1]["calls_per_chunk"].as_f64().unwrap(), steps as f64);
        // Tiny at K = 1: one encoder call and `steps` denoiser steps, numbers as above.
        if k == 1 {
            assert_eq!(chunk_flops, 107_139_072 + 6_291_456 + steps * 60_232_704);
        }
        assert_eq!(r["chunk"]["flops"].as_u64().unwrap(), chunk_flops);
    }
}

#[test]
fn profile_help_documents_the_work_section() {
    let (code, out, _) = run(mowam_run().args(["profile", "--help"]));
    assert_eq!(code, 0);
    for want in ["FLOP", "peak", "intensity"] {
        assert!(out.contains(want), "no {want:?} in\n{out}");
    }
}
