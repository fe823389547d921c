//! Language-conditioned tasks on the simulated arm: what each instruction asks, when it is
//! done (a success test on the scene), and a scripted expert that does it.
//!
//! ```text
//!  instruction text ─► Task ─► TaskMonitor (scene at reset) ─► success after every tick
//!                         └──► Expert (true object poses) ─► end-effector delta actions
//! ```
//!
//! Object positions are drawn at every reset, and every scene holds all three objects, so
//! a policy needs the images to know where to go and the instruction to know which object.
//! "Left" is the robot's left: +y of the base frame (the right of the agentview image,
//! which looks back at the arm).

pub mod accuracy;
mod expert;
pub mod stats;
mod watch;

pub use expert::Expert;
pub use watch::{Watch, WatchedArm, NOT_DONE};

use crate::sim::{SimArm, SimError};

/// Distance (m) from the reach point within which a reach task counts as done.
pub const REACH_TOLERANCE: f64 = 0.03;
/// Height (m) of the reach point above the object's top.
pub const REACH_HEIGHT: f64 = 0.03;
/// How far (m) toward +y the block must move for the push task.
pub const PUSH_DISTANCE: f64 = 0.06;
/// How far (m) above its height at reset the held cube's centre must be for the pick task:
/// its own height, so the cube's bottom is well clear of the table, not just closed on.
pub const LIFT_HEIGHT: f64 = 0.05;
/// Height (m) of the TCP when pushing in [`TaskMonitor::staged_value`]: the closed fingers
/// overlap the block's side (as the scripted expert pushes).
pub const PUSH_HEIGHT: f64 = 0.02;
/// Gap (m) between the block's −y face and the push point of [`TaskMonitor::staged_value`].
pub const PUSH_SIDE_GAP: f64 = 0.01;
/// Height (m) of the TCP (the fingertips) at the grasp point of [`TaskMonitor::staged_value`]
/// (where the scripted expert closes on the cube).
pub const GRASP_HEIGHT: f64 = 0.015;
/// What holding the cube adds in [`TaskMonitor::staged_value`] (m): more than any distance
/// in the workspace, so every held scene ranks above every unheld one.
pub const HELD_BONUS: f64 = 1.0;

/// A task and its instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Task {
    /// Bring the gripper centre just above the red cube.
    ReachRedCube,
    /// Bring the gripper centre just above the green ball.
    ReachGreenBall,
    /// Push the blue block at least [`PUSH_DISTANCE`] toward the robot's left (+y).
    PushBlueBlockLeft,
    /// Grasp the red cube and lift it at least [`LIFT_HEIGHT`] while holding it.
    PickUpRedCube,
}

/// A task-level failure: an unknown task, or a scene without the task's object.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TaskError {
    /// The text names no known task.
    #[error("unknown task {given:?}; known tasks: {}", known_list())]
    Unknown {
        /// What was asked for.
        given: String,
    },
    /// The scene has no object of that name.
    #[error("the scene has no {name:?}, which task {task:?} needs; use the default objects")]
    MissingObject {
        /// Object name.
        name: &'static str,
        /// Task text.
        task: &'static str,
    },
    /// The simulator refused something.
    #[error("simulator: {0}")]
    Sim(#[from] SimError),
    /// A request that cannot work (counts, paths, options).
    #[error("{0}")]
    Request(String),
    /// An output path cannot be used, or a file could not be written whole.
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// A file could not be written or read.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The LeRobot dataset (`collect --format lerobot`) could not be written.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
}

fn known_list() -> String {
    Task::ALL
        .iter()
        .map(|t| format!("{:?}", t.text()))
        .collect::<Vec<_>>()
        .join(", ")
}

impl Task {
    /// Every task, in a fixed order (new tasks go at the end: indices are stable).
    pub const ALL: [Task; 4] = [
        Task::ReachRedCube,
        Task::PushBlueBlockLeft,
        Task::ReachGreenBall,
        Task::PickUpRedCube,
    ];

    /// The instruction text (as listed in the bundle).
    pub fn text(self) -> &'static str {
        match self {
            Task::ReachRedCube => "reach the red cube",
            Task::ReachGreenBall => "reach the green ball",
            Task::PushBlueBlockLeft => "push the blue block to the left",
            Task::PickUpRedCube => "pick up the red cube",
        }
    }

    /// The task for an instruction text or a short name (`reach-red-cube`...).
    pub fn parse(text: &str) -> Result<Task, TaskError> {
        let norm = text.trim().to_lowercase().replace(['-', '_'], " ");
        Task::ALL
            .into_iter()
            .find(|t| t.text() == norm || t.text().replace("the ", "") == norm)
            .ok_or_else(|| TaskError::Unknown {
                given: text.to_string(),
            })
    }

    /// Name of the object the task is about.
    pub fn object(self) -> &'static str {
        match self {
            Task::ReachRedCube | Task::PickUpRedCube => "red cube",
            Task::ReachGreenBall => "green ball",
            Task::PushBlueBlockLeft => "blue block",
        }
    }

    /// Control steps an episode of this task gets (at 20 Hz), in collection and evaluation.
    pub fn episode_steps(self) -> u64 {
        match self {
            Task::ReachRedCube | Task::ReachGreenBall => 100,
            Task::PushBlueBlockLeft => 140,
            // The expert lifts the cube in 45-60 ticks (at most about 75); the rest is
            // slack for a slower learned policy.
            Task::PickUpRedCube => 150,
        }
    }

    /// Index of the task's object in the sim's scene.
    pub fn object_index(self, sim: &SimArm) -> Result<usize, TaskError> {
        sim.objects()
            .iter()
            .position(|o| o.name == self.object())
            .ok_or(TaskError::MissingObject {
                name: self.object(),
                task: self.text(),
            })
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.text())
    }
}

/// The point (base frame) a reach task brings the TCP to: above the object's top.
pub fn reach_point(sim: &SimArm, object: usize) -> [f64; 3] {
    let o = &sim.objects()[object];
    let top = o.shape.support(&o.pose.rotation, &nalgebra::Vector3::z());
    let c = o.pose.translation.vector;
    [c.x, c.y, c.z + top + REACH_HEIGHT]
}

/// Watches one episode: remembers the scene at reset and says whether the task is done.
/// Success is latched: once done, the episode counts as a success.
#[derive(Debug, Clone)]
pub struct TaskMonitor {
    task: Task,
    object: usize,
    start_y: f64,
    start_z: f64,
    done_at: Option<u64>,
    best: f64,
}

impl TaskMonitor {
    /// Starts watching `sim` (just reset) for `task`.
    pub fn new(task: Task, sim: &SimArm) -> Result<Self, TaskError> {
        let object = task.object_index(sim)?;
        Ok(Self {
            task,
            object,
            start_y: sim.objects()[object].pose.translation.y,
            start_z: sim.objects()[object].pose.translation.z,
            done_at: None,
            best: f64::NAN,
        })
    }

    /// How far the task is now, in metres: the TCP's distance to the reach point (reach
    /// tasks), how far the block has moved toward +y (push), or how far the cube's centre
    /// is above its height at reset (pick). The lift is not clamped at zero: a held cube
    /// pressed below its resting height (held objects pass through the table) reads
    /// negative.
    pub fn progress(&self, sim: &SimArm) -> f64 {
        match self.task {
            Task::ReachRedCube | Task::ReachGreenBall => {
                let p = reach_point(sim, self.object);
                let tcp = sim.tcp_pose().translation.vector;
                (tcp - nalgebra::Vector3::from(p)).norm()
            }
            Task::PushBlueBlockLeft => sim.objects()[self.object].pose.translation.y - self.start_y,
            Task::PickUpRedCube => sim.objects()[self.object].pose.translation.z - self.start_z,
        }
    }

    /// Whether the scene now meets the task's success test.
    pub fn is_done_now(&self, sim: &SimArm) -> bool {
        let progress = self.progress(sim);
        match self.task {
            Task::ReachRedCube | Task::ReachGreenBall => progress < REACH_TOLERANCE,
            Task::PushBlueBlockLeft => {
                !sim.objects()[self.object].grasped && progress >= PUSH_DISTANCE
            }
            Task::PickUpRedCube => sim.objects()[self.object].grasped && progress >= LIFT_HEIGHT,
        }
    }

    /// Checks the scene after a tick; returns whether the episode has succeeded so far.
    pub fn update(&mut self, sim: &SimArm) -> bool {
        let progress = self.progress(sim);
        let better = match self.task {
            Task::PushBlueBlockLeft | Task::PickUpRedCube => progress > self.best,
            _ => progress < self.best,
        };
        if better || self.best.is_nan() {
            self.best = progress;
        }
        if self.done_at.is_none() && self.is_done_now(sim) {
            self.done_at = Some(sim.tick());
        }
        self.done_at.is_some()
    }

    /// The scene's value for comparing candidate chunks (higher is better), in metres: the
    /// [`progress`](Self::progress) of a one-stage task, with the stage before it made visible
    /// for the two whose progress stays zero until contact.
    ///
    /// - reach: minus the TCP's distance to the reach point;
    /// - push: the block's displacement toward +y minus half the TCP's distance to the
    ///   block's push side (the point [`PUSH_SIDE_GAP`] behind its −y face, at
    ///   [`PUSH_HEIGHT`]), so that before the block moves, closer to pushing is better;
    /// - pick: while the cube is not held, minus the TCP's distance to the grasp point (the
    ///   cube's centre at [`GRASP_HEIGHT`]); held, [`HELD_BONUS`] plus the lift, above any
    ///   unheld scene.
    ///
    /// Without the approach terms every candidate of a chunk before contact has the same
    /// value, which leaves a greedy one-chunk oracle nothing to choose by and a verifier
    /// trained on its outcomes nothing to learn from in most pick and push chunks.
    pub fn staged_value(&self, sim: &SimArm) -> f64 {
        let tcp = sim.tcp_pose().translation.vector;
        let o = &sim.objects()[self.object];
        let c = o.pose.translation.vector;
        match self.task {
            Task::ReachRedCube | Task::ReachGreenBall => -self.progress(sim),
            Task::PushBlueBlockLeft => {
                let half_y = o.shape.support(&o.pose.rotation, &nalgebra::Vector3::y());
                let side = nalgebra::Vector3::new(c.x, c.y - half_y - PUSH_SIDE_GAP, PUSH_HEIGHT);
                self.progress(sim) - 0.5 * (tcp - side).norm()
            }
            Task::PickUpRedCube if o.grasped => HELD_BONUS + self.progress(sim),
            Task::PickUpRedCube => -(tcp - nalgebra::Vector3::new(c.x, c.y, GRASP_HEIGHT)).norm(),
        }
    }

    /// The best [`progress`](Self::progress) seen by [`update`](Self::update): the
    /// closest approach (reach), the furthest push or the highest lift (m); NaN before the
    /// first update.
    pub fn best_progress(&self) -> f64 {
        self.best
    }

    /// The tick at which the task was first done, if it was.
    pub fn done_at(&self) -> Option<u64> {
        self.done_at
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_texts_and_short_names() {
        for t in Task::ALL {
            assert_eq!(Task::parse(t.text()).unwrap(), t);
        }
        assert_eq!(Task::parse("reach-red-cube").unwrap(), Task::ReachRedCube);
        assert_eq!(
            Task::parse("pick-up-red-cube").unwrap(),
            Task::PickUpRedCube
        );
        assert_eq!(Task::ALL[3], Task::PickUpRedCube, "existing indices moved");
        let e = Task::parse("fly away").unwrap_err().to_string();
        assert!(
            e.contains("fly away") && e.contains("reach the red cube"),
            "{e}"
        );
    }
}
