//! `mowam-run infer`: one chunk from files, exactly as the bundle contract describes.

use std::{fmt::Write, path::PathBuf};

use crate::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    npz,
    policy::{Noise, Policy, PolicyError},
};

/// Which language embedding to use.
#[derive(Debug, Clone)]
pub enum LanguageChoice {
    /// An instruction text listed in the bundle's manifest.
    Instruction(String),
    /// A `.npy` `[L, D]` (or `.npz` with `lang` and `mask`) file.
    File(PathBuf),
}

/// Everything `infer` needs.
#[derive(Debug, Clone)]
pub struct InferRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// OBS.npz.
    pub obs: PathBuf,
    /// Instruction or embedding file.
    pub language: LanguageChoice,
    /// K; taken from the noise file when one is given.
    pub candidates: Option<usize>,
    /// NOISE.npz.
    pub noise: Option<PathBuf>,
    /// Seed for generated noise.
    pub seed: u64,
    /// OUT.npz.
    pub out: PathBuf,
}

/// Runs `infer`; returns a human-readable summary. Inputs are all checked before ONNX Runtime
/// is loaded, so a bad file never costs a session build.
pub fn run(req: &InferRequest, engine_config: EngineConfig) -> Result<String, crate::Error> {
    // The output first: a bad --out must not cost a bundle check, nor replace an input.
    crate::output::check_file("--out", &req.out)?;
    let mut inputs = vec![("--obs", req.obs.as_path())];
    if let Some(n) = &req.noise {
        inputs.push(("--noise", n.as_path()));
    }
    if let LanguageChoice::File(l) = &req.language {
        inputs.push(("--lang", l.as_path()));
    }
    crate::output::check_not_input("--out", &req.out, &inputs)?;
    let bundle = Bundle::open(&req.model)?;
    let obs = npz::read_observation_for(&req.obs, &bundle.dims)?;
    obs.check(&bundle.dims)?;
    let language = match &req.language {
        LanguageChoice::Instruction(text) => bundle
            .instruction(text)
            .map(|i| i.language.clone())
            .ok_or_else(|| {
                PolicyError::Request(format!(
                    "instruction {text:?} is not in the bundle; it lists: {}; or pass --lang FILE with an embedding",
                    bundle.instruction_list()
                ))
            })?,
        LanguageChoice::File(path) => npz::read_language(path, bundle.dims.tokens, bundle.dims.lang_dim)?,
    };
    let noise = match &req.noise {
        Some(path) => npz::read_noise_for(path, &bundle.dims)?,
        None => Noise::Seeded(req.seed),
    };
    let k = match (noise.candidates(), req.candidates) {
        (Some(from_noise), Some(asked)) if from_noise != asked => {
            return Err(PolicyError::Request(format!(
                "--candidates {asked} disagrees with the noise file, which holds {from_noise} candidates; drop one of them"
            ))
            .into())
        }
        (Some(n), _) => n,
        (None, asked) => asked.unwrap_or(1),
    };

    let engine = Engine::load(engine_config)?;
    // On a GPU provider: every node where it may run, before the chunk is trusted.
    let placement = super::placement::gpu_check(&bundle, &engine, k)?;
    let mut policy = Policy::load(bundle, &engine)?;
    policy.check_candidates(k)?;
    crate::profiling::memory::check_candidates_fit(&mut policy, &obs, &language, k)?;
    let chunk = policy.infer(&obs, &language, k, &noise)?;
    npz::write_chunk(&req.out, &chunk)?;

    let mut s = String::new();
    s.push_str(&placement);
    let _ = writeln!(s, "bundle     {}", policy.bundle().manifest.name);
    for (graph, provider, fallback) in policy.providers() {
        let note = fallback
            .map(|r| format!("  (FALLBACK from {}: {r})", engine.config().provider))
            .unwrap_or_default();
        let _ = writeln!(s, "graph      {graph:<14} on {provider}{note}");
    }
    let _ = writeln!(
        s,
        "binding    {}",
        if policy.uses_io_binding() {
            "IoBinding (encoder outputs bound once per chunk)"
        } else {
            "plain run calls"
        }
    );
    let _ = writeln!(s, "candidates {k}, chosen {}", chunk.chosen);
    if let Some(scores) = &chunk.scores {
        let list: Vec<String> = scores.iter().map(|v| format!("{v:.4}")).collect();
        let _ = writeln!(s, "scores     [{}]", list.join(", "));
    }
    let (h, a) = chunk.action.dim();
    let _ = writeln!(
        s,
        "action     [{h}, {a}] raw units; first step: {}",
        fmt_row(chunk.action.row(0).iter())
    );
    let _ = match chunk.motion.shape()[1] {
        0 => writeln!(s, "motion     none (an action-only bundle)"),
        views => writeln!(
            s,
            "motion     [{}, {views}, 10] pixels; first step, first view: {}",
            chunk.motion.shape()[0],
            fmt_row(chunk.motion.slice(ndarray::s![0, 0, ..]).iter())
        ),
    };
    let t = &chunk.timing;
    let steps_ms: f64 = t.steps.iter().map(|d| d.as_secs_f64() * 1e3).sum();
    let _ = writeln!(
        s,
        "latency    {:.2} ms total: encoder {:.2} ms, {} denoising steps {:.2} ms, verifier {}, mowam overhead {:.3} ms",
        t.total.as_secs_f64() * 1e3,
        t.encoder.as_secs_f64() * 1e3,
        t.steps.len(),
        steps_ms,
        t.verifier.map_or("not run".into(), |d| format!("{:.2} ms", d.as_secs_f64() * 1e3)),
        t.overhead().as_secs_f64() * 1e3
    );
    let _ = writeln!(s, "wrote      {}", req.out.display());
    Ok(s)
}

fn fmt_row<'a>(values: impl Iterator<Item = &'a f32>) -> String {
    let v: Vec<String> = values.map(|x| format!("{x:+.3}")).collect();
    format!("[{}]", v.join(", "))
}
