//! Cameras: where each of the bundle's views gets its frames, and turning those frames into
//! the bundle's `[V, height, width, 3]` RGB layout with exposure timestamps.
//!
//! - [`convert`]: the step every source shares: decode (MJPEG) or convert (YUYV, BGR, RGBA) a
//!   frame and fit it to the bundle's size the way the model was trained (`[observation]
//!   resize`: stretch, crop or pad), into a caller-owned buffer.
//! - [`source`]: the [`ViewSource`] trait every source implements, and the mapping of driver
//!   timestamps onto the pipeline clock.
//! - [`config`]: `[cameras.<view>]` tables.

pub mod config;
pub mod convert;
#[cfg(feature = "gstreamer")]
pub mod gst;
pub mod replay;
pub mod rig;
pub mod sim;
pub mod source;
#[cfg(target_os = "linux")]
pub mod v4l2;

pub use config::{CaptureRequest, RigSettings, SourceSpec, ViewConfig};
pub use rig::{CameraRig, Cameras, RigInput, SharedRig, ViewCounters};
pub use source::{CameraError, FrameStamp, MonotonicMap, SourceCounters, ViewSource};
