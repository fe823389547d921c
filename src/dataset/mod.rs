//! Datasets for training elsewhere: the LeRobot v3.0 layout (docs/lerobot.md).
//!
//! ```text
//!  collect dir (meta.json + episode_*.npz) ─┐
//!  --record run.mcap (read_recording) ──────┤ source: episodes of (state, action, images, task)
//!  collect --format lerobot (in memory) ────┘
//!                                           ▼
//!               LeRobotWriter: one ffmpeg per camera (lossless H.264, stdin rawvideo),
//!               frame rows, episode rows, tasks, stats ─► a temporary directory beside OUT,
//!               renamed to OUT only when everything is written
//! ```
//!
//! Nothing here panics on bad input: every problem is a [`DatasetError`] naming the file and
//! what is wrong.

mod lerobot;
mod parquet_table;
mod source;
mod video;

use std::path::PathBuf;

pub use lerobot::{
    DatasetSpec, EpisodeFrames, ExportSummary, LeRobotWriter, ACTION_NAMES, CODEBASE_VERSION,
    STATE_NAMES,
};
pub use source::{export, ExportReport, ExportRequest, InputKind, COLLECT_ROBOT, RECORDING_ROBOT};
pub use video::{FFMPEG_ENV, VIDEO_CODEC};

/// What can go wrong while exporting a dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// An input file or directory cannot be used: it names the file and what is wrong.
    #[error("{}: {problem}", path.display())]
    Input {
        /// The file or directory read.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// The request cannot be carried out as given (a missing flag, a bad value).
    #[error("{0}")]
    Request(String),
    /// The output directory cannot be used or written.
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// Writing a file of the dataset failed (a full disk, a closed pipe to ffmpeg).
    #[error("writing {}: {problem}", path.display())]
    Write {
        /// The file being written.
        path: PathBuf,
        /// What failed.
        problem: String,
    },
    /// The `ffmpeg` tool that encodes the camera videos is missing or failed.
    #[error("{0}")]
    Ffmpeg(String),
}

impl DatasetError {
    pub(crate) fn input(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Self::Input {
            path: path.into(),
            problem: problem.into(),
        }
    }

    pub(crate) fn write(path: impl Into<PathBuf>, problem: impl std::fmt::Display) -> Self {
        Self::Write {
            path: path.into(),
            problem: problem.to_string(),
        }
    }
}
