//! The real-time, multi-threaded loop: four named tasks and the queues between them.
//!
//! | task            | role    | loop                                                      |
//! |-----------------|---------|-----------------------------------------------------------|
//! | `mowam-control` | control | [`ControlLoop::run`]: ticks on absolute deadlines          |
//! | `mowam-infer`   | worker  | waits for a request, takes the freshest observation, infers |
//! | `mowam-observe` | worker  | one observation per period into a latest-value slot        |
//! | `mowam-robot`   | worker  | applies commands, publishes the arm state                  |
//!
//! Every thread takes its [`ThreadRole`] under the run's [`CorePlan`](crate::rt::CorePlan)
//! itself when it starts; nothing inherits the control thread's class or core.

use std::{
    sync::{
        atomic::{AtomicBool, AtomicU64, Ordering},
        Arc, Mutex,
    },
    thread::{JoinHandle, Thread},
    time::{Duration, Instant},
};

use crossbeam_queue::ArrayQueue;

use super::{
    control::ControlCore, observe, recording, schedule, CaptureReport, ChunkBuf, LatencySamples,
    PipelineError, PipelineSpec, Producer, RunReport, ViewReport,
};
use crate::{
    camera::{Cameras, FrameStamp},
    policy::{Observation, PolicyError},
    profiling::{self, Stage},
    record::RecordSender,
    robot::{Arm, ArmState, Command},
    rt::{
        threads::{self, ThreadInfo},
        Clock, DurationHistogram, RtStatus, ThreadRole,
    },
};

/// Exposure → observation latencies kept per view for the summary (the latest this many).
const LATENCY_SAMPLES: usize = 8192;

/// Observation buffers: one in the latest-value slot, one the worker uses, one being filled.
const OBSERVATION_BUFFERS: usize = 3;

/// Everything the threads share: lock-free queues and atomic counters. The failure slot is
/// only written by a thread that is about to stop, never by the control thread.
struct Shared {
    /// The latest observation and its time (the oldest exposure of its frame set).
    observation: ArrayQueue<(Duration, Observation)>,
    /// Observation buffers not in use: the capture thread fills one, the worker gives each
    /// back when done, so no observation is allocated after start-up.
    observation_free: ArrayQueue<Observation>,
    chunks: ArrayQueue<ChunkBuf>,
    recycle: ArrayQueue<ChunkBuf>,
    /// (step of the request, p95 delay in steps).
    requests: ArrayQueue<(u64, u32)>,
    commands: ArrayQueue<Command>,
    state_for_control: ArrayQueue<ArmState>,
    state_for_capture: ArrayQueue<ArmState>,
    stop: AtomicBool,
    failed: AtomicBool,
    failure: Mutex<Option<PipelineError>>,
    stale: AtomicU64,
    commands_dropped: AtomicU64,
    /// Progress for the terminal, written by the control thread: steps done in this episode.
    done: AtomicU64,
    chunks_started: AtomicU64,
    holds: AtomicU64,
    /// The worker holds a request (set before it looks for one, cleared after its chunk is
    /// queued), so "no request pending and not busy" means nothing is coming.
    busy: AtomicBool,
}

impl Shared {
    /// Keeps the first failure, typed, so it reaches the exit code as it is.
    fn fail(&self, why: PipelineError) {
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
    /// (control steps done this episode, chunks started, holds).
    pub fn read(&self) -> (u64, u64, u64) {
        (
            self.0.done.load(Ordering::Relaxed),
            self.0.chunks_started.load(Ordering::Relaxed),
            self.0.holds.load(Ordering::Relaxed),
        )
    }

    /// Finished chunks waiting for the control thread to take them at its next tick.
    pub fn chunks_waiting(&self) -> usize {
        self.0.chunks.len()
    }

    /// Whether a chunk is being produced or has been asked for and not yet delivered.
    pub fn inference_pending(&self) -> bool {
        self.0.busy.load(Ordering::SeqCst) || !self.0.requests.is_empty()
    }
}

/// The control thread's per-tick work. Allocation-free after construction.
pub struct ControlLoop {
    shared: Arc<Shared>,
    clock: Arc<dyn Clock>,
    spec: PipelineSpec,
    core: ControlCore,
    state: ArmState,
    worker: Thread,
    robot: Thread,
    jitter: DurationHistogram,
    deadline_misses: u64,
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
            self.core.accept(buf, step, |b| {
                let _ = s.recycle.push(b);
            });
        }
        while let Some(st) = s.state_for_control.pop() {
            self.state = st;
        }
        let out = self
            .core
            .tick(step, &self.state, s.failed.load(Ordering::Relaxed), |b| {
                let _ = s.recycle.push(b);
            });
        if let Some(d95) = out.request {
            let _ = s.requests.force_push((step, d95));
            self.worker.unpark();
        }
        if let Some(rec) = &self.recorder {
            let time_ns = self.clock.now().as_nanos() as u64;
            recording::tick(rec, step, time_ns, &out.play, &out.command, out.events);
        }
        if s.commands.force_push(out.command).is_some() {
            s.commands_dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.robot.unpark();
        s.chunks_started
            .store(self.core.counters().chunks_started, Ordering::Relaxed);
        if matches!(out.play, super::Play::Hold(_)) {
            s.holds.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Runs ticks on absolute deadlines on the calling thread until `steps` are done, `stop`
    /// is set, a thread failed or the arm stopped tracking; returns the steps run.
    pub fn run(&mut self, steps: u64, stop: &AtomicBool) -> u64 {
        let timing = self.spec.timing;
        // Steps count on the shared clock (the observation thread stamps with it too); start at
        // the next whole period so start-up time is not counted as lateness.
        let first = timing.step_at(self.clock.now()) + 1;
        let mut step = first;
        while step - first < steps
            && !stop.load(Ordering::Relaxed)
            && !self.shared.failed.load(Ordering::Relaxed)
            && self.core.fault().is_none()
        {
            let deadline = timing.deadline(step);
            self.clock.sleep_until(deadline);
            let late = self.clock.now().saturating_sub(deadline);
            self.jitter.record(late);
            if late > timing.period {
                self.deadline_misses += 1;
            }
            self.tick(step);
            step += 1;
            self.shared.done.store(step - first, Ordering::Relaxed);
        }
        step - first
    }
}

/// A started pipeline: the worker, observation and robot threads are running.
pub struct Pipeline {
    /// The control loop (run it with [`Pipeline::run`]; tests tick it directly).
    pub control: ControlLoop,
    /// Progress counters for a display.
    pub progress: Progress,
    handles: Vec<JoinHandle<()>>,
    capture: Option<JoinHandle<CaptureReport>>,
    worker: Option<JoinHandle<Vec<f64>>>,
    /// Real-time settings of the control thread that were not granted (after [`Pipeline::run`]).
    pub rt: RtStatus,
    threads: Vec<ThreadInfo>,
    /// Memory locked and resident (KiB) during the episode.
    memory: Option<(u64, u64)>,
}

/// Builds the producer on the inference thread; returns it ready to produce.
pub type MakeProducer = Box<dyn FnOnce() -> Result<Producer, PolicyError> + Send>;

impl Pipeline {
    /// Starts the worker (building the policy there, then two warm-up chunks to measure the
    /// delay), the observation thread and the robot thread, and checks `d ≤ s ≤ H − d`.
    pub fn start(
        spec: PipelineSpec,
        make_producer: MakeProducer,
        mut arm: Box<dyn Arm>,
        mut cameras: Box<dyn Cameras>,
        clock: Arc<dyn Clock>,
        recorder: Option<RecordSender>,
    ) -> Result<Self, PipelineError> {
        let shared = Arc::new(Shared {
            observation: ArrayQueue::new(1),
            observation_free: ArrayQueue::new(OBSERVATION_BUFFERS),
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
            done: AtomicU64::new(0),
            chunks_started: AtomicU64::new(0),
            busy: AtomicBool::new(false),
            holds: AtomicU64::new(0),
        });
        // Before any thread starts: a camera that cannot take the clock leaves nothing running.
        cameras.attach(&clock)?;
        let initial = arm.state();
        let _ = shared.state_for_capture.push(initial);
        let timing = spec.timing;
        let spawn_err = |what: &str, e: std::io::Error| {
            PipelineError::Config(format!("cannot start the {what} thread: {e}"))
        };

        // Robot I/O: applies commands as they come, publishes state.
        let robot = {
            let s = shared.clone();
            threads::spawn("mowam-robot", spec.robot_role, &spec.cores, move || {
                while !s.stop.load(Ordering::Relaxed) {
                    while let Some(cmd) = s.commands.pop() {
                        let _io = crate::stage_span!("robot_io").entered();
                        if let Err(e) = arm.apply(&cmd) {
                            s.fail(e.into());
                            let _ = arm.apply(&Command::Hold);
                            return;
                        }
                        let st = arm.state();
                        s.state_for_control.force_push(st);
                        s.state_for_capture.force_push(st);
                    }
                    std::thread::park_timeout(Duration::from_millis(50));
                }
                // Leave the arm holding.
                let _ = arm.apply(&Command::Hold);
            })
            .map_err(|e| spawn_err("robot", e))?
        };

        for _ in 0..OBSERVATION_BUFFERS {
            let _ = shared
                .observation_free
                .push(super::observation_buffer(&spec.dims));
        }
        // Observation capture: one frame set per control period into the latest-value slot.
        let capture = {
            let s = shared.clone();
            let clock = clock.clone();
            let rec = recorder.clone();
            let views = spec.views.clone();
            threads::spawn(
                "mowam-observe",
                ThreadRole::Worker,
                &spec.cores,
                move || {
                    let mut stamps = vec![FrameStamp::default(); views.len()];
                    let mut state = initial;
                    let mut next = Duration::ZERO;
                    // Each built, not cloned: a clone of an empty Vec has no capacity.
                    let mut latency: Vec<_> = (0..views.len())
                        .map(|_| LatencySamples::with_capacity(LATENCY_SAMPLES))
                        .collect();
                    let mut sets = 0u64;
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
                        // Three buffers: one in the slot, one with the worker, one filled
                        // here; an empty pool means the worker still holds two, so wait.
                        let Some(mut obs) = s.observation_free.pop() else {
                            continue;
                        };
                        let captured = {
                            let _span = crate::stage_span!("capture").entered();
                            observe(cameras.as_mut(), clock.now(), &state, &mut obs, &mut stamps)
                        };
                        match captured {
                            Ok(Some(time)) => {
                                let now = clock.now();
                                for (h, st) in latency.iter_mut().zip(&stamps) {
                                    h.record(now.saturating_sub(st.exposure));
                                }
                                sets += 1;
                                if let Some(rec) = &rec {
                                    recording::observation(
                                        rec,
                                        timing.step_at(time),
                                        now.as_nanos() as u64,
                                        &obs,
                                        &stamps,
                                        &views,
                                        cameras.keypoints(),
                                    );
                                }
                                if let Some((_, old)) = s.observation.force_push((time, obs)) {
                                    let _ = s.observation_free.push(old);
                                }
                            }
                            Ok(None) => {
                                let _ = s.observation_free.push(obs);
                            }
                            Err(e) => {
                                let _ = s.observation_free.push(obs);
                                s.fail(e);
                                break;
                            }
                        }
                    }
                    let counters = cameras.counters();
                    CaptureReport {
                        views: counters
                            .into_iter()
                            .zip(latency)
                            .map(|(counters, latency)| ViewReport { counters, latency })
                            .collect(),
                        sets,
                    }
                },
            )
            .map_err(|e| spawn_err("observation", e))?
        };

        // Inference worker.
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<u32, PipelineError>>();
        let worker = {
            let s = shared.clone();
            let clock = clock.clone();
            let max_age = spec.config.max_observation_age;
            let rec = recorder.clone();
            let motion_views = spec.motion_views.clone();
            let input_views = spec.views.clone();
            threads::spawn("mowam-infer", ThreadRole::Worker, &spec.cores, move || {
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
                    std::thread::park_timeout(Duration::from_millis(1));
                };
                let warmed = producer.warm_up(&first, timing.period);
                let _ = s.observation_free.push(first);
                let delay = match warmed {
                    Ok(d) => d,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.into()));
                        return latencies;
                    }
                };
                let _ = ready_tx.send(Ok(delay));
                let mut latest: Option<(Duration, Observation)> = None;
                // A request a remote policy could not serve (it is reconnecting): asked
                // again with a fresh observation; the arm holds when the chunk runs out.
                let mut retry: Option<(u64, u32)> = None;
                while !s.stop.load(Ordering::Relaxed) {
                    s.busy.store(true, Ordering::SeqCst);
                    let Some((step, d95)) = retry.take().or_else(|| s.requests.pop()) else {
                        s.busy.store(false, Ordering::SeqCst);
                        std::thread::park_timeout(Duration::from_millis(20));
                        continue;
                    };
                    let waiting = crate::stage_span!("observation_wait").entered();
                    // Age and step come from the frames' exposure, not from when capture
                    // returned: a frame that sat in a driver queue is as old as it is.
                    let (obs_step, obs) = loop {
                        if let Some(o) = s.observation.pop() {
                            if let Some((_, old)) = latest.replace(o) {
                                let _ = s.observation_free.push(old);
                            }
                        }
                        if let Some((time, obs)) = latest.take() {
                            let age = clock.now().saturating_sub(time);
                            if age <= max_age {
                                break (timing.step_at(time), obs);
                            }
                            s.stale.fetch_add(1, Ordering::Relaxed);
                            let _ = s.observation_free.push(obs);
                        }
                        if s.stop.load(Ordering::Relaxed) {
                            return latencies;
                        }
                        std::thread::park_timeout(Duration::from_millis(1));
                    };
                    drop(waiting);
                    let produced = producer.produce(&obs, obs_step, d95, s.recycle.pop());
                    if let (Some(rec), Ok(p)) = (&rec, &produced) {
                        // The set's exposure (its oldest frame's) for every view: the worker
                        // gets the set without per-view stamps.
                        let exposure = timing.deadline(obs_step).as_nanos() as u64;
                        recording::chunk(
                            rec,
                            p,
                            clock.now().as_nanos() as u64,
                            &motion_views,
                            (&obs, vec![(exposure, 0); input_views.len()], &input_views),
                        );
                    }
                    let _ = s.observation_free.push(obs);
                    match produced {
                        Ok(mut p) => {
                            latencies.push(p.latency.as_secs_f64() * 1e3);
                            p.buf.ready_at = Some(Instant::now());
                            if s.chunks.push(p.buf).is_err() {
                                s.fail(PipelineError::Config(
                                    "chunk queue overflow (more chunks than requests)".into(),
                                ));
                            }
                            s.busy.store(false, Ordering::SeqCst);
                        }
                        // Ctrl-C abandoned the chunk in progress: a stop, not a failure.
                        Err(PolicyError::Interrupted) => return latencies,
                        Err(e) if e.is_transient() => retry = Some((step, d95)),
                        Err(e) => {
                            s.fail(e.into());
                            return latencies;
                        }
                    }
                }
                latencies
            })
            .map_err(|e| spawn_err("inference", e))?
        };
        let stop_all = |shared: &Shared| {
            shared.stop.store(true, Ordering::SeqCst);
            worker.thread().unpark();
            robot.thread().unpark();
        };
        let delay = match ready_rx.recv() {
            Ok(Ok(d)) => d,
            Ok(Err(e)) => {
                stop_all(&shared);
                return Err(e);
            }
            Err(_) => {
                stop_all(&shared);
                let why = shared
                    .failure
                    .lock()
                    .ok()
                    .and_then(|mut f| f.take())
                    .unwrap_or_else(|| {
                        PipelineError::Config("the inference thread stopped".into())
                    });
                return Err(why);
            }
        };
        if let Err(e) = schedule::check_horizons(delay as usize, timing.execute, timing.horizon) {
            stop_all(&shared);
            return Err(PipelineError::Config(e));
        }
        let core = ControlCore::new(
            timing,
            &spec.config,
            spec.safety,
            spec.dims.action_dim,
            delay,
        );
        let control = ControlLoop {
            shared: shared.clone(),
            clock,
            core,
            state: initial,
            worker: worker.thread().clone(),
            robot: robot.thread().clone(),
            jitter: DurationHistogram::new(),
            deadline_misses: 0,
            recorder,
            spec,
        };
        Ok(Self {
            control,
            progress: Progress(shared),
            handles: vec![robot],
            capture: Some(capture),
            worker: Some(worker),
            rt: RtStatus::default(),
            threads: Vec::new(),
            memory: None,
        })
    }

    /// Runs the control loop on its own real-time thread (`mowam-control`, SCHED_FIFO on the
    /// control core) for `steps` steps or until `stop`. The calling thread's class is never
    /// touched; like every other thread of the process it is moved off the control core.
    /// Returns the steps run.
    pub fn run(&mut self, steps: u64, stop: &AtomicBool) -> Result<u64, PipelineError> {
        let plan = self.control.spec.cores.clone();
        // Threads this crate did not start (a library's, the caller's) leave the control core too.
        threads::keep_off_control_core(&plan);
        let control = &mut self.control;
        let (ran, status, census) = std::thread::scope(|scope| {
            std::thread::Builder::new()
                .name("mowam-control".into())
                .spawn_scoped(scope, move || {
                    let status = threads::apply(ThreadRole::Control, &plan);
                    if let Some(p) = profiling::global() {
                        p.register_current_thread();
                    }
                    let ran = control.run(steps, stop);
                    // Every thread of the episode is still running: see what each really got.
                    (ran, status, (threads::census(), threads::memory_status()))
                })
                .map_err(|e| {
                    PipelineError::Config(format!("cannot start the control thread: {e}"))
                })?
                .join()
                .map_err(|_| PipelineError::Config("the control thread panicked".into()))
        })?;
        self.rt = status;
        (self.threads, self.memory) = census;
        Ok(ran)
    }

    /// Stops the threads (the robot thread sends a final hold) and collects the report; the
    /// first failure of any thread is returned as it was raised.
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
        let cameras = self
            .capture
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        if let Some(f) = self.control.core.fault() {
            return Err(PipelineError::Tracking(f));
        }
        if let Some(e) = s.failure.lock().ok().and_then(|mut f| f.take()) {
            return Err(e);
        }
        let c = &self.control;
        Ok(RunReport {
            steps,
            executor: c.core.counters(),
            chunks_produced: latencies.len() as u64,
            latencies_ms: latencies,
            delay_p95_steps: c.core.delay_p95(),
            deadline_misses: c.deadline_misses,
            jitter: c.jitter.clone(),
            safety: c.core.safety_counts(),
            tracking_error_m: c.core.tracking_error(),
            stale_observations: s.stale.load(Ordering::Relaxed),
            commands_dropped: s.commands_dropped.load(Ordering::Relaxed),
            wall,
            threads: std::mem::take(&mut self.threads),
            memory: self.memory,
            cameras,
        })
    }
}
