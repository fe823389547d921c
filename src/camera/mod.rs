//! Cameras: turning captured frames into the bundle's `[V, height, width, 3]` RGB layout.
//!
//! [`convert`] is the step every camera source shares: decode (MJPEG) or convert (YUYV, BGR,
//! RGBA) a frame and fit it to the bundle's size the way the model was trained
//! (`[observation] resize`: stretch, crop or pad), into a caller-owned buffer, without
//! allocating per frame after construction (MJPEG decoding excepted: zune-jpeg allocates
//! its per-image state).

pub mod convert;
