//! What gets recorded: one [`Record`] per event, sent to the writer thread.
//!
//! The variants sent from the real-time control thread ([`Record::Action`], [`Record::Safety`],
//! [`Record::Link`]) are fixed-size: building, sending and dropping them never touches the heap.
//! The others carry vectors and strings and come from threads that may allocate (the observation
//! thread, the policy thread, the run loop's start and end).

use super::RecordError;

/// The widest action a [`Record::Action`] holds; wider arms need a bigger constant.
pub const MAX_ACTION_DIM: usize = 16;

/// One recorded event. `time_ns` is the run clock: monotonic nanoseconds since the run started
/// (the caller's clock, so simulated runs record simulated time). It becomes the MCAP log and
/// publish time.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// An observation's proprioceptive state and, every `image_every`th observation, its images.
    Observation {
        /// Control step the observation belongs to.
        step: u64,
        /// Run clock, ns.
        time_ns: u64,
        /// Proprioceptive state.
        state: Vec<f32>,
        /// Per view, in the bundle's order: the frame's exposure time (run clock, ns) and its
        /// source's sequence number.
        frames: Vec<(u64, u64)>,
        /// Camera images, when this observation's images are recorded.
        images: Option<Images>,
        /// Projected fingertips and palm per view, `(view, [left_x, left_y, right_x, right_y,
        /// palm_x, palm_y])` in pixels, where the camera source knows them (the simulator);
        /// empty otherwise.
        keypoints: Vec<(String, [f32; 6])>,
    },
    /// A policy chunk: the verifier's choice among the candidates and what it predicts.
    Chunk {
        /// Sequence number of the chunk in this run.
        chunk_id: u64,
        /// Step of the observation the chunk was computed from.
        obs_step: u64,
        /// Run clock when the chunk became available, ns.
        time_ns: u64,
        /// Number of sampled candidates (K).
        candidates: u32,
        /// Index of the chosen candidate.
        chosen: u32,
        /// Verifier score of each candidate.
        scores: Vec<f32>,
        /// The chosen action chunk, `[horizon, action_dim]` row-major.
        action: Vec<f32>,
        /// Predicted keypoint motion, `[horizon, motion_views.len(), D]` row-major.
        motion: Vec<f32>,
        /// Chunk length in steps (H).
        horizon: u32,
        /// Action width (A).
        action_dim: u32,
        /// Camera views the motion is predicted for.
        motion_views: Vec<String>,
        /// Policy latency for this chunk, ms.
        latency_ms: f32,
        /// Every candidate's actions, `[candidates, horizon, action_dim]` row-major.
        candidates_action: Vec<f32>,
        /// Every candidate's motion, `[candidates, horizon, motion_views.len(), D]` row-major
        /// (empty when the policy gave none).
        candidates_motion: Vec<f32>,
        /// Seed of the chunk's initial noise (`Noise::Seeded`), so a replay draws the same.
        noise_seed: u64,
        /// Inference delay in control steps the producer was given (the frozen prefix when
        /// inpainting).
        delay_steps: u32,
        /// What the policy saw, when recorded (every chunk of a run; [`crate::record`] docs).
        input: Option<ChunkInput>,
    },
    /// The action the control thread sent to the arm at one step.
    Action {
        /// Control step.
        step: u64,
        /// Run clock, ns.
        time_ns: u64,
        /// The action; only the first `len` values are meaningful.
        action: [f32; MAX_ACTION_DIM],
        /// Number of values used in `action`.
        len: u8,
        /// Where the action came from.
        source: ActionSource,
    },
    /// A safety filter stepped in.
    Safety {
        /// Control step.
        step: u64,
        /// Run clock, ns.
        time_ns: u64,
        /// What the filter did.
        kind: SafetyKind,
        /// Kind-specific numbers (e.g. requested and allowed magnitude); unused slots are 0.
        detail: [f32; 4],
    },
    /// Something happened on the link to the arm.
    Link {
        /// Run clock, ns.
        time_ns: u64,
        /// What happened.
        kind: LinkEvent,
        /// Kind-specific counter (e.g. frames rejected so far).
        counter: u64,
    },
    /// An episode starts: the recorder puts the episode's clock after the last one's (each
    /// episode's run clock starts at 0), so the file's times keep increasing.
    Episode {
        /// Episode index in the run, from 0.
        index: u32,
        /// The episode's scene seed.
        seed: u64,
    },
    /// A line of text for Foxglove's Log panel.
    Log {
        /// Run clock, ns.
        time_ns: u64,
        /// Severity.
        level: LogLevel,
        /// The message.
        text: String,
    },
    /// End-of-run summary (any JSON; a non-object is wrapped as `{"value": ...}`).
    Summary {
        /// Run clock, ns.
        time_ns: u64,
        /// The summary.
        summary: serde_json::Value,
    },
}

impl Record {
    /// Builds a [`Record::Action`] from a slice, without allocating.
    pub fn action(
        step: u64,
        time_ns: u64,
        values: &[f32],
        source: ActionSource,
    ) -> Result<Self, RecordError> {
        if values.len() > MAX_ACTION_DIM {
            return Err(RecordError::ActionTooWide {
                len: values.len(),
                max: MAX_ACTION_DIM,
            });
        }
        let mut action = [0.0; MAX_ACTION_DIM];
        action[..values.len()].copy_from_slice(values);
        Ok(Self::Action {
            step,
            time_ns,
            action,
            // Fits: at most MAX_ACTION_DIM (16).
            len: values.len() as u8,
            source,
        })
    }

    /// The record's run-clock time, ns.
    pub fn time_ns(&self) -> u64 {
        match self {
            Self::Observation { time_ns, .. }
            | Self::Chunk { time_ns, .. }
            | Self::Action { time_ns, .. }
            | Self::Safety { time_ns, .. }
            | Self::Link { time_ns, .. }
            | Self::Log { time_ns, .. }
            | Self::Summary { time_ns, .. } => *time_ns,
            Self::Episode { .. } => 0,
        }
    }

    /// Moves every time in the record (log time, exposures) `offset` ns later: an episode's
    /// clock onto the recording's.
    pub(crate) fn shift_time(&mut self, offset: u64) {
        if offset == 0 {
            return;
        }
        let shift_frames = |frames: &mut Vec<(u64, u64)>| {
            frames
                .iter_mut()
                .for_each(|f| f.0 = f.0.saturating_add(offset));
        };
        match self {
            Self::Observation {
                time_ns, frames, ..
            } => {
                *time_ns = time_ns.saturating_add(offset);
                shift_frames(frames);
            }
            Self::Chunk { time_ns, input, .. } => {
                *time_ns = time_ns.saturating_add(offset);
                if let Some(i) = input {
                    shift_frames(&mut i.frames);
                }
            }
            Self::Action { time_ns, .. }
            | Self::Safety { time_ns, .. }
            | Self::Link { time_ns, .. }
            | Self::Log { time_ns, .. }
            | Self::Summary { time_ns, .. } => *time_ns = time_ns.saturating_add(offset),
            Self::Episode { .. } => {}
        }
    }

    /// Whether this record owns no heap memory, so the real-time thread may send and drop it.
    pub fn is_fixed_size(&self) -> bool {
        matches!(
            self,
            Self::Action { .. } | Self::Safety { .. } | Self::Link { .. } | Self::Episode { .. }
        )
    }
}

/// The observation a chunk was computed from.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkInput {
    /// Proprioceptive state, raw units.
    pub state: Vec<f32>,
    /// Per view: exposure time (run clock, ns) and source sequence number.
    pub frames: Vec<(u64, u64)>,
    /// The images, written to `/mowam/chunk/input/<view>`.
    pub images: Images,
}

/// Camera images of one observation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Images {
    /// View names, one per image; each becomes the topic `/mowam/camera/<view>`.
    pub views: Vec<String>,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
    /// RGB bytes, `[views, height, width, 3]` row-major.
    pub data: Vec<u8>,
}

/// Where an executed action came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionSource {
    /// Row `index` of chunk `chunk_id`.
    Chunk {
        /// The chunk's sequence number.
        chunk_id: u64,
        /// Row within the chunk.
        index: u32,
    },
    /// No chunk row was due (e.g. the next chunk is late): the arm holds its last target.
    Hold,
}

/// What a safety filter did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum SafetyKind {
    /// A step's change was larger than allowed and was clipped.
    DeltaClipped,
    /// A target outside the workspace box was clipped to it.
    WorkspaceClipped,
    /// A gripper command outside its range was clipped.
    GripperClipped,
    /// A NaN or infinite value was replaced (the step held instead).
    NonFinite,
    /// The action had the wrong length for the arm (the step held instead).
    WrongLength,
    /// The chunk being executed ran out before the next one arrived.
    ChunkLate,
    /// The run was stopped for safety.
    EmergencyStop,
}

impl SafetyKind {
    /// The name written to the recording.
    pub fn name(self) -> &'static str {
        match self {
            Self::DeltaClipped => "delta_clipped",
            Self::WorkspaceClipped => "workspace_clipped",
            Self::GripperClipped => "gripper_clipped",
            Self::NonFinite => "non_finite",
            Self::WrongLength => "wrong_length",
            Self::ChunkLate => "chunk_late",
            Self::EmergencyStop => "emergency_stop",
        }
    }
}

/// An event on the link to the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum LinkEvent {
    /// The link came up.
    Connected,
    /// The link went down.
    Lost,
    /// The link came back after being lost.
    Reconnected,
    /// A frame failed its checks and was discarded.
    FrameRejected,
    /// The other side missed a heartbeat.
    HeartbeatMissed,
    /// State feedback that cannot be used (non-finite, wrong joint count).
    BadFeedback,
    /// The controller reported a fault.
    Fault,
}

impl LinkEvent {
    /// The name written to the recording.
    pub fn name(self) -> &'static str {
        match self {
            Self::Connected => "connected",
            Self::Lost => "lost",
            Self::Reconnected => "reconnected",
            Self::FrameRejected => "frame_rejected",
            Self::HeartbeatMissed => "heartbeat_missed",
            Self::BadFeedback => "bad_feedback",
            Self::Fault => "fault",
        }
    }
}

/// Severity of a [`Record::Log`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum LogLevel {
    /// Detail for debugging.
    Debug,
    /// Normal operation.
    Info,
    /// Something unexpected that the run survived.
    Warn,
    /// Something failed.
    Error,
    /// The run cannot go on.
    Fatal,
}

impl LogLevel {
    /// The level number of Foxglove's `foxglove.Log` schema.
    pub fn foxglove_level(self) -> u8 {
        match self {
            Self::Debug => 1,
            Self::Info => 2,
            Self::Warn => 3,
            Self::Error => 4,
            Self::Fatal => 5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_fills_and_rejects_too_wide() {
        let r = Record::action(3, 7, &[1.0, 2.0], ActionSource::Hold).unwrap();
        match r {
            Record::Action { action, len, .. } => {
                assert_eq!(len, 2);
                assert_eq!(&action[..3], &[1.0, 2.0, 0.0]);
            }
            other => panic!("not an action: {other:?}"),
        }
        assert!(r.is_fixed_size());
        assert_eq!(r.time_ns(), 7);
        let wide = [0.0; MAX_ACTION_DIM + 1];
        assert!(matches!(
            Record::action(0, 0, &wide, ActionSource::Hold),
            Err(RecordError::ActionTooWide { len: 17, max: 16 })
        ));
    }
}
