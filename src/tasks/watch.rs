//! The simulated arm with a task's success test run after every command, for `run` and
//! `eval`. The first successful tick is published through an atomic, so whoever started
//! the loop reads it without sharing a lock with the robot I/O thread.

use std::sync::{
    atomic::{AtomicU64, Ordering},
    Arc,
};

use super::{Task, TaskError, TaskMonitor};
use crate::robot::{sim::SimArmIo, Arm, ArmState, Command, RobotError};

/// The value of [`WatchedArm`]'s shared tick while the task is not done.
pub const NOT_DONE: u64 = u64::MAX;

/// A [`SimArmIo`] whose task success test runs after every applied command.
pub struct WatchedArm {
    io: SimArmIo,
    monitor: TaskMonitor,
    done_tick: Arc<AtomicU64>,
    best: Arc<AtomicU64>,
}

/// What a [`WatchedArm`] publishes: the first successful tick ([`NOT_DONE`] while not
/// done) and the best progress so far (f64 bits; see [`TaskMonitor::best_progress`]).
#[derive(Debug, Clone)]
pub struct Watch {
    done_tick: Arc<AtomicU64>,
    best: Arc<AtomicU64>,
}

impl Watch {
    /// The first successful tick, if any.
    pub fn done_tick(&self) -> Option<u64> {
        done_tick(&self.done_tick)
    }

    /// The best progress so far (m).
    pub fn best_progress(&self) -> f64 {
        f64::from_bits(self.best.load(Ordering::Acquire))
    }
}

impl WatchedArm {
    /// The simulator as it is now.
    pub fn sim(&self) -> &crate::sim::SimArm {
        self.io.sim()
    }

    /// Watches `io` (just reset) for `task`.
    pub fn new(io: SimArmIo, task: Task) -> Result<(Self, Watch), TaskError> {
        let monitor = TaskMonitor::new(task, io.sim())?;
        let watch = Watch {
            done_tick: Arc::new(AtomicU64::new(NOT_DONE)),
            best: Arc::new(AtomicU64::new(f64::NAN.to_bits())),
        };
        Ok((
            Self {
                io,
                monitor,
                done_tick: watch.done_tick.clone(),
                best: watch.best.clone(),
            },
            watch,
        ))
    }
}

fn done_tick(done: &AtomicU64) -> Option<u64> {
    Some(done.load(Ordering::Acquire)).filter(|&t| t != NOT_DONE)
}

impl Arm for WatchedArm {
    fn apply(&mut self, command: &Command) -> Result<(), RobotError> {
        self.io.apply(command)?;
        if self.monitor.update(self.io.sim()) {
            if let Some(t) = self.monitor.done_at() {
                self.done_tick.store(t, Ordering::Release);
            }
        }
        self.best
            .store(self.monitor.best_progress().to_bits(), Ordering::Release);
        Ok(())
    }

    fn state(&self) -> ArmState {
        self.io.state()
    }
}
