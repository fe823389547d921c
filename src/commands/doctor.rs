//! `mowam-run doctor`: which ONNX Runtime is used, and which providers really work here.

use std::fmt::Write;

use crate::engine::{candidates, Engine, EngineConfig, EngineError};

/// Loads ONNX Runtime per `config` and renders the report; `Err` when it cannot be loaded.
pub fn run(config: EngineConfig) -> Result<String, EngineError> {
    let mut s = String::new();
    let _ = writeln!(s, "ONNX Runtime search order:");
    for (source, path) in candidates(config.ort_lib.as_deref()) {
        let _ = writeln!(s, "  {source:<28} {}", path.display());
    }
    let engine = Engine::load(config)?;
    let lib = engine.library();
    let _ = writeln!(
        s,
        "\nlibrary    {} (found via {})",
        lib.path.display(),
        lib.source
    );
    let _ = writeln!(s, "version    {}", lib.version);
    let _ = writeln!(
        s,
        "API level  {} (this build needs ONNX Runtime >= 1.{})",
        lib.api_level, lib.api_level
    );
    let _ = writeln!(s, "build      {}", lib.build_info);
    let _ = writeln!(s, "compiled-in providers: {}", lib.providers.join(", "));
    let _ = writeln!(s, "\nprovider   compiled in   runs here");
    for probe in engine.probe_providers() {
        let works = match &probe.works {
            Ok(placement) => format!("yes (profiled: {})", placement.summary()),
            Err(e) => format!("no: {}", e.lines().next().unwrap_or_default()),
        };
        let _ = writeln!(
            s,
            "{:<10} {:<13} {works}",
            probe.provider.to_string(),
            if probe.compiled_in { "yes" } else { "no" }
        );
    }
    let _ = writeln!(
        s,
        "\nTensorRT   {} (libnvinfer)\nGPU        {}",
        crate::engine::tensorrt::tensorrt_version().unwrap_or_else(|| "not found".into()),
        crate::engine::tensorrt::gpu_name(engine.config().device_id)
            .unwrap_or_else(|| "none found".into())
    );
    let _ = writeln!(
        s,
        "engines    {} (TensorRT engine cache root)",
        engine.config().tensorrt.cache_root().display()
    );
    Ok(s)
}
