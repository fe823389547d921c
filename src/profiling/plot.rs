//! The scaling figure: chunk latency (p50, p99) and peak memory against K, as an SVG file.

use std::{fmt::Write, path::Path};

use super::{sweep::KResult, ProfilingError};

const W: f64 = 900.0;
const H: f64 = 380.0;
const PANEL_W: f64 = 360.0;
const PANEL_H: f64 = 260.0;
const TOP: f64 = 60.0;

/// Checks that `path` names a format the plot is written in (SVG), before anything runs.
pub fn check_path(path: &Path) -> Result<(), ProfilingError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("svg") => Ok(()),
        _ => Err(ProfilingError::Request(format!(
            "--plot {}: the plot is written as SVG; give a file name ending in .svg (convert with e.g. `rsvg-convert -o plot.png plot.svg` if you need a PNG)",
            path.display()
        ))),
    }
}

/// Writes the figure for `results` to `path`; only `.svg` is supported.
pub fn write_plot(path: &Path, title: &str, results: &[KResult]) -> Result<(), ProfilingError> {
    check_path(path)?;
    if results.is_empty() {
        return Err(ProfilingError::Request(
            "nothing was measured to plot".into(),
        ));
    }
    crate::output::write_atomic("--plot", path, svg(title, results).as_bytes())
        .map_err(ProfilingError::Output)
}

/// Writes the comparison figure of several bundles measured in one run to `path` (`.svg`):
/// p50 chunk latency and peak memory against K, one line per bundle.
pub fn write_comparison(
    path: &Path,
    title: &str,
    bundles: &[(&str, &[KResult])],
) -> Result<(), ProfilingError> {
    check_path(path)?;
    if bundles.iter().all(|(_, r)| r.is_empty()) {
        return Err(ProfilingError::Request(
            "nothing was measured to plot".into(),
        ));
    }
    crate::output::write_atomic("--plot", path, comparison_svg(title, bundles).as_bytes())
        .map_err(ProfilingError::Output)
}

/// Colours of the comparison's lines, in bundle order.
const PALETTE: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf",
];

/// The comparison SVG: K on a shared axis (every K any bundle measured; a bundle's line
/// skips the K it has no measurement for).
pub fn comparison_svg(title: &str, bundles: &[(&str, &[KResult])]) -> String {
    let mut ks: Vec<usize> = bundles
        .iter()
        .flat_map(|(_, r)| r.iter().map(|x| x.k))
        .collect();
    ks.sort_unstable();
    ks.dedup();
    let on_axis = |r: &[KResult], f: fn(&KResult) -> f64| -> Vec<f64> {
        ks.iter()
            .map(|k| r.iter().find(|x| x.k == *k).map_or(f64::NAN, f))
            .collect()
    };
    let latency: Vec<Vec<f64>> = bundles
        .iter()
        .map(|(_, r)| on_axis(r, |x| x.chunk.p50_ms))
        .collect();
    let memory: Vec<Vec<f64>> = bundles
        .iter()
        .map(|(_, r)| on_axis(r, |x| x.peak_rss_mib.unwrap_or(f64::NAN)))
        .collect();
    let ks: Vec<f64> = ks.iter().map(|&k| k as f64).collect();
    let mut s = String::new();
    header(&mut s, title);
    panel(
        &mut s,
        70.0,
        "chunk latency, p50 (ms)",
        &ks,
        &lines(bundles, &latency),
    );
    panel(
        &mut s,
        70.0 + PANEL_W + 90.0,
        "peak resident memory (MiB)",
        &ks,
        &lines(bundles, &memory),
    );
    s.push_str("</svg>\n");
    s
}

/// One named, coloured line per bundle.
fn lines<'a>(
    bundles: &[(&'a str, &[KResult])],
    values: &'a [Vec<f64>],
) -> Vec<(&'a str, &'static str, &'a [f64])> {
    bundles
        .iter()
        .zip(values)
        .enumerate()
        .map(|(i, ((name, _), v))| (*name, PALETTE[i % PALETTE.len()], v.as_slice()))
        .collect()
}

fn header(s: &mut String, title: &str) {
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" text-anchor="middle" font-size="15">{}</text>"#,
        W / 2.0,
        escape(title)
    );
}

/// The SVG document.
pub fn svg(title: &str, results: &[KResult]) -> String {
    let ks: Vec<f64> = results.iter().map(|r| r.k as f64).collect();
    let p50: Vec<f64> = results.iter().map(|r| r.chunk.p50_ms).collect();
    let p99: Vec<f64> = results.iter().map(|r| r.chunk.p99_ms).collect();
    let mem: Vec<f64> = results
        .iter()
        .map(|r| r.peak_rss_mib.unwrap_or(f64::NAN))
        .collect();
    let mut s = String::new();
    header(&mut s, title);
    panel(
        &mut s,
        70.0,
        "chunk latency (ms)",
        &ks,
        &[("p50", "#1f77b4", &p50), ("p99", "#d62728", &p99)],
    );
    panel(
        &mut s,
        70.0 + PANEL_W + 90.0,
        "peak resident memory (MiB)",
        &ks,
        &[("peak RSS", "#2ca02c", &mem)],
    );
    s.push_str("</svg>\n");
    s
}

fn panel(s: &mut String, x0: f64, ylabel: &str, ks: &[f64], series: &[(&str, &str, &[f64])]) {
    let finite = series
        .iter()
        .flat_map(|(_, _, v)| v.iter().copied())
        .filter(|v| v.is_finite());
    let ymax = finite.fold(0.0f64, f64::max).max(1e-9) * 1.1;
    // K on a log2 axis, as K doubles.
    let (kmin, kmax) = (ks[0].log2(), ks[ks.len() - 1].log2());
    let span = (kmax - kmin).max(1.0);
    let px = |k: f64| x0 + (k.log2() - kmin) / span * PANEL_W;
    let py = |v: f64| TOP + PANEL_H - v / ymax * PANEL_H;
    let _ = writeln!(
        s,
        r##"<rect x="{x0}" y="{TOP}" width="{PANEL_W}" height="{PANEL_H}" fill="none" stroke="#444"/>"##
    );
    for i in 0..=4 {
        let v = ymax * f64::from(i) / 4.0;
        let y = py(v);
        let _ = writeln!(
            s,
            r##"<line x1="{x0}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            x0 + PANEL_W,
            x0 - 6.0,
            y + 4.0,
            tick(v)
        );
    }
    for &k in ks {
        let x = px(k);
        let _ = writeln!(
            s,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#444"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{k}</text>"##,
            TOP + PANEL_H,
            TOP + PANEL_H + 5.0,
            TOP + PANEL_H + 19.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">candidates K</text>"#,
        x0 + PANEL_W / 2.0,
        TOP + PANEL_H + 38.0
    );
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" transform="rotate(-90 {:.1} {:.1})">{}</text>"#,
        x0 - 48.0,
        TOP + PANEL_H / 2.0,
        x0 - 48.0,
        TOP + PANEL_H / 2.0,
        escape(ylabel)
    );
    for (i, (name, colour, values)) in series.iter().enumerate() {
        let points: Vec<String> = ks
            .iter()
            .zip(values.iter())
            .filter(|(_, v)| v.is_finite())
            .map(|(&k, &v)| format!("{:.1},{:.1}", px(k), py(v)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline class="series" data-name="{name}" points="{}" fill="none" stroke="{colour}" stroke-width="2"/>"#,
            points.join(" ")
        );
        for p in &points {
            let (x, y) = p.split_once(',').unwrap_or(("0", "0"));
            let _ = writeln!(s, r#"<circle cx="{x}" cy="{y}" r="3" fill="{colour}"/>"#);
        }
        let ly = TOP + 14.0 + 16.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="{colour}" stroke-width="2"/><text x="{:.1}" y="{:.1}">{name}</text>"#,
            x0 + 10.0,
            x0 + 30.0,
            x0 + 35.0,
            ly + 4.0
        );
    }
}

fn tick(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
