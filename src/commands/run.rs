//! `mowam-run run`: the closed loop on a robot (the built-in simulated arm by default).

use std::{
    fmt::Write,
    path::PathBuf,
    sync::{atomic::AtomicBool, Arc},
    time::Duration,
};

use crate::{
    bundle::{Bundle, Language},
    config::Config,
    engine::{Engine, EngineConfig},
    pipeline::{self, PipelineConfig, PipelineError, Producer, RunReport, Timing, Transition},
    policy::Policy,
    profiling::{self, ProfilingError},
    record::{RecordOptions, Recorder},
    robot::{sim::sim_pair, Arm},
    sim::SimConfig,
    tasks::{Task, WatchedArm},
};

/// Everything `run` needs beyond the engine settings.
#[derive(Debug, Clone)]
pub struct RunRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// `sim` or `serial:/dev/PATH`.
    pub robot: String,
    /// Candidates per chunk.
    pub candidates: usize,
    /// Instruction text (default: the bundle's first).
    pub instruction: Option<String>,
    /// Episodes to run.
    pub episodes: u32,
    /// Seconds of control per episode.
    pub duration_s: f64,
    /// Overrides `[pipeline] transition`.
    pub transition: Option<Transition>,
    /// MCAP file to record to.
    pub record: Option<PathBuf>,
    /// Virtual time, as fast as possible (evaluation) instead of real time.
    pub fast: bool,
    /// Seed for noise and scenes.
    pub seed: u64,
    /// Print progress while running.
    pub progress: bool,
    /// Robot, safety, pipeline and record settings from the config file.
    pub config: Config,
    /// Pick K as the largest of [`BUDGET_CANDIDATES`] whose p99 chunk latency fits (ms).
    pub latency_budget: Option<f64>,
    /// Chrome/Perfetto trace of every stage.
    pub trace: Option<PathBuf>,
    /// Folder for ONNX Runtime's per-operator profiles.
    pub ort_profile: Option<PathBuf>,
}

/// Candidate counts `--latency-budget` chooses among (up to the bundle's limits).
pub const BUDGET_CANDIDATES: [usize; 6] = [1, 2, 4, 8, 16, 32];

fn config_err(e: impl Into<String>) -> crate::Error {
    PipelineError::Config(e.into()).into()
}

/// Runs the closed loop; returns the summary. `stop` ends the run early (Ctrl-C).
pub fn run(
    req: &RunRequest,
    mut engine_config: EngineConfig,
    stop: Arc<AtomicBool>,
) -> Result<String, crate::Error> {
    let bundle = Bundle::open(&req.model)?;
    let m = bundle.manifest.clone();
    let (language, text): (Language, String) =
        super::instruction_language(&bundle, req.instruction.as_deref())?;
    let started_at = std::time::SystemTime::now();
    if let Some(dir) = &req.ort_profile {
        std::fs::create_dir_all(dir).map_err(|source| ProfilingError::Write {
            path: dir.clone(),
            source,
        })?;
        engine_config.ort_profile_dir = Some(dir.clone());
    }
    if req.robot != "sim" {
        return match req.robot.strip_prefix("serial:") {
            #[cfg(unix)]
            Some(spec) => {
                super::run_serial::run(req, &bundle, language, &text, spec, engine_config, stop)
            }
            #[cfg(not(unix))]
            Some(_) => Err(config_err("--robot serial:PATH needs a Unix host")),
            None => Err(config_err(format!(
                "--robot {}: expected `sim` or `serial:/dev/PATH`",
                req.robot
            ))),
        };
    }
    req.config.safety.validate().map_err(config_err)?;
    let mut pcfg: PipelineConfig = req.config.pipeline.clone();
    if let Some(t) = req.transition {
        pcfg.transition = t;
    }
    let rate = req.config.robot.rate_hz.unwrap_or(m.control.rate_hz);
    if !(rate.is_finite() && rate > 0.0) {
        return Err(config_err(format!(
            "robot.rate_hz is {rate}, must be positive"
        )));
    }
    let timing = Timing {
        period: Duration::from_secs_f64(1.0 / rate),
        execute: m.control.execute,
        horizon: m.action.horizon,
    };
    let steps = control_steps(req, rate)?;
    let sim_config = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz: rate,
        seed: req.config.robot.sim_seed.unwrap_or(req.seed),
        cameras: req.config.cameras,
        state_frame_base: req.config.robot.state_frame_base.unwrap_or_default(),
        ..SimConfig::default()
    };
    // Check the simulator settings before ONNX Runtime is loaded.
    sim_config
        .validate()
        .map_err(|e| config_err(format!("robot config: {e}")))?;

    let engine = Engine::load(engine_config)?;
    let (req, placement, budget_line) = start_up(req, &bundle, &engine, &language, &sim_config)?;
    let req = &req;
    let recording = Recording::open(req)?;
    let sender = recording.as_ref().map(|r| r.recorder.sender());

    let mut out = String::new();
    let _ = writeln!(
        out,
        "run        {} on the simulated arm, {} candidates, \"{text}\", {} transition, {rate} Hz, {} episode(s) x {:.1} s, {}",
        m.name,
        req.candidates,
        pcfg.transition,
        req.episodes,
        req.duration_s,
        if req.fast { "as fast as possible (virtual time)" } else { "real time" }
    );
    out.push_str(&placement);
    if let Some(line) = budget_line {
        let _ = writeln!(out, "{line}");
    }
    let task = Task::parse(&text).ok();
    let mut successes = 0u32;
    let mut fast_producer: Option<Producer> = None;
    let mut reports: Vec<RunReport> = Vec::new();
    for episode in 0..req.episodes {
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        let ep_seed = req.seed.wrapping_add(episode as u64);
        let (io, mut cameras) =
            sim_pair(sim_config.clone(), ep_seed).map_err(|e| config_err(e.to_string()))?;
        // An instruction that is one of the sim's tasks gets its success test run.
        let (mut arm, done): (Box<dyn Arm>, _) = match task {
            Some(t) => {
                let (arm, done) = WatchedArm::new(io, t)?;
                (Box::new(arm), Some(done))
            }
            None => (Box::new(io), None),
        };
        let report = if req.fast {
            let producer = match fast_producer.as_mut() {
                Some(p) => p,
                None => {
                    let policy = Policy::load(bundle.clone(), &engine)?;
                    fast_producer.insert(Producer::new(
                        policy,
                        language.clone(),
                        req.candidates,
                        pcfg.transition,
                        req.seed,
                    )?)
                }
            };
            let delay = match pcfg.simulated_delay_steps {
                Some(d) => d,
                None => measured_delay(producer, &mut cameras, &*arm, timing)?,
            };
            pipeline::run_fast(
                producer,
                &mut *arm,
                &mut cameras,
                &pcfg,
                &req.config.safety,
                timing,
                delay,
                steps,
                sender.as_ref(),
                |_, _, _, _| {},
            )?
        } else {
            let b = bundle.clone();
            let e = engine.clone();
            let lang = language.clone();
            let (k, tr, seed) = (req.candidates, pcfg.transition, req.seed);
            let make: pipeline::MakeProducer =
                Box::new(move || Producer::new(Policy::load(b, &e)?, lang, k, tr, seed));
            let clock: Arc<dyn pipeline::Clock> = Arc::new(pipeline::RealClock::new());
            let started = std::time::Instant::now();
            let mut p = pipeline::Pipeline::start(
                make,
                arm,
                Box::new(cameras),
                clock,
                timing,
                pcfg.clone(),
                req.config.safety,
                bundle.dims,
                sender.clone(),
                m.observation.views.clone(),
                m.motion.views.clone(),
            )?;
            if episode == 0 {
                for w in &p.rt.warnings {
                    tracing::warn!("real-time: {w}");
                }
            }
            let printer = req
                .progress
                .then(|| spawn_progress(p.progress.clone(), steps, stop.clone()));
            let ran = p.control.run(steps, &stop);
            let result = p.finish(ran, started.elapsed());
            if let Some((done, h)) = printer {
                done.store(true, std::sync::atomic::Ordering::Relaxed);
                let _ = h.join();
            }
            result?
        };
        let _ = writeln!(
            out,
            "\nepisode {episode} (seed {ep_seed})\n{}",
            indent(&report.render(rate))
        );
        if let (Some(t), Some(done)) = (task, &done) {
            let line = match done.done_tick() {
                Some(tick) => {
                    successes += 1;
                    format!("SUCCESS at step {tick} ({:.1} s)", tick as f64 / rate)
                }
                None => format!(
                    "not done in {:.1} s (best: {:.3} m)",
                    report.steps as f64 / rate,
                    done.best_progress()
                ),
            };
            let _ = writeln!(out, "  task             {t}: {line}");
        }
        reports.push(report);
    }
    if let Some(t) = task {
        let _ = writeln!(
            out,
            "\nsuccess    {successes}/{} episodes of \"{t}\"",
            reports.len()
        );
    }
    if let Some(r) = recording {
        out.push_str(&r.finish()?);
    }
    drop(fast_producer);
    out.push_str(&profile_section(req, started_at)?);
    if stop.load(std::sync::atomic::Ordering::Relaxed) {
        let _ = writeln!(out, "stopped    by interrupt; the arm was left holding");
    }
    Ok(out)
}

/// Control steps per episode; `--duration forever` (infinite) runs until stopped.
pub(crate) fn control_steps(req: &RunRequest, rate: f64) -> Result<u64, crate::Error> {
    if req.duration_s.is_nan() || req.duration_s <= 0.0 || req.episodes == 0 {
        return Err(config_err(
            "--duration must be positive (or `forever`) and --episodes at least 1",
        ));
    }
    if req.duration_s.is_infinite() {
        if req.fast {
            return Err(config_err(
                "--duration forever needs real time: in virtual time (--fast) the run would never end; give seconds",
            ));
        }
        if req.episodes > 1 {
            return Err(config_err(
                "--duration forever runs one episode until stopped; drop --episodes",
            ));
        }
        return Ok(u64::MAX);
    }
    Ok((req.duration_s * rate).round() as u64)
}

/// Start-up checks shared by every robot: the placement check (the provider really runs the
/// graphs) and `--latency-budget`'s choice of K. Returns the request with K set and the lines
/// for the report.
pub(crate) fn start_up(
    req: &RunRequest,
    bundle: &Bundle,
    engine: &Engine,
    language: &Language,
    sim_config: &SimConfig,
) -> Result<(RunRequest, String, Option<String>), crate::Error> {
    let placement = super::placement::startup_check(bundle, engine, req.candidates)?;
    let mut req = req.clone();
    let budget_line = apply_budget(&mut req, bundle, engine, language, sim_config)?;
    Ok((req, placement, budget_line))
}

/// The MCAP file a run writes (`--record` or `[record] path`).
pub(crate) struct Recording {
    path: PathBuf,
    /// The writer; hand out senders with [`Recorder::sender`].
    pub(crate) recorder: Recorder,
}

impl Recording {
    /// Creates the file if the request asks for one.
    pub(crate) fn open(req: &RunRequest) -> Result<Option<Self>, crate::Error> {
        let Some(path) = req
            .record
            .clone()
            .or_else(|| req.config.record.path.clone())
        else {
            return Ok(None);
        };
        let recorder = Recorder::create(
            &path,
            RecordOptions {
                image_every: req.config.record.image_every.unwrap_or(10),
                ..RecordOptions::default()
            },
        )
        .map_err(|e| config_err(e.to_string()))?;
        Ok(Some(Self { path, recorder }))
    }

    /// Flushes and closes the file; returns the report line.
    pub(crate) fn finish(self) -> Result<String, crate::Error> {
        let stats = self
            .recorder
            .finish()
            .map_err(|e| config_err(e.to_string()))?;
        Ok(format!(
            "recorded   {} ({} messages, {} dropped)\n",
            self.path.display(),
            stats.messages_per_topic.values().sum::<u64>(),
            stats.dropped
        ))
    }
}

/// With `--latency-budget`, measures K on a simulated observation and sets `req.candidates`
/// to the largest that fits; returns the line for the report.
fn apply_budget(
    req: &mut RunRequest,
    bundle: &Bundle,
    engine: &Engine,
    language: &Language,
    sim_config: &SimConfig,
) -> Result<Option<String>, crate::Error> {
    let Some(budget) = req.latency_budget else {
        return Ok(None);
    };
    let profiler = profiling::global().ok_or_else(|| {
        config_err("--latency-budget needs the stage profiler installed (mowam-run does)")
    })?;
    let mut policy = Policy::load(bundle.clone(), engine)?;
    let (arm, mut cameras) =
        sim_pair(sim_config.clone(), req.seed).map_err(|e| config_err(e.to_string()))?;
    let obs = first_observation(&mut cameras, &arm, bundle.dims)?;
    let (k, line) = super::profile::calibrate(
        &mut policy,
        language,
        &obs,
        &BUDGET_CANDIDATES,
        budget,
        profiler,
    )?;
    req.candidates = k;
    // The calibration's stage samples are not the run's.
    profiler.take();
    Ok(Some(line))
}

/// The stage table of the whole run, the trace file and ONNX Runtime's operator profile.
/// Sessions must have ended (their profiles are written when they are dropped).
pub(crate) fn profile_section(
    req: &RunRequest,
    started_at: std::time::SystemTime,
) -> Result<String, crate::Error> {
    let mut out = String::new();
    if let Some(p) = profiling::global() {
        let samples = p.samples();
        if !samples.is_empty() {
            let _ = writeln!(
                out,
                "
stages (all episodes{})
{}",
                if p.dropped() > 0 {
                    format!(", {} samples dropped", p.dropped())
                } else {
                    String::new()
                },
                profiling::format_table(&profiling::summarize(&samples))
            );
        }
        if let Some(path) = &req.trace {
            profiling::write_chrome_trace(path, &samples, &p.thread_names(), p.dropped())?;
            let _ = writeln!(out, "trace      {}", path.display());
        }
    } else if req.trace.is_some() {
        return Err(config_err(
            "--trace needs the stage profiler installed (mowam-run does)",
        ));
    }
    if let Some(dir) = &req.ort_profile {
        let per_graph = profiling::ort_profile::collect_dir(dir, started_at)?;
        let _ = writeln!(
            out,
            "
ONNX Runtime per-operator profile (files in {}), top 10 per graph:
{}",
            dir.display(),
            profiling::ort_profile::format_top(&per_graph, 10)
        );
    }
    Ok(out)
}

fn first_observation(
    cameras: &mut crate::robot::sim::SimCameras,
    arm: &dyn Arm,
    dims: crate::bundle::Dims,
) -> Result<crate::policy::Observation, crate::Error> {
    let mut images = ndarray::Array4::<u8>::zeros((dims.views, dims.height, dims.width, 3));
    Ok(pipeline::observe(cameras, &arm.state(), &mut images).map_err(PipelineError::from)?)
}

/// Measures the inference delay in control steps from two warm-up chunks.
fn measured_delay(
    producer: &mut Producer,
    cameras: &mut crate::robot::sim::SimCameras,
    arm: &dyn Arm,
    timing: Timing,
) -> Result<u32, crate::Error> {
    let obs = first_observation(cameras, arm, producer.policy().bundle().dims)?;
    Ok(producer.warm_up(&obs, timing.period)?)
}

fn indent(s: &str) -> String {
    s.lines()
        .map(|l| format!("  {l}"))
        .collect::<Vec<_>>()
        .join("\n")
}

fn spawn_progress(
    progress: pipeline::Progress,
    steps: u64,
    stop: Arc<AtomicBool>,
) -> (Arc<AtomicBool>, std::thread::JoinHandle<()>) {
    use std::io::IsTerminal;
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let tty = std::io::stderr().is_terminal();
    let h = std::thread::spawn(move || {
        let every = if tty {
            Duration::from_millis(250)
        } else {
            Duration::from_secs(2)
        };
        while !d.load(std::sync::atomic::Ordering::Relaxed)
            && !stop.load(std::sync::atomic::Ordering::Relaxed)
        {
            std::thread::sleep(every);
            let (step, chunks, holds) = progress.read();
            let total = if steps == u64::MAX {
                "until stopped".to_string()
            } else {
                steps.to_string()
            };
            let line = format!("step {step:>6}/{total}  chunks {chunks:>4}  holds {holds:>4}");
            if tty {
                eprint!("\r{line}");
            } else {
                eprintln!("{line}");
            }
        }
        if tty {
            eprintln!();
        }
    });
    (done, h)
}
