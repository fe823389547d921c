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
}

impl WatchedArm {
    /// Watches `io` (just reset) for `task`; the returned atomic holds the first successful
    /// tick, or [`NOT_DONE`].
    pub fn new(io: SimArmIo, task: Task) -> Result<(Self, Arc<AtomicU64>), TaskError> {
        let monitor = TaskMonitor::new(task, io.sim())?;
        let done_tick = Arc::new(AtomicU64::new(NOT_DONE));
        Ok((
            Self {
                io,
                monitor,
                done_tick: done_tick.clone(),
            },
            done_tick,
        ))
    }
}

/// The first successful tick in `done`, if any.
pub fn done_tick(done: &AtomicU64) -> Option<u64> {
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
        Ok(())
    }

    fn state(&self) -> ArmState {
        self.io.state()
    }
}
