//! `mowam-run doctor`: which ONNX Runtime is used, and which providers really work here.
//!
//! A provider "runs here" only when an arithmetic graph built, ran and gave exactly the
//! expected numbers on it, with every node on that provider in ONNX Runtime's profile. On a
//! Jetson, the L4T release is read from `/etc/nv_tegra_release` and one older than JetPack 6.1
//! is flagged.

use std::fmt::Write;

use crate::engine::{candidates, jetson, Engine, EngineConfig, EngineError};

/// Loads ONNX Runtime per `config` and renders the report; `Err` when it cannot be loaded.
pub fn run(config: EngineConfig) -> Result<String, EngineError> {
    let mut s = String::new();
    let _ = writeln!(s, "ONNX Runtime search order:");
    for (source, path) in candidates(config.ort_lib.as_deref()) {
        let _ = writeln!(s, "  {source:<28} {}", path.display());
    }
    let jetson = jetson::report_here();
    let engine = Engine::load(config).inspect_err(|_| {
        // The report is not printed when ONNX Runtime cannot load: say it on stderr.
        if let Some((_, Some(warning))) = &jetson {
            tracing::warn!("{warning}");
        }
    })?;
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
            Ok(placement) => format!(
                "yes (profiled: {}; computed (a·b + c)·s = {} exactly)",
                placement.summary(),
                crate::engine::probe_values(crate::bundle::ARITHMETIC_PROBE_OUTPUT.values)
            ),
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
    s.push_str(&jetson_lines(jetson.as_ref()));
    Ok(s)
}

/// The report's Jetson lines from [`jetson::report`]'s result: nothing when not a Jetson.
fn jetson_lines(jetson: Option<&(String, Option<String>)>) -> String {
    let mut s = String::new();
    if let Some((line, warning)) = jetson {
        let _ = writeln!(s, "Jetson     {line}");
        if let Some(w) = warning {
            let _ = writeln!(s, "WARNING    {w}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    const JP62: &str = "# R36 (release), REVISION: 4.3, GCID: 38968081, BOARD: generic, EABI: aarch64, DATE: Wed Jan  8 01:49:37 UTC 2025";
    const JP60: &str = "# R36 (release), REVISION: 3.0, GCID: 36191598, BOARD: generic, EABI: aarch64, DATE: Mon May  6 17:34:21 UTC 2024";

    #[test]
    fn doctor_names_the_jetpack_and_warns_only_on_an_old_one() {
        assert_eq!(
            jetson_lines(jetson::report(Some(JP62)).as_ref()),
            "Jetson     L4T R36.4.3 (JetPack 6.2)\n"
        );
        let old = jetson_lines(jetson::report(Some(JP60)).as_ref());
        assert!(
            old.starts_with("Jetson     L4T R36.3.0 (JetPack 6.0)\nWARNING    "),
            "{old}"
        );
        assert!(old.contains("need JetPack >= 6.1 (L4T >= 36.4)"), "{old}");
        // Not a Jetson: not a word.
        assert_eq!(jetson_lines(jetson::report(None).as_ref()), "");
    }
}
