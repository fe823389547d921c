//! `mowam-run profile`: the K-scaling curve of a bundle on this machine and provider — chunk
//! and per-stage latency, runtime overhead and peak memory per K — with JSON, SVG, a
//! Chrome trace, ONNX Runtime's per-operator profile and the K a latency budget allows.

use std::{fmt::Write, path::PathBuf, time::Instant};

use crate::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{observe_once, PipelineError},
    plan::{PolicySource, PolicySpec},
    policy::{ChunkPolicy, Policy, PolicyError},
    profiling::{
        flops::BundleCounter,
        ort_profile,
        peak::{self, Peak},
        plot,
        roofline::{self, WorkReport},
        sweep::{self, KResult, SweepReport},
        write_chrome_trace, Profiler, ProfilingError,
    },
    robot::{sim::sim_pair, Arm},
};

/// Everything `profile` needs beyond the engine settings.
#[derive(Debug, Clone)]
pub struct ProfileRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// Candidate counts to measure, increasing.
    pub candidates: Vec<usize>,
    /// Measured chunks per K.
    pub iters: usize,
    /// Warm-up chunks per K.
    pub warmup: usize,
    /// Instruction text (default: the bundle's first).
    pub instruction: Option<String>,
    /// Noise and scene seed.
    pub seed: u64,
    /// Machine-readable results.
    pub json: Option<PathBuf>,
    /// The scaling figure (.svg).
    pub plot: Option<PathBuf>,
    /// Chrome/Perfetto trace of every stage.
    pub trace: Option<PathBuf>,
    /// Folder for ONNX Runtime's per-operator profiles.
    pub ort_profile: Option<PathBuf>,
    /// Budget for the p99 chunk latency, ms.
    pub latency_budget: Option<f64>,
    /// Progress lines on stderr.
    pub progress: bool,
    /// Where chunks come from: a remote policy is profiled by its round trips.
    pub policy: crate::plan::PolicySpec,
    /// More bundles measured in the same run, after `model`, for one comparison (the cost
    /// curve of several models on one machine).
    pub compare: Vec<PathBuf>,
    /// Time K > 1 of a bundle without a verifier as sampling K candidates (first kept).
    pub unverified: bool,
}

/// Runs the sweep; returns the report. Stage times come from `profiler`, whose layer the
/// caller installed in the `tracing` subscriber.
pub fn run(
    req: &ProfileRequest,
    engine_config: EngineConfig,
    profiler: &Profiler,
) -> Result<String, crate::Error> {
    // Every request problem is reported before anything is measured or even loaded.
    if let Some(p) = &req.plot {
        plot::check_path(p)?;
        crate::output::check_file("--plot", p)?;
    }
    if let Some(p) = &req.json {
        crate::output::check_file("--json", p)?;
    }
    if let Some(p) = &req.trace {
        crate::output::check_file("--trace", p)?;
    }
    if let Some(d) = &req.ort_profile {
        crate::output::check_dir("--ort-profile", d)?;
    }
    if let Some(ms) = req.latency_budget {
        crate::profiling::check_budget(ms)?;
    }
    if req.iters == 0 {
        return Err(ProfilingError::Request("--iters must be at least 1".into()).into());
    }
    if !req.compare.is_empty() {
        let refuse = |what: &str| -> Result<(), crate::Error> {
            Err(ProfilingError::Request(format!(
                "--compare measures several local bundles in one run; {what} applies to one bundle: run it without --compare"
            ))
            .into())
        };
        if !matches!(req.policy, PolicySpec::Local) {
            refuse("--policy remote:")?;
        }
        if req.trace.is_some() {
            refuse("--trace")?;
        }
        if req.ort_profile.is_some() {
            refuse("--ort-profile")?;
        }
        if req.instruction.is_some() {
            refuse("--instruction (bundles may list different instructions)")?;
        }
    }
    // Every bundle opens before any is measured: a bad one is reported at once.
    let mut bundles = vec![(req.model.clone(), Bundle::open(&req.model)?)];
    for path in &req.compare {
        bundles.push((path.clone(), Bundle::open(path)?));
    }
    // Ctrl-C ends the sweep early; what was measured is still reported.
    let _ = crate::record::interrupt_flag();

    let mut out = String::new();
    let mut reports = Vec::new();
    // The GEMM peak, measured once (by the first local bundle) for every bundle of the run.
    let mut peak = None;
    for (i, (path, bundle)) in bundles.into_iter().enumerate() {
        if i > 0 && crate::record::interrupted() {
            break;
        }
        let measured = measure(
            req,
            &path,
            bundle,
            engine_config.clone(),
            profiler,
            &mut peak,
        )?;
        if i > 0 {
            out.push('\n');
        }
        out.push_str(&measured.text);
        if i == 0 {
            if let Some(path) = &req.trace {
                write_chrome_trace(
                    path,
                    &measured.samples,
                    &profiler.thread_names(),
                    profiler.dropped(),
                )?;
            }
        }
        reports.push(measured.report);
    }
    // Bundles are told apart by name, and by directory where two share a name.
    let labels: Vec<String> = reports
        .iter()
        .zip(std::iter::once(&req.model).chain(&req.compare))
        .map(|(r, path)| {
            if reports.iter().filter(|o| o.name == r.name).count() > 1 {
                format!("{} ({})", r.name, path.display())
            } else {
                r.name.clone()
            }
        })
        .collect();
    if reports.len() > 1 {
        out.push_str(&compare_table(&reports, &labels));
    }
    if let Some(path) = &req.json {
        let text = match reports.as_slice() {
            [one] => serde_json::to_string_pretty(one),
            many => serde_json::to_string_pretty(&serde_json::json!({ "bundles": many })),
        }
        .map_err(|e| ProfilingError::Request(format!("cannot encode the report: {e}")))?;
        crate::output::write_atomic("--json", path, text.as_bytes())?;
        let _ = writeln!(out, "json       {}", path.display());
    }
    if let Some(path) = &req.plot {
        let machine = sweep::machine_description();
        match reports.as_slice() {
            [one] => plot::write_plot(path, &format!("{} — {machine}", one.name), &one.results)?,
            many => {
                let series: Vec<(&str, &[sweep::KResult])> = many
                    .iter()
                    .zip(&labels)
                    .map(|(r, label)| (label.as_str(), r.results.as_slice()))
                    .collect();
                plot::write_comparison(path, &format!("cost per chunk — {machine}"), &series)?;
            }
        }
        let _ = writeln!(out, "plot       {}", path.display());
    }
    if let Some(path) = &req.trace {
        let _ = writeln!(out, "trace      {}", path.display());
    }
    Ok(out)
}

/// One bundle's sweep: its report and its printed lines.
struct Measured {
    report: SweepReport,
    text: String,
    samples: Vec<crate::profiling::Sample>,
}

/// Loads `bundle` (from `path`), sweeps the request's K values and renders the report.
/// `peak` is the run's GEMM peak, measured here if no earlier bundle did.
fn measure(
    req: &ProfileRequest,
    path: &std::path::Path,
    bundle: Bundle,
    mut engine_config: EngineConfig,
    profiler: &Profiler,
    peak: &mut Option<Result<Peak, String>>,
) -> Result<Measured, crate::Error> {
    req.policy.check_engine(&engine_config)?;
    let (language, text) = super::instruction_language(&bundle, req.instruction.as_deref())?;
    let m = bundle.manifest.clone();
    let rate = crate::plan::control_rate(&m, None)?;
    let sim_config =
        crate::plan::sim_config(&bundle, rate, req.seed, &crate::config::Config::default())?;
    crate::plan::profile_operators_into(&mut engine_config, req.ort_profile.as_deref())?;

    let (arm, mut cameras) =
        sim_pair(sim_config, req.seed).map_err(|e| PipelineError::Config(e.to_string()))?;
    // Local: the graphs here. Remote: the same sweep over the server's round trips.
    let mut local: Option<(Engine, Policy)> = None;
    let mut placement_lines = String::new();
    let mut remote: Option<Box<dyn ChunkPolicy>> = None;
    let mut unverified_note = false;
    match &req.policy {
        PolicySpec::Local => {
            let engine = Engine::load(engine_config)?;
            let k_max = req.candidates.iter().copied().max().unwrap_or(1);
            placement_lines = super::placement::gpu_check(&bundle, &engine, k_max)?;
            let mut policy = Policy::load(bundle.clone(), &engine)?;
            if req.unverified && bundle.graph(crate::bundle::Role::Verifier).is_none() {
                policy = policy.time_unverified_candidates();
                unverified_note = k_max > 1;
            }
            for &k in &req.candidates {
                policy.check_candidates(k).map_err(|e| match e {
                    PolicyError::Request(why) if k > 1 && !req.unverified => PolicyError::Request(format!(
                        "{}: {why}; to time the cost of sampling K candidates anyway (the first is kept), add --unverified",
                        path.display()
                    )),
                    e => e,
                })?;
            }
            if let Some(&k_max) = req.candidates.iter().max() {
                let obs = observe_once(&mut cameras, &arm.state(), &bundle.dims)?;
                crate::profiling::memory::check_candidates_fit(
                    &mut policy,
                    &obs,
                    &language,
                    k_max,
                )?;
            }
            local = Some((engine, policy));
        }
        PolicySpec::Remote(spec) => {
            if req.ort_profile.is_some() {
                return Err(ProfilingError::Request(
                    "--ort-profile profiles local ONNX Runtime sessions; with a remote policy run `mowam-run profile` on the server".into(),
                )
                .into());
            }
            let source = PolicySource::remote(
                bundle.clone(),
                spec.clone(),
                crate::remote::RemoteMonitor::new(),
            );
            remote = Some(source.open(&text)?);
        }
    }
    let mut capture = || -> Result<_, crate::Error> {
        observe_once(&mut cameras, &arm.state(), &bundle.dims).map_err(crate::Error::from)
    };
    let started = Instant::now();
    let mut last_print = Instant::now();
    let mut progress = |done: usize, total: usize| {
        if req.progress && (last_print.elapsed().as_secs_f64() >= 1.0 || done == total) {
            last_print = Instant::now();
            // Progress only: a stderr that cannot be written must not panic the sweep.
            let _ = std::io::Write::write_fmt(
                &mut std::io::stderr(),
                format_args!(
                    "profile: {}: {done}/{total} chunks, {:.1} s\n",
                    m.name,
                    started.elapsed().as_secs_f64()
                ),
            );
        }
    };
    let cfg = sweep::SweepConfig {
        candidates: req.candidates.clone(),
        iters: req.iters,
        warmup: req.warmup,
        seed: req.seed,
    };
    let policy: &mut dyn ChunkPolicy = match (&mut local, &mut remote) {
        (Some((_, p)), _) => p,
        (None, Some(p)) => &mut **p,
        (None, None) => return Err(ProfilingError::Request("no policy to profile".into()).into()),
    };
    let (results, samples) = sweep::sweep(
        policy,
        &language,
        &cfg,
        profiler,
        &mut capture,
        &mut progress,
    )?;

    let mut report = SweepReport {
        name: m.name.clone(),
        bundle: format!("{} ({}), \"{text}\"", m.name, path.display()),
        providers: match (&local, &req.policy) {
            (Some((_, policy)), _) => policy
                .providers()
                .into_iter()
                .map(|(g, p, fb)| (g, p.to_string(), fb))
                .collect(),
            (None, PolicySpec::Remote(spec)) => {
                vec![("all graphs".into(), format!("remote {}", spec.url), None)]
            }
            (None, PolicySpec::Local) => Vec::new(),
        },
        machine: sweep::machine_description(),
        onnxruntime: local.as_ref().map_or_else(
            || "on the server".into(),
            |(e, _)| e.library().version.clone(),
        ),
        runtime: local
            .as_ref()
            .map_or_else(String::new, |(e, _)| e.describe_threads()),
        iters: req.iters,
        warmup: req.warmup,
        interrupted: results.len() < req.candidates.len(),
        unverified: unverified_note,
        results,
        budget: None,
        work: None,
    };
    if let Some((engine, policy)) = &local {
        if req.progress {
            let _ = std::io::Write::write_fmt(
                &mut std::io::stderr(),
                format_args!(
                    "profile: {}: counting FLOPs, measuring the GEMM peak\n",
                    m.name
                ),
            );
        }
        report.work = Some(work_report(&bundle, engine, policy, &report.results, peak));
    }
    if let Some(b) = req.latency_budget {
        // A budget nothing fits is reported, not an error: the measurements are still wanted.
        if let Err(e) = report.choose(b) {
            if !matches!(e, ProfilingError::NothingFits { .. }) {
                return Err(e.into());
            }
        }
    }
    let mut out = placement_lines;
    out.push_str(&report.render());
    if unverified_note {
        let _ = writeln!(
            out,
            "(no verifier: K > 1 is timed as sampling K candidates and keeping the first, with --unverified; `run` refuses K > 1 for this bundle)"
        );
    }
    if remote.is_some() {
        let _ = writeln!(
            out,
            "(a remote policy: a chunk's time is the round trip, network and the server's inference; ONNX Runtime runs on the server, so \"in ORT\" and \"overhead\" do not apply here: run `mowam-run profile` on the server for those)"
        );
    }
    if let (true, Some((_, policy))) = (req.ort_profile.is_some(), &mut local) {
        let files = policy.end_profiling()?;
        let mut per_graph = Vec::new();
        for (graph, file) in &files {
            per_graph.push((graph.clone(), ort_profile::read(file)?));
        }
        let _ = writeln!(
            out,
            "\nONNX Runtime per-operator profile (all K, warm-up included), top 10 per graph:"
        );
        out.push_str(&ort_profile::format_top(&per_graph, 10));
        for (graph, file) in &files {
            let _ = writeln!(out, "ort profile {graph}: {}", file.display());
        }
    }
    Ok(Measured {
        report,
        text: out,
        samples,
    })
}

/// The work section: every graph counted at each measured K, over the measured latencies and
/// the GEMM peak. Neither a graph that cannot be counted nor a failed peak stops the profile:
/// the latencies are still reported, with the reason in place of the figures.
fn work_report(
    bundle: &Bundle,
    engine: &Engine,
    policy: &Policy,
    results: &[KResult],
    peak: &mut Option<Result<Peak, String>>,
) -> WorkReport {
    if peak.is_none() {
        // The denoiser's provider (second of encoder, denoiser, verifier): it runs most often.
        let provider = policy
            .providers()
            .into_iter()
            .nth(1)
            .map_or(engine.config().provider, |(_, p, _)| p);
        // Without --ort-profile's operator profiling, which would slow the product and add a
        // file to the user's profile folder.
        let measured = if engine.config().ort_profile_dir.is_some() {
            let config = EngineConfig {
                ort_profile_dir: None,
                ..engine.config().clone()
            };
            Engine::load(config)
                .map_err(|e| e.to_string())
                .and_then(|e| peak::measure(&e, provider).map_err(|e| e.to_string()))
        } else {
            peak::measure(engine, provider).map_err(|e| e.to_string())
        };
        *peak = Some(measured);
    }
    let (peak, peak_problem) = match peak {
        Some(Ok(p)) => (Some(p.clone()), None),
        Some(Err(e)) => (None, Some(e.clone())),
        None => (None, None),
    };
    let counted = BundleCounter::open(bundle).and_then(|c| {
        results
            .iter()
            .map(|r| c.at(r.k))
            .collect::<Result<Vec<_>, _>>()
    });
    let (results, count_problem) = match counted {
        Ok(works) => (roofline::rates(&works, results, peak.as_ref()), None),
        Err(e) => (Vec::new(), Some(e.to_string())),
    };
    WorkReport {
        method: roofline::METHOD,
        peak,
        peak_problem,
        count_problem,
        results,
    }
}

/// Bundles side by side per K: p50 chunk latency and peak memory, and the latency as a
/// multiple of the first bundle's (measured in the same run, so the ratio is the figure).
fn compare_table(reports: &[SweepReport], labels: &[String]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\ncompared in one run (p50 chunk ms / peak RSS MiB; × = p50 relative to {}):",
        labels[0]
    );
    for (i, label) in labels.iter().enumerate() {
        let _ = writeln!(s, "  [{}] {label}", i + 1);
    }
    let mut header = format!("{:>4}", "K");
    for i in 0..reports.len() {
        let _ = write!(header, "  {:>28}", format!("[{}]", i + 1));
    }
    let _ = writeln!(s, "{header}");
    for (row, first) in reports[0].results.iter().enumerate() {
        let mut line = format!("{:>4}", first.k);
        for r in reports {
            let cell = match r.results.get(row).filter(|x| x.k == first.k) {
                Some(x) => format!(
                    "{:.1} ms / {} ({:.2}×)",
                    x.chunk.p50_ms,
                    x.peak_rss_mib.map_or("-".into(), |m| format!("{m:.0}")),
                    x.chunk.p50_ms / first.chunk.p50_ms
                ),
                None => "-".into(),
            };
            let _ = write!(line, "  {cell:>28}");
        }
        let _ = writeln!(s, "{line}");
    }
    s
}

/// Quick calibration for `run --latency-budget`: measures each K of `candidates` on one
/// simulated observation and returns the largest whose p99 fits, with a report line.
pub fn calibrate(
    policy: &mut Policy,
    language: &crate::bundle::Language,
    obs: &crate::policy::Observation,
    candidates: &[usize],
    budget_ms: f64,
    profiler: &Profiler,
) -> Result<(usize, String), crate::Error> {
    let cfg = sweep::SweepConfig {
        candidates: candidates
            .iter()
            .copied()
            .filter(|&k| policy.check_candidates(k).is_ok())
            .collect(),
        iters: 10,
        warmup: 2,
        seed: 0,
    };
    if cfg.candidates.is_empty() {
        return Err(PolicyError::Request(format!(
            "--latency-budget: none of the candidate counts {candidates:?} can be served by this bundle"
        ))
        .into());
    }
    let mut capture = || Ok(obs.clone());
    let (results, _) = sweep::sweep(
        policy,
        language,
        &cfg,
        profiler,
        &mut capture,
        &mut |_, _| {},
    )?;
    let measured: Vec<(usize, f64)> = results.iter().map(|r| (r.k, r.chunk.p99_ms)).collect();
    let k = crate::profiling::pick_candidates(&measured, budget_ms)?;
    let line = format!(
        "budget     {budget_ms} ms for the p99 chunk latency: K = {k} ({})",
        measured
            .iter()
            .map(|(k, p)| format!("K={k} p99 {p:.1} ms"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok((k, line))
}
