//! The stages a chunk and a control tick go through, as profiled.

/// `tracing` target of every stage span; the profiler listens to this target only.
pub const TARGET: &str = "mowam::stage";

/// One profiled stage. Span names are [`Stage::name`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// Camera frames into the observation buffer (observation thread).
    Capture,
    /// The inference worker waiting for a fresh observation after a request.
    ObservationWait,
    /// Observation and language tensors for ONNX Runtime (normalising, batching).
    Preprocess,
    /// The encoder graph (once per chunk).
    Encoder,
    /// One denoiser graph call (all K candidates).
    DenoiseStep,
    /// The verifier graph (K > 1).
    Verifier,
    /// Choosing the candidate and converting actions and motion to raw units.
    Decode,
    /// A whole chunk, from observation to decoded actions.
    Chunk,
    /// A remote policy's round trip: the observation sent, the chunk received (network
    /// and the server's inference).
    RemoteRoundTrip,
    /// A finished chunk waiting for the control thread to take it.
    HandoffWait,
    /// The safety layer on one command (control thread).
    Safety,
    /// Sending one command to the arm and reading its state (robot thread).
    RobotIo,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 12] = [
        Stage::Capture,
        Stage::ObservationWait,
        Stage::Preprocess,
        Stage::Encoder,
        Stage::DenoiseStep,
        Stage::Verifier,
        Stage::Decode,
        Stage::Chunk,
        Stage::RemoteRoundTrip,
        Stage::HandoffWait,
        Stage::Safety,
        Stage::RobotIo,
    ];

    /// The span name.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::ObservationWait => "observation_wait",
            Stage::Preprocess => "preprocess",
            Stage::Encoder => "encoder",
            Stage::DenoiseStep => "denoise_step",
            Stage::Verifier => "verifier",
            Stage::Decode => "decode",
            Stage::Chunk => "chunk",
            Stage::RemoteRoundTrip => "remote_round_trip",
            Stage::HandoffWait => "handoff_wait",
            Stage::Safety => "safety",
            Stage::RobotIo => "robot_io",
        }
    }

    /// The stage a span name stands for.
    pub fn from_name(name: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.name() == name)
    }

    /// Whether the stage is inside ONNX Runtime (a graph run).
    pub const fn in_runtime(self) -> bool {
        matches!(self, Stage::Encoder | Stage::DenoiseStep | Stage::Verifier)
    }
}

/// A span for `stage`: `stage_span!("encoder")` or with fields, `stage_span!("denoise_step", step = i)`.
#[macro_export]
macro_rules! stage_span {
    ($name:literal $(, $($fields:tt)*)?) => {
        ::tracing::info_span!(target: "mowam::stage", $name $(, $($fields)*)?)
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for s in Stage::ALL {
            assert_eq!(Stage::from_name(s.name()), Some(s));
        }
        assert_eq!(Stage::from_name("nothing"), None);
    }
}
