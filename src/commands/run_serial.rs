//! `mowam-run run --robot serial:PATH`: the closed loop on a controller over a serial line,
//! in real time, with [`TwinCameras`](crate::robot::serial::TwinCameras) standing in for
//! cameras. Called by [`super::run::run`] for serial robots.
#![warn(missing_docs)]

use std::{
    fmt::Write,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::Duration,
};

use super::run::RunRequest;
use crate::{
    bundle::{Bundle, Language},
    engine::{Engine, EngineConfig},
    pipeline::{self, Clock, PipelineConfig, PipelineError, Producer, RealClock, Timing},
    policy::Policy,
    robot::{
        serial::{serial_pair, LinkMonitor, LinkRecorder, SerialConfig},
        RobotError,
    },
    sim::SimConfig,
};

fn config_err(e: impl Into<String>) -> crate::Error {
    PipelineError::Config(e.into()).into()
}

/// Runs `req` on the controller at `spec` (`PATH[?baud=N&...]`, see
/// [`SerialConfig::from_spec`]) with the resolved instruction; returns the summary.
pub fn run(
    req: &RunRequest,
    bundle: &Bundle,
    language: Language,
    text: &str,
    spec: &str,
    engine_config: EngineConfig,
    stop: Arc<AtomicBool>,
) -> Result<String, crate::Error> {
    let link_config = SerialConfig::from_spec(spec).map_err(|e| config_err(e.to_string()))?;
    if req.fast {
        return Err(config_err(
            "--fast runs in virtual time, which a real controller cannot follow; drop --fast or use --robot sim",
        ));
    }
    let m = bundle.manifest.clone();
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
    let steps = super::run::control_steps(req, rate)?;
    let twin = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz: rate,
        seed: req.config.robot.sim_seed.unwrap_or(req.seed),
        cameras: req.config.cameras,
        // The state frame matters here too: the state is computed with the sim's kinematics.
        state_frame_base: req.config.robot.state_frame_base.unwrap_or_default(),
        ..SimConfig::default()
    };
    // Check the twin's settings before ONNX Runtime is loaded.
    twin.validate()
        .map_err(|e| config_err(format!("robot config: {e}")))?;
    let engine = Engine::load(engine_config)?;
    let started_at = std::time::SystemTime::now();
    let (req, placement, budget_line) =
        super::run::start_up(req, bundle, &engine, &language, &twin)?;
    let req = &req;
    let recording = super::run::Recording::open(req)?;
    let sender = recording.as_ref().map(|r| r.recorder.sender());

    let mut out = String::new();
    out.push_str(&placement);
    let _ = writeln!(
        out,
        "run        {} on the controller at {} ({} baud), {} candidates, \"{text}\", {} transition, {rate} Hz, {} episode(s) x {:.1} s, real time",
        m.name,
        link_config.path.display(),
        link_config.baud,
        req.candidates,
        pcfg.transition,
        req.episodes,
        req.duration_s,
    );
    let _ = writeln!(
        out,
        "cameras    stand-in: the simulator rendered at the measured joints"
    );
    if let Some(line) = budget_line {
        let _ = writeln!(out, "{line}");
    }
    for episode in 0..req.episodes {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let ep_seed = req.seed.wrapping_add(u64::from(episode));
        // One clock for the pipeline and the link, so link events line up with the rest.
        let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
        let link_recorder = sender.clone().map(|sender| LinkRecorder {
            sender,
            clock: clock.clone(),
        });
        // Not reaching the controller at all is a request that cannot be met (exit 2); a
        // link lost mid-run is a robot fault (exit 6).
        let (arm, cameras) = serial_pair(link_config.clone(), twin.clone(), ep_seed, link_recorder)
            .map_err(|e| config_err(e.to_string()))?;
        let monitor = arm.monitor();
        for w in monitor.warnings() {
            let _ = writeln!(out, "warning    {w}");
        }
        let (b, e, lang) = (bundle.clone(), engine.clone(), language.clone());
        let (k, tr, seed) = (req.candidates, pcfg.transition, req.seed);
        let make: pipeline::MakeProducer =
            Box::new(move || Producer::new(Policy::load(b, &e)?, lang, k, tr, seed));
        let started = std::time::Instant::now();
        let mut p = pipeline::Pipeline::start(
            make,
            Box::new(arm),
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
            .then(|| spawn_progress(p.progress.clone(), monitor.clone(), steps, stop.clone()));
        let ran = p.control.run(steps, &stop);
        let result = p.finish(ran, started.elapsed());
        if let Some((done, h)) = printer {
            done.store(true, Ordering::Relaxed);
            let _ = h.join();
        }
        let report = result.map_err(|e| match e {
            // The counters belong with the message: they say what the line did before it went.
            PipelineError::Robot(r) => PipelineError::Robot(RobotError(format!(
                "{}\nlink: {}",
                r.0,
                monitor.stats().to_string().replace('\n', "; ")
            ))),
            other => other,
        })?;
        let _ = writeln!(
            out,
            "\nepisode {episode} (seed {ep_seed})\n{}\n{}",
            indent(&report.render(rate)),
            indent(&link_summary(&monitor))
        );
    }
    if let Some(r) = recording {
        out.push_str(&r.finish()?);
    }
    out.push_str(&super::run::profile_section(req, started_at)?);
    if stop.load(Ordering::Relaxed) {
        let _ = writeln!(out, "stopped    by interrupt; the controller was disabled");
    }
    Ok(out)
}

/// The link's lines of an episode summary.
fn link_summary(monitor: &LinkMonitor) -> String {
    let s = monitor.stats();
    let rt = monitor.round_trip();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let mut text = String::new();
    let mut lines = s.to_string();
    lines = lines.replace('\n', "\n                 ");
    let _ = writeln!(text, "link             {lines}");
    let _ = write!(
        text,
        "setpoint→state   p50 {:.1} ms  p99 {:.1} ms  max {:.1} ms  ({} round trips)",
        ms(rt.p50),
        ms(rt.p99),
        ms(rt.max),
        rt.count
    );
    if let Some(o) = monitor.last_outage() {
        let _ = write!(text, "; last outage {:.0} ms", ms(o));
    }
    text
}

fn indent(s: &str) -> String {
    s.lines()
        .map(|l| format!("  {l}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Prints progress with the link's state every 2 s (every 250 ms on a terminal).
fn spawn_progress(
    progress: pipeline::Progress,
    monitor: LinkMonitor,
    steps: u64,
    stop: Arc<AtomicBool>,
) -> (Arc<AtomicBool>, std::thread::JoinHandle<()>) {
    use std::io::IsTerminal;
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let tty = std::io::stderr().is_terminal();
    let h = std::thread::spawn(move || {
        let every = Duration::from_millis(if tty { 250 } else { 2000 });
        while !d.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(every);
            let (step, chunks, holds) = progress.read();
            let s = monitor.stats();
            let line = format!(
                "step {step:>6}/{steps}  chunks {chunks:>4}  holds {holds:>4}  link {:?}  rejected {}  lost {}",
                monitor.status(),
                s.rejected.total(),
                s.losses
            );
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
