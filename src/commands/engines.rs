//! `mowam-run engines build`: builds every TensorRT engine of a bundle ahead of time.
//!
//! On an Orin each engine takes minutes to build; doing it here, once, keeps that off the
//! robot's start-up and control path. Engines land in the keyed cache folder
//! (see [`crate::engine::tensorrt`]); `run` then finds them and refuses to start without them.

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
    engine::{Engine, EngineConfig, Provider, SessionOptions},
    policy::{Noise, Observation, Policy},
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
        "engines    {} -> {}\n           key {} (ONNX Runtime {}, TensorRT {}, GPU {}, fp16={} bf16={} int8={}, K 1..{})",
        bundle.dir.display(),
        plan.dir.display(),
        plan.key,
        plan.platform.ort_version,
        plan.platform.tensorrt_version,
        plan.platform.gpu,
        plan.config.fp16,
        plan.config.bf16,
        plan.config.int8,
        plan.config.candidates_max
    ));
    let graphs: Vec<_> = bundle.graphs.values().collect();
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
        drop(session);
        progress(&format!(
            "[{}/{}]      built {} in {:.1} s",
            i + 1,
            graphs.len(),
            graph.file,
            t0.elapsed().as_secs_f64()
        ));
    }
    plan.mark_built(&bundle)?;

    // Load from the cache and run the smallest and largest K, which must not rebuild anything.
    let mut policy = Policy::load(bundle.clone(), &engine)?;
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
    if bundle.graph(Role::Verifier).is_some() && plan.config.candidates_max > 1 {
        ks.push(plan.config.candidates_max);
    }
    for k in ks {
        let t0 = Instant::now();
        policy.infer(&obs, &language, k, &Noise::Seeded(0))?;
        progress(&format!(
            "check      K = {k}: one chunk from the cached engines in {:.1} ms",
            t0.elapsed().as_secs_f64() * 1e3
        ));
    }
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
