//! The real-time, multi-threaded loop.

use std::{
    sync::{
        atomic::{AtomicBool, AtomicU64, Ordering},
        Arc, Mutex,
    },
    thread::{self, JoinHandle, Thread},
    time::{Duration, Instant},
};

use crossbeam_queue::ArrayQueue;

use super::{
    command_from, executor::Executor, observe, rt, schedule, stats::DurationHistogram, ChunkBuf,
    Clock, PipelineConfig, PipelineError, Play, Producer, RunReport, SafetyConfig, Timing,
};
use crate::{
    policy::{Observation, PolicyError},
    profiling::{self, Stage},
    record::RecordSender,
    robot::{Arm, ArmState, Cameras, Command, RobotError},
};

/// Everything the threads share: lock-free queues and atomic counters.
struct Shared {
    observation: ArrayQueue<(u64, Observation)>,
    chunks: ArrayQueue<ChunkBuf>,
    recycle: ArrayQueue<ChunkBuf>,
    /// (step of the request, p95 delay in steps).
    requests: ArrayQueue<(u64, u32)>,
    commands: ArrayQueue<Command>,
    state_for_control: ArrayQueue<ArmState>,
    state_for_capture: ArrayQueue<ArmState>,
    stop: AtomicBool,
    failed: AtomicBool,
    failure: Mutex<Option<String>>,
    stale: AtomicU64,
    commands_dropped: AtomicU64,
    /// Progress for the terminal, written by the control thread.
    step: AtomicU64,
    chunks_started: AtomicU64,
    holds: AtomicU64,
}

impl Shared {
    fn fail(&self, why: String) {
        if let Ok(mut f) = self.failure.lock() {
            f.get_or_insert(why);
        }
        self.failed.store(true, Ordering::SeqCst);
    }
}

/// Read-only view of a running pipeline's progress.
#[derive(Clone)]
pub struct Progress(Arc<Shared>);

impl Progress {
    /// (control step, chunks started, holds).
    pub fn read(&self) -> (u64, u64, u64) {
        (
            self.0.step.load(Ordering::Relaxed),
            self.0.chunks_started.load(Ordering::Relaxed),
            self.0.holds.load(Ordering::Relaxed),
        )
    }
}

/// The control thread's per-tick work. Allocation-free after construction.
pub struct ControlLoop {
    shared: Arc<Shared>,
    clock: Arc<dyn Clock>,
    timing: Timing,
    safety: SafetyConfig,
    config: PipelineConfig,
    executor: Executor,
    tracker: schedule::LatencyTracker,
    state: ArmState,
    action: Vec<f32>,
    outstanding: bool,
    worker: Thread,
    robot: Thread,
    jitter: DurationHistogram,
    deadline_misses: u64,
    safety_counts: [u64; 5],
    initial_delay: u32,
    recorder: Option<RecordSender>,
}

impl ControlLoop {
    /// One control step: take arrived chunks, maybe request the next, play or hold, safety
    /// layer, hand the command to the robot thread.
    pub fn tick(&mut self, step: u64) {
        let s = &self.shared;
        while let Some(buf) = s.chunks.pop() {
            if let Some(ready) = buf.ready_at {
                profiling::record(Stage::HandoffWait, ready, Instant::now());
            }
            self.tracker
                .record(step.saturating_sub(buf.obs_step) as u32);
            self.outstanding = false;
            for retired in self.executor.accept(buf, step).into_iter().flatten() {
                let _ = s.recycle.push(retired);
            }
        }
        if let Some(retired) = self.executor.retire_faded(step) {
            let _ = s.recycle.push(retired);
        }
        while let Some(st) = s.state_for_control.pop() {
            self.state = st;
        }
        let d95 = self.tracker.p95().unwrap_or(self.initial_delay);
        if !self.outstanding
            && schedule::should_request(
                step,
                self.executor.active().map(|c| c.obs_step),
                self.timing.execute,
                self.timing.horizon,
                d95,
                self.config.request_margin,
            )
        {
            let _ = s.requests.force_push((step, d95));
            self.outstanding = true;
            self.worker.unpark();
        }
        let play = self.executor.tick(step, &mut self.action);
        let (command, events) = if s.failed.load(Ordering::Relaxed) {
            (Command::Hold, Default::default())
        } else {
            let t0 = Instant::now();
            let r = command_from(
                &play,
                &self.action,
                &self.state,
                &self.safety,
                &mut self.safety_counts,
            );
            profiling::record(Stage::Safety, t0, Instant::now());
            r
        };
        if let Some(rec) = &self.recorder {
            let time_ns = self.clock.now().as_nanos() as u64;
            super::recording::tick(rec, step, time_ns, &play, &command, events);
        }
        if s.commands.force_push(command).is_some() {
            s.commands_dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.robot.unpark();
        s.step.store(step, Ordering::Relaxed);
        let c = self.executor.counters();
        s.chunks_started.store(c.chunks_started, Ordering::Relaxed);
        if matches!(play, Play::Hold(_)) {
            s.holds.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Runs ticks on absolute deadlines until `steps` are done, `stop` is set, or a thread
    /// failed.
    pub fn run(&mut self, steps: u64, stop: &AtomicBool) -> u64 {
        // Steps count on the shared clock (the observation thread stamps with it too); start at
        // the next whole period so start-up time is not counted as lateness.
        let first = self.timing.step_at(self.clock.now()) + 1;
        let mut step = first;
        while step - first < steps
            && !stop.load(Ordering::Relaxed)
            && !self.shared.failed.load(Ordering::Relaxed)
        {
            let deadline = self.timing.deadline(step);
            self.clock.sleep_until(deadline);
            let late = self.clock.now().saturating_sub(deadline);
            self.jitter.record(late);
            if late > self.timing.period {
                self.deadline_misses += 1;
            }
            self.tick(step);
            step += 1;
        }
        step - first
    }
}

/// A started pipeline: the worker, observation and robot threads are running.
pub struct Pipeline {
    /// The control loop, to run on the calling thread.
    pub control: ControlLoop,
    /// Progress counters for a display.
    pub progress: Progress,
    handles: Vec<JoinHandle<()>>,
    worker: Option<JoinHandle<Vec<f64>>>,
    /// Real-time settings that were not granted.
    pub rt: rt::RtStatus,
}

/// Builds the producer on the inference thread (so ONNX Runtime's threads inherit its core
/// mask); returns it with the measured start-up inference latency.
pub type MakeProducer = Box<dyn FnOnce() -> Result<Producer, PolicyError> + Send>;

impl Pipeline {
    #[allow(clippy::too_many_arguments)]
    /// Starts the worker (building the policy there, then two warm-up chunks to measure the
    /// delay), the observation thread and the robot thread, and checks `d ≤ s ≤ H − d`.
    pub fn start(
        make_producer: MakeProducer,
        mut arm: Box<dyn Arm>,
        mut cameras: Box<dyn Cameras>,
        clock: Arc<dyn Clock>,
        timing: Timing,
        config: PipelineConfig,
        safety: SafetyConfig,
        dims: crate::bundle::Dims,
        recorder: Option<RecordSender>,
        views: Vec<String>,
        motion_views: Vec<String>,
    ) -> Result<Self, PipelineError> {
        let shared = Arc::new(Shared {
            observation: ArrayQueue::new(1),
            chunks: ArrayQueue::new(4),
            recycle: ArrayQueue::new(8),
            requests: ArrayQueue::new(1),
            commands: ArrayQueue::new(4),
            state_for_control: ArrayQueue::new(1),
            state_for_capture: ArrayQueue::new(1),
            stop: AtomicBool::new(false),
            failed: AtomicBool::new(false),
            failure: Mutex::new(None),
            stale: AtomicU64::new(0),
            commands_dropped: AtomicU64::new(0),
            step: AtomicU64::new(0),
            chunks_started: AtomicU64::new(0),
            holds: AtomicU64::new(0),
        });
        let (control_core, other_cores) = rt::plan_cores();
        let initial = arm.state();
        let _ = shared.state_for_capture.push(initial);

        // Robot I/O: applies commands as they come, publishes state.
        let robot = {
            let s = shared.clone();
            thread::Builder::new()
                .name("mowam-robot".into())
                .spawn(move || {
                    let _ = rt::pin_current_thread(&other_cores_or_all());
                    while !s.stop.load(Ordering::Relaxed) {
                        while let Some(cmd) = s.commands.pop() {
                            let _io = crate::stage_span!("robot_io").entered();
                            if let Err(e) = arm.apply(&cmd) {
                                s.fail(format!("robot: {e}"));
                                return;
                            }
                            let st = arm.state();
                            s.state_for_control.force_push(st);
                            s.state_for_capture.force_push(st);
                        }
                        thread::park_timeout(Duration::from_millis(50));
                    }
                    // Leave the arm holding.
                    let _ = arm.apply(&Command::Hold);
                })
                .map_err(|e| PipelineError::Config(format!("cannot start the robot thread: {e}")))?
        };

        // Observation capture: one frame set per control period into the latest-value slot.
        let capture = {
            let s = shared.clone();
            let clock = clock.clone();
            let rec = recorder.clone();
            thread::Builder::new()
                .name("mowam-observe".into())
                .spawn(move || {
                    let _ = rt::pin_current_thread(&other_cores_or_all());
                    let mut images =
                        ndarray::Array4::<u8>::zeros((dims.views, dims.height, dims.width, 3));
                    let mut state = initial;
                    let mut next = Duration::ZERO;
                    while !s.stop.load(Ordering::Relaxed) {
                        if !clock.sleep_until_unless(next, &s.stop) {
                            break;
                        }
                        // After a stall, resume on the period grid rather than capturing a burst.
                        next = (next + timing.period)
                            .max(timing.deadline(timing.step_at(clock.now()) + 1));
                        while let Some(st) = s.state_for_capture.pop() {
                            state = st;
                        }
                        let step = timing.step_at(clock.now());
                        let captured = {
                            let _span = crate::stage_span!("capture").entered();
                            observe(cameras.as_mut(), &state, &mut images)
                        };
                        match captured {
                            Ok(obs) => {
                                if let Some(rec) = &rec {
                                    super::recording::observation(
                                        rec,
                                        step,
                                        clock.now().as_nanos() as u64,
                                        &obs,
                                        &views,
                                    );
                                }
                                s.observation.force_push((step, obs));
                            }
                            Err(e) => {
                                s.fail(format!("cameras: {e}"));
                                return;
                            }
                        }
                    }
                })
                .map_err(|e| {
                    PipelineError::Config(format!("cannot start the observation thread: {e}"))
                })?
        };

        // Inference worker.
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<u32, PipelineError>>();
        let worker = {
            let s = shared.clone();
            let clock = clock.clone();
            let cores = other_cores.clone();
            let max_age = config.max_observation_age;
            let rec = recorder.clone();
            thread::Builder::new()
                .name("mowam-infer".into())
                .spawn(move || {
                    let _ = rt::pin_current_thread(&cores);
                    let mut latencies = Vec::new();
                    let mut producer = match make_producer() {
                        Ok(p) => p,
                        Err(e) => {
                            let _ = ready_tx.send(Err(e.into()));
                            return latencies;
                        }
                    };
                    // Warm-up on the first observation: primes ONNX Runtime and measures delay.
                    let first = loop {
                        if let Some((_, o)) = s.observation.pop() {
                            break o;
                        }
                        if s.stop.load(Ordering::Relaxed) {
                            return latencies;
                        }
                        thread::park_timeout(Duration::from_millis(1));
                    };
                    let delay = match producer.warm_up(&first, timing.period) {
                        Ok(d) => d,
                        Err(e) => {
                            let _ = ready_tx.send(Err(e.into()));
                            return latencies;
                        }
                    };
                    let _ = ready_tx.send(Ok(delay));
                    let mut latest: Option<(u64, Observation)> = None;
                    while !s.stop.load(Ordering::Relaxed) {
                        let Some((_, d95)) = s.requests.pop() else {
                            thread::park_timeout(Duration::from_millis(20));
                            continue;
                        };
                        let waiting = crate::stage_span!("observation_wait").entered();
                        let (obs_step, obs) = loop {
                            if let Some(o) = s.observation.pop() {
                                latest = Some(o);
                            }
                            if let Some((step, obs)) = latest.take() {
                                let age = clock.now().saturating_sub(timing.deadline(step));
                                if age <= max_age {
                                    break (step, obs);
                                }
                                s.stale.fetch_add(1, Ordering::Relaxed);
                            }
                            if s.stop.load(Ordering::Relaxed) {
                                return latencies;
                            }
                            thread::park_timeout(Duration::from_millis(1));
                        };
                        drop(waiting);
                        match producer.produce(&obs, obs_step, d95, s.recycle.pop()) {
                            Ok(mut p) => {
                                latencies.push(p.latency.as_secs_f64() * 1e3);
                                if let Some(rec) = &rec {
                                    super::recording::chunk(
                                        rec,
                                        &p,
                                        clock.now().as_nanos() as u64,
                                        &motion_views,
                                    );
                                }
                                p.buf.ready_at = Some(Instant::now());
                                if s.chunks.push(p.buf).is_err() {
                                    s.fail("chunk queue overflow".into());
                                }
                            }
                            Err(e) => {
                                s.fail(format!("policy: {e}"));
                                return latencies;
                            }
                        }
                    }
                    latencies
                })
                .map_err(|e| {
                    PipelineError::Config(format!("cannot start the inference thread: {e}"))
                })?
        };
        let delay = match ready_rx.recv() {
            Ok(Ok(d)) => d,
            Ok(Err(e)) => {
                shared.stop.store(true, Ordering::SeqCst);
                return Err(e);
            }
            Err(_) => {
                shared.stop.store(true, Ordering::SeqCst);
                let why = shared
                    .failure
                    .lock()
                    .ok()
                    .and_then(|f| f.clone())
                    .unwrap_or_else(|| "the inference thread stopped".into());
                return Err(PipelineError::Config(why));
            }
        };
        if let Err(e) = schedule::check_horizons(delay as usize, timing.execute, timing.horizon) {
            shared.stop.store(true, Ordering::SeqCst);
            return Err(PipelineError::Config(e));
        }
        let rt = rt::make_current_thread_realtime(80, control_core);
        if let Some(p) = profiling::global() {
            p.register_current_thread();
        }
        let control = ControlLoop {
            shared: shared.clone(),
            clock,
            timing,
            safety,
            executor: Executor::new(config.transition, config.blend_steps),
            config,
            tracker: schedule::LatencyTracker::new(),
            state: initial,
            action: vec![0.0; dims.action_dim],
            outstanding: false,
            worker: worker.thread().clone(),
            robot: robot.thread().clone(),
            jitter: DurationHistogram::new(),
            deadline_misses: 0,
            safety_counts: [0; 5],
            initial_delay: delay,
            recorder,
        };
        Ok(Self {
            control,
            progress: Progress(shared),
            handles: vec![robot, capture],
            worker: Some(worker),
            rt,
        })
    }

    /// Stops the threads (the robot thread sends a final hold) and collects the report.
    pub fn finish(mut self, steps: u64, wall: Duration) -> Result<RunReport, PipelineError> {
        let s = self.progress.0.clone();
        s.stop.store(true, Ordering::SeqCst);
        self.control.worker.unpark();
        self.control.robot.unpark();
        let latencies = self
            .worker
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
        let c = &self.control;
        let report = RunReport {
            steps,
            executor: c.executor.counters(),
            chunks_produced: latencies.len() as u64,
            latencies_ms: latencies,
            delay_p95_steps: c.tracker.p95().unwrap_or(c.initial_delay),
            deadline_misses: c.deadline_misses,
            jitter: c.jitter.clone(),
            safety: c.safety_counts,
            stale_observations: s.stale.load(Ordering::Relaxed),
            commands_dropped: s.commands_dropped.load(Ordering::Relaxed),
            wall,
        };
        if let Some(why) = s.failure.lock().ok().and_then(|f| f.clone()) {
            return Err(PipelineError::Robot(RobotError(format!(
                "{why} (the arm was left holding)"
            ))));
        }
        Ok(report)
    }
}

fn other_cores_or_all() -> Vec<usize> {
    let (_, rest) = rt::plan_cores();
    rest
}

/// Starts, runs `steps` control steps (or until `stop`), and finishes.
#[allow(clippy::too_many_arguments)]
pub fn run_realtime(
    make_producer: MakeProducer,
    arm: Box<dyn Arm>,
    cameras: Box<dyn Cameras>,
    timing: Timing,
    config: PipelineConfig,
    safety: SafetyConfig,
    dims: crate::bundle::Dims,
    steps: u64,
    stop: &AtomicBool,
    recorder: Option<RecordSender>,
    views: Vec<String>,
    motion_views: Vec<String>,
) -> Result<(RunReport, rt::RtStatus), PipelineError> {
    let clock: Arc<dyn Clock> = Arc::new(super::RealClock::new());
    let started = std::time::Instant::now();
    let mut p = Pipeline::start(
        make_producer,
        arm,
        cameras,
        clock,
        timing,
        config,
        safety,
        dims,
        recorder,
        views,
        motion_views,
    )?;
    let rt = p.rt.clone();
    let ran = p.control.run(steps, stop);
    let report = p.finish(ran, started.elapsed())?;
    Ok((report, rt))
}
