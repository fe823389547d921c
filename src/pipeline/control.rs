//! One control tick, written once: the real-time control thread and the virtual-time loop
//! both drive a [`ControlCore`].
//!
//! Per tick: chunks that arrived take over (their delay feeds the latency tracker), faded
//! chunks retire, the next chunk is requested when the schedule says so, the executor plays
//! an action or holds, the tracking monitor compares the arm with its last target, and the
//! safety layer turns the action into the command the robot gets. Allocation-free.

use super::{
    executor::{ChunkBuf, Executor, ExecutorCounters, Play},
    safety::{self, SafetyCounts, SafetyEvents, TrackingFault, TrackingMonitor},
    schedule, PipelineConfig, SafetyConfig, Timing,
};
use crate::robot::{ArmState, Command, MAX_ACTION_DIM};

/// What one tick decided.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TickOut {
    /// What the executor played.
    pub(crate) play: Play,
    /// What the robot gets.
    pub(crate) command: Command,
    /// What the safety layer did.
    pub(crate) events: SafetyEvents,
    /// Request the next chunk now, with this p95 delay (steps) for its guidance.
    pub(crate) request: Option<u32>,
}

/// The control state shared by both modes.
pub(crate) struct ControlCore {
    timing: Timing,
    safety: SafetyConfig,
    request_margin: u32,
    executor: Executor,
    tracker: schedule::LatencyTracker,
    tracking: TrackingMonitor,
    counts: SafetyCounts,
    action: Vec<f32>,
    outstanding: bool,
    initial_delay: u32,
    fault: Option<TrackingFault>,
}

impl ControlCore {
    /// A core for chunks of `action_dim` actions; `initial_delay` (steps) stands in for the
    /// measured p95 until chunks have arrived.
    pub(crate) fn new(
        timing: Timing,
        config: &PipelineConfig,
        safety: SafetyConfig,
        action_dim: usize,
        initial_delay: u32,
    ) -> Self {
        Self {
            timing,
            safety,
            request_margin: config.request_margin,
            executor: Executor::new(config.transition, config.blend_steps),
            tracker: schedule::LatencyTracker::new(),
            tracking: TrackingMonitor::new(&safety, timing.period),
            counts: SafetyCounts::default(),
            action: vec![0.0; action_dim],
            outstanding: false,
            initial_delay,
            fault: None,
        }
    }

    /// A chunk arrived at `step`; what it replaces goes to `retire`.
    pub(crate) fn accept(&mut self, buf: ChunkBuf, step: u64, mut retire: impl FnMut(ChunkBuf)) {
        self.tracker
            .record(step.saturating_sub(buf.obs_step) as u32);
        self.outstanding = false;
        for retired in self.executor.accept(buf, step).into_iter().flatten() {
            retire(retired);
        }
    }

    /// Runs tick `step` against the latest arm state. `hold` forces a hold (another part of
    /// the pipeline failed).
    pub(crate) fn tick(
        &mut self,
        step: u64,
        state: &ArmState,
        hold: bool,
        retire: impl FnOnce(ChunkBuf),
    ) -> TickOut {
        if let Some(faded) = self.executor.retire_faded(step) {
            retire(faded);
        }
        let d95 = self.delay_p95();
        let request = (!self.outstanding
            && schedule::should_request(
                step,
                self.executor.active().map(|c| c.obs_step),
                self.timing.execute,
                self.timing.horizon,
                d95,
                self.request_margin,
            ))
        .then_some(d95);
        if request.is_some() {
            self.outstanding = true;
        }
        let play = self.executor.tick(step, &mut self.action);
        if !state.delivering {
            self.tracking.pause();
        } else if self.fault.is_none() {
            if let Err(f) = self.tracking.check(state.ee_position) {
                self.fault = Some(f);
            }
        }
        let (command, events) = if hold || self.fault.is_some() {
            (Command::Hold, SafetyEvents::default())
        } else {
            let t0 = std::time::Instant::now();
            let r = self.command(&play, state);
            crate::profiling::record(
                crate::profiling::Stage::Safety,
                t0,
                std::time::Instant::now(),
            );
            r
        };
        TickOut {
            play,
            command,
            events,
            request,
        }
    }

    fn command(&mut self, play: &Play, state: &ArmState) -> (Command, SafetyEvents) {
        if matches!(play, Play::Hold(_)) {
            return (Command::Hold, SafetyEvents::default());
        }
        let mut values = [0.0f32; MAX_ACTION_DIM];
        let len = self.action.len();
        // Longer actions are refused by bundle validation; never truncate one silently.
        let (verdict, events) = if len > MAX_ACTION_DIM {
            safety::check(&self.safety, &mut [], state.ee_position)
        } else {
            values[..len].copy_from_slice(&self.action);
            safety::check(&self.safety, &mut values[..len], state.ee_position)
        };
        self.counts.add(events);
        match verdict {
            safety::Verdict::Send => {
                if state.delivering {
                    self.tracking.commanded(state.ee_position, &values[..len]);
                }
                (Command::Action { values, len }, events)
            }
            safety::Verdict::Hold => (Command::Hold, events),
        }
    }

    /// The p95 inference delay in steps (the initial estimate before any chunk arrived).
    pub(crate) fn delay_p95(&self) -> u32 {
        self.tracker.p95().unwrap_or(self.initial_delay)
    }

    /// The arm stopped following its commands (the run must stop, holding).
    pub(crate) fn fault(&self) -> Option<TrackingFault> {
        self.fault
    }

    /// Executor counters.
    pub(crate) fn counters(&self) -> ExecutorCounters {
        self.executor.counters()
    }

    /// Largest distance between the measured and the commanded position so far (m).
    pub(crate) fn tracking_error(&self) -> f32 {
        self.tracking.largest_error()
    }

    /// Safety events so far.
    pub(crate) fn safety_counts(&self) -> SafetyCounts {
        self.counts
    }
}
