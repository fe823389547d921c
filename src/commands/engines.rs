//! `mowam-run engines build`: builds every TensorRT engine of a bundle ahead of time.
//!
//! On an Orin each engine takes minutes to build; doing it here, once, keeps that off the
//! robot's start-up and control path. Engines land in the keyed cache folder
//! (see [`crate::engine::tensorrt`]); `run` then finds them and refuses to start without them.
//!
//! A graph TensorRT does not take whole is split: the nodes it refuses run on CUDA, and the
//! tensors between the pieces get shapes no profile covers. The build therefore ends with a
//! profiled run from the cache and reports, per graph, every node that did not run inside a
//! TensorRT engine, by operator type and name.

use std::{
    fmt::Write,
    path::PathBuf,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::{Duration, Instant},
};

use crate::{
    bundle::{Bundle, Role},
    engine::{
        placement::{PlacedNode, Placement},
        Engine, EngineConfig, EngineError, Provider, SessionOptions,
    },
    policy::{LoadOptions, Noise, Observation, Policy},
};

/// What to build.
#[derive(Debug, Clone)]
pub struct BuildRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// Largest K the engines must accept; default `[runtime.tensorrt] candidates_max`.
    pub candidates_max: Option<usize>,
}

/// Builds the engines of every graph with TensorRT, printing progress through `progress`,
/// then runs one chunk at K = 1 and at the largest K from the cache. Returns the summary.
pub fn build(
    req: &BuildRequest,
    mut config: EngineConfig,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<String, crate::Error> {
    let bundle = Bundle::open(&req.model)?;
    // Engines are TensorRT's; building on anything else, or falling back, builds nothing.
    config.provider = Provider::Tensorrt;
    config.fallback = None;
    config.allow_engine_build = true;
    if let Some(k) = req.candidates_max {
        config.tensorrt.candidates_max = k;
    }
    config.tensorrt.validate()?;
    let engine = Engine::load(config)?;
    let started = Instant::now();
    let mut out = String::new();
    let lib = engine.library();
    if !engine.has_provider(Provider::Tensorrt) {
        return Err(crate::engine::EngineError::ProviderUnavailable {
            provider: Provider::Tensorrt,
            reason: format!(
                "the ONNX Runtime library at {} was built without TensorrtExecutionProvider (it has: {}), so there are no engines to build",
                lib.path.display(),
                lib.providers.join(", ")
            ),
            can_fall_back: false,
        }
        .into());
    }
    let plan = engine.engine_plan(&bundle)?.ok_or_else(|| {
        crate::policy::PolicyError::Request("no TensorRT plan for this bundle".into())
    })?;
    plan.create_dirs()?;
    progress(&format!(
        "engines    {} -> {}\n           key {} (ONNX Runtime {}, TensorRT {} from {}, GPU {}, fp16={} bf16={} int8={}, K 1..{})",
        bundle.dir.display(),
        plan.dir.display(),
        plan.key,
        plan.platform.ort_version,
        plan.platform.tensorrt_version,
        plan.platform.tensorrt_source,
        plan.platform.gpu,
        plan.config.fp16,
        plan.config.bf16,
        plan.config.int8,
        plan.config.candidates_max
    ));
    let graphs: Vec<_> = bundle.graphs.values().collect();
    let mut stages = Vec::with_capacity(graphs.len());
    for (i, graph) in graphs.iter().enumerate() {
        if let Some(p) = plan.profiles.get(&graph.role) {
            progress(&format!(
                "           {} profile min {} | opt {} | max {}",
                graph.file, p.min, p.opt, p.max
            ));
        }
        progress(&format!(
            "[{}/{}]      building {} ...",
            i + 1,
            graphs.len(),
            graph.file
        ));
        let t0 = Instant::now();
        let options = SessionOptions {
            tensorrt: Some(plan.graph_options(graph.role, &graph.file)),
            profile_prefix: None,
        };
        let session = with_ticker(&graph.file, progress, || {
            engine.session_for_graph(&graph.path, &options)
        })?;
        stages.push((
            graph.file.clone(),
            session.provider,
            session.fallback_reason.clone(),
        ));
        drop(session);
        progress(&format!(
            "[{}/{}]      built {} in {:.1} s",
            i + 1,
            graphs.len(),
            graph.file,
            t0.elapsed().as_secs_f64()
        ));
    }
    // Load from the cache and run the smallest and largest K, which must not rebuild
    // anything, profiled to see which nodes ran outside TensorRT.
    let dir = crate::engine::profile_dir("engines")?;
    let checked = check_from_cache(&bundle, &engine, plan.config.candidates_max, &dir, progress);
    let _ = std::fs::remove_dir_all(&dir);
    if checked.is_err() {
        // Loading the policy may have marked the folder built; a failed check must not leave
        // that claim behind.
        let _ = std::fs::remove_file(plan.dir.join(crate::engine::tensorrt::BUILT_MARKER));
    }
    let placement = checked?;
    for line in &placement {
        let _ = writeln!(out, "{line}");
    }
    plan.mark_built_checked(&bundle, &stages)?;
    let _ = writeln!(
        out,
        "engines    built {} graph(s) for {} in {:.1} s into {}",
        graphs.len(),
        bundle.manifest.name,
        started.elapsed().as_secs_f64(),
        plan.dir.display()
    );
    Ok(out)
}

/// Loads `bundle` from the engine cache with profiling, runs one chunk at K = 1 and (with a
/// verifier) at `k_max`, and returns one report line per graph on where its nodes ran. A node
/// where TensorRT allows none (the CPU, beyond shape arithmetic) fails, as in `run`'s
/// start-up check ([`Placement::verify`]).
fn check_from_cache(
    bundle: &Bundle,
    engine: &Engine,
    k_max: usize,
    dir: &std::path::Path,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Vec<String>, crate::Error> {
    let options = LoadOptions {
        profile_dir: Some(dir.to_path_buf()),
    };
    let mut policy = Policy::load_with(bundle.clone(), engine, &options)?;
    let d = bundle.dims;
    let obs = Observation {
        images: ndarray::Array4::zeros((d.views, d.height, d.width, 3)),
        state: ndarray::Array1::from(bundle.manifest.observation.state_offset.clone()),
    };
    let language = bundle
        .instructions
        .first()
        .map(|i| i.language.clone())
        .ok_or_else(|| {
            crate::policy::PolicyError::Request("the bundle lists no instructions".into())
        })?;
    let mut ks = vec![1];
    if bundle.graph(Role::Verifier).is_some() && k_max > 1 {
        ks.push(k_max);
    }
    for k in ks {
        let t0 = Instant::now();
        policy.infer(&obs, &language, k, &Noise::Seeded(0))?;
        progress(&format!(
            "check      K = {k}: one chunk from the cached engines in {:.1} ms (profiled)",
            t0.elapsed().as_secs_f64() * 1e3
        ));
    }
    let providers = policy.providers();
    let mut lines = Vec::new();
    for (graph, file) in policy.end_profiling()? {
        let provider = providers
            .iter()
            .find(|(g, _, _)| *g == graph)
            .map_or(Provider::Tensorrt, |(_, p, _)| *p);
        let placement_error = |detail: String| EngineError::Placement {
            graph: graph.clone(),
            provider,
            detail,
        };
        let placement = Placement::from_profile_file(&file).map_err(placement_error)?;
        let line = if placement.total() == 0 {
            format!(
                "tensorrt   {graph}: did not run in the check, so where its nodes run is not known"
            )
        } else {
            render_refused(&graph, &outside_tensorrt(&placement))
        };
        progress(&line);
        lines.push(line);
        if placement.total() > 0 {
            placement
                .verify(Provider::Tensorrt)
                .map_err(placement_error)?;
        }
    }
    Ok(lines)
}

/// The nodes of one graph's profiled run that did not run inside a TensorRT engine, in the
/// order they first ran. ONNX Runtime's own copies between host and device
/// (`MemcpyFromHost`, `MemcpyToHost`) are not nodes TensorRT was offered, so they are left
/// out.
pub fn outside_tensorrt(placement: &Placement) -> Vec<&PlacedNode> {
    placement
        .nodes
        .iter()
        .filter(|n| n.provider != "TensorrtExecutionProvider" && !n.op.starts_with("Memcpy"))
        .collect()
}

/// The report line for one graph, from [`outside_tensorrt`]:
/// `tensorrt   denoiser.onnx: TensorRT did not take 3 nodes (Shape x2, NonZero x1) — they run
/// on CUDA: Shape_3, NonZero_1, Shape_7; …`.
pub fn render_refused(graph: &str, nodes: &[&PlacedNode]) -> String {
    if nodes.is_empty() {
        return format!("tensorrt   {graph}: TensorRT took every node");
    }
    let mut providers: Vec<&str> = Vec::new();
    for n in nodes {
        if !providers.contains(&n.provider.as_str()) {
            providers.push(&n.provider);
        }
    }
    let mut parts = Vec::new();
    for provider in providers {
        let here: Vec<&PlacedNode> = nodes
            .iter()
            .copied()
            .filter(|n| n.provider == provider)
            .collect();
        // Operator types by count, most first; ties in first-seen order.
        let mut ops: Vec<(&str, usize)> = Vec::new();
        for n in &here {
            match ops.iter_mut().find(|(o, _)| *o == n.op) {
                Some((_, c)) => *c += 1,
                None => ops.push((&n.op, 1)),
            }
        }
        ops.sort_by_key(|&(_, c)| std::cmp::Reverse(c));
        const SHOWN: usize = 12;
        let names: Vec<&str> = here.iter().take(SHOWN).map(|n| n.node.as_str()).collect();
        let more = match here.len().saturating_sub(SHOWN) {
            0 => String::new(),
            m => format!(", and {m} more"),
        };
        let on = match provider {
            "CUDAExecutionProvider" => "CUDA".to_string(),
            "CPUExecutionProvider" if here.iter().all(|n| n.shape_work) => {
                "the CPU (shape arithmetic)".to_string()
            }
            "CPUExecutionProvider" => "the CPU".to_string(),
            other => other.to_string(),
        };
        parts.push(format!(
            "{} node{} ({}) — {} on {on}: {}{more}",
            here.len(),
            if here.len() == 1 { "" } else { "s" },
            ops.iter()
                .map(|(op, c)| format!("{op} x{c}"))
                .collect::<Vec<_>>()
                .join(", "),
            if here.len() == 1 {
                "it runs"
            } else {
                "they run"
            },
            names.join(", ")
        ));
    }
    format!(
        "tensorrt   {graph}: TensorRT did not take {}; ONNX Runtime's verbose log (`--log ort=trace`) gives TensorRT's reasons",
        parts.join("; ")
    )
}

/// Runs `f`, saying every 15 s that the build of `what` is still going.
fn with_ticker<T>(what: &str, progress: &(dyn Fn(&str) + Sync), f: impl FnOnce() -> T) -> T {
    let done = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    std::thread::scope(|scope| {
        let d = done.clone();
        scope.spawn(move || {
            let mut next = Duration::from_secs(15);
            while !d.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                if started.elapsed() >= next {
                    progress(&format!(
                        "           still building {what} ({:.0} s so far; TensorRT takes minutes on a Jetson)",
                        started.elapsed().as_secs_f64()
                    ));
                    next += Duration::from_secs(15);
                }
            }
        });
        let r = f();
        done.store(true, Ordering::Relaxed);
        r
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A profile event as ONNX Runtime writes it.
    fn event(node: &str, op: &str, provider: &str, ins: &str, outs: &str) -> String {
        format!(
            r#"{{"cat":"Node","name":"{node}_kernel_time","args":{{"op_name":"{op}","provider":"{provider}","input_type_shape":{ins},"output_type_shape":{outs}}}}}"#
        )
    }

    fn placement(events: &[String]) -> Placement {
        Placement::from_profile_json(&format!("[{}]", events.join(","))).unwrap()
    }

    const TRT: &str = "TensorrtExecutionProvider";
    const CUDA: &str = "CUDAExecutionProvider";
    const F: &str = r#"[{"float":[8,32]}]"#;
    const I: &str = r#"[{"int64":[2]}]"#;

    #[test]
    fn nodes_tensorrt_did_not_take_are_listed_by_type_and_name() {
        // Two runs (K = 1 and K = 8): each node appears twice; the copies are ORT's own.
        let mut events = Vec::new();
        for _ in 0..2 {
            events.extend([
                event("MemcpyFromHost_0", "MemcpyFromHost", CUDA, F, F),
                event(
                    "TRTKernel_graph_main_1_0",
                    "TRTKernel_graph_main_1_0",
                    TRT,
                    F,
                    F,
                ),
                event("Shape_3", "Shape", CUDA, F, I),
                event("NonZero_1", "NonZero", CUDA, F, I),
                event("Shape_7", "Shape", CUDA, F, I),
                event(
                    "TRTKernel_graph_main_1_1",
                    "TRTKernel_graph_main_1_1",
                    TRT,
                    F,
                    F,
                ),
                event("MemcpyToHost_0", "MemcpyToHost", CUDA, F, F),
            ]);
        }
        let p = placement(&events);
        let nodes = outside_tensorrt(&p);
        assert_eq!(nodes.len(), 3, "{nodes:?}");
        assert_eq!(
            render_refused("denoiser.onnx", &nodes),
            "tensorrt   denoiser.onnx: TensorRT did not take 3 nodes (Shape x2, NonZero x1) — they run on CUDA: Shape_3, NonZero_1, Shape_7; ONNX Runtime's verbose log (`--log ort=trace`) gives TensorRT's reasons"
        );
        let one = placement(&[event("Where_2", "Where", CUDA, F, F)]);
        assert!(render_refused("verifier.onnx", &outside_tensorrt(&one))
            .contains("did not take 1 node (Where x1) — it runs on CUDA: Where_2;"));
        // Shape arithmetic ONNX Runtime keeps on the CPU is said to be that.
        let cpu = placement(&[
            event("Shape_9", "Shape", "CPUExecutionProvider", F, I),
            event("Gather_4", "Gather", CUDA, F, F),
        ]);
        let line = render_refused("encoder.onnx", &outside_tensorrt(&cpu));
        assert!(
            line.contains("1 node (Shape x1) — it runs on the CPU (shape arithmetic): Shape_9; 1 node (Gather x1) — it runs on CUDA: Gather_4;"),
            "{line}"
        );
        assert_eq!(
            render_refused("encoder.onnx", &outside_tensorrt(&placement(&events[..2]))),
            "tensorrt   encoder.onnx: TensorRT took every node"
        );
    }

    #[test]
    fn long_lists_are_cut() {
        let events: Vec<String> = (0..20)
            .map(|i| event(&format!("Shape_{i}"), "Shape", CUDA, F, I))
            .collect();
        let p = placement(&events);
        let line = render_refused("denoiser.onnx", &outside_tensorrt(&p));
        assert!(line.contains("20 nodes (Shape x20)"), "{line}");
        assert!(line.contains("Shape_11, and 8 more;"), "{line}");
        assert!(!line.contains("Shape_12"), "{line}");
    }
}
