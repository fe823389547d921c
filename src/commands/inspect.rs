//! `mowam-run inspect`: what a bundle holds, and whether it is valid.

use std::fmt::Write;

use crate::bundle::{Bundle, Role};

/// Renders a human-readable description of a validated bundle.
pub fn render(bundle: &Bundle) -> String {
    let m = &bundle.manifest;
    let d = &bundle.dims;
    let mut s = String::new();
    let _ = writeln!(s, "bundle    {} ({})", m.name, bundle.dir.display());
    let _ = writeln!(s, "format    {}", m.format);
    let _ = writeln!(
        s,
        "observe   views {:?} at {}x{} RGB (camera frames fitted by {}), state_dim {}",
        m.observation.views, d.height, d.width, m.observation.resize, d.state_dim
    );
    let _ = writeln!(s, "language  L = {} tokens, D = {}", d.tokens, d.lang_dim);
    let _ = writeln!(
        s,
        "action    A = {}, horizon H = {}",
        d.action_dim, d.horizon
    );
    let _ = match &m.motion {
        Some(mo) => writeln!(
            s,
            "motion    views {:?} (Vm = {}), 10 components per step",
            mo.views, d.motion_views
        ),
        None => writeln!(
            s,
            "motion    none: an action-only bundle (no [motion]; the denoiser predicts actions alone)"
        ),
    };
    let _ = writeln!(
        s,
        "sampler   N = {} steps, shift {}, time_scale {}",
        m.sampler.steps, m.sampler.shift, m.sampler.time_scale
    );
    let _ = writeln!(
        s,
        "control   {} Hz, execute {} of {} actions per chunk",
        m.control.rate_hz, m.control.execute, d.horizon
    );
    let k = match &bundle.routing.fixed_candidates {
        Some((role, tensor, n)) => format!("fixed to {n} by {}:{tensor}", role.name()),
        None => "dynamic".into(),
    };
    let verifier = if bundle.graph(Role::Verifier).is_some() {
        ""
    } else {
        " (no verifier: K = 1 only)"
    };
    let _ = writeln!(s, "K         {k}{verifier}");
    for graph in bundle.graphs.values() {
        let sig = &graph.signature;
        let _ = writeln!(
            s,
            "\n{} graph: {} (IR {}, opset {}, {})",
            graph.role.name(),
            graph.file,
            sig.ir_version,
            sig.default_opset.map_or("-".into(), |o| o.to_string()),
            if sig.producer.is_empty() {
                "unknown producer"
            } else {
                sig.producer.as_str()
            }
        );
        let passed = bundle
            .routing
            .pass_through
            .get(&graph.role)
            .cloned()
            .unwrap_or_default();
        for input in &sig.inputs {
            let from = if passed.contains(&input.name) {
                "  <- encoder output"
            } else {
                "  <- runtime"
            };
            let _ = writeln!(s, "  in   {:<14} {}{from}", input.name, input.describe());
        }
        for output in &sig.outputs {
            let mut to: Vec<&str> = bundle
                .routing
                .pass_through
                .iter()
                .filter(|(_, names)| names.contains(&output.name))
                .map(|(r, _)| r.name())
                .collect();
            if graph.role == Role::Encoder && to.is_empty() {
                to.push("unused");
            }
            let to = if to.is_empty() {
                String::new()
            } else {
                format!("  -> {}", to.join(", "))
            };
            let _ = writeln!(s, "  out  {:<14} {}{to}", output.name, output.describe());
        }
        if !sig.external_locations.is_empty() {
            let _ = writeln!(s, "  external data: {}", sig.external_locations.join(", "));
        }
    }
    let _ = writeln!(s, "\ninstructions ({})", bundle.instructions.len());
    for ins in &bundle.instructions {
        let valid = ins.language.mask.iter().filter(|m| **m).count();
        let _ = writeln!(
            s,
            "  {:?}  {}  ({valid}/{} tokens valid)",
            ins.text, ins.file, d.tokens
        );
    }
    let _ = writeln!(
        s,
        "\nchecksums: {} files verified (sha256)",
        bundle.verified.len()
    );
    for (file, digest) in &bundle.verified {
        let _ = writeln!(s, "  ok  {file}  {}…", &digest[..16]);
    }
    s
}
