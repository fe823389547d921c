//! V4L2 capture: USB (UVC) cameras and capture cards read straight through the kernel's video
//! API, in pure Rust over `libc` ioctls (no bindgen and no C library, so the aarch64
//! cross-build needs nothing but the Rust target).
//!
//! - [`V4l2Source`] (a [`ViewSource`](crate::camera::ViewSource)) negotiates the format, size
//!   and rate at open (`VIDIOC_S_FMT`, `VIDIOC_S_PARM`, strict: a driver that substitutes
//!   something else is a configuration error naming what it offers), maps its driver buffers
//!   (`VIDIOC_REQBUFS`, `VIDIOC_QUERYBUF`, `mmap`), queues them and starts streaming. Each
//!   `next_frame` polls, dequeues every filled buffer, queues all but the newest again at once,
//!   converts the newest and queues it again. It allocates nothing.
//! - Timestamps: a buffer flagged `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC` is stamped with the
//!   driver's time (start of exposure for UVC, which sets `TSTAMP_SRC_SOE`), mapped onto the
//!   episode clock by the [`MonotonicMap`](crate::camera::MonotonicMap) sampled in `attach`
//!   and never later than its dequeue; any other is stamped with its dequeue time, and
//!   `describe()` says which.
//! - Counting: a gap in the driver's sequence numbers between two dequeued buffers (delivered
//!   or skipped) is that many dropped frames; a buffer flagged `V4L2_BUF_FLAG_ERROR`, a frame
//!   that does not decode, or one shorter than its format needs is corrupt. Older buffers
//!   skipped for a newer one count as neither.
//! - [`list_devices`] is `mowam-run cameras`: every `/dev/videoN`, its stable names and what
//!   it offers, printed as the `[cameras.<view>]` settings to copy.

mod device;
mod list;
mod negotiate;
mod stream;
mod sys;

pub use device::V4l2Source;
pub use list::{
    list_devices, DeviceDetails, DeviceInfo, FormatInfo, FrameRates, FrameSize, SizeInfo,
};
pub use negotiate::FourCc;

/// Sizes and offsets of the V4L2 structs and the ioctl request numbers as this crate lays them
/// out, one `name 0xvalue` line each (`tests/camera_v4l2.rs` compares them with the C header).
#[doc(hidden)]
pub fn layout_report() -> String {
    sys::layout_report()
}
