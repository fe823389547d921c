//! The simulator's cameras: every view rendered from the latest snapshot of the simulated arm
//! (or of the twin that follows a real arm's measured joints), exposed at the capture time.

use std::{sync::Arc, time::Duration};

use crossbeam_queue::ArrayQueue;

use super::{rig::ViewCounters, CameraError, Cameras, FrameStamp, SourceCounters};
use crate::{
    rt::Clock,
    sim::{SimArm, SimSnapshot},
};

/// Renders a [`SimArm`] as it is after the latest snapshot the arm side published.
pub struct SimCameras {
    current: SimArm,
    snapshots: Arc<ArrayQueue<SimSnapshot>>,
    /// `true` for a serial robot's stand-in (the scene is the simulator's, the arm the real
    /// one's joints).
    twin: bool,
    sequence: u64,
}

impl SimCameras {
    /// Cameras on `arm`, following the snapshots pushed into `snapshots`.
    pub fn new(arm: SimArm, snapshots: Arc<ArrayQueue<SimSnapshot>>, twin: bool) -> SimCameras {
        SimCameras {
            current: arm,
            snapshots,
            twin,
            sequence: 0,
        }
    }

    fn source_name(&self) -> &'static str {
        if self.twin {
            "sim twin (the simulator rendered at the measured joints)"
        } else {
            "sim"
        }
    }

    fn fail(&self, what: &str, e: impl std::fmt::Display) -> CameraError {
        CameraError::Device {
            view: self.current.config().views.join(", "),
            source_name: self.source_name().into(),
            message: format!("{what}: {e}"),
        }
    }
}

impl Cameras for SimCameras {
    fn attach(&mut self, _clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        Ok(())
    }

    fn capture(
        &mut self,
        now: Duration,
        out: &mut [u8],
        stamps: &mut [FrameStamp],
    ) -> Result<bool, CameraError> {
        while let Some(s) = self.snapshots.pop() {
            self.current
                .restore(&s)
                .map_err(|e| self.fail("snapshot", e))?;
        }
        self.current
            .render(out)
            .map_err(|e| self.fail("render", e))?;
        // Rendered now, from the arm as it is now: exposure is the capture time.
        self.sequence += 1;
        stamps.fill(FrameStamp {
            exposure: now,
            sequence: self.sequence,
        });
        Ok(true)
    }

    fn counters(&self) -> Vec<ViewCounters> {
        self.current
            .config()
            .views
            .iter()
            .map(|v| ViewCounters {
                view: v.clone(),
                source: self.source_name().into(),
                source_counts: SourceCounters {
                    delivered: self.sequence,
                    ..SourceCounters::default()
                },
                ..ViewCounters::default()
            })
            .collect()
    }

    fn keypoints(&self) -> Vec<(String, [f32; 6])> {
        self.current
            .config()
            .views
            .iter()
            .zip(self.current.keypoints())
            .filter(|(_, k)| k.valid)
            .map(|(v, k)| {
                let xy = [
                    k.left[0], k.left[1], k.right[0], k.right[1], k.palm[0], k.palm[1],
                ];
                (v.clone(), xy)
            })
            .collect()
    }

    fn describe(&self) -> Vec<String> {
        self.current
            .config()
            .views
            .iter()
            .map(|v| format!("{v}: {}", self.source_name()))
            .collect()
    }
}
