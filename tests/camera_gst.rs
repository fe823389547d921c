//! `camera::gst` against real GStreamer pipelines (`videotestsrc`, `jpegenc`; no mocks): pixels
//! after conversion and resizing for every format the appsink accepts, timestamps and rate of
//! a live source, appsink selection and caps, errors for broken pipelines, end of stream, and,
//! with a counting allocator, that a steady-state frame allocates nothing on the Rust side.
//!
//! Tolerances: RGB, BGR, RGBA and RGBx frames are copied and resampled without loss, and a
//! flat region resamples to itself, so those pixels are exact (asserted within 1).
//! `videotestsrc` makes YUY2 by converting its RGB colours to 8-bit BT.601 limited range, and
//! the converter converts back in 6-bit fixed point: within 3 grey levels (measured: 2, on the
//! saturated bars). The JPEG pixels checked lie in the middle of flat 45-pixel-wide bars, where
//! the 16x16 blocks (4:2:0) around them are constant and `jpegenc` loses nothing: within 4
//! (measured: 0). Timing bounds are loose on purpose (the suite must pass with both cores
//! busy): the rate is measured from the frames' own timestamps and sequence numbers, and a
//! frame's age when pulled must be under 100 ms at the median, 500 ms at worst.
#![cfg(feature = "gstreamer")]

use std::{
    sync::Arc,
    time::{Duration, Instant},
};

use mowam::camera::convert::ResizeMode;
use mowam::camera::gst::GstSource;
use mowam::camera::{CameraError, FrameStamp, ViewSource};
use mowam::rt::{Clock, RealClock};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

/// The bundle's image side in these tests.
const OUT: usize = 64;
const VIEW: &str = "front";

/// A live 320x240 test source at 30 fps in `format`, with `pattern` (videotestsrc properties).
fn live(pattern: &str, caps: &str) -> String {
    format!(
        "videotestsrc is-live=true {pattern} ! video/x-raw,{caps}width=320,height=240,framerate=30/1 \
         ! appsink name=mowam"
    )
}

fn open(pipeline: &str, resize: ResizeMode) -> GstSource {
    GstSource::open(VIEW, pipeline, OUT, OUT, resize).unwrap_or_else(|e| panic!("{e}"))
}

/// The next frame, waiting up to 5 s for it.
fn frame(src: &mut GstSource) -> (Vec<u8>, FrameStamp) {
    let mut out = vec![0u8; OUT * OUT * 3];
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Some(stamp) = src.next_frame(&mut out, Duration::from_secs(1)).unwrap() {
            return (out, stamp);
        }
    }
    panic!("no frame in 5 s from {}", src.describe());
}

fn px(img: &[u8], x: usize, y: usize) -> [u8; 3] {
    let i = (y * OUT + x) * 3;
    [img[i], img[i + 1], img[i + 2]]
}

fn assert_near(got: [u8; 3], want: [u8; 3], tol: u8, what: &str) {
    let ok = got.iter().zip(want).all(|(&g, w)| g.abs_diff(w) <= tol);
    assert!(ok, "{what}: got {got:?}, want {want:?} ± {tol}");
}

#[path = "support/smpte.rs"]
mod smpte;
use smpte::SMPTE_TOP;

/// Checks the centre of each top bar (stretched to 64x64: bars ~9 px wide, the top part 42
/// rows; the resampling filter at the centre never reaches the next bar).
fn check_smpte(img: &[u8], tol: u8, what: &str) {
    for (i, want) in SMPTE_TOP.iter().enumerate() {
        let x = ((2 * i + 1) * OUT) / 14;
        for y in [8, 20, 32] {
            assert_near(
                px(img, x, y),
                *want,
                tol,
                &format!("{what} bar {i} at ({x}, {y})"),
            );
        }
    }
}

#[test]
fn a_solid_colour_comes_out_in_every_raw_format() {
    // (caps format, tolerance): YUY2 goes through limited-range YUV and back.
    for (format, tol) in [
        ("RGB", 1),
        ("BGR", 1),
        ("RGBA", 1),
        ("RGBx", 1),
        ("YUY2", 3),
    ] {
        let p = live(
            "pattern=solid-color foreground-color=0xff2040c0",
            &format!("format={format},"),
        );
        let mut src = open(&p, ResizeMode::Stretch);
        assert!(
            src.describe().contains(&format!("→ {format} 320x240@30")),
            "{}",
            src.describe()
        );
        let (img, _) = frame(&mut src);
        for (x, y) in [(0, 0), (31, 31), (63, 63), (5, 50)] {
            assert_near(px(&img, x, y), [0x20, 0x40, 0xc0], tol, format);
        }
    }
}

#[test]
fn pad_letterboxes_the_frame_and_the_rate_is_the_caps() {
    let p = live(
        "pattern=solid-color foreground-color=0xff2040c0",
        "format=RGB,",
    );
    let mut src = open(&p, ResizeMode::Pad);
    assert_eq!(
        src.frame_period(),
        Some(Duration::from_secs_f64(1.0 / 30.0))
    );
    let (img, _) = frame(&mut src);
    // 320x240 into 64x64: 64x48 at row 8, black above and below.
    assert_eq!(px(&img, 10, 3), [0, 0, 0]);
    assert_eq!(px(&img, 10, 60), [0, 0, 0]);
    assert_near(px(&img, 10, 8), [0x20, 0x40, 0xc0], 1, "first image row");
    assert_near(px(&img, 50, 55), [0x20, 0x40, 0xc0], 1, "last image row");
}

#[test]
fn smpte_bars_land_where_they_should_in_rgb_yuy2_and_jpeg() {
    let rgb = live("pattern=smpte", "format=RGB,");
    let yuy2 = live("pattern=smpte", "format=YUY2,");
    // RGB into jpegenc: from I420 it would write limited-range YUV into the JPEG (white at
    // 235), which no camera does; the converter reads JPEGs as full range, as JPEG defines.
    let jpeg = "videotestsrc is-live=true pattern=smpte \
                ! video/x-raw,format=RGB,width=320,height=240,framerate=30/1 ! jpegenc \
                ! appsink name=mowam";
    for (p, tol, what) in [
        (rgb.as_str(), 1, "RGB"),
        (yuy2.as_str(), 3, "YUY2"),
        (jpeg, 4, "JPEG"),
    ] {
        let mut src = open(p, ResizeMode::Stretch);
        assert!(
            src.describe().contains(&format!("→ {what} 320x240@30")),
            "{}",
            src.describe()
        );
        let (img, _) = frame(&mut src);
        check_smpte(&img, tol, what);
        assert_eq!(src.counters().corrupt, 0);
    }
}

#[test]
fn timestamps_follow_the_pipeline_clock_at_the_caps_rate() {
    let mut src = open(&live("pattern=ball", "format=RGB,"), ResizeMode::Stretch);
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    src.attach(&clock).unwrap();
    let mut out = vec![0u8; OUT * OUT * 3];
    let mut stamps: Vec<FrameStamp> = Vec::new();
    let mut ages = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(1200) || stamps.len() < 10 {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "too few frames: {stamps:?}"
        );
        if let Some(s) = src.next_frame(&mut out, Duration::from_secs(1)).unwrap() {
            let now = clock.now();
            // A frame is never from the future (the map's error is a microsecond or so).
            assert!(
                s.exposure <= now + Duration::from_millis(1),
                "{s:?} at {now:?}"
            );
            ages.push(now.saturating_sub(s.exposure));
            stamps.push(s);
        }
    }
    for w in stamps.windows(2) {
        assert!(w[1].exposure > w[0].exposure, "{w:?}");
        assert!(w[1].sequence > w[0].sequence, "{w:?}");
    }
    ages.sort();
    let (median, worst) = (ages[ages.len() / 2], ages[ages.len() - 1]);
    assert!(median < Duration::from_millis(100), "median age {median:?}");
    assert!(worst < Duration::from_millis(500), "worst age {worst:?}");
    let (first, last) = (stamps[0], stamps[stamps.len() - 1]);
    let rate =
        (last.sequence - first.sequence) as f64 / (last.exposure - first.exposure).as_secs_f64();
    assert!(
        (27.0..33.0).contains(&rate),
        "{rate} frames/s from the timestamps"
    );
    let c = src.counters();
    assert_eq!(c.delivered, stamps.len() as u64);
    // Every frame between the first and last was delivered, dropped, or skipped as stale.
    assert!(
        c.delivered + c.dropped <= last.sequence - first.sequence + 1,
        "{c:?}"
    );
}

#[test]
fn frames_lost_while_nobody_reads_count_as_dropped() {
    let mut slow = open(&live("pattern=ball", "format=RGB,"), ResizeMode::Stretch);
    let (_, first) = frame(&mut slow);
    // While six frames of another 30 fps source go by (≥ 165 ms), `slow` makes ≥ 5 that
    // nobody reads; its appsink keeps the newest 2 and drops the rest.
    let mut other = open(&live("pattern=snow", "format=RGB,"), ResizeMode::Stretch);
    for _ in 0..6 {
        frame(&mut other);
    }
    let (_, next) = frame(&mut slow);
    let gap = next.sequence - first.sequence;
    let c = slow.counters();
    assert!(gap >= 5, "{first:?} then {next:?}");
    // The frames between are dropped ones and the ≤ 2 that were queued (one delivered, the
    // older skipped as stale; a frame that came in during the pull may add one more).
    assert!(
        c.dropped >= 1 && c.dropped < gap,
        "{c:?} over a gap of {gap}"
    );
    assert!(c.dropped + 3 >= gap, "{c:?} over a gap of {gap}");
    assert_eq!((c.delivered, c.corrupt), (2, 0));
}

#[test]
fn a_steady_frame_allocates_nothing() {
    let mut src = open(&live("pattern=ball", "format=YUY2,"), ResizeMode::Crop);
    let mut out = vec![0u8; OUT * OUT * 3];
    for _ in 0..3 {
        frame(&mut src);
    }
    let mut delivered = 0;
    let before = allocations();
    for _ in 0..20 {
        if src
            .next_frame(&mut out, Duration::from_secs(2))
            .unwrap()
            .is_some()
        {
            delivered += 1;
        }
    }
    let made = allocations() - before;
    assert!(delivered >= 10, "{delivered} frames");
    assert_eq!(made, 0, "{made} allocations in {delivered} frames");
}

#[test]
fn the_appsink_named_mowam_is_read_and_caps_set_on_it_are_kept() {
    // Two appsinks: the named one is read; its own caps (BGR) are not replaced.
    let p = "videotestsrc is-live=true pattern=solid-color foreground-color=0xff2040c0 \
             ! video/x-raw,width=320,height=240,framerate=30/1 ! tee name=t \
             t. ! queue ! videoconvert ! appsink name=mowam caps=video/x-raw,format=BGR \
             t. ! queue ! appsink name=other";
    let mut src = open(p, ResizeMode::Stretch);
    assert!(
        src.describe().contains("→ BGR 320x240@30"),
        "{}",
        src.describe()
    );
    let (img, _) = frame(&mut src);
    assert_near(
        px(&img, 30, 30),
        [0x20, 0x40, 0xc0],
        1,
        "BGR via the named sink",
    );

    let two = "videotestsrc ! tee name=t t. ! queue ! appsink t. ! queue ! appsink";
    let e = GstSource::open(VIEW, two, OUT, OUT, ResizeMode::Stretch).unwrap_err();
    assert!(
        e.is_config() && e.to_string().contains("appsink name=mowam"),
        "{e}"
    );

    // Caps the converter cannot read, set by the user: a setting to change.
    let nv12 = "videotestsrc ! video/x-raw,width=320,height=240 \
                ! appsink name=mowam caps=video/x-raw,format=NV12";
    let e = GstSource::open(VIEW, nv12, OUT, OUT, ResizeMode::Stretch).unwrap_err();
    assert!(
        e.is_config() && e.to_string().contains("videoconvert"),
        "{e}"
    );
}

/// The error names the view and the pipeline.
fn assert_names(e: &CameraError, pipeline: &str, also: &str) {
    let text = e.to_string();
    assert!(text.contains(VIEW) && text.contains(pipeline), "{text}");
    assert!(text.contains(also), "{text} does not say {also:?}");
}

#[test]
fn broken_pipelines_are_errors_that_say_what_to_do() {
    let open_err = |p: &str| GstSource::open(VIEW, p, OUT, OUT, ResizeMode::Stretch).unwrap_err();

    let p = "videotestsrc ! ! appsink name=mowam";
    let e = open_err(p);
    assert!(e.is_config(), "{e:?}");
    assert_names(&e, p, "does not parse");

    let p = "videotestsrc ! fakesink";
    let e = open_err(p);
    assert!(e.is_config(), "{e:?}");
    assert_names(&e, p, "! appsink name=mowam");

    let p = "nosuchcamerasrc ! appsink name=mowam";
    let e = open_err(p);
    assert!(e.is_config(), "{e:?}");
    assert_names(&e, p, "`nosuchcamerasrc` is in no installed plugin");

    // Jetson's camera source, on a machine without NVIDIA's plugins.
    let p = "nvarguscamerasrc sensor-id=0 ! nvvidconv ! appsink name=mowam";
    let e = open_err(p);
    assert_names(&e, p, "nvidia-l4t-gstreamer");

    // Negotiation fails while starting: GStreamer's message, and what to put in.
    let p = "videotestsrc ! video/x-raw,format=NV12 ! appsink name=mowam";
    let e = open_err(p);
    assert!(matches!(e, CameraError::Device { .. }), "{e:?}");
    assert_names(&e, p, "videoconvert");
}

#[test]
fn a_finite_stream_ends_after_its_frames() {
    // Not live: sync=true plays it at 30 fps, so every frame arrives.
    let p = "videotestsrc num-buffers=5 ! video/x-raw,format=RGB,width=320,height=240,\
             framerate=30/1 ! appsink name=mowam";
    let mut src = open(p, ResizeMode::Stretch);
    let mut out = vec![0u8; OUT * OUT * 3];
    let mut sequences = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    let end = loop {
        assert!(Instant::now() < deadline, "no end of stream: {sequences:?}");
        match src.next_frame(&mut out, Duration::from_secs(1)) {
            Ok(Some(s)) => sequences.push(s.sequence),
            Ok(None) => {}
            Err(e) => break e,
        }
    };
    assert!(matches!(end, CameraError::Ended { .. }), "{end:?}");
    assert_names(&end, p, "end of stream");
    assert_eq!(sequences.last(), Some(&4), "{sequences:?}");
    assert!(sequences.windows(2).all(|w| w[0] < w[1]), "{sequences:?}");
    // Still ended.
    assert!(matches!(
        src.next_frame(&mut out, Duration::ZERO),
        Err(CameraError::Ended { .. })
    ));
}
