//! The start-up check that every graph of a bundle runs on the provider it was built for.
//!
//! One chunk is produced with ONNX Runtime profiling on; each node event in the profiles names
//! the provider that ran it. A node on any other provider fails the check, so a silent CPU
//! fallback can never go unnoticed on the robot.

use std::fmt::Write;

use ndarray::{Array1, Array4};

use crate::{
    bundle::Bundle,
    engine::{placement::Placement, profile_dir, Engine, EngineError, Provider},
    policy::{LoadOptions, Noise, Observation, Policy},
};

/// Where each graph's nodes ran in the check chunk.
#[derive(Debug, Clone)]
pub struct GraphPlacement {
    /// Graph file.
    pub graph: String,
    /// Provider its session was built for (the CPU after an allowed fallback).
    pub provider: Provider,
    /// Why the requested provider was replaced by the CPU, if it was.
    pub fallback_reason: Option<String>,
    /// Node counts by provider.
    pub placement: Placement,
}

/// The check `run` makes at start-up, rendered for its report. On the CPU provider there is
/// nothing to fall back from, so the extra profiled chunk is skipped (start-up stays short);
/// on cuda and tensorrt, also after an allowed fallback, every graph is checked.
pub fn startup_check(bundle: &Bundle, engine: &Engine, k: usize) -> Result<String, crate::Error> {
    if engine.config().provider == Provider::Cpu {
        return Ok(
            "placement  cpu requested: every graph runs on ONNX Runtime's CPU kernels (nothing to fall back from)\n"
                .into(),
        );
    }
    gpu_check(bundle, engine, k)
}

/// [`startup_check`] for commands that say nothing about the CPU: the rendered check on
/// cuda and tensorrt, empty on the CPU.
pub fn gpu_check(bundle: &Bundle, engine: &Engine, k: usize) -> Result<String, crate::Error> {
    if engine.config().provider == Provider::Cpu {
        return Ok(String::new());
    }
    Ok(render(&check(bundle, engine, k)?))
}

/// Loads `bundle` with profiling, runs one chunk of `k` candidates on a blank observation and
/// checks every node's provider. An error names the graph and where its nodes ran.
pub fn check(
    bundle: &Bundle,
    engine: &Engine,
    k: usize,
) -> Result<Vec<GraphPlacement>, crate::Error> {
    let dir = profile_dir("placement")?;
    let result = check_in(bundle, engine, k, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn check_in(
    bundle: &Bundle,
    engine: &Engine,
    k: usize,
    dir: &std::path::Path,
) -> Result<Vec<GraphPlacement>, crate::Error> {
    let options = LoadOptions {
        profile_dir: Some(dir.to_path_buf()),
    };
    let mut policy = Policy::load_with(bundle.clone(), engine, &options)?;
    let d = bundle.dims;
    let obs = Observation {
        images: Array4::zeros((d.views, d.height, d.width, 3)),
        state: Array1::from(bundle.manifest.observation.state_offset.clone()),
    };
    let language = match bundle.instructions.first() {
        Some(i) => i.language.clone(),
        None => crate::bundle::Language {
            lang: ndarray::Array2::zeros((d.tokens, d.lang_dim)),
            mask: Array1::from_elem(d.tokens, true),
        },
    };
    let (k, verifier_runs) = check_candidates(
        bundle.graph(crate::bundle::Role::Verifier).is_some(),
        bundle.routing.fixed_candidates.as_ref().map(|(_, _, n)| *n),
        k,
        |k| policy.check_candidates(k).is_ok(),
    );
    policy.infer(&obs, &language, k, &Noise::Seeded(0))?;
    let providers = policy.providers();
    let files = policy.end_profiling()?;
    let verifier_file = bundle
        .graph(crate::bundle::Role::Verifier)
        .map(|g| g.file.clone());
    let mut out = Vec::new();
    for ((graph, provider, fallback_reason), (_, file)) in providers.into_iter().zip(files) {
        if !verifier_runs && verifier_file.as_deref() == Some(graph.as_str()) {
            // K is at most 1 in this process: the verifier never runs, so nothing to check.
            let _ = std::fs::remove_file(&file);
            continue;
        }
        let placement =
            Placement::from_profile_file(&file).map_err(|reason| EngineError::Placement {
                graph: graph.clone(),
                provider,
                detail: reason,
            })?;
        placement
            .verify(provider)
            .map_err(|detail| EngineError::Placement {
                graph: graph.clone(),
                provider,
                detail,
            })?;
        out.push(GraphPlacement {
            graph,
            provider,
            fallback_reason,
            placement,
        });
    }
    Ok(out)
}

/// The K of the check chunk, and whether the verifier runs in it. The verifier only runs
/// with K > 1, so the check uses K ≥ 2 when it can; when the bundle fixes K, that K; and when
/// no K above 1 can be served (TensorRT engines built for `candidates_max = 1`), `k`, with
/// the verifier left out: it then never runs in this process.
fn check_candidates(
    has_verifier: bool,
    fixed: Option<i64>,
    k: usize,
    can_serve: impl Fn(usize) -> bool,
) -> (usize, bool) {
    match (has_verifier, fixed) {
        (false, _) => (k, false),
        (true, Some(n)) => {
            let n = usize::try_from(n).unwrap_or(k);
            (n, n > 1)
        }
        (true, None) if can_serve(k.max(2)) => (k.max(2), true),
        (true, None) => (k, k > 1),
    }
}

/// `placement  encoder.onnx  57 nodes, all on CPUExecutionProvider` lines for reports.
pub fn render(rows: &[GraphPlacement]) -> String {
    let mut s = String::new();
    for r in rows {
        let _ = writeln!(
            s,
            "placement  {:<14} {} nodes checked: {}{}",
            r.graph,
            r.placement.total(),
            r.placement.summary(),
            match &r.fallback_reason {
                Some(why) => format!(" (FALLBACK to cpu: {why})"),
                None => String::new(),
            }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::check_candidates;

    #[test]
    fn the_check_runs_the_verifier_when_any_k_above_one_can_run() {
        assert_eq!(check_candidates(true, None, 1, |_| true), (2, true));
        assert_eq!(check_candidates(true, None, 8, |_| true), (8, true));
        // Engines built for candidates_max = 1 refuse K = 2: check K = 1 without the verifier.
        assert_eq!(check_candidates(true, None, 1, |k| k <= 1), (1, false));
        assert_eq!(check_candidates(true, Some(4), 1, |_| true), (4, true));
        assert_eq!(check_candidates(true, Some(1), 1, |_| true), (1, false));
        assert_eq!(check_candidates(false, None, 3, |_| true), (3, false));
    }
}
