//! `[cameras.<view>]`: which source feeds each of the bundle's views, and what to ask it for.
//!
//! ```toml
//! [cameras.agentview]
//! source = "v4l2:/dev/v4l/by-id/usb-046d_C922_Pro_Stream_Webcam_1234-video-index0"
//! format = "mjpeg"        # what the device delivers (v4l2 only): mjpeg, yuyv, rgb24, bgr24
//! width = 640
//! height = 480
//! fps = 30
//!
//! [cameras.wrist]
//! source = "gst:nvarguscamerasrc sensor-id=0 ! nvvidconv ! video/x-raw,format=RGBA ! appsink name=mowam"
//! ```

use std::{path::PathBuf, str::FromStr, time::Duration};

use serde::Deserialize;

use super::convert::PixelFormat;

/// Where one view's frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// The built-in simulator's renderer (with `--robot sim`; a twin at the measured joints
    /// with `--robot serial:`).
    Sim,
    /// A V4L2 capture device (`/dev/videoN` or a stable `/dev/v4l/by-id/...` link).
    V4l2(PathBuf),
    /// A GStreamer pipeline description ending in an `appsink` (Cargo feature `gstreamer`).
    Gst(String),
    /// The camera frames and their timestamps from an earlier `--record`ing.
    Replay(PathBuf),
}

impl SourceSpec {
    /// The source as the user writes it.
    pub fn spelling(&self) -> String {
        match self {
            SourceSpec::Sim => "sim".into(),
            SourceSpec::V4l2(p) => format!("v4l2:{}", p.display()),
            SourceSpec::Gst(p) => format!("gst:{p}"),
            SourceSpec::Replay(p) => format!("replay:{}", p.display()),
        }
    }
}

impl FromStr for SourceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let nonempty = |rest: &str, what: &str| {
            if rest.trim().is_empty() {
                Err(format!("camera source {s:?} names no {what}"))
            } else {
                Ok(rest.to_string())
            }
        };
        if s == "sim" {
            Ok(SourceSpec::Sim)
        } else if let Some(rest) = s.strip_prefix("v4l2:") {
            nonempty(rest, "device").map(|p| SourceSpec::V4l2(p.into()))
        } else if let Some(rest) = s.strip_prefix("gst:") {
            nonempty(rest, "pipeline").map(SourceSpec::Gst)
        } else if let Some(rest) = s.strip_prefix("replay:") {
            nonempty(rest, "recording").map(|p| SourceSpec::Replay(p.into()))
        } else {
            Err(format!(
                "camera source {s:?}: expected `sim`, `v4l2:/dev/PATH`, `gst:PIPELINE ! appsink` or `replay:FILE.mcap`"
            ))
        }
    }
}

impl<'de> Deserialize<'de> for SourceSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// What to ask a device for. Every field is optional: a V4L2 device keeps what it has for the
/// ones not given (and reports what it negotiated).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CaptureRequest {
    /// Pixel format the device should deliver.
    pub format: Option<PixelFormat>,
    /// Frame width, pixels.
    pub width: Option<usize>,
    /// Frame height, pixels.
    pub height: Option<usize>,
    /// Frames per second.
    pub fps: Option<f64>,
    /// Driver buffers to queue (V4L2; default 4).
    pub buffers: Option<u32>,
}

/// One `[cameras.<view>]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewConfig {
    /// `sim`, `v4l2:/dev/...`, `gst:... ! appsink` or `replay:FILE.mcap`.
    pub source: SourceSpec,
    /// Pixel format to request (`mjpeg`, `yuyv`, `rgb24`, `bgr24`, `rgba`).
    pub format: Option<PixelFormat>,
    /// Width to request.
    pub width: Option<usize>,
    /// Height to request.
    pub height: Option<usize>,
    /// Rate to request (frames per second).
    pub fps: Option<f64>,
    /// Driver buffers (V4L2).
    pub buffers: Option<u32>,
}

impl ViewConfig {
    /// A view fed by `source` with nothing requested.
    pub fn new(source: SourceSpec) -> ViewConfig {
        ViewConfig {
            source,
            format: None,
            width: None,
            height: None,
            fps: None,
            buffers: None,
        }
    }

    /// The device request this table makes.
    pub fn request(&self) -> CaptureRequest {
        CaptureRequest {
            format: self.format,
            width: self.width,
            height: self.height,
            fps: self.fps,
            buffers: self.buffers,
        }
    }

    /// Checks the numbers; `view` names the table in the message.
    pub fn validate(&self, view: &str) -> Result<(), String> {
        let side = |v: Option<usize>, key: &str| match v {
            Some(n) if !(1..=super::convert::MAX_SOURCE_SIDE).contains(&n) => Err(format!(
                "[cameras.{view}] {key} = {n}: give 1 to {} pixels",
                super::convert::MAX_SOURCE_SIDE
            )),
            _ => Ok(()),
        };
        side(self.width, "width")?;
        side(self.height, "height")?;
        if let Some(f) = self.fps {
            if !(f.is_finite() && (0.1..=1000.0).contains(&f)) {
                return Err(format!(
                    "[cameras.{view}] fps = {f:?}: give a rate between 0.1 and 1000"
                ));
            }
        }
        if let Some(b) = self.buffers {
            if !(2..=32).contains(&b) {
                return Err(format!(
                    "[cameras.{view}] buffers = {b}: give 2 to 32 driver buffers"
                ));
            }
        }
        let device_only = self.format.is_some() || self.buffers.is_some();
        if device_only && !matches!(self.source, SourceSpec::V4l2(_)) {
            return Err(format!(
                "[cameras.{view}] format and buffers are V4L2 settings; a {} source gets its format from its pipeline or recording",
                self.source.spelling().split(':').next().unwrap_or("")
            ));
        }
        Ok(())
    }
}

/// Settings for all views: the sync rule and what a stalled camera may cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigSettings {
    /// Largest spread of a frame set's exposure times (default: half the shortest frame
    /// period among the views).
    pub max_spread: Option<Duration>,
    /// A view without a new frame for this long is reported as stopped (default 500 ms).
    pub stall_after: Duration,
    /// A stopped view that has not come back within this time ends the run as a robot fault
    /// (default 3 s).
    pub stall_timeout: Duration,
}

impl Default for RigSettings {
    fn default() -> Self {
        RigSettings {
            max_spread: None,
            stall_after: Duration::from_millis(500),
            stall_timeout: Duration::from_secs(3),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_and_bad_ones_are_named() {
        assert_eq!("sim".parse::<SourceSpec>(), Ok(SourceSpec::Sim));
        assert_eq!(
            "v4l2:/dev/video0".parse::<SourceSpec>(),
            Ok(SourceSpec::V4l2("/dev/video0".into()))
        );
        assert_eq!(
            "gst:videotestsrc ! appsink".parse::<SourceSpec>(),
            Ok(SourceSpec::Gst("videotestsrc ! appsink".into()))
        );
        assert!("v4l2:"
            .parse::<SourceSpec>()
            .unwrap_err()
            .contains("device"));
        let e = "usb:0".parse::<SourceSpec>().unwrap_err();
        assert!(e.contains("usb:0") && e.contains("v4l2:"), "{e}");
    }

    #[test]
    fn view_tables_are_checked() {
        let t: ViewConfig =
            toml::from_str("source = \"v4l2:/dev/video0\"\nformat = \"mjpeg\"\nfps = 30\n")
                .unwrap();
        assert_eq!(t.format, Some(PixelFormat::Mjpeg));
        assert!(t.validate("agentview").is_ok());
        let bad: ViewConfig =
            toml::from_str("source = \"gst:videotestsrc ! appsink\"\nformat = \"yuyv\"\n").unwrap();
        assert!(bad.validate("wrist").unwrap_err().contains("V4L2"));
        let bad: ViewConfig = toml::from_str("source = \"sim\"\nfps = 0\n").unwrap();
        assert!(bad.validate("wrist").unwrap_err().contains("fps"));
        assert!(toml::from_str::<ViewConfig>("source = \"sim\"\nrate = 3\n").is_err());
    }
}
