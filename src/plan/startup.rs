//! Start-up of a planned run: ONNX Runtime, the placement check, `--latency-budget`'s choice
//! of K, and the recording; and the profiling section that closes the run.

use std::{fmt::Write, path::PathBuf, time::SystemTime};

use super::{config_err, PolicySource, PolicySpec, RunPlan};
use crate::{
    engine::{Engine, EngineConfig},
    pipeline,
    policy::{Observation, Policy},
    profiling::{self, ProfilingError},
    record::{RecordOptions, Recorder},
    robot::{sim::sim_pair, Arm},
};

/// Candidate counts `--latency-budget` chooses among (up to the bundle's limits).
pub const BUDGET_CANDIDATES: [usize; 6] = [1, 2, 4, 8, 16, 32];

/// What start-up produced.
pub struct Started {
    /// Opens the run's policy (local graphs on the loaded ONNX Runtime, or the server).
    pub source: PolicySource,
    /// Report lines: where the graphs run, and K's budget choice.
    pub lines: String,
    /// The MCAP file, when one is asked for.
    pub recording: Option<Recording>,
    /// When the run started (ONNX Runtime profiles written after it belong to it).
    pub started_at: SystemTime,
    /// The real cameras, opened once for every episode (`None`: the robot's own).
    pub cameras: Option<crate::camera::SharedRig>,
}

/// Loads ONNX Runtime, checks that every graph runs on the requested provider, lets the
/// budget choose K (written into `plan`), and opens the recording.
pub fn start_up(
    plan: &mut RunPlan,
    mut engine_config: EngineConfig,
) -> Result<Started, crate::Error> {
    let started_at = SystemTime::now();
    plan.policy.check_engine(&engine_config)?;
    // Cameras first: a missing device is named before ONNX Runtime or a server is touched.
    let cameras = plan.cameras.open(
        &plan.bundle,
        plan.spec.config.max_observation_age,
        &plan.spec.cores,
    )?;
    let mut camera_lines = String::new();
    if let Some(rig) = &cameras {
        use crate::camera::Cameras;
        for line in rig.describe() {
            let _ = writeln!(camera_lines, "camera     {line}");
        }
    }
    if let PolicySpec::Remote(spec) = plan.policy.clone() {
        // No ONNX Runtime on this side: the server runs the graphs.
        let (source, lines) = remote_start(plan, spec)?;
        let recording = Recording::open(plan, engine_config.encoder_reuse, jpeg_views(&cameras))?;
        return Ok(Started {
            source,
            lines: camera_lines + &lines,
            recording,
            started_at,
            cameras,
        });
    }
    profile_operators_into(&mut engine_config, plan.ort_profile.as_deref())?;
    let encoder_reuse = engine_config.encoder_reuse;
    let engine = Engine::load(engine_config)?;
    // A K the machine cannot hold is refused before any chunk of it runs (the placement
    // check runs one on a GPU provider).
    if plan.latency_budget.is_none() && plan.candidates > crate::profiling::memory::PROBE_CANDIDATES
    {
        let mut policy = Policy::load(plan.bundle.clone(), &engine)?;
        policy.check_candidates(plan.candidates)?;
        let obs = first_observation(plan)?;
        crate::profiling::memory::check_candidates_fit(
            &mut policy,
            &obs,
            &plan.language,
            plan.candidates,
        )?;
    }
    let mut lines =
        crate::commands::placement::startup_check(&plan.bundle, &engine, plan.candidates)?;
    if let Some(line) = apply_budget(plan, &engine)? {
        let _ = writeln!(lines, "{line}");
    }
    let recording = Recording::open(plan, encoder_reuse, jpeg_views(&cameras))?;
    Ok(Started {
        source: PolicySource::local(plan.bundle.clone(), engine),
        lines: camera_lines + &lines,
        recording,
        started_at,
        cameras,
    })
}

/// Connects to the policy server once to learn what it is, and fits the plan to it: a
/// server that is not mowam gives actions only, so K is 1 and chunks cannot be inpainted.
fn remote_start(
    plan: &mut RunPlan,
    spec: crate::remote::RemoteSpec,
) -> Result<(PolicySource, String), crate::Error> {
    use crate::policy::ChunkPolicy;
    let monitor = crate::remote::RemoteMonitor::new();
    let probe = crate::remote::RemotePolicy::connect(
        &spec,
        &plan.bundle,
        &plan.instruction,
        monitor.clone(),
    )?;
    let mut lines = String::new();
    match &probe.info().mowam {
        Some(m) => {
            let _ = writeln!(
                lines,
                "policy     remote {}: mowam {} serving {} on {} (verifier: {})",
                spec.url,
                m.version,
                m.bundle,
                m.provider,
                if m.verifier { "yes" } else { "no" }
            );
        }
        None => {
            let mut notes = vec!["K = 1, no verifier, no motion".to_string()];
            if plan.candidates != 1 {
                notes.push(format!("--candidates {} does not apply", plan.candidates));
                plan.candidates = 1;
            }
            if plan.spec.config.transition == crate::pipeline::Transition::Inpaint {
                notes.push(
                    "chunks switch instead of inpainting (inpainting needs a mowam server; pass --transition blend to cross-fade)".into(),
                );
                plan.spec.config.transition = crate::pipeline::Transition::Switch;
            }
            let keys = probe.info().keys.join(", ");
            let _ = writeln!(
                lines,
                "policy     remote {}: not a mowam server (metadata keys: {}), so actions only: {}",
                spec.url,
                if keys.is_empty() { "none" } else { &keys },
                notes.join("; ")
            );
        }
    }
    probe.check_candidates(plan.candidates)?;
    // The probe's connection closes here; each episode opens its own.
    drop(probe);
    monitor.take();
    Ok((
        PolicySource::remote(plan.bundle.clone(), spec, monitor),
        lines,
    ))
}

/// `--ort-profile DIR`: creates the folder and has every session profile its operators there.
pub fn profile_operators_into(
    engine_config: &mut EngineConfig,
    dir: Option<&std::path::Path>,
) -> Result<(), crate::Error> {
    if let Some(dir) = dir {
        std::fs::create_dir_all(dir).map_err(|source| ProfilingError::Write {
            path: dir.to_path_buf(),
            source,
        })?;
        engine_config.ort_profile_dir = Some(dir.to_path_buf());
    }
    Ok(())
}

/// The MCAP file a run writes (`--record` or `[record] path`).
pub struct Recording {
    path: PathBuf,
    /// The writer; hand out senders with [`Recorder::sender`].
    pub recorder: Recorder,
}

impl Recording {
    /// Creates the file and starts the live view if the plan asks for them.
    pub fn open(
        plan: &RunPlan,
        encoder_reuse: crate::policy::EncoderReuse,
        jpeg_views: Vec<String>,
    ) -> Result<Option<Self>, crate::Error> {
        if plan.record.is_none() && plan.live.is_none() {
            return Ok(None);
        }
        let (path, image_every) = (plan.record.clone(), plan.image_every);
        let recorder = Recorder::open(
            path.as_deref(),
            RecordOptions {
                image_every,
                live: plan.live.clone(),
                views: plan.bundle.manifest.observation.views.clone(),
                jpeg_views,
                metadata: vec![("mowam.policy".into(), policy_metadata(plan, encoder_reuse))],
                ..RecordOptions::default()
            },
        )
        .map_err(|e| config_err(e.to_string()))?;
        Ok(Some(Self {
            path: path.unwrap_or_default(),
            recorder,
        }))
    }

    /// The live view's address, when the run serves one.
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.recorder.live_addr()
    }

    /// Flushes and closes the file; returns the report line.
    pub fn finish(self) -> Result<String, crate::Error> {
        let path = self.path.clone();
        let live_addr = self.recorder.live_addr();
        let stats = self.recorder.finish().map_err(|e| {
            // The MCAP library's error hides the operating system's (disk full) as its source.
            let mut why = e.to_string();
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                let text = s.to_string();
                if !why.contains(&text) {
                    why = format!("{why}: {text}");
                }
                source = s.source();
            }
            config_err(format!(
                "{why}\nthe recording {} is incomplete: it stops where writing failed and has no MCAP summary or end magic; everything written before that is kept and readable (mowam::record::read_recording reads such a file; `mcap recover` rewrites it whole)",
                path.display()
            ))
        })?;
        let mut line = String::new();
        if !self.path.as_os_str().is_empty() {
            line = format!(
                "recorded   {} ({} messages, {} dropped, {:.1} MB, recorder thread {:.0} ms CPU)\n",
                self.path.display(),
                stats.messages_per_topic.values().sum::<u64>(),
                stats.dropped,
                stats.bytes as f64 / 1e6,
                stats.writer_cpu_ns as f64 / 1e6
            );
        }
        if let Some(addr) = live_addr {
            line += &format!(
                "live       ws://{addr}: {} viewer(s) connected, {} live messages dropped (a slow viewer loses live messages only)\n",
                stats.live_clients, stats.live_dropped
            );
        }
        Ok(line)
    }
}

/// The views of the real cameras whose sources deliver JPEG.
fn jpeg_views(cameras: &Option<crate::camera::SharedRig>) -> Vec<String> {
    use crate::camera::Cameras;
    cameras.as_ref().map(|c| c.jpeg_views()).unwrap_or_default()
}

/// What `replay` needs to compute the run's chunks again: the bundle, the instruction, K, the
/// noise seed, the hand-over and the encoder reuse (MCAP metadata `mowam.policy`).
fn policy_metadata(
    plan: &RunPlan,
    encoder_reuse: crate::policy::EncoderReuse,
) -> std::collections::BTreeMap<String, String> {
    let policy = match &plan.policy {
        PolicySpec::Local => "local".to_string(),
        PolicySpec::Remote(spec) => format!("remote:{}", spec.url),
    };
    std::collections::BTreeMap::from([
        ("model".into(), plan.bundle.dir.display().to_string()),
        ("model_name".into(), plan.bundle.manifest.name.clone()),
        (
            "model_digest".into(),
            crate::commands::replay::manifest_digest(&plan.bundle).unwrap_or_default(),
        ),
        ("instruction".into(), plan.instruction.clone()),
        ("candidates".into(), plan.candidates.to_string()),
        ("seed".into(), plan.seed.to_string()),
        ("transition".into(), plan.spec.config.transition.to_string()),
        ("encoder_reuse".into(), encoder_reuse.to_string()),
        ("policy".into(), policy),
        (
            "horizon".into(),
            plan.bundle.manifest.action.horizon.to_string(),
        ),
        (
            "action_dim".into(),
            plan.bundle.manifest.action.dim.to_string(),
        ),
    ])
}

/// With `--latency-budget`, measures K on a simulated observation and sets the plan's K to
/// the largest that fits; returns the line for the report.
fn apply_budget(plan: &mut RunPlan, engine: &Engine) -> Result<Option<String>, crate::Error> {
    let Some(budget) = plan.latency_budget else {
        return Ok(None);
    };
    let profiler = profiling::global().ok_or_else(|| {
        config_err("--latency-budget needs the stage profiler installed (mowam-run does)")
    })?;
    let mut policy = Policy::load(plan.bundle.clone(), engine)?;
    let obs = first_observation(plan)?;
    let (k, line) = crate::commands::profile::calibrate(
        &mut policy,
        &plan.language,
        &obs,
        &BUDGET_CANDIDATES,
        budget,
        profiler,
    )?;
    plan.candidates = k;
    // The calibration's stage samples are not the run's.
    profiler.take();
    Ok(Some(line))
}

/// One observation of the plan's simulated scene (the budget and the placement check need a
/// realistic input before the robot is connected).
pub(crate) fn first_observation(plan: &RunPlan) -> Result<Observation, crate::Error> {
    let (arm, mut cameras) =
        sim_pair(plan.sim.clone(), plan.seed).map_err(|e| config_err(e.to_string()))?;
    Ok(pipeline::observe_once(
        &mut cameras,
        &arm.state(),
        &plan.bundle.dims,
    )?)
}

/// The stage table of the whole run, the trace file and ONNX Runtime's operator profile.
/// Sessions must have ended (their profiles are written when they are dropped).
pub fn profile_section(
    trace: Option<&std::path::Path>,
    ort_profile: Option<&std::path::Path>,
    started_at: SystemTime,
) -> Result<String, crate::Error> {
    let mut out = String::new();
    if let Some(p) = profiling::global() {
        let samples = p.samples();
        if !samples.is_empty() {
            let _ = writeln!(
                out,
                "\nstages (all episodes{})\n{}",
                if p.dropped() > 0 {
                    format!(", {} samples dropped", p.dropped())
                } else {
                    String::new()
                },
                profiling::format_table(&profiling::summarize(&samples))
            );
        }
        if let Some(path) = trace {
            profiling::write_chrome_trace(path, &samples, &p.thread_names(), p.dropped())?;
            let _ = writeln!(out, "trace      {}", path.display());
        }
    } else if trace.is_some() {
        return Err(config_err(
            "--trace needs the stage profiler installed (mowam-run does)",
        ));
    }
    if let Some(dir) = ort_profile {
        let per_graph = profiling::ort_profile::collect_dir(dir, started_at)?;
        let _ = writeln!(
            out,
            "\nONNX Runtime per-operator profile (files in {}), top 10 per graph:\n{}",
            dir.display(),
            profiling::ort_profile::format_top(&per_graph, 10)
        );
    }
    Ok(out)
}
