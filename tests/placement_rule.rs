//! The placement rule for GPU providers, checked on the CPU library with the real graphs: the
//! CPU run's profile lists the same nodes a CUDA run partitions. The denoiser's and verifier's
//! shape chains from the dynamic K axis (Shape → Concat) count as shape arithmetic, which the
//! CUDA provider leaves on the CPU and the check allows; every float node does not.

mod common;

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{
        placement::{PlacedNode, Placement},
        Engine, EngineConfig, Provider,
    },
    policy::{LoadOptions, Noise, Observation, Policy},
};

/// One K = 2 chunk of the tiny bundle on the CPU with profiling: each graph's placement.
fn profiled() -> Vec<(String, Placement)> {
    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let options = LoadOptions {
        profile_dir: Some(dir.path().to_path_buf()),
    };
    let mut policy = Policy::load_with(bundle.clone(), &engine, &options).unwrap();
    let d = bundle.dims;
    let obs = Observation {
        images: ndarray::Array4::zeros((d.views, d.height, d.width, 3)),
        state: ndarray::Array1::from(bundle.manifest.observation.state_offset.clone()),
    };
    policy
        .infer(&obs, &bundle.instructions[0].language, 2, &Noise::Seeded(0))
        .unwrap();
    policy
        .end_profiling()
        .unwrap()
        .into_iter()
        .map(|(g, f)| (g, Placement::from_profile_file(&f).unwrap()))
        .collect()
}

/// `p` as the CUDA provider would place it: every node that is not shape arithmetic on CUDA.
fn as_cuda_would(p: &Placement) -> Placement {
    let nodes: Vec<PlacedNode> = p
        .nodes
        .iter()
        .cloned()
        .map(|mut n| {
            if !n.shape_work {
                n.provider = "CUDAExecutionProvider".into();
            }
            n
        })
        .collect();
    let mut by = std::collections::BTreeMap::new();
    for n in &nodes {
        *by.entry(n.provider.clone()).or_insert(0usize) += 1;
    }
    Placement {
        nodes_by_provider: by,
        nodes,
    }
}

#[test]
fn shape_chains_of_the_real_graphs_may_stay_on_the_cpu_and_float_nodes_may_not() {
    let graphs = profiled();
    for (graph, p) in &graphs {
        let shapes: Vec<&PlacedNode> = p.nodes.iter().filter(|n| n.shape_work).collect();
        // What the rule calls shape arithmetic only ever produces small integer tensors.
        assert!(
            shapes
                .iter()
                .all(|n| !matches!(n.op.as_str(), "MatMul" | "Gemm" | "Softmax" | "FusedMatMul")),
            "{graph}: {shapes:?}"
        );
        // The CPU run itself is fine on the CPU, and not on CUDA: its float nodes are named.
        assert!(p.verify(Provider::Cpu).is_ok(), "{graph}");
        let e = p.verify(Provider::Cuda).unwrap_err();
        assert!(e.contains("not allowed there"), "{graph}: {e}");
        assert!(
            !e.contains("(Shape) on"),
            "{graph}: shape nodes are allowed: {e}"
        );
        // Partitioned as the CUDA provider does, it passes for cuda and tensorrt.
        let cuda = as_cuda_would(p);
        assert!(
            cuda.verify(Provider::Cuda).is_ok(),
            "{graph}: {:?}",
            cuda.verify(Provider::Cuda)
        );
        assert!(cuda.verify(Provider::Tensorrt).is_ok(), "{graph}");
    }
    // The K-axis chains the issue names: Shape(t) → Concat in the denoiser, Shape(motion) →
    // Concat in the verifier.
    for graph in ["denoiser.onnx", "verifier.onnx"] {
        let (_, p) = graphs
            .iter()
            .find(|(g, _)| g == graph)
            .unwrap_or_else(|| panic!("no profile for {graph}"));
        let ops: Vec<&str> = p
            .nodes
            .iter()
            .filter(|n| n.shape_work)
            .map(|n| n.op.as_str())
            .collect();
        assert!(
            ops.contains(&"Shape") && ops.contains(&"Concat"),
            "{graph}: shape arithmetic {ops:?}"
        );
    }
}
