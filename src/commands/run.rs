//! `mowam-run run`: the closed loop on the planned robot, one episode loop for every robot
//! and both modes. What a run is made of is decided by [`crate::plan`].

use std::{
    fmt::Write,
    io::Write as _,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::Duration,
};

pub use crate::plan::{RunRequest, BUDGET_CANDIDATES};
use crate::{
    engine::EngineConfig,
    pipeline::{self, MakeProducer, Pipeline, PipelineError, Producer, RunReport},
    plan::{self, Connected, Mode, PolicySource, RunPlan},
    policy::PolicyError,
    robot::RobotError,
    rt::{Clock, RealClock},
};

/// Runs the closed loop; returns the summary. `stop` ends the run early (Ctrl-C), in real
/// and in virtual time.
pub fn run(
    req: &RunRequest,
    engine_config: EngineConfig,
    stop: Arc<AtomicBool>,
) -> Result<String, crate::Error> {
    Ok(run_with_reports(req, engine_config, stop)?.summary)
}

/// What a run produced: the summary and each episode's report.
#[derive(Debug)]
pub struct RunOutcome {
    /// The text `mowam-run run` prints.
    pub summary: String,
    /// One report per episode that ran, in order.
    pub reports: Vec<RunReport>,
}

/// [`run`], keeping each episode's report (for benchmarks and tools that read numbers).
pub fn run_with_reports(
    req: &RunRequest,
    engine_config: EngineConfig,
    stop: Arc<AtomicBool>,
) -> Result<RunOutcome, crate::Error> {
    let mut plan = RunPlan::new(req)?;
    let started = match plan::start_up(&mut plan, engine_config) {
        // Ctrl-C while waiting for a policy server: a stop before anything moved.
        Err(crate::Error::Policy(PolicyError::Interrupted)) => {
            return Ok(RunOutcome {
                summary: "stopped    by interrupt while connecting to the policy server; nothing was enabled\n".into(),
                reports: Vec::new(),
            })
        }
        r => r?,
    };
    let plan = &plan;
    let sender = started.recording.as_ref().map(|r| r.recorder.sender());
    let mut out = String::new();
    out.push_str(&started.lines);
    if let Some(addr) = started.recording.as_ref().and_then(|r| r.live_addr()) {
        let line = format!(
            "live       ws://{addr} (Foxglove: Open connection → Foxglove WebSocket; layout docs/foxglove-layout.json)"
        );
        // Now, not with the summary: the viewer is for while the run goes on.
        if plan.progress {
            eprintln!("{line}");
        }
        let _ = writeln!(out, "{line}");
    }
    let _ = writeln!(
        out,
        "run        {}{} on {}, {} candidates, \"{}\", {} transition, {} Hz, {} episode(s) x {}, {}",
        plan.bundle.manifest.name,
        plan.policy.describe(),
        plan.robot.describe(),
        plan.candidates,
        plan.instruction,
        plan.spec.config.transition,
        plan.rate_hz,
        plan.episodes,
        match plan.steps {
            plan::Steps::Forever => "until stopped".to_string(),
            plan::Steps::Count(n) => format!("{:.1} s", n as f64 / plan.rate_hz),
        },
        match plan.mode {
            Mode::RealTime => "real time".to_string(),
            Mode::Virtual { delay_steps } => format!(
                "as fast as possible (virtual time, inference delay fixed at {delay_steps} steps)"
            ),
        }
    );
    // Real cameras have their own `camera` lines from start-up; the robot's own get a note.
    if plan.cameras == plan::CameraPlan::Robot {
        if let Some(note) = plan.robot.camera_note() {
            let _ = writeln!(out, "cameras    {note}");
        }
    }
    // Virtual time keeps one producer (and its sessions) for every episode.
    let mut virtual_producer: Option<Producer> = None;
    let mut successes = 0u32;
    let mut episodes = 0u32;
    let mut task_name = None;
    let mut reports = Vec::new();
    // Whether a robot was ever connected (and so may have moved), for the stop message.
    let mut connected_any = false;
    let ran = (|| -> Result<(), crate::Error> {
        for episode in 0..plan.episodes {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            if let Some(s) = &sender {
                // Before anything of the episode: its clock starts at 0 again.
                let _ = s.begin_episode(episode, plan.seed.wrapping_add(u64::from(episode)));
            }
            // One clock for the pipeline and the link, so link events line up with the rest.
            let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
            let Some(connected) =
                plan.connect(episode, &clock, sender.as_ref(), started.cameras.as_ref())?
            else {
                break; // interrupted while connecting
            };
            connected_any = true;
            #[cfg(unix)]
            let link = connected.link.clone();
            #[cfg(unix)]
            if let Some(l) = &link {
                for w in l.warnings() {
                    let _ = writeln!(out, "warning    {w}");
                }
            }
            let task = connected.task.as_ref().map(|(t, w)| (*t, w.clone()));
            let report = match plan.mode {
                Mode::RealTime => {
                    real_time_episode(plan, &started.source, connected, clock, &sender, &stop)
                }
                Mode::Virtual { delay_steps } => {
                    let producer = match virtual_producer.as_mut() {
                        Some(p) => p,
                        None => virtual_producer.insert(producer(plan, &started.source)?),
                    };
                    virtual_episode(plan, producer, connected, delay_steps, &sender, &stop)
                }
            };
            #[cfg(unix)]
            let report = report.map_err(|e| with_link_counters(e, link.as_ref()));
            let seed = plan.seed.wrapping_add(u64::from(episode));
            let report = match report {
                // A stop abandons the chunk in progress (large K): the episode ends there.
                Err(PipelineError::Policy(PolicyError::Interrupted)) => {
                    let _ = writeln!(
                        out,
                        "\nepisode {episode} (seed {seed})\n  stopped by interrupt in the middle of a chunk (discarded); the arm was left holding"
                    );
                    break;
                }
                r => r?,
            };
            let _ = writeln!(
                out,
                "\nepisode {episode} (seed {seed})\n{}",
                indent(&report.render(plan.rate_hz))
            );
            #[cfg(unix)]
            if let Some(l) = &link {
                let _ = writeln!(out, "{}", indent(&link_summary(l)));
            }
            if let Some(m) = started.source.monitor() {
                let _ = writeln!(out, "  remote           {}", m.take().render());
            }
            if let Some((t, watch)) = task {
                let line = match watch.done_tick() {
                    Some(tick) => {
                        successes += 1;
                        format!(
                            "SUCCESS at step {tick} ({:.1} s)",
                            tick as f64 / plan.rate_hz
                        )
                    }
                    None => format!(
                        "not done in {:.1} s (best: {:.3} m)",
                        report.steps as f64 / plan.rate_hz,
                        watch.best_progress()
                    ),
                };
                let _ = writeln!(out, "  task             {t}: {line}");
                task_name = Some(t);
            }
            episodes += 1;
            reports.push(report);
        }
        Ok(())
    })();
    if let Some(s) = &sender {
        let _ = s.try_record(crate::record::Record::Summary {
            time_ns: 0,
            summary: serde_json::json!({
                "model": plan.bundle.manifest.name,
                "instruction": plan.instruction,
                "candidates": plan.candidates,
                "episodes": episodes,
                "successes": task_name.map(|_| successes),
                "chunks_per_episode": reports.iter().map(|r| r.chunks_produced).collect::<Vec<_>>(),
                "error": ran.as_ref().err().map(ToString::to_string),
            }),
        });
    }
    // The recording is closed whatever happened: nothing recorded is lost on a fault.
    let recorded = started.recording.map(|r| r.finish()).transpose();
    ran?;
    if let Some(t) = task_name {
        let _ = writeln!(
            out,
            "\nsuccess    {successes}/{episodes} episodes of \"{t}\""
        );
    }
    if let Some(line) = recorded? {
        out.push_str(&line);
    }
    // ONNX Runtime writes its profiles when the sessions are dropped.
    drop(virtual_producer);
    out.push_str(&plan::profile_section(
        plan.trace.as_deref(),
        plan.ort_profile.as_deref(),
        started.started_at,
    )?);
    if stop.load(Ordering::Relaxed) {
        let _ = writeln!(
            out,
            "stopped    by interrupt; {}",
            if connected_any {
                "the arm was left holding"
            } else {
                "nothing was enabled (it came before the robot was connected)"
            }
        );
    }
    Ok(RunOutcome {
        summary: out,
        reports,
    })
}

fn producer(plan: &RunPlan, source: &PolicySource) -> Result<Producer, crate::Error> {
    Ok(Producer::new(
        source.open(&plan.instruction)?,
        plan.language.clone(),
        plan.candidates,
        plan.spec.config.transition,
        plan.seed,
    )?)
}

fn real_time_episode(
    plan: &RunPlan,
    source: &PolicySource,
    robot: Connected,
    clock: Arc<dyn Clock>,
    sender: &Option<crate::record::RecordSender>,
    stop: &Arc<AtomicBool>,
) -> Result<RunReport, PipelineError> {
    let (source, language, instruction) = (
        source.clone(),
        plan.language.clone(),
        plan.instruction.clone(),
    );
    let (k, transition, seed) = (plan.candidates, plan.spec.config.transition, plan.seed);
    // Built on the inference thread, which has its role already.
    let make: MakeProducer =
        Box::new(move || Producer::new(source.open(&instruction)?, language, k, transition, seed));
    let started = std::time::Instant::now();
    let mut p = Pipeline::start(
        plan.spec.clone(),
        make,
        robot.arm,
        robot.cameras,
        clock,
        sender.clone(),
    )?;
    #[cfg(unix)]
    let link = robot.link;
    #[cfg(not(unix))]
    let link: Option<()> = None;
    let printer = plan.progress.then(|| {
        let steps = plan.steps;
        let progress = p.progress.clone();
        let status = move || {
            let (done, chunks, holds) = progress.read();
            #[allow(unused_mut)]
            let mut line = format!("step {done:>6}/{steps}  chunks {chunks:>4}  holds {holds:>4}");
            #[cfg(unix)]
            if let Some(l) = &link {
                let s = l.stats();
                let _ = write!(
                    line,
                    "  link {:?}  rejected {}  lost {}",
                    l.status(),
                    s.rejected.total(),
                    s.losses
                );
            }
            #[cfg(not(unix))]
            let _ = &link;
            line
        };
        ProgressPrinter::spawn(status, plan.spec.cores.clone(), stop.clone())
    });
    let ran = p.run(plan.steps.count(), stop);
    if let Some(printer) = printer {
        printer.finish();
    }
    let ran = ran?;
    for w in &p.rt.warnings {
        tracing::warn!("real-time: {w}");
    }
    p.finish(ran, started.elapsed())
}

fn virtual_episode(
    plan: &RunPlan,
    producer: &mut Producer,
    mut robot: Connected,
    delay_steps: u32,
    sender: &Option<crate::record::RecordSender>,
    stop: &AtomicBool,
) -> Result<RunReport, PipelineError> {
    pipeline::run_fast(
        producer,
        &mut *robot.arm,
        &mut *robot.cameras,
        &plan.spec,
        delay_steps,
        plan.steps.count(),
        sender.as_ref(),
        |_, _, _, _| {},
        || stop.load(Ordering::Relaxed),
    )
}

/// A robot fault on a serial link says what the line did before it went.
#[cfg(unix)]
fn with_link_counters(
    e: PipelineError,
    link: Option<&crate::robot::serial::LinkMonitor>,
) -> PipelineError {
    match (e, link) {
        (PipelineError::Robot(r), Some(l)) => PipelineError::Robot(RobotError(format!(
            "{}\nlink: {}",
            r.0,
            l.stats().to_string().replace('\n', "; ")
        ))),
        (e, _) => e,
    }
}

/// The link's lines of an episode summary.
#[cfg(unix)]
fn link_summary(monitor: &crate::robot::serial::LinkMonitor) -> String {
    let s = monitor.stats();
    let rt = monitor.round_trip();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let mut text = String::new();
    let lines = s.to_string().replace('\n', "\n                 ");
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

/// The live progress line on stderr: every 250 ms on a terminal (rewritten in place), every
/// 2 s otherwise.
struct ProgressPrinter {
    done: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    tty: bool,
}

impl ProgressPrinter {
    fn spawn(
        line: impl Fn() -> String + Send + 'static,
        cores: crate::rt::CorePlan,
        stop: Arc<AtomicBool>,
    ) -> Self {
        use std::io::IsTerminal;
        let done = Arc::new(AtomicBool::new(false));
        let tty = std::io::stderr().is_terminal();
        let d = done.clone();
        let every = Duration::from_millis(if tty { 250 } else { 2000 });
        let thread = crate::rt::threads::spawn(
            "mowam-progress",
            crate::rt::ThreadRole::Worker,
            &cores,
            move || {
                let mut last = std::time::Instant::now();
                while !d.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
                    // Short naps, so the printer ends as soon as the episode does.
                    std::thread::park_timeout(Duration::from_millis(50));
                    if last.elapsed() < every {
                        continue;
                    }
                    last = std::time::Instant::now();
                    let text = line();
                    // A closed or full stderr must not stop the run.
                    let mut err = std::io::stderr().lock();
                    let _ = if tty {
                        write!(err, "\r{text}")
                    } else {
                        writeln!(err, "{text}")
                    };
                }
            },
        )
        .ok();
        Self { done, thread, tty }
    }

    fn finish(mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
        if self.tty {
            let _ = writeln!(std::io::stderr());
        }
    }
}
