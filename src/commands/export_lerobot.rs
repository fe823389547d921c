//! `mowam-run export-lerobot INPUT OUT`: a collect directory or a `--record`ing as a LeRobot
//! v3.0 dataset (docs/lerobot.md). The work is [`crate::dataset::export`].

use std::fmt::Write;

use crate::dataset::{export, DatasetError, ExportReport, ExportRequest, InputKind};

/// Exports and returns the report.
pub fn run(req: &ExportRequest) -> Result<String, DatasetError> {
    Ok(render(&export(req)?))
}

/// The report of an export.
pub fn render(r: &ExportReport) -> String {
    let s = &r.summary;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "export     {} -> LeRobot {} dataset {}",
        match r.kind {
            InputKind::Collect => "collect directory",
            InputKind::Recording => "recording",
        },
        crate::dataset::CODEBASE_VERSION,
        s.out.display()
    );
    let _ = writeln!(
        out,
        "wrote      {} episodes, {} frames at {} fps, {} task(s), videos {}",
        s.episodes,
        s.frames,
        s.fps,
        s.tasks.len(),
        s.video_keys.join(", ")
    );
    for t in &s.tasks {
        let _ = writeln!(out, "task       {t}");
    }
    for n in &r.notes {
        let _ = writeln!(out, "note       {n}");
    }
    out
}
