//! `replay:FILE.mcap`: one view's camera frames from an earlier `--record`ing, played on the
//! pipeline clock at the times they were exposed.
//!
//! The file is read once when the source opens: every frame of the view is decoded and fitted
//! to the bundle's size then (a recording made at another size is resized with the bundle's
//! mode), so [`ViewSource::next_frame`] only copies. Frame `i` is due `t_i − t_0` after the
//! episode's attach, where `t_0` is the earliest camera timestamp in the file over all views:
//! the views keep the offsets they had when recorded. A recording keeps every frame only when
//! it was made with `[record] image_every = 1`; with a larger value the replay has gaps.

use std::{
    path::{Path, PathBuf},
    sync::Arc,
    time::Duration,
};

use base64::Engine as _;

use super::{
    convert::{FrameConverter, PixelFormat, ResizeMode, SourceFormat},
    CameraError, FrameStamp, SourceCounters, ViewSource,
};
use crate::{
    record::{read_recording, topics},
    rt::Clock,
};

/// Most frame bytes a replay holds in memory.
pub const MAX_REPLAY_BYTES: usize = 2 << 30;

/// The recorded frames of one view.
pub struct ReplaySource {
    view: String,
    path: PathBuf,
    /// (time after the recording's first camera frame, pixels at the bundle's size).
    frames: Vec<(Duration, Box<[u8]>)>,
    next: usize,
    clock: Option<Arc<dyn Clock>>,
    start: Duration,
    period: Option<Duration>,
    counters: SourceCounters,
    /// Frames are handed over this long after their exposure (a camera with transport
    /// latency); their stamps keep the exposure.
    transport_delay: Duration,
}

impl ReplaySource {
    /// Reads `view`'s frames from `path`, fitted to `height × width` with `resize`.
    pub fn open(
        view: &str,
        path: &Path,
        height: usize,
        width: usize,
        resize: ResizeMode,
    ) -> Result<ReplaySource, CameraError> {
        let config = |message: String| CameraError::Config {
            view: view.into(),
            message: format!("replay:{}: {message}", path.display()),
        };
        let recording = read_recording(path).map_err(|e| config(e.to_string()))?;
        let prefix = topics::CAMERA_PREFIX;
        let mut first = u64::MAX;
        let mut views = std::collections::BTreeSet::new();
        for m in &recording.messages {
            // `/mowam/camera/<view>` only, not its `/annotations`.
            if let Some(v) = m.topic.strip_prefix(prefix).filter(|v| !v.contains('/')) {
                views.insert(v.to_string());
                if let Some(t) = stamp_ns(&m.data) {
                    first = first.min(t);
                }
            }
        }
        let topic = format!("{prefix}{view}");
        let mut frames = Vec::new();
        let mut bytes = 0usize;
        let mut converter: Option<FrameConverter> = None;
        for (n, m) in recording
            .messages
            .iter()
            .filter(|m| m.topic == topic)
            .enumerate()
        {
            let bad = |what: &str| config(format!("camera message {n} of {topic}: {what}"));
            let d = &m.data;
            let t = stamp_ns(d).ok_or_else(|| bad("no timestamp"))?;
            if d.get("encoding").and_then(|e| e.as_str()) != Some("rgb8") {
                return Err(bad("encoding is not rgb8"));
            }
            let dim = |k: &str| {
                d.get(k)
                    .and_then(|v| v.as_u64())
                    .and_then(|v| usize::try_from(v).ok())
                    .ok_or_else(|| bad(&format!("no {k}")))
            };
            let (w, h) = (dim("width")?, dim("height")?);
            let pixels = d
                .get("data")
                .and_then(|v| v.as_str())
                .and_then(|s| base64::engine::general_purpose::STANDARD.decode(s).ok())
                .ok_or_else(|| bad("data is not base64"))?;
            let source = SourceFormat::new(PixelFormat::Rgb24, w, h);
            let conv = match &mut converter {
                Some(c) if c.source() == source => c,
                slot => slot.insert(
                    FrameConverter::new(source, height, width, resize)
                        .map_err(|e| bad(&e.to_string()))?,
                ),
            };
            let mut out = vec![0u8; conv.output_len()].into_boxed_slice();
            conv.convert(&pixels, &mut out)
                .map_err(|e| bad(&e.to_string()))?;
            bytes += out.len();
            if bytes > MAX_REPLAY_BYTES {
                return Err(config(format!(
                    "its frames of {view} exceed {} GiB at the bundle's size; replay a shorter recording",
                    MAX_REPLAY_BYTES >> 30
                )));
            }
            frames.push((Duration::from_nanos(t.saturating_sub(first)), out));
        }
        if frames.is_empty() {
            let have: Vec<_> = views.into_iter().collect();
            return Err(config(if have.is_empty() {
                "has no camera frames; record with `[record] image_every = 1` to replay a run"
                    .into()
            } else {
                format!("has no frames of view {view:?} (it has {have:?})")
            }));
        }
        // Out-of-order writes are not expected, but replay in time order whatever the file.
        frames.sort_by_key(|(t, _)| *t);
        let period = (frames.len() > 1)
            .then(|| (frames[frames.len() - 1].0 - frames[0].0) / (frames.len() as u32 - 1).max(1));
        Ok(ReplaySource {
            view: view.into(),
            path: path.into(),
            frames,
            next: 0,
            clock: None,
            start: Duration::ZERO,
            period,
            counters: SourceCounters::default(),
            transport_delay: Duration::ZERO,
        })
    }

    /// Hands each frame over `delay` after its exposure time (default 0): replays a camera
    /// whose frames reach the host late, e.g. to check the sync rule against it.
    pub fn set_transport_delay(&mut self, delay: Duration) {
        self.transport_delay = delay;
    }

    /// Frames in the recording for this view.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are none (never true for an opened source).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// A camera message's `timestamp` as ns.
fn stamp_ns(d: &serde_json::Value) -> Option<u64> {
    let t = d.get("timestamp")?;
    let sec = t.get("sec")?.as_u64()?;
    let nsec = t.get("nsec")?.as_u64()?;
    sec.checked_mul(1_000_000_000)?.checked_add(nsec)
}

impl ViewSource for ReplaySource {
    fn next_frame(
        &mut self,
        out: &mut [u8],
        timeout: Duration,
    ) -> Result<Option<FrameStamp>, CameraError> {
        let Some(clock) = self.clock.clone() else {
            return Ok(None);
        };
        if self.next >= self.frames.len() {
            return Err(CameraError::Ended {
                view: self.view.clone(),
                source_name: format!("replay:{}", self.path.display()),
                message: format!("all {} recorded frames were played", self.frames.len()),
            });
        }
        let now = clock.now();
        let lag = self.transport_delay;
        let due = |i: usize, f: &[(Duration, Box<[u8]>)]| self.start + f[i].0 + lag;
        if due(self.next, &self.frames) > now {
            // Wait for the next frame's time, at most `timeout`.
            let until = due(self.next, &self.frames).min(now + timeout);
            clock.sleep_until(until);
            if due(self.next, &self.frames) > clock.now() {
                return Ok(None);
            }
        }
        let now = clock.now();
        let mut i = self.next;
        while i + 1 < self.frames.len() && due(i + 1, &self.frames) <= now {
            i += 1;
        }
        let (_, pixels) = &self.frames[i];
        if out.len() != pixels.len() {
            return Err(CameraError::Config {
                view: self.view.clone(),
                message: format!(
                    "frame buffer of {} bytes, {} expected",
                    out.len(),
                    pixels.len()
                ),
            });
        }
        out.copy_from_slice(pixels);
        self.counters.delivered += 1;
        self.next = i + 1;
        Ok(Some(FrameStamp {
            exposure: due(i, &self.frames) - lag,
            sequence: i as u64,
        }))
    }

    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        // Each episode replays the recording from its start, frame i due t_i − t_0 after the
        // episode clock's zero: the same for every view, so their offsets survive.
        self.start = Duration::ZERO;
        self.next = 0;
        self.clock = Some(clock.clone());
        Ok(())
    }

    fn frame_period(&self) -> Option<Duration> {
        self.period
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        format!(
            "replay:{} ({} frames{})",
            self.path.display(),
            self.frames.len(),
            self.period
                .map(|p| format!(", every {:.1} ms", p.as_secs_f64() * 1e3))
                .unwrap_or_default()
        )
    }
}
