//! The GEMM rate ONNX Runtime reaches on this machine: one large float32 matrix product run
//! through the same library, provider and thread pool as the bundle's graphs, so "share of
//! peak" compares the graphs with what this runtime can do here, not with a datasheet.

use std::{borrow::Cow, time::Instant};

use serde::Serialize;

use super::ProfilingError;
use crate::{
    bundle::GraphSignature,
    engine::{Engine, Provider},
};

/// Largest side tried: 3 × 64 MiB of float32, a few ms on a large GPU.
const MAX_N: usize = 4096;
/// The side grows until one product takes at least this long (timer and call overhead
/// become negligible), ms.
const MIN_RUN_MS: f64 = 20.0;
/// Timed runs at the chosen side; the fastest is the peak.
const BEST_OF: usize = 5;

/// The measured peak.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Peak {
    /// FLOP/s of the fastest run, in units of 10⁹.
    pub gflop_per_s: f64,
    /// Side of the square matrices multiplied.
    pub n: usize,
    /// The fastest run, ms.
    pub best_ms: f64,
    /// Timed runs at side `n`.
    pub runs: usize,
    /// Provider the product ran on.
    pub provider: String,
    /// How it was measured, in words.
    pub method: String,
}

/// Measures the peak on `provider` (TensorRT is measured on CUDA, where its small-graph
/// kernels come from, as the sampler's Euler update does).
pub fn measure(engine: &Engine, provider: Provider) -> Result<Peak, ProfilingError> {
    let provider = match provider {
        Provider::Tensorrt => Provider::Cuda,
        p => p,
    };
    let fail = |what: &str, e: &dyn std::fmt::Display| ProfilingError::Peak(format!("{what}: {e}"));
    let mut session = engine
        .session_from_memory(
            "gemm peak",
            provider,
            &GraphSignature::gemm_peak_model_bytes(),
        )
        .map_err(|e| fail("cannot build the benchmark session", &e))?;
    let one = || ort::value::Tensor::from_array(([1usize, 1], vec![1.0f32]));
    let x = one().map_err(|e| fail("input", &e))?.into_dyn();
    let y = one().map_err(|e| fail("input", &e))?.into_dyn();
    // The fastest of `runs` products of side n, ms; each result is checked.
    let mut time = |n: usize, runs: usize| -> Result<f64, ProfilingError> {
        let side = n as i64;
        let shape = ort::value::Tensor::from_array(([2usize], vec![side, side]))
            .map_err(|e| fail("input", &e))?
            .into_dyn();
        let mut best = f64::INFINITY;
        for _ in 0..runs {
            let inputs: Vec<(Cow<'_, str>, ort::session::SessionInputValue<'_>)> = vec![
                ("x".into(), (&x).into()),
                ("y".into(), (&y).into()),
                ("shape".into(), (&shape).into()),
            ];
            let start = Instant::now();
            let out = session
                .session
                .run(inputs)
                .map_err(|e| fail("running the matrix product", &e))?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            let (_, sum) = out["sum"]
                .try_extract_tensor::<f32>()
                .map_err(|e| fail("the product's output", &e))?;
            // Ones times ones: every element is n, the sum n³, exact in float32 (see the model).
            let want = (n as f64).powi(3);
            if sum.len() != 1 || f64::from(sum[0]) != want {
                return Err(ProfilingError::Peak(format!(
                    "the {n}×{n} product summed to {sum:?}, not {want}: {provider} computed a wrong result"
                )));
            }
            best = best.min(ms);
        }
        Ok(best)
    };
    let mut n = 128;
    let mut best = time(n, 2)?;
    while best < MIN_RUN_MS && n < MAX_N {
        n *= 2;
        best = time(n, 2)?;
    }
    best = best.min(time(n, BEST_OF)?);
    let flops = 2.0 * (n as f64).powi(3);
    Ok(Peak {
        gflop_per_s: flops / (best * 1e6),
        n,
        best_ms: best,
        runs: BEST_OF + 2,
        provider: provider.to_string(),
        method: format!(
            "one ONNX Runtime MatMul node, {n}×{n} · {n}×{n} float32, on {provider} with the graphs' library and thread pool; fastest of {} runs",
            BEST_OF + 2
        ),
    })
}
