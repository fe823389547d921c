//! `mowam-run cameras`: what someone setting up a robot runs first. `list` shows the V4L2
//! devices (formats, sizes, rates, stable names); `check` opens the configured sources for a
//! while and measures what the run would see.

use std::{
    fmt::Write as _,
    path::Path,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::{Duration, Instant},
};

use crate::{
    bundle::Bundle,
    camera::{Cameras, FrameStamp, SourceSpec},
    config::Config,
    pipeline::{LatencySamples, PipelineError},
    plan::CameraPlan,
    rt::{Clock, CorePlan, RealClock},
};

/// The V4L2 capture devices of this machine, readable.
pub fn list() -> String {
    #[cfg(target_os = "linux")]
    {
        let devices = crate::camera::v4l2::list_devices();
        if devices.is_empty() {
            return "no V4L2 devices (/dev/video*): plug in a USB camera, or on a Jetson use a CSI camera through gst: (docs/cameras.md)\n".into();
        }
        let mut out = String::new();
        for d in devices {
            let _ = writeln!(out, "{d}");
        }
        out
    }
    #[cfg(not(target_os = "linux"))]
    {
        "V4L2 exists on Linux only; use gst: sources here\n".into()
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Opens every configured source for `seconds` and reports per view: frames, measured fps,
/// drops, corrupt frames, exposure → buffer latency, sync rejections and stalls, and the
/// spread of the frame sets.
pub fn check(
    model: &Path,
    config: &Config,
    flag: Option<&SourceSpec>,
    seconds: f64,
    stop: &Arc<AtomicBool>,
) -> Result<String, crate::Error> {
    if !(seconds.is_finite() && (0.1..=3600.0).contains(&seconds)) {
        return Err(PipelineError::Config(format!(
            "--seconds {seconds}: give 0.1 to 3600 seconds"
        ))
        .into());
    }
    let bundle = Bundle::open(model)?;
    let plan = CameraPlan::resolve(&bundle, &config.cameras, flag, false)?;
    if plan == CameraPlan::Robot {
        return Err(PipelineError::Config(
            "no real cameras to check: give [cameras.<view>] tables in --config FILE, or --cameras SOURCE for every view".into(),
        )
        .into());
    }
    let max_age = config.pipeline.max_observation_age;
    let Some(rig) = plan.open(&bundle, max_age, CorePlan::of_process())? else {
        return Ok(String::new());
    };
    let mut rig = rig;
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    rig.attach(&clock).map_err(PipelineError::from)?;
    let d = bundle.dims;
    let mut out_buf = vec![0u8; d.views * d.height * d.width * 3];
    let mut stamps = vec![FrameStamp::default(); d.views];
    let before = rig.counters();
    // Each built, not cloned: a clone of an empty Vec has no capacity.
    let mut buffer: Vec<_> = (0..d.views)
        .map(|_| LatencySamples::with_capacity(1 << 16))
        .collect();
    let mut spread = LatencySamples::with_capacity(1 << 16);
    let mut sets = 0u64;
    let started = Instant::now();
    let watch = Duration::from_secs_f64(seconds);
    while started.elapsed() < watch && !stop.load(Ordering::Relaxed) {
        let now = clock.now();
        if rig
            .capture(now, &mut out_buf, &mut stamps)
            .map_err(PipelineError::from)?
        {
            sets += 1;
            let lo = stamps.iter().map(|s| s.exposure).min().unwrap_or_default();
            let hi = stamps.iter().map(|s| s.exposure).max().unwrap_or_default();
            spread.record(hi - lo);
            let lat = rig.0.lock().map(|r| r.buffer_latencies().to_vec());
            for (h, l) in buffer.iter_mut().zip(lat.unwrap_or_default()) {
                h.record(l);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let elapsed = started.elapsed().as_secs_f64();
    let after = rig.counters();
    let tolerance = rig.0.lock().map(|r| r.tolerance()).unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "cameras check: {:.1} s, bundle {} ({} views at {}x{}, resize {})",
        elapsed,
        bundle.manifest.name,
        d.views,
        d.width,
        d.height,
        bundle.manifest.observation.resize
    );
    for (v, (a, b)) in after.iter().zip(&before).enumerate() {
        let frames = a.source_counts.delivered - b.source_counts.delivered;
        let _ = writeln!(
            out,
            "  {:<12} {}\n               {} frames, {:.1} fps, dropped {}, corrupt {}, exposure -> buffer p50 {:.1} ms p99 {:.1} ms, sync rejections {}, too old {}, stalls {}",
            a.view,
            a.source,
            frames,
            frames as f64 / elapsed,
            a.source_counts.dropped - b.source_counts.dropped,
            a.source_counts.corrupt - b.source_counts.corrupt,
            buffer[v].quantile_ms(0.5),
            buffer[v].quantile_ms(0.99),
            a.sync_rejections,
            a.stale,
            a.stalls
        );
    }
    let _ = writeln!(
        out,
        "  frame sets   {sets}, spread p50 {:.1} ms max {:.1} ms (tolerance {:.1} ms)",
        spread.quantile_ms(0.5),
        spread.quantile_ms(1.0),
        ms(tolerance)
    );
    if sets == 0 {
        return Err(PipelineError::Config(format!(
            "{out}no frame set in {elapsed:.1} s: a camera delivers nothing, or the views never line up within {:.1} ms ([cameras] max_spread_ms)",
            ms(tolerance)
        ))
        .into());
    }
    Ok(out)
}
