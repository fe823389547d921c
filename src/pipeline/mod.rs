//! The closed loop: inference of the next chunk overlaps execution of the current one.
//!
//! ```text
//!  observation thread ──(latest-value slot)──► inference worker (owns the ONNX Runtime sessions)
//!         ▲                                          │ chunk, tagged with its observation's step
//!         │ state/snapshots                          ▼
//!  robot I/O thread ◄──(command queue)── control executor: ticks at control.rate_hz on absolute
//!                                          deadlines, plays action (now − obs_step), safety layer
//! ```
//!
//! Every hand-off is a lock-free `crossbeam` queue; the control thread never allocates, locks,
//! blocks or logs in steady state (`tests/control_alloc.rs` counts its allocations). The same
//! executor, scheduler and safety layer also run in a single-threaded, virtual-time mode
//! ([`run_fast`]) for evaluation as fast as possible, with a fixed simulated inference delay.

mod control;
pub mod executor;
mod producer;
mod realtime;
mod recording;
pub mod safety;
pub mod schedule;

use std::time::Duration;

use serde::Deserialize;

pub use executor::{ChunkBuf, Executor, ExecutorCounters, HoldReason, Play, Transition};
pub use producer::{Produced, Producer, Selection};
pub use realtime::{ControlLoop, MakeProducer, Pipeline, Progress};
pub use safety::{SafetyConfig, SafetyCounts, SafetyEvent, TrackingFault};

use crate::{
    camera::{Cameras, FrameStamp},
    policy::{Observation, PolicyError},
    robot::{Arm, ArmState, Command, RobotError},
    rt::{stats, threads::ThreadInfo, CorePlan},
};

/// Everything a loop needs to run one episode, in either mode: decided once per run by the
/// run plan ([`crate::plan`]).
#[derive(Debug, Clone)]
pub struct PipelineSpec {
    /// Control period and chunk geometry.
    pub timing: Timing,
    /// Transitions, scheduling and freshness.
    pub config: PipelineConfig,
    /// The robot's limits.
    pub safety: SafetyConfig,
    /// The bundle's dims (image buffers, action length).
    pub dims: crate::bundle::Dims,
    /// Observation view names, for the recording.
    pub views: Vec<String>,
    /// Motion view names, for the recording.
    pub motion_views: Vec<String>,
    /// Which cores the control thread and everything else run on.
    pub cores: CorePlan,
    /// How the robot I/O thread is scheduled: [`ThreadRole::Io`] for a real controller
    /// (its setpoints share the link with the heartbeats), [`ThreadRole::Worker`] for the
    /// simulator.
    pub robot_role: crate::rt::ThreadRole,
}

/// How the loop runs. The `[pipeline]` table of the robot config.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Chunk hand-over.
    pub transition: Transition,
    /// Steps of cross-fade for `blend`.
    pub blend_steps: usize,
    /// Extra steps of head start on top of the p95 delay when requesting the next chunk.
    pub request_margin: u32,
    /// An observation older than this is not used for inference.
    #[serde(with = "millis")]
    pub max_observation_age: Duration,
    /// Inference delay (control steps) assumed in virtual-time mode (`--fast`); fixed, so a
    /// virtual-time run gives the same result on any machine. Default 2.
    pub simulated_delay_steps: Option<u32>,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            transition: Transition::Inpaint,
            blend_steps: 4,
            request_margin: 1,
            max_observation_age: Duration::from_millis(200),
            simulated_delay_steps: None,
        }
    }
}

/// Longest `[pipeline] max_observation_age` (ms): an hour; older than that an observation
/// describes another scene, and beyond it the value is a typo.
pub const MAX_OBSERVATION_AGE_MS: f64 = 3_600_000.0;

impl PipelineConfig {
    /// Checks the settings against the chunk geometry (`horizon` actions per chunk, of which
    /// `execute` play before the next takes over); the message names the key and the range.
    pub fn validate(&self, execute: usize, horizon: usize) -> Result<(), String> {
        // The chunk being replaced has at most `horizon - execute` actions left to fade from.
        let blend_max = horizon.saturating_sub(execute);
        if self.blend_steps == 0 {
            return Err(format!(
                "[pipeline] blend_steps is 0; give 1 to {blend_max} steps of cross-fade (horizon {horizon} - execute {execute})"
            ));
        }
        if self.transition == Transition::Blend && self.blend_steps > blend_max {
            return Err(format!(
                "[pipeline] blend_steps is {}, but the chunk being replaced has at most {blend_max} actions left to blend with (horizon {horizon} - execute {execute}); give 1 to {blend_max}",
                self.blend_steps
            ));
        }
        if self.request_margin as usize > horizon {
            return Err(format!(
                "[pipeline] request_margin is {} steps, more than a whole chunk ({horizon}); give 0 to {horizon}",
                self.request_margin
            ));
        }
        Ok(())
    }
}

mod millis {
    use serde::{Deserialize, Deserializer};
    use std::time::Duration;
    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let ms = f64::deserialize(d)?;
        if ms <= 0.0 {
            return Err(serde::de::Error::custom(format!(
                "{ms:?} ms must be a positive number of milliseconds"
            )));
        }
        crate::rt::duration_from_millis(
            "[pipeline] max_observation_age",
            ms,
            0.0..=super::MAX_OBSERVATION_AGE_MS,
        )
        .map_err(serde::de::Error::custom)
    }
}

/// A loop that could not run, or stopped on a fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    /// The policy failed (the arm held; nothing unsafe was sent).
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The robot failed.
    #[error("{0}")]
    Robot(RobotError),
    /// A setting that cannot work.
    #[error("{0}")]
    Config(String),
    /// A camera cannot be opened or stopped delivering (the message names view and device).
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    /// The arm stopped following its commands; it was left holding.
    #[error("the arm did not follow its commands: {:.3} m from the commanded position for {} ticks in a row (worst {:.3} m, limit {:.3} m, [safety] max_tracking_error / tracking_ticks); the arm was left holding. Check for a collision or a controller that stopped following, then restart", .0.error_m, .0.ticks, .0.worst_m, .0.limit_m)]
    Tracking(TrackingFault),
}

impl From<RobotError> for PipelineError {
    fn from(e: RobotError) -> Self {
        // The message already names the side that failed; no source chain to repeat it.
        Self::Robot(e)
    }
}

/// What a run did, for the summary.
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// Control steps run.
    pub steps: u64,
    /// Executor counters (holds, starvations, chunks...).
    pub executor: ExecutorCounters,
    /// Chunks produced by the policy.
    pub chunks_produced: u64,
    /// Inference wall latency per chunk, ms, in order.
    pub latencies_ms: Vec<f64>,
    /// Inference delay in control steps, p95, at the end.
    pub delay_p95_steps: u32,
    /// Ticks whose start missed its deadline by more than one period.
    pub deadline_misses: u64,
    /// Control-period jitter (wake-up lateness).
    pub jitter: stats::DurationHistogram,
    /// Safety events by kind.
    pub safety: SafetyCounts,
    /// Largest distance between the measured and the commanded end-effector position (m).
    pub tracking_error_m: f32,
    /// Observations too old to use.
    pub stale_observations: u64,
    /// Commands the robot I/O side did not take in time.
    pub commands_dropped: u64,
    /// Wall time of the run.
    pub wall: Duration,
    /// Every thread of the process with its class and cores, taken during the episode (real
    /// time only).
    pub threads: Vec<ThreadInfo>,
    /// Memory locked and resident (KiB) during the episode (real time, Linux).
    pub memory: Option<(u64, u64)>,
    /// The cameras: per view frames, drops, latency and sync rejections (real time).
    pub cameras: CaptureReport,
}

/// What the observation thread saw of the cameras in one episode.
#[derive(Debug, Clone, Default)]
pub struct CaptureReport {
    /// Per view, in the bundle's order.
    pub views: Vec<ViewReport>,
    /// Frame sets that became observations.
    pub sets: u64,
}

/// One view's counts and its exposure → observation latency.
#[derive(Debug, Clone, Default)]
pub struct ViewReport {
    /// The camera's counts.
    pub counters: crate::camera::ViewCounters,
    /// From a frame's exposure to its observation being published.
    pub latency: LatencySamples,
}

/// Exact latency samples with room for a fixed number, allocated once: recording one never
/// allocates (the oldest is overwritten when full), so the observation thread can keep them.
#[derive(Debug, Clone, Default)]
pub struct LatencySamples {
    us: Vec<u32>,
    seen: u64,
}

impl LatencySamples {
    /// Room for `n` samples.
    pub fn with_capacity(n: usize) -> Self {
        LatencySamples {
            us: Vec::with_capacity(n),
            seen: 0,
        }
    }

    /// Adds one (µs resolution, saturating at about 71 minutes).
    pub fn record(&mut self, d: Duration) {
        let v = u32::try_from(d.as_micros()).unwrap_or(u32::MAX);
        let cap = self.us.capacity();
        if self.us.len() < cap {
            self.us.push(v);
        } else if cap > 0 {
            self.us[(self.seen % cap as u64) as usize] = v;
        }
        self.seen += 1;
    }

    /// Samples recorded (including overwritten ones).
    pub fn count(&self) -> u64 {
        self.seen
    }

    /// Exact quantile `q` of the samples kept, ms (NaN when there are none).
    pub fn quantile_ms(&self, q: f64) -> f64 {
        let mut v: Vec<f64> = self.us.iter().map(|&u| f64::from(u) / 1e3).collect();
        v.sort_by(f64::total_cmp);
        stats::percentile(&v, q)
    }
}

impl RunReport {
    /// Human-readable summary table.
    pub fn render(&self, rate_hz: f64) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let mut lat = self.latencies_ms.clone();
        lat.sort_by(f64::total_cmp);
        let e = &self.executor;
        let _ = writeln!(
            s,
            "steps            {} ({:.1} s of control at {rate_hz} Hz, {:.1} s wall)",
            self.steps,
            self.steps as f64 / rate_hz,
            self.wall.as_secs_f64()
        );
        let _ = writeln!(
            s,
            "chunks           {} produced, {} started, {} late (dropped), {} stale actions skipped",
            self.chunks_produced, e.chunks_started, e.chunks_late, e.actions_skipped
        );
        let _ = writeln!(
            s,
            "inference        p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms  max {:.1} ms  (delay p95 {} steps)",
            stats::percentile(&lat, 0.5),
            stats::percentile(&lat, 0.95),
            stats::percentile(&lat, 0.99),
            lat.last().copied().unwrap_or(f64::NAN),
            self.delay_p95_steps
        );
        let us = |d: Duration| d.as_secs_f64() * 1e6;
        let _ = writeln!(
            s,
            "control jitter   p50 {:.0} µs  p99 {:.0} µs  max {:.0} µs  deadline misses {}",
            us(self.jitter.quantile(0.5)),
            us(self.jitter.quantile(0.99)),
            us(self.jitter.max()),
            self.deadline_misses
        );
        let _ = writeln!(
            s,
            "holds            {} at start-up, {} starved",
            e.startup_holds, e.starvations
        );
        let safety: Vec<String> = self
            .safety
            .iter()
            .map(|(e, c)| format!("{} {c}", e.name()))
            .collect();
        let _ = writeln!(s, "safety events    {}", safety.join(", "));
        let _ = writeln!(
            s,
            "tracking         largest {:.3} m between measured and commanded position",
            self.tracking_error_m
        );
        let _ = writeln!(
            s,
            "observations     {} too old to use; commands dropped {}",
            self.stale_observations, self.commands_dropped
        );
        for v in &self.cameras.views {
            let c = &v.counters;
            let ms = |q| v.latency.quantile_ms(q);
            let _ = writeln!(
                s,
                "camera {:<9} {} frames in {} observations, dropped {}, corrupt {}; exposure -> observation p50 {:.1} ms p99 {:.1} ms; sync rejections {}, too old {}, stalls {}",
                c.view,
                c.source_counts.delivered,
                v.latency.count(),
                c.source_counts.dropped,
                c.source_counts.corrupt,
                ms(0.5),
                ms(0.99),
                c.sync_rejections,
                c.stale,
                c.stalls
            );
        }
        if !self.threads.is_empty() {
            let _ = writeln!(s, "threads          {}", threads_line(&self.threads));
        }
        if let Some((locked, resident)) = self.memory {
            let _ = writeln!(
                s,
                "memory           {:.1} MiB locked of {:.1} MiB resident (pages lock as the process touches them)",
                locked as f64 / 1024.0,
                resident as f64 / 1024.0
            );
        }
        s
    }
}

/// `real-time: mowam-control [1]; other: mowam-infer, mowam-observe, mowam-robot [0];
/// mowam-run [0,1]`: thread names grouped by class and allowed cores, for the summary.
fn threads_line(threads: &[ThreadInfo]) -> String {
    let group = |realtime: bool| {
        let mut groups: Vec<(Vec<usize>, Vec<String>)> = Vec::new();
        for t in threads.iter().filter(|t| t.realtime == realtime) {
            match groups.iter_mut().find(|(c, _)| *c == t.cores) {
                Some((_, names)) => names.push(t.name.clone()),
                None => groups.push((t.cores.clone(), vec![t.name.clone()])),
            }
        }
        if groups.is_empty() {
            return "none".to_string();
        }
        groups
            .into_iter()
            .map(|(cores, mut names)| {
                names.sort();
                // ONNX Runtime's pool threads share a name: count them.
                let mut shown: Vec<String> = Vec::new();
                for n in &names {
                    let count = names.iter().filter(|m| *m == n).count();
                    let label = if count > 1 {
                        format!("{n} x{count}")
                    } else {
                        n.clone()
                    };
                    if !shown.contains(&label) {
                        shown.push(label);
                    }
                }
                let cores: Vec<String> = cores.iter().map(|c| c.to_string()).collect();
                format!("{} [{}]", shown.join(", "), cores.join(","))
            })
            .collect::<Vec<_>>()
            .join("; ")
    };
    format!("real-time: {} | other: {}", group(true), group(false))
}

/// Control-step bookkeeping shared by both modes.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    /// Control period.
    pub period: Duration,
    /// Actions per chunk executed before the next takes over.
    pub execute: usize,
    /// Chunk length.
    pub horizon: usize,
}

impl Timing {
    /// Step whose deadline is the latest at or before `t`.
    pub fn step_at(&self, t: Duration) -> u64 {
        (t.as_nanos() / self.period.as_nanos().max(1)) as u64
    }
    /// Deadline of `step`.
    pub fn deadline(&self, step: u64) -> Duration {
        // u128 nanoseconds: no truncation of the step count on long runs.
        let ns = self.period.as_nanos() * step as u128;
        Duration::new((ns / 1_000_000_000) as u64, (ns % 1_000_000_000) as u32)
    }
}

/// One observation from the cameras and the arm state, into `obs`'s own buffers: the frame
/// set the cameras have as of `now`, with each view's stamp in `stamps`. Returns the set's
/// time (its oldest exposure, on the pipeline clock), or `None` when the cameras have no new
/// set that passes the sync rule. Allocation-free.
pub fn observe(
    cameras: &mut dyn Cameras,
    now: Duration,
    state: &ArmState,
    obs: &mut Observation,
    stamps: &mut [FrameStamp],
) -> Result<Option<Duration>, PipelineError> {
    let buf = obs
        .images
        .as_slice_mut()
        .ok_or_else(|| PipelineError::Config("image buffer not contiguous".into()))?;
    if !cameras.capture(now, buf, stamps)? {
        return Ok(None);
    }
    if obs.state.len() == state.len {
        obs.state
            .iter_mut()
            .zip(state.vector())
            .for_each(|(d, s)| *d = *s);
    } else {
        obs.state = ndarray::Array1::from(state.vector().to_vec());
    }
    Ok(stamps.iter().map(|s| s.exposure).min())
}

/// One observation of `cameras` now, in a fresh buffer: for the checks before a run (the
/// budget, the placement check, profiling), not for the loop. Cameras that have no set are
/// an error.
pub fn observe_once(
    cameras: &mut dyn Cameras,
    state: &ArmState,
    dims: &crate::bundle::Dims,
) -> Result<Observation, PipelineError> {
    let mut obs = observation_buffer(dims);
    let mut stamps = vec![FrameStamp::default(); dims.views];
    match observe(cameras, Duration::ZERO, state, &mut obs, &mut stamps)? {
        Some(_) => Ok(obs),
        None => Err(PipelineError::Config(
            "the cameras gave no frame set".into(),
        )),
    }
}

/// An observation buffer of the bundle's dims (zero images, zero state).
pub fn observation_buffer(dims: &crate::bundle::Dims) -> Observation {
    Observation {
        images: ndarray::Array4::<u8>::zeros((dims.views, dims.height, dims.width, 3)),
        state: ndarray::Array1::zeros(dims.state_dim),
    }
}

/// Runs `steps` control steps in virtual time, single-threaded and deterministic: a chunk
/// requested at step `n` arrives at `n + delay`. Ends early, before the first step at which
/// `stop()` is true (an evaluation whose task is done, or Ctrl-C); the report counts the steps
/// that ran. `on_step` sees every tick.
#[allow(clippy::too_many_arguments)]
pub fn run_fast(
    producer: &mut Producer,
    arm: &mut dyn Arm,
    cameras: &mut dyn Cameras,
    spec: &PipelineSpec,
    delay: u32,
    steps: u64,
    recorder: Option<&crate::record::RecordSender>,
    mut on_step: impl FnMut(u64, &Play, &Command, &ArmState),
    mut stop: impl FnMut() -> bool,
) -> Result<RunReport, PipelineError> {
    let timing = spec.timing;
    schedule::check_horizons(delay as usize, timing.execute, timing.horizon)
        .map_err(PipelineError::Config)?;
    let started = std::time::Instant::now();
    let dims = spec.dims;
    let mut obs = observation_buffer(&dims);
    let mut stamps = vec![FrameStamp::default(); dims.views];
    let mut core =
        control::ControlCore::new(timing, &spec.config, spec.safety, dims.action_dim, delay);
    let mut report = RunReport::default();
    let mut pending: Option<(ChunkBuf, u64)> = None;
    let mut spare: Vec<ChunkBuf> = Vec::new();
    let mut ran = 0;
    for step in 0..steps {
        if stop() || core.fault().is_some() {
            break;
        }
        ran = step + 1;
        let time_ns = timing.deadline(step).as_nanos() as u64;
        if let Some((buf, arrive)) = pending.take() {
            if arrive <= step {
                core.accept(buf, step, |b| spare.push(b));
            } else {
                pending = Some((buf, arrive));
            }
        }
        let state = arm.state();
        let out = core.tick(step, &state, false, |b| spare.push(b));
        if out.request.is_some() {
            let taken = {
                let _span = crate::stage_span!("capture").entered();
                observe(
                    cameras,
                    timing.deadline(step),
                    &state,
                    &mut obs,
                    &mut stamps,
                )?
            };
            // Virtual time has only the simulator's cameras, which always have a set.
            if taken.is_none() {
                return Err(PipelineError::Config(
                    "the cameras gave no frame set in virtual time; --fast runs only with the simulator's cameras".into(),
                ));
            }
            if let Some(rec) = recorder {
                recording::observation(
                    rec,
                    step,
                    time_ns,
                    &obs,
                    &stamps,
                    &spec.views,
                    cameras.keypoints(),
                );
            }
            // Virtual time stands still while a remote policy reconnects: the same
            // observation is asked again until it answers or its reconnect window ends.
            let produced = loop {
                match producer.produce(&obs, step, delay, spare.pop()) {
                    Err(e) if e.is_transient() => continue,
                    r => break r,
                }
            };
            let p = match produced {
                // Ctrl-C abandoned the chunk in progress: the episode ends as stopped.
                Err(crate::policy::PolicyError::Interrupted) => {
                    ran = step;
                    break;
                }
                r => r?,
            };
            if let Some(rec) = recorder {
                // In virtual time the chunk becomes available when it arrives.
                let frames = stamps
                    .iter()
                    .map(|s| (s.exposure.as_nanos() as u64, s.sequence))
                    .collect();
                recording::chunk(
                    rec,
                    &p,
                    timing.deadline(step + delay as u64).as_nanos() as u64,
                    &spec.motion_views,
                    (&obs, frames, &spec.views),
                );
            }
            report.chunks_produced += 1;
            report.latencies_ms.push(p.latency.as_secs_f64() * 1e3);
            pending = Some((p.buf, step + delay as u64));
        }
        {
            let _io = crate::stage_span!("robot_io").entered();
            arm.apply(&out.command)?;
        }
        if let Some(rec) = recorder {
            recording::tick(rec, step, time_ns, &out.play, &out.command, out.events);
        }
        on_step(step, &out.play, &out.command, &state);
    }
    if let Some(f) = core.fault() {
        return Err(PipelineError::Tracking(f));
    }
    report.steps = ran;
    report.executor = core.counters();
    report.safety = core.safety_counts();
    report.tracking_error_m = core.tracking_error();
    report.delay_p95_steps = core.delay_p95();
    report.wall = started.elapsed();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_do_not_wrap_on_long_runs() {
        let t = Timing {
            period: Duration::from_millis(1),
            execute: 10,
            horizon: 32,
        };
        let step = 5_000_000_000u64; // 58 days at 1 kHz, past u32
        assert_eq!(t.deadline(step), Duration::from_secs(5_000_000));
        assert_eq!(t.step_at(t.deadline(step)), step);
    }
}
