//! What the loop records, in one place for both modes.

use super::{safety::SafetyEvents, Play, Produced, SafetyEvent};
use crate::{
    record::{ActionSource, ChunkInput, Images, Record, RecordSender, SafetyKind},
    robot::Command,
};

fn kind(e: SafetyEvent) -> SafetyKind {
    match e {
        SafetyEvent::DeltaClipped => SafetyKind::DeltaClipped,
        SafetyEvent::WorkspaceClipped => SafetyKind::WorkspaceClipped,
        SafetyEvent::GripperClipped => SafetyKind::GripperClipped,
        SafetyEvent::NonFinite => SafetyKind::NonFinite,
        SafetyEvent::WrongLength => SafetyKind::WrongLength,
    }
}

/// Records the executed command and any safety events of one tick. Allocation-free.
pub(crate) fn tick(
    rec: &RecordSender,
    step: u64,
    time_ns: u64,
    play: &Play,
    command: &Command,
    events: SafetyEvents,
) {
    let (values, len) = match command {
        Command::Action { values, len } => (*values, *len),
        Command::Hold => ([0.0; 16], 0),
    };
    let source = match (play, command) {
        (Play::Action { chunk, index, .. }, Command::Action { .. }) => ActionSource::Chunk {
            chunk_id: *chunk,
            index: *index as u32,
        },
        _ => ActionSource::Hold,
    };
    if let Ok(r) = Record::action(step, time_ns, &values[..len], source) {
        let _ = rec.try_record(r);
    }
    for e in events.iter() {
        let _ = rec.try_record(Record::Safety {
            step,
            time_ns,
            kind: kind(e),
            detail: [0.0; 4],
        });
    }
    if matches!(play, Play::Hold(super::HoldReason::Starved)) {
        let _ = rec.try_record(Record::Safety {
            step,
            time_ns,
            kind: SafetyKind::ChunkLate,
            detail: [0.0; 4],
        });
    }
}

/// Records a produced chunk with every candidate and the observation it was computed from
/// (its images on `/mowam/chunk/input/<view>`), so that `replay` can compute it again.
/// `frames` are the input's per-view exposure times and sequence numbers.
pub(crate) fn chunk(
    rec: &RecordSender,
    p: &Produced,
    time_ns: u64,
    motion_views: &[String],
    input: (&crate::policy::Observation, Vec<(u64, u64)>, &[String]),
) {
    let c = &p.chunk;
    let (obs, frames, views) = input;
    let (_, h, w, _) = obs.images.dim();
    let has_motion = c.motion.shape()[1] != 0;
    let _ = rec.try_record(Record::Chunk {
        chunk_id: p.buf.id,
        obs_step: p.buf.obs_step,
        time_ns,
        candidates: c.candidates_action.shape()[0] as u32,
        chosen: c.chosen as u32,
        scores: c.scores.as_ref().map(|s| s.to_vec()).unwrap_or_default(),
        action: c.action.iter().copied().collect(),
        motion: c.motion.iter().copied().collect(),
        horizon: c.action.nrows() as u32,
        action_dim: c.action.ncols() as u32,
        // A policy server that gives actions only predicts no motion.
        motion_views: if has_motion {
            motion_views.to_vec()
        } else {
            Vec::new()
        },
        latency_ms: (p.latency.as_secs_f64() * 1e3) as f32,
        candidates_action: c.candidates_action.iter().copied().collect(),
        candidates_motion: if has_motion && c.candidates_motion.shape()[2] != 0 {
            c.candidates_motion.iter().copied().collect()
        } else {
            Vec::new()
        },
        noise_seed: p.noise_seed,
        delay_steps: p.delay,
        input: Some(ChunkInput {
            state: obs.state.iter().copied().collect(),
            frames,
            images: Images {
                views: views.to_vec(),
                height: h as u32,
                width: w as u32,
                data: obs.images.iter().copied().collect(),
            },
        }),
    });
}

/// Records an observation (images only every `image_every`th, as the sender decides), each
/// view's image stamped with its exposure time.
pub(crate) fn observation(
    rec: &RecordSender,
    step: u64,
    time_ns: u64,
    obs: &crate::policy::Observation,
    stamps: &[crate::camera::FrameStamp],
    views: &[String],
    keypoints: Vec<(String, [f32; 6])>,
) {
    let (_, h, w, _) = obs.images.dim();
    let frames = || {
        stamps
            .iter()
            .map(|s| (s.exposure.as_nanos() as u64, s.sequence))
            .collect()
    };
    let _ = rec.record_observation(
        step,
        time_ns,
        obs.state.as_slice().unwrap_or(&[]),
        frames(),
        keypoints,
        || {
            Some(Images {
                views: views.to_vec(),
                height: h as u32,
                width: w as u32,
                data: obs.images.iter().copied().collect(),
            })
        },
    );
}
