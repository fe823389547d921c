//! What GStreamer 1.22's `videotestsrc pattern=smpte` draws in its top two thirds: seven bars
//! of equal width, at full intensity. Shared by the GStreamer tests:
//! `#[path = "support/smpte.rs"] mod smpte;`.
#![allow(dead_code)]

/// The bars' RGB colours, left to right.
pub const SMPTE_TOP: [[u8; 3]; 7] = [
    [255, 255, 255],
    [255, 255, 0],
    [0, 255, 255],
    [0, 255, 0],
    [255, 0, 255],
    [255, 0, 0],
    [0, 0, 255],
];
