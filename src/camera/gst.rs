//! GStreamer capture (`gst:` sources, Cargo feature `gstreamer`): a `gst-launch` pipeline
//! description that ends in an `appsink`, read newest-frame-first into the bundle's layout.
//!
//! ```text
//! gst:nvarguscamerasrc sensor-id=0 ! video/x-raw(memory:NVMM),width=1280,height=720,framerate=30/1
//!     ! nvvidconv ! video/x-raw,format=RGBA ! appsink name=mowam
//! ```
//!
//! **The appsink** read is the one named `mowam`, else the pipeline's only appsink. It is set
//! to `max-buffers=2 drop=true emit-signals=false` (a slow reader gets the newest frames, the
//! lost ones show as sequence gaps), `sync=false` when the pipeline is live (a camera: deliver
//! at once) and `sync=true` when it is not (a file then plays at its own rate). Unless the
//! pipeline gives the appsink caps, they are limited to what [`FrameConverter`] reads:
//! `video/x-raw` RGB, RGBA, RGBx, BGR or YUY2, or `image/jpeg`, in that order of preference.
//! The negotiated caps (size, format, row stride, YUV range, rate) build the converter; caps
//! that change mid-stream rebuild it (the only time frames allocate).
//!
//! **Timestamps.** A buffer's PTS (else DTS) is turned into running time through the sample's
//! segment, plus the pipeline's base time: the pipeline clock's time of the frame (for live
//! sources such as `v4l2src` and `nvarguscamerasrc`, the capture time). GStreamer's default
//! clock is the system clock on CLOCK_MONOTONIC, whose times [`MonotonicMap`] maps as they
//! are; another clock (an audio device's, a network clock) is compared with CLOCK_MONOTONIC on
//! every frame. A buffer without PTS or DTS is stamped when it was pulled, and
//! [`ViewSource::describe`] says so. **Sequence** numbers are the buffers' offsets where they
//! are frame numbers (`offset_end == offset + 1`, as `v4l2src` and `videotestsrc` set them),
//! otherwise a count of the buffers pulled (then no gap, and no drop, can be seen).

use std::{
    sync::Arc,
    time::{Duration, Instant},
};

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app::AppSink;
use gstreamer_video as gst_video;

use super::convert::{FrameConverter, PixelFormat, ResizeMode, SourceFormat, YuvRange};
use super::source::{
    monotonic_ns, CameraError, FrameStamp, MonotonicMap, SourceCounters, ViewSource,
};
use crate::rt::Clock;

/// How long the pipeline may take to reach PLAYING (and so deliver its first frame).
const START_TIMEOUT: Duration = Duration::from_secs(5);

/// The appsink caps when the pipeline sets none: what [`FrameConverter`] reads, cheapest first.
const SINK_CAPS: &str = "video/x-raw,format={RGB,RGBA,RGBx,BGR,YUY2}; image/jpeg";

/// What to add to a pipeline that has no appsink to read.
const ADD_APPSINK: &str = "end the pipeline with `! appsink name=mowam`";

/// Which package brings the elements people ask for most.
const PLUGIN_PACKAGES: &[(&[&str], &str)] = &[
    (
        &[
            "nvarguscamerasrc",
            "nvvidconv",
            "nvv4l2decoder",
            "nvjpegdec",
            "nvv4l2camerasrc",
        ],
        "NVIDIA's nvidia-l4t-gstreamer (JetPack), only on a Jetson",
    ),
    (
        &[
            "videotestsrc",
            "videoconvert",
            "videoscale",
            "videorate",
            "appsink",
            "decodebin",
            "uridecodebin",
            "playbin",
        ],
        "gstreamer1.0-plugins-base",
    ),
    (
        &[
            "v4l2src",
            "jpegenc",
            "jpegdec",
            "rtspsrc",
            "rtpjpegdepay",
            "rtph264depay",
            "udpsrc",
            "qtdemux",
            "matroskademux",
        ],
        "gstreamer1.0-plugins-good",
    ),
    (&["h264parse", "h265parse"], "gstreamer1.0-plugins-bad"),
    (&["avdec_h264", "avdec_h265"], "gstreamer1.0-libav"),
    (&["libcamerasrc"], "gstreamer1.0-libcamera"),
];

/// One view's frames from a GStreamer pipeline (see the module docs).
#[derive(Debug)]
pub struct GstSource {
    view: String,
    description: String,
    pipeline: gst::Pipeline,
    appsink: AppSink,
    bus: gst::Bus,
    height: usize,
    width: usize,
    resize: ResizeMode,
    /// Built from the negotiated caps; `None` until caps are known.
    converter: Option<FrameConverter>,
    /// The caps the converter was built for (compared by pointer first: caps objects are
    /// shared, so an unchanged stream costs no comparison).
    caps: Option<gst::Caps>,
    /// Byte offset of the first row in a buffer.
    offset: usize,
    /// The caps' format, for [`ViewSource::describe`].
    format_name: &'static str,
    fps: Option<gst::Fraction>,
    clock: Timebase,
    map: MonotonicMap,
    last_sequence: Option<u64>,
    counters: SourceCounters,
    /// Frames stamped when pulled, for want of a PTS.
    unstamped: u64,
}

/// What the pipeline clock's times are.
#[derive(Debug, Clone)]
enum Timebase {
    /// No clock yet (not PLAYING).
    Unknown,
    /// GStreamer's system clock on CLOCK_MONOTONIC, with the pipeline's base time.
    Monotonic(gst::ClockTime),
    /// Another clock, with the pipeline's base time: compared with CLOCK_MONOTONIC per frame.
    Other(gst::Clock, gst::ClockTime),
}

/// What negotiated caps say about the frames.
struct Negotiated {
    format: SourceFormat,
    offset: usize,
    fps: Option<gst::Fraction>,
    name: &'static str,
}

impl GstSource {
    /// Builds `pipeline` (a `gst-launch-1.0` description), starts it and waits (up to 5 s)
    /// for it to play, converting into `height × width` RGB with `resize`. A description
    /// that cannot be parsed, has no appsink or negotiates a format the converter cannot read
    /// is a [`CameraError::Config`]; a pipeline that fails to start is a
    /// [`CameraError::Device`] with GStreamer's message and debug text.
    pub fn open(
        view: &str,
        pipeline: &str,
        height: usize,
        width: usize,
        resize: ResizeMode,
    ) -> Result<GstSource, CameraError> {
        let config = |message: String| CameraError::Config {
            view: view.to_string(),
            message: format!("gst:{pipeline}: {message}"),
        };
        gst::init().map_err(|e| CameraError::Device {
            view: view.to_string(),
            source_name: format!("gst:{pipeline}"),
            message: format!("GStreamer did not initialise: {e}"),
        })?;
        let mut context = gst::ParseContext::new();
        let element =
            gst::parse::launch_full(pipeline, Some(&mut context), gst::ParseFlags::FATAL_ERRORS)
                .map_err(|e| config(parse_error(&e, &context.missing_elements())))?;
        let pipe = match element.downcast::<gst::Pipeline>() {
            Ok(p) => p,
            Err(single) => {
                // A description of one element (or one bin) is not wrapped in a pipeline.
                let p = gst::Pipeline::new();
                p.add(&single)
                    .map_err(|e| config(format!("cannot put it in a pipeline: {e}")))?;
                p
            }
        };
        let appsink = find_appsink(&pipe).map_err(config)?;
        if appsink.caps().is_none() {
            let caps: gst::Caps = SINK_CAPS.parse().expect("the constant caps parse");
            appsink.set_caps(Some(&caps));
        }
        appsink.set_max_buffers(2);
        appsink.set_drop(true);
        appsink.set_property("emit-signals", false);
        let bus = pipe.bus().expect("a pipeline has a bus");
        let mut source = GstSource {
            view: view.to_string(),
            description: pipeline.to_string(),
            pipeline: pipe,
            appsink,
            bus,
            height,
            width,
            resize,
            converter: None,
            caps: None,
            offset: 0,
            format_name: "?",
            fps: None,
            clock: Timebase::Unknown,
            map: MonotonicMap::with_zero(monotonic_ns()),
            last_sequence: None,
            counters: SourceCounters::default(),
            unstamped: 0,
        };
        // From here on an error drops `source`, which stops the pipeline.
        source.start()?;
        if let Some(caps) = source
            .appsink
            .static_pad("sink")
            .and_then(|p| p.current_caps())
        {
            source.set_caps(&caps, None)?;
        }
        Ok(source)
    }

    /// PAUSED (which says whether the pipeline is live), then PLAYING, waiting for it.
    fn start(&mut self) -> Result<(), CameraError> {
        let live = match self.pipeline.set_state(gst::State::Paused) {
            Ok(gst::StateChangeSuccess::NoPreroll) => true,
            Ok(_) => false,
            Err(_) => return Err(self.startup_failure("it could not be paused")),
        };
        self.appsink.set_sync(!live);
        if self.pipeline.set_state(gst::State::Playing).is_err() {
            return Err(self.startup_failure("it could not be started"));
        }
        let deadline = Instant::now() + START_TIMEOUT;
        loop {
            let (result, current, _) = self.pipeline.state(gst::ClockTime::ZERO);
            if result.is_err() {
                return Err(self.startup_failure("it failed to start"));
            }
            if current == gst::State::Playing || self.appsink.is_eos() {
                break;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(self.device(format!(
                    "it did not start playing within {} s: a source that delivers nothing (is \
                     the camera connected and free?)",
                    START_TIMEOUT.as_secs()
                )));
            }
            let wait = left.min(Duration::from_millis(100));
            if let Some(msg) = self.bus.timed_pop_filtered(
                clock_time(wait),
                &[
                    gst::MessageType::Error,
                    gst::MessageType::AsyncDone,
                    gst::MessageType::StateChanged,
                ],
            ) {
                if let gst::MessageView::Error(e) = msg.view() {
                    return Err(self.device(error_text(&msg, e)));
                }
            }
        }
        // A source that failed (not-negotiated, say) posts its error and then sends EOS, which
        // also ends the wait above.
        self.poll_bus()?;
        self.read_clock();
        Ok(())
    }

    /// The first error on the bus, or `what` when GStreamer posted none.
    fn startup_failure(&self, what: &str) -> CameraError {
        let posted = self
            .bus
            .timed_pop_filtered(
                gst::ClockTime::from_mseconds(500),
                &[gst::MessageType::Error],
            )
            .and_then(|msg| match msg.view() {
                gst::MessageView::Error(e) => Some(error_text(&msg, e)),
                _ => None,
            });
        self.device(posted.unwrap_or_else(|| format!("{what} (GStreamer gave no reason)")))
    }

    fn device(&self, message: String) -> CameraError {
        CameraError::Device {
            view: self.view.clone(),
            source_name: format!("gst:{}", self.description),
            message,
        }
    }

    fn config(&self, message: String) -> CameraError {
        CameraError::Config {
            view: self.view.clone(),
            message: format!("gst:{}: {message}", self.description),
        }
    }

    /// The pipeline's clock and base time (they change only when it restarts or loses its
    /// clock).
    fn read_clock(&mut self) {
        let base = self.pipeline.base_time();
        self.clock = match (self.pipeline.clock(), base) {
            (Some(clock), Some(base)) => {
                let monotonic = clock
                    .downcast_ref::<gst::SystemClock>()
                    .is_some_and(|c| c.clock_type() == gst::ClockType::Monotonic);
                if monotonic {
                    Timebase::Monotonic(base)
                } else {
                    tracing::info!(
                        view = %self.view,
                        clock = %clock.name(),
                        "gst pipeline clock is not CLOCK_MONOTONIC: mapping it frame by frame"
                    );
                    Timebase::Other(clock, base)
                }
            }
            _ => Timebase::Unknown,
        };
    }

    /// Handles what is on the bus without waiting: an error ends the source.
    fn poll_bus(&mut self) -> Result<(), CameraError> {
        // Other messages (state changes, stream status, EOS: the appsink reports that) are
        // dropped here, so the bus does not grow.
        while let Some(msg) = self.bus.pop_filtered(&[
            gst::MessageType::Error,
            gst::MessageType::Warning,
            gst::MessageType::NewClock,
            gst::MessageType::ClockLost,
            gst::MessageType::Latency,
        ]) {
            match msg.view() {
                gst::MessageView::Error(e) => return Err(self.device(error_text(&msg, e))),
                gst::MessageView::Warning(w) => tracing::warn!(
                    view = %self.view,
                    "gst: {} ({})",
                    w.error(),
                    w.debug().as_deref().unwrap_or("")
                ),
                gst::MessageView::NewClock(_) => self.read_clock(),
                gst::MessageView::ClockLost(_) => {
                    // GStreamer's rule: PAUSED then PLAYING makes the pipeline pick a new clock.
                    let _ = self.pipeline.set_state(gst::State::Paused);
                    let _ = self.pipeline.set_state(gst::State::Playing);
                }
                gst::MessageView::Latency(_) => {
                    let _ = self.pipeline.recalculate_latency();
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// (Re)builds the converter for new caps or a buffer's own stride (`layout`: a
    /// `GstVideoMeta`'s stride and offset). Allocates.
    fn set_caps(
        &mut self,
        caps: &gst::CapsRef,
        layout: Option<(usize, usize)>,
    ) -> Result<(), CameraError> {
        let mut n = negotiated(caps).map_err(|m| self.config(m))?;
        if let Some((stride, offset)) = layout {
            n.format = n.format.with_stride(stride);
            n.offset = offset;
        }
        let converter = FrameConverter::new(n.format, self.height, self.width, self.resize)
            .map_err(|e| self.config(format!("{} frames: {e}", n.name)))?;
        if self.converter.is_some() {
            tracing::info!(view = %self.view, caps = %caps, "gst caps changed: converter rebuilt");
        }
        self.converter = Some(converter);
        self.caps = Some(caps.to_owned());
        self.offset = n.offset;
        self.format_name = n.name;
        self.fps = n.fps;
        Ok(())
    }

    /// Rebuilds the converter if this sample's caps or stride differ from the last.
    fn follow_caps(&mut self, sample: &gst::SampleRef) -> Result<(), CameraError> {
        let Some(caps) = sample.caps() else {
            return Ok(());
        };
        let layout = sample
            .buffer()
            .and_then(|b| b.meta::<gst_video::VideoMeta>())
            .and_then(|m| {
                let stride = usize::try_from(*m.stride().first()?).ok()?;
                Some((stride, *m.offset().first()?))
            });
        let same_layout = match (layout, &self.converter) {
            (Some((stride, offset)), Some(c)) => {
                c.source().row_stride() == stride && self.offset == offset
            }
            (None, _) => true,
            (_, None) => false,
        };
        match &self.caps {
            Some(old) if old.as_ptr() == caps.as_ptr() && same_layout => Ok(()),
            Some(old) if old.as_ref() == caps && same_layout => {
                self.caps = Some(caps.to_owned());
                Ok(())
            }
            _ => self.set_caps(caps, layout),
        }
    }

    /// The frame's sequence number; counts a gap as dropped frames.
    fn note_sequence(&mut self, buffer: Option<&gst::BufferRef>) -> u64 {
        let next = self.last_sequence.map_or(0, |s| s.wrapping_add(1));
        let sequence = match buffer {
            Some(b)
                if b.offset() != gst::format::Buffers::OFFSET_NONE
                    && b.offset_end() == b.offset().wrapping_add(1) =>
            {
                b.offset()
            }
            _ => next,
        };
        if self.last_sequence.is_some() && sequence > next {
            self.counters.dropped += sequence - next;
        }
        self.last_sequence = Some(sequence);
        sequence
    }

    /// CLOCK_MONOTONIC time (ns) of the frame, or `None` when the buffer has no timestamp.
    fn exposure_monotonic(&self, sample: &gst::SampleRef, buffer: &gst::BufferRef) -> Option<i128> {
        let ts = buffer.pts().or_else(|| buffer.dts())?;
        let running = match sample
            .segment()
            .and_then(|s| s.downcast_ref::<gst::ClockTime>())
        {
            Some(segment) => segment.to_running_time(ts)?,
            None => ts,
        };
        let clock_ns =
            |base: gst::ClockTime| i128::from(base.nseconds()) + i128::from(running.nseconds());
        match &self.clock {
            Timebase::Unknown => None,
            Timebase::Monotonic(base) => Some(clock_ns(*base)),
            Timebase::Other(clock, base) => {
                // The clock read between two monotonic reads, as MonotonicMap::sample does.
                let a = monotonic_ns();
                let now = i128::from(clock.time().nseconds());
                let b = monotonic_ns();
                Some(clock_ns(*base) - now + (a + b) / 2)
            }
        }
    }

    /// Converts one pulled sample into `out`; `None` when it was corrupt (counted).
    fn deliver(
        &mut self,
        sample: &gst::SampleRef,
        pulled_ns: i128,
        out: &mut [u8],
    ) -> Result<Option<FrameStamp>, CameraError> {
        let sequence = self.note_sequence(sample.buffer());
        self.follow_caps(sample)?;
        let (Some(buffer), Some(converter)) = (sample.buffer(), self.converter.as_mut()) else {
            self.counters.corrupt += 1;
            return Ok(None);
        };
        let Ok(map) = buffer.map_readable() else {
            self.counters.corrupt += 1;
            return Ok(None);
        };
        let frame = map.as_slice().get(self.offset..).unwrap_or(&[]);
        match converter.convert(frame, out) {
            Ok(()) => {}
            Err(e) if e.is_corrupt() => {
                self.counters.corrupt += 1;
                tracing::debug!(view = %self.view, "gst: skipped a frame: {e}");
                return Ok(None);
            }
            Err(e) => return Err(self.config(e.to_string())),
        }
        let monotonic = match self.exposure_monotonic(sample, buffer) {
            Some(t) => t,
            None => {
                self.unstamped += 1;
                pulled_ns
            }
        };
        self.counters.delivered += 1;
        Ok(Some(FrameStamp {
            exposure: self.map.to_pipeline(monotonic),
            sequence,
        }))
    }

    fn ended(&self) -> CameraError {
        CameraError::Ended {
            view: self.view.clone(),
            source_name: format!("gst:{}", self.description),
            message: format!("end of stream after {} frames", self.counters.delivered),
        }
    }
}

impl ViewSource for GstSource {
    fn is_jpeg(&self) -> bool {
        // Known once caps are: a pipeline that has not negotiated yet counts as raw.
        self.converter
            .as_ref()
            .is_some_and(|c| c.source().format == PixelFormat::Mjpeg)
    }

    fn next_frame(
        &mut self,
        out: &mut [u8],
        timeout: Duration,
    ) -> Result<Option<FrameStamp>, CameraError> {
        self.poll_bus()?;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(mut sample) = self.appsink.try_pull_sample(clock_time(left)) else {
                if self.appsink.is_eos() {
                    return Err(self.ended());
                }
                // An error stops the stream: say why rather than time out.
                self.poll_bus()?;
                return Ok(None);
            };
            let mut pulled = monotonic_ns();
            // Keep the newest of what is queued; the older ones are neither dropped nor corrupt.
            while let Some(newer) = self.appsink.try_pull_sample(gst::ClockTime::ZERO) {
                self.note_sequence(sample.buffer());
                sample = newer;
                pulled = monotonic_ns();
            }
            if let Some(stamp) = self.deliver(&sample, pulled, out)? {
                return Ok(Some(stamp));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        self.poll_bus()?;
        while let Some(old) = self.appsink.try_pull_sample(gst::ClockTime::ZERO) {
            self.note_sequence(old.buffer());
        }
        self.read_clock();
        self.map = MonotonicMap::sample(clock.as_ref());
        Ok(())
    }

    fn frame_period(&self) -> Option<Duration> {
        let fps = self.fps?;
        let (n, d) = (fps.numer(), fps.denom());
        (n > 0 && d > 0).then(|| Duration::from_secs_f64(f64::from(d) / f64::from(n)))
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        let (w, h) = self
            .converter
            .as_ref()
            .map_or((0, 0), |c| (c.source().width, c.source().height));
        let rate = match self.fps {
            Some(f) if f.numer() > 0 && f.denom() == 1 => f.numer().to_string(),
            Some(f) if f.numer() > 0 && f.denom() > 0 => {
                format!("{:.2}", f64::from(f.numer()) / f64::from(f.denom()))
            }
            _ => "?".into(),
        };
        let unstamped = if self.unstamped > 0 {
            " (buffers without timestamps: stamped when pulled)"
        } else {
            ""
        };
        format!(
            "gst: {} → {} {w}x{h}@{rate}{unstamped}",
            self.description, self.format_name
        )
    }
}

impl Drop for GstSource {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

fn clock_time(d: Duration) -> gst::ClockTime {
    gst::ClockTime::from_nseconds(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX - 1))
}

/// The appsink named `mowam`, else the only one.
fn find_appsink(pipe: &gst::Pipeline) -> Result<AppSink, String> {
    if let Some(named) = pipe.by_name("mowam") {
        let kind = named
            .factory()
            .map_or_else(|| "?".into(), |f| f.name().to_string());
        return named
            .downcast::<AppSink>()
            .map_err(|_| format!("the element named mowam is a {kind}, not an appsink"));
    }
    let sinks: Vec<AppSink> = pipe
        .iterate_recurse()
        .into_iter()
        .filter_map(Result::ok)
        .filter_map(|e| e.downcast::<AppSink>().ok())
        .collect();
    match sinks.len() {
        1 => Ok(sinks.into_iter().next().expect("one")),
        0 => Err(format!(
            "the pipeline has no appsink to read: {ADD_APPSINK}"
        )),
        n => Err(format!(
            "the pipeline has {n} appsinks: name the one to read `appsink name=mowam`"
        )),
    }
}

/// A parse error, with the package of a missing element where it is a known one.
fn parse_error(e: &gst::glib::Error, missing: &[String]) -> String {
    let mut text = format!("the pipeline does not parse: {e}");
    for name in missing {
        match PLUGIN_PACKAGES
            .iter()
            .find(|(elements, _)| elements.contains(&name.as_str()))
        {
            Some((_, package)) => text += &format!("; `{name}` comes with {package}"),
            None => {
                text +=
                    &format!("; `{name}` is in no installed plugin (gst-inspect-1.0 lists them)")
            }
        }
    }
    text
}

/// GStreamer's error message with the element that posted it, its debug text, and a hint.
fn error_text(msg: &gst::Message, e: &gst::message::Error) -> String {
    let from = msg
        .src()
        .map_or_else(|| "?".into(), |s| s.path_string().to_string());
    let debug = e.debug().map(|d| d.to_string()).unwrap_or_default();
    let mut text = format!("{} (from {from}; {debug})", e.error());
    if debug.contains("not-negotiated") {
        text += &format!(
            "; the appsink takes {SINK_CAPS}: put `videoconvert !` (`nvvidconv !` on a Jetson) \
             before it"
        );
    }
    text
}

/// Frame layout and rate from the appsink's caps.
fn negotiated(caps: &gst::CapsRef) -> Result<Negotiated, String> {
    let s = caps
        .structure(0)
        .ok_or_else(|| "the appsink negotiated empty caps".to_string())?;
    if let Some(f) = caps.features(0) {
        if !f.is_any() && !f.is_empty() && !f.contains(gst::CAPS_FEATURE_MEMORY_SYSTEM_MEMORY) {
            return Err(format!(
                "the appsink gets frames in {f} memory, which the CPU cannot read: convert them \
                 first (on a Jetson `! nvvidconv ! video/x-raw,format=RGBA !`)"
            ));
        }
    }
    let unsupported = |what: &str| {
        format!(
            "the appsink gets {what}, which mowam does not read; it reads {SINK_CAPS}: put \
             `videoconvert ! video/x-raw,format=RGB !` before the appsink"
        )
    };
    match s.name().as_str() {
        "video/x-raw" => {
            let info = gst_video::VideoInfo::from_caps(caps)
                .map_err(|e| format!("unreadable video caps {caps}: {e}"))?;
            let (format, name) = match info.format() {
                gst_video::VideoFormat::Rgb => (PixelFormat::Rgb24, "RGB"),
                gst_video::VideoFormat::Bgr => (PixelFormat::Bgr24, "BGR"),
                gst_video::VideoFormat::Rgba => (PixelFormat::Rgba, "RGBA"),
                gst_video::VideoFormat::Rgbx => (PixelFormat::Rgba, "RGBx"),
                gst_video::VideoFormat::Yuy2 => (PixelFormat::Yuyv, "YUY2"),
                other => return Err(unsupported(&format!("{other:?} video"))),
            };
            let colorimetry = info.colorimetry();
            if format == PixelFormat::Yuyv
                && colorimetry.matrix() != gst_video::VideoColorMatrix::Bt601
            {
                tracing::warn!(
                    "gst: YUY2 frames with the {:?} matrix are converted with BT.601",
                    colorimetry.matrix()
                );
            }
            let range = match colorimetry.range() {
                gst_video::VideoColorRange::Range0_255 => YuvRange::Full,
                _ => YuvRange::Limited,
            };
            let stride = usize::try_from(info.stride()[0])
                .map_err(|_| format!("negative row stride in {caps}"))?;
            Ok(Negotiated {
                format: SourceFormat::new(format, info.width() as usize, info.height() as usize)
                    .with_stride(stride)
                    .with_yuv_range(range),
                offset: info.offset()[0],
                fps: Some(info.fps()),
                name,
            })
        }
        "image/jpeg" => {
            let side = |key: &str| s.get::<i32>(key).ok().and_then(|v| usize::try_from(v).ok());
            let (Some(width), Some(height)) = (side("width"), side("height")) else {
                return Err(format!(
                    "the appsink gets {caps} without a size: give it, e.g. \
                     `image/jpeg,width=640,height=480 !`"
                ));
            };
            Ok(Negotiated {
                format: SourceFormat::new(PixelFormat::Mjpeg, width, height),
                offset: 0,
                fps: s.get::<gst::Fraction>("framerate").ok(),
                name: "JPEG",
            })
        }
        other => Err(unsupported(other)),
    }
}
