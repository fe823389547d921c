//! One captured camera frame into the bundle's image layout: `height × width × 3` RGB `u8`.
//!
//! Every camera source (V4L2, GStreamer, replay) hands its frames to a [`FrameConverter`],
//! built once per view for the source's pixel format and size and the bundle's size and
//! [`ResizeMode`]. Every buffer is allocated when it is built; converting a frame into the
//! caller's slice allocates nothing, except inside the MJPEG decoder (zune-jpeg builds its
//! per-image state, a few small buffers, for every image it decodes; `tests/camera_convert.rs`
//! measures and bounds the count).
//!
//! **Formats.** [`PixelFormat::Rgb24`], [`PixelFormat::Bgr24`] and [`PixelFormat::Rgba`]
//! (alpha dropped) are read in place. [`PixelFormat::Yuyv`] (packed 4:2:2, `Y0 U Y1 V`) is
//! converted with yuvutils-rs using the BT.601 matrix and, by default, limited ("studio")
//! range — Y in 16..=235, Cb/Cr in 16..=240 — which is what V4L2 UVC cameras send unless they
//! say otherwise; [`YuvRange::Full`] is for the cameras that send 0..=255 (V4L2's
//! `V4L2_QUANTIZATION_FULL_RANGE`). Both pixels of a pair take the pair's chroma (no chroma
//! interpolation). yuvutils computes in 6-bit fixed point, so a pixel may differ from the exact
//! BT.601 formula by a grey level or two. [`PixelFormat::Mjpeg`] is decoded with zune-jpeg
//! (pure Rust) in strict mode: a frame that is empty, does not start with the JPEG start of
//! image marker, does not end with the end-of-image marker (after the zero padding some UVC
//! cameras add), fails to decode, or decodes to another size than configured is a
//! [`FrameError::Corrupt`] that says why, and the caller's buffer is left untouched — no
//! partial image is ever passed on. The decoder runs under `catch_unwind`, so a decoder bug on
//! a hostile frame is a corrupt frame too, not a dead capture thread.
//!
//! **Resizing** is PIL's `Image.resize(..., Image.BILINEAR)`, re-implemented here so that its
//! coefficients are computed once, when the converter is built: a triangle filter whose support
//! grows with the scale when shrinking (antialiasing), weights normalised to sum 1, rounded to
//! 22-bit fixed point, a horizontal pass then a vertical pass, each rounded to `u8` — Pillow's
//! `Resample.c` step for step (`precompute_coeffs`, `normalize_coeffs_8bpc`,
//! `ImagingResampleHorizontal_8bpc`/`Vertical_8bpc`), so the output equals Pillow's. (Pillow's
//! crop box is a C `float`, and so is it here.) fast_image_resize, the crate first chosen for
//! this, computes its coefficients (and allocates a vector per output pixel) on every call,
//! which the capture thread must not do; `benches/camera.rs` times both.
//!
//! The three [`ResizeMode`]s, for a source of `sw × sh` and a bundle of `width × height`:
//! - `stretch`: `resize((width, height))` of the whole frame.
//! - `crop`: PIL's `ImageOps.fit(image, (width, height), BILINEAR, centering=(0.5, 0.5))`:
//!   the largest centred box of the bundle's aspect ratio (fractional edges allowed) is resized
//!   to the full output.
//! - `pad`: openpi's `image_tools.resize_with_pad`: `ratio = max(sw / width, sh / height)`, the
//!   frame is resized to `int(sw / ratio) × int(sh / ratio)` (truncated) and pasted at
//!   `(int((width - rw) / 2), int((height - rh) / 2))` on black, so an odd leftover pixel
//!   goes to the right/bottom.
//!
//! When the source box maps onto output pixels one to one (the frame already has the bundle's
//! size, or a crop/pad needs no scaling) the pixels are copied straight.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::{fmt, str::FromStr};

use yuvutils_rs::{YuvPackedImage, YuvStandardMatrix};
use zune_jpeg::zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
use zune_jpeg::JpegDecoder;

use crate::bundle::ObservationSpec;

/// Channels of the converted image (RGB).
pub const CHANNELS: usize = 3;

/// Largest source side accepted, pixels (a JPEG cannot exceed 65535).
pub const MAX_SOURCE_SIDE: usize = 16384;

/// Largest output side, pixels (the manifest's bound).
pub const MAX_OUTPUT_SIDE: usize = crate::bundle::MAX_IMAGE_SIDE;

/// Pillow's fixed point for 8-bit images: 32 bits − 8 for the pixel − 2 for sign and overflow.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// How a camera frame is fitted to the bundle's image size: the manifest's
/// `observation.resize` (see the module docs for the exact rules).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum ResizeMode {
    /// Resize to exactly height × width, ignoring the aspect ratio (the default).
    #[default]
    Stretch,
    /// Scale to cover height × width, then cut out the centre (PIL's `ImageOps.fit`).
    Crop,
    /// Scale to fit inside height × width, then pad centred with black (openpi's
    /// `resize_with_pad`).
    Pad,
}

impl ResizeMode {
    /// Every mode, in the order the docs list them.
    pub const ALL: [ResizeMode; 3] = [ResizeMode::Stretch, ResizeMode::Crop, ResizeMode::Pad];

    /// The manifest's spelling: `stretch`, `crop` or `pad`.
    pub fn as_str(self) -> &'static str {
        match self {
            ResizeMode::Stretch => "stretch",
            ResizeMode::Crop => "crop",
            ResizeMode::Pad => "pad",
        }
    }
}

impl fmt::Display for ResizeMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ResizeMode {
    type Err = String;

    /// Parses the manifest's spelling (exactly; `Stretch` is not `stretch`).
    fn from_str(s: &str) -> Result<Self, String> {
        ResizeMode::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| {
                format!("{s:?} is not a resize mode; choose \"stretch\", \"crop\" or \"pad\"")
            })
    }
}

/// The layout of a captured frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Packed `R G B`, 3 bytes per pixel (V4L2 `RGB3`).
    Rgb24,
    /// Packed `B G R`, 3 bytes per pixel (V4L2 `BGR3`, OpenCV's order).
    Bgr24,
    /// Packed `R G B A`, 4 bytes per pixel; alpha is dropped.
    Rgba,
    /// Packed YUV 4:2:2, `Y0 U Y1 V`, 2 bytes per pixel (V4L2 `YUYV`, GStreamer `YUY2`).
    Yuyv,
    /// One JPEG image per frame (V4L2 `MJPG`).
    Mjpeg,
}

impl PixelFormat {
    /// Every format.
    pub const ALL: [PixelFormat; 5] = [
        PixelFormat::Rgb24,
        PixelFormat::Bgr24,
        PixelFormat::Rgba,
        PixelFormat::Yuyv,
        PixelFormat::Mjpeg,
    ];

    /// The configuration spelling: `rgb24`, `bgr24`, `rgba`, `yuyv`, `mjpeg`.
    pub fn as_str(self) -> &'static str {
        match self {
            PixelFormat::Rgb24 => "rgb24",
            PixelFormat::Bgr24 => "bgr24",
            PixelFormat::Rgba => "rgba",
            PixelFormat::Yuyv => "yuyv",
            PixelFormat::Mjpeg => "mjpeg",
        }
    }

    /// Bytes per pixel of a raw format; `None` for MJPEG (compressed).
    pub fn bytes_per_pixel(self) -> Option<usize> {
        match self {
            PixelFormat::Rgb24 | PixelFormat::Bgr24 => Some(3),
            PixelFormat::Rgba => Some(4),
            PixelFormat::Yuyv => Some(2),
            PixelFormat::Mjpeg => None,
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for PixelFormat {
    type Err = String;

    /// Parses [`PixelFormat::as_str`]'s names, and the FourCC-style `yuy2` and `mjpg`.
    fn from_str(s: &str) -> Result<Self, String> {
        let alias = match s {
            "yuy2" => "yuyv",
            "mjpg" => "mjpeg",
            other => other,
        };
        PixelFormat::ALL
            .into_iter()
            .find(|f| f.as_str() == alias)
            .ok_or_else(|| {
                format!(
                    "{s:?} is not a pixel format; choose \"mjpeg\", \"yuyv\", \"rgb24\", \"bgr24\" or \"rgba\""
                )
            })
    }
}

impl<'de> serde::Deserialize<'de> for PixelFormat {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The quantisation range of a YUV source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum YuvRange {
    /// Y 16..=235, Cb/Cr 16..=240 (BT.601 "studio" range): what V4L2 cameras send by default.
    #[default]
    Limited,
    /// Y, Cb and Cr 0..=255 (JPEG's range).
    Full,
}

/// What a source delivers: pixel format, size, row stride and YUV range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SourceFormat {
    /// Pixel layout.
    pub format: PixelFormat,
    /// Frame width, pixels.
    pub width: usize,
    /// Frame height, pixels.
    pub height: usize,
    /// Bytes per row of a raw format (V4L2's `bytesperline`); 0 = tightly packed. Ignored for
    /// MJPEG.
    pub stride: usize,
    /// Range of a YUV format; ignored for the others (a JPEG is full range by definition).
    pub yuv_range: YuvRange,
}

impl SourceFormat {
    /// A tightly packed source, limited-range YUV.
    pub fn new(format: PixelFormat, width: usize, height: usize) -> Self {
        SourceFormat {
            format,
            width,
            height,
            stride: 0,
            yuv_range: YuvRange::Limited,
        }
    }

    /// The same with `bytes_per_row` per row (0 = tightly packed).
    pub fn with_stride(self, bytes_per_row: usize) -> Self {
        SourceFormat {
            stride: bytes_per_row,
            ..self
        }
    }

    /// The same with another YUV range.
    pub fn with_yuv_range(self, range: YuvRange) -> Self {
        SourceFormat {
            yuv_range: range,
            ..self
        }
    }

    /// Bytes of pixel data per row of a raw format (0 for MJPEG).
    pub fn row_bytes(&self) -> usize {
        self.format.bytes_per_pixel().unwrap_or(0) * self.width
    }

    /// Bytes from one row's start to the next's (0 for MJPEG).
    pub fn row_stride(&self) -> usize {
        if self.stride == 0 {
            self.row_bytes()
        } else {
            self.stride
        }
    }

    /// Smallest frame a raw format can be (the last row need not be padded); 0 for MJPEG.
    pub fn min_frame_len(&self) -> usize {
        match self.format {
            PixelFormat::Mjpeg => 0,
            _ => self.row_stride() * (self.height - 1) + self.row_bytes(),
        }
    }
}

/// A converter that cannot be built: the sizes or the stride make no sense.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SetupError {
    /// A source side is 0 or too large.
    #[error("source frames of {width}x{height}: each side must be 1 to {MAX_SOURCE_SIDE} pixels")]
    SourceSize {
        /// Source width.
        width: usize,
        /// Source height.
        height: usize,
    },
    /// An output side is 0 or too large.
    #[error("an output of {height}x{width} (height x width): each side must be 1 to {MAX_OUTPUT_SIDE} pixels")]
    OutputSize {
        /// Output height.
        height: usize,
        /// Output width.
        width: usize,
    },
    /// YUYV carries two pixels per chroma pair.
    #[error("YUYV frames must have an even width, not {width}")]
    OddYuyvWidth {
        /// Source width.
        width: usize,
    },
    /// The row stride is shorter than a row.
    #[error("a row stride of {stride} bytes is shorter than a {format} row of {width} pixels ({row_bytes} bytes)")]
    Stride {
        /// Pixel format.
        format: PixelFormat,
        /// Source width.
        width: usize,
        /// Requested stride.
        stride: usize,
        /// Bytes a row needs.
        row_bytes: usize,
    },
    /// `pad` would scale one side of the frame to nothing.
    #[error("padding a {sw}x{sh} frame into {height}x{width} (height x width) leaves no image ({rw}x{rh}); the aspect ratio is too extreme")]
    NothingLeft {
        /// Source width.
        sw: usize,
        /// Source height.
        sh: usize,
        /// Output height.
        height: usize,
        /// Output width.
        width: usize,
        /// Resized width.
        rw: usize,
        /// Resized height.
        rh: usize,
    },
}

/// Why one frame could not be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The caller's output slice has the wrong length (a bug in the caller, not the camera).
    #[error("output buffer holds {got} bytes, but a {height}x{width} RGB image is {expected}")]
    Output {
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        got: usize,
        /// Output height.
        height: usize,
        /// Output width.
        width: usize,
    },
    /// The frame is damaged or not what the source was configured for: drop it and count it.
    #[error("corrupt {format} frame: {why}")]
    Corrupt {
        /// The configured format.
        format: PixelFormat,
        /// What is wrong with it.
        why: Corrupt,
    },
}

impl FrameError {
    /// Whether the frame itself was at fault (drop and count it) rather than the caller.
    pub fn is_corrupt(&self) -> bool {
        matches!(self, FrameError::Corrupt { .. })
    }
}

/// What is wrong with a corrupt frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Corrupt {
    /// A raw frame shorter than its size needs.
    #[error("{got} bytes, but a {width}x{height} frame ({stride} bytes per row) needs at least {needed}")]
    Short {
        /// Bytes received.
        got: usize,
        /// Bytes needed.
        needed: usize,
        /// Configured width.
        width: usize,
        /// Configured height.
        height: usize,
        /// Row stride.
        stride: usize,
    },
    /// No bytes at all.
    #[error("empty")]
    Empty,
    /// Not a JPEG.
    #[error("does not start with the JPEG start-of-image marker FF D8")]
    NotJpeg,
    /// Cut short (a USB transfer that lost its tail).
    #[error("truncated: {len} bytes without the end-of-image marker FF D9 at the end")]
    Truncated {
        /// Bytes received (trailing zero padding not counted).
        len: usize,
    },
    /// A JPEG of another size than configured.
    #[error("decodes to {width}x{height}, not the configured {expected_width}x{expected_height}")]
    Size {
        /// Decoded width.
        width: usize,
        /// Decoded height.
        height: usize,
        /// Configured width.
        expected_width: usize,
        /// Configured height.
        expected_height: usize,
    },
    /// The decoder or converter refused it.
    #[error("{0}")]
    Decode(String),
    /// The JPEG decoder panicked on it (caught; a decoder bug on this input).
    #[error("the JPEG decoder panicked on it")]
    Panicked,
}

/// Where the source lands in the output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// The part of the source that is used: left, top, width, height in source pixels
    /// (fractional for some crops).
    pub source: [f64; 4],
    /// Where it goes in the output: x, y, width, height in output pixels (the rest is black).
    pub output: [usize; 4],
}

/// One axis of Pillow's separable filter: for each output pixel, the first input pixel and
/// the 22-bit fixed-point weights of the pixels from there.
#[derive(Debug, Clone)]
struct Axis {
    /// Weights per output pixel (the stride of `weights`).
    ksize: usize,
    /// First input pixel and number of weights, per output pixel.
    bounds: Vec<(usize, usize)>,
    /// `ksize` weights per output pixel.
    weights: Vec<i32>,
}

impl Axis {
    /// Pillow's `precompute_coeffs` with the bilinear (triangle) filter, then
    /// `normalize_coeffs_8bpc`: input `[in0, in1)` of `in_size` pixels onto `out_size` pixels.
    fn bilinear(in_size: usize, in0: f64, in1: f64, out_size: usize) -> Axis {
        const SUPPORT: f64 = 1.0;
        let triangle = |x: f64| {
            let x = x.abs();
            if x < 1.0 {
                1.0 - x
            } else {
                0.0
            }
        };
        let scale = (in1 - in0) / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = SUPPORT * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut bounds = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; ksize * out_size];
        let mut k = vec![0f64; ksize];
        for xx in 0..out_size {
            let center = in0 + (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C's (int) truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = xmax.saturating_sub(xmin).min(ksize);
            let mut ww = 0.0;
            for (x, w) in k[..n].iter_mut().enumerate() {
                *w = triangle(((x + xmin) as f64 - center + 0.5) * ss);
                ww += *w;
            }
            let out = &mut weights[xx * ksize..][..n];
            for (o, w) in out.iter_mut().zip(&k[..n]) {
                let w = if ww != 0.0 { w / ww } else { *w };
                let fixed = w * f64::from(1u32 << PRECISION_BITS);
                *o = if w < 0.0 {
                    (-0.5 + fixed) as i32
                } else {
                    (0.5 + fixed) as i32
                };
            }
            bounds.push((xmin, n));
        }
        Axis {
            ksize,
            bounds,
            weights,
        }
    }

    fn taps(&self, out: usize) -> (usize, &[i32]) {
        let (start, n) = self.bounds[out];
        (start, &self.weights[out * self.ksize..][..n])
    }
}

#[inline(always)]
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Pillow's two-pass resample of a source box onto an output rectangle.
#[derive(Debug, Clone)]
struct Resampler {
    /// Horizontal weights (absolute source columns); `None` when the columns map one to one.
    horiz: Option<Axis>,
    /// Vertical weights (source rows, relative to `first_row` when `horiz` is set).
    vert: Option<Axis>,
    /// First source row read.
    first_row: usize,
    /// Source rows read.
    rows: usize,
    /// Source column of output column 0 when there is no horizontal pass.
    first_col: usize,
    /// The horizontal pass's output, `rows` × output width × 3, when both passes run.
    temp: Vec<u8>,
    /// One output row's accumulators for the vertical pass.
    acc: Vec<i32>,
}

impl Resampler {
    /// Pillow's `ImagingResampleInner` plan for a box of a `sw × sh` source onto `dw × dh`.
    fn new(sw: usize, sh: usize, b: [f64; 4], dw: usize, dh: usize) -> Resampler {
        let [left, top, bw, bh] = b;
        let (right, bottom) = (left + bw, top + bh);
        let acc = vec![0i32; dw * CHANNELS];
        if left.fract() == 0.0 && top.fract() == 0.0 && bw == dw as f64 && bh == dh as f64 {
            // One to one: Pillow's weights would be 1 and 0, the same as a copy.
            return Resampler {
                horiz: None,
                vert: None,
                first_row: top as usize,
                rows: dh,
                first_col: left as usize,
                temp: Vec::new(),
                acc,
            };
        }
        let need_h = dw != sw || left != 0.0 || right != dw as f64;
        let need_v = dh != sh || top != 0.0 || bottom != dh as f64;
        let horiz = need_h.then(|| Axis::bilinear(sw, left, right, dw));
        let mut vert = Axis::bilinear(sh, top, bottom, dh);
        // Source rows the vertical pass reads.
        let first_row = vert.bounds[0].0;
        let last = vert.bounds[dh - 1];
        let rows = last.0 + last.1 - first_row;
        let (first_row, rows, temp) = match (need_h, need_v) {
            (true, true) => {
                for b in &mut vert.bounds {
                    b.0 -= first_row;
                }
                (first_row, rows, vec![0u8; rows * dw * CHANNELS])
            }
            // Horizontal only: every source row, one to one (so `top` is 0).
            _ => (0, dh, Vec::new()),
        };
        Resampler {
            horiz,
            vert: need_v.then_some(vert),
            first_row,
            rows,
            first_col: left as usize,
            temp,
            acc,
        }
    }

    /// Resamples `src` (3-byte pixels, `stride` bytes per row) into the `dw`-pixel-wide rows
    /// of `out` that start at byte `out_at`, `out_stride` bytes apart.
    fn run(&mut self, src: &[u8], stride: usize, out: &mut [u8], out_at: usize, out_stride: usize) {
        let row_len = self.acc.len();
        match (&self.horiz, &self.vert) {
            (Some(h), Some(v)) => {
                let at = self.first_row * stride;
                horizontal(h, &src[at..], stride, self.rows, &mut self.temp, 0, row_len);
                let temp = &self.temp[..];
                let rows = move |r: usize| &temp[r * row_len..][..row_len];
                vertical(v, &mut self.acc, rows, out, out_at, out_stride);
            }
            (Some(h), None) => {
                let at = self.first_row * stride;
                horizontal(h, &src[at..], stride, self.rows, out, out_at, out_stride);
            }
            (None, Some(v)) => {
                let col = self.first_col * CHANNELS;
                let rows = move |r: usize| &src[r * stride + col..][..row_len];
                vertical(v, &mut self.acc, rows, out, out_at, out_stride);
            }
            (None, None) => {
                for y in 0..self.rows {
                    let from = (self.first_row + y) * stride + self.first_col * CHANNELS;
                    out[out_at + y * out_stride..][..row_len]
                        .copy_from_slice(&src[from..][..row_len]);
                }
            }
        }
    }
}

/// `ImagingResampleHorizontal_8bpc`: `rows` rows of 3-byte pixels, `stride` bytes apart in
/// `src`, into rows `out_stride` bytes apart from byte `out_at` of `out`.
fn horizontal(
    axis: &Axis,
    src: &[u8],
    stride: usize,
    rows: usize,
    out: &mut [u8],
    out_at: usize,
    out_stride: usize,
) {
    const HALF: i32 = 1 << (PRECISION_BITS - 1);
    let row_len = axis.bounds.len() * CHANNELS;
    for y in 0..rows {
        let row = &src[y * stride..];
        let dst = &mut out[out_at + y * out_stride..][..row_len];
        for (xx, px) in dst.chunks_exact_mut(CHANNELS).enumerate() {
            let (start, k) = axis.taps(xx);
            let input = &row[start * CHANNELS..][..k.len() * CHANNELS];
            let (mut r, mut g, mut b) = (HALF, HALF, HALF);
            for (p, &w) in input.chunks_exact(CHANNELS).zip(k) {
                r += i32::from(p[0]) * w;
                g += i32::from(p[1]) * w;
                b += i32::from(p[2]) * w;
            }
            px[0] = clip8(r);
            px[1] = clip8(g);
            px[2] = clip8(b);
        }
    }
}

/// `ImagingResampleVertical_8bpc`: each output row (`out_stride` bytes apart from byte
/// `out_at`) from the input rows `row(r)`.
fn vertical<'s>(
    axis: &Axis,
    acc: &mut [i32],
    row: impl Fn(usize) -> &'s [u8],
    out: &mut [u8],
    out_at: usize,
    out_stride: usize,
) {
    const HALF: i32 = 1 << (PRECISION_BITS - 1);
    for yy in 0..axis.bounds.len() {
        let (start, k) = axis.taps(yy);
        acc.fill(HALF);
        for (j, &w) in k.iter().enumerate() {
            for (a, &p) in acc.iter_mut().zip(row(start + j)) {
                *a += i32::from(p) * w;
            }
        }
        let dst = &mut out[out_at + yy * out_stride..][..acc.len()];
        for (o, &a) in dst.iter_mut().zip(acc.iter()) {
            *o = clip8(a);
        }
    }
}

/// Converts frames of one source into the bundle's RGB layout, allocation-free per frame
/// (see the module docs).
#[derive(Debug, Clone)]
pub struct FrameConverter {
    source: SourceFormat,
    height: usize,
    width: usize,
    resize: ResizeMode,
    fit: Fit,
    resampler: Resampler,
    /// The whole frame as tight RGB (YUYV, MJPEG and RGBA sources); empty otherwise.
    rgb: Vec<u8>,
    jpeg: DecoderOptions,
}

impl FrameConverter {
    /// A converter from `source` frames to `height × width` RGB fitted by `resize`.
    pub fn new(
        source: SourceFormat,
        height: usize,
        width: usize,
        resize: ResizeMode,
    ) -> Result<FrameConverter, SetupError> {
        let (sw, sh) = (source.width, source.height);
        if !(1..=MAX_SOURCE_SIDE).contains(&sw) || !(1..=MAX_SOURCE_SIDE).contains(&sh) {
            return Err(SetupError::SourceSize {
                width: sw,
                height: sh,
            });
        }
        if !(1..=MAX_OUTPUT_SIDE).contains(&width) || !(1..=MAX_OUTPUT_SIDE).contains(&height) {
            return Err(SetupError::OutputSize { height, width });
        }
        if source.format == PixelFormat::Yuyv && sw % 2 == 1 {
            return Err(SetupError::OddYuyvWidth { width: sw });
        }
        if source.format != PixelFormat::Mjpeg
            && source.stride != 0
            && source.stride < source.row_bytes()
        {
            return Err(SetupError::Stride {
                format: source.format,
                width: sw,
                stride: source.stride,
                row_bytes: source.row_bytes(),
            });
        }
        let fit = fit(sw, sh, height, width, resize)?;
        let [_, _, dw, dh] = fit.output;
        let resampler = Resampler::new(sw, sh, fit.source, dw, dh);
        let rgb = match source.format {
            PixelFormat::Rgb24 | PixelFormat::Bgr24 => Vec::new(),
            PixelFormat::Rgba | PixelFormat::Yuyv | PixelFormat::Mjpeg => {
                vec![0u8; sw * sh * CHANNELS]
            }
        };
        let jpeg = DecoderOptions::new_fast()
            .set_strict_mode(true)
            .jpeg_set_out_colorspace(ColorSpace::RGB)
            .set_max_width(MAX_SOURCE_SIDE)
            .set_max_height(MAX_SOURCE_SIDE);
        Ok(FrameConverter {
            source,
            height,
            width,
            resize,
            fit,
            resampler,
            rgb,
            jpeg,
        })
    }

    /// A converter for one view of a bundle with this observation spec.
    pub fn for_observation(
        source: SourceFormat,
        observation: &ObservationSpec,
    ) -> Result<FrameConverter, SetupError> {
        FrameConverter::new(
            source,
            observation.height,
            observation.width,
            observation.resize,
        )
    }

    /// The source this converter reads.
    pub fn source(&self) -> SourceFormat {
        self.source
    }

    /// Output height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Output width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The resize mode.
    pub fn resize(&self) -> ResizeMode {
        self.resize
    }

    /// Bytes of one output image: height × width × 3.
    pub fn output_len(&self) -> usize {
        self.height * self.width * CHANNELS
    }

    /// Where the source lands in the output (to map image coordinates between the two).
    pub fn fit(&self) -> Fit {
        self.fit
    }

    /// Whether frames are copied without resampling (the source box maps one to one).
    pub fn is_copy(&self) -> bool {
        self.resampler.horiz.is_none() && self.resampler.vert.is_none()
    }

    /// Converts one frame into `out` (height × width × 3 RGB). On an error `out` is left as
    /// it was.
    pub fn convert(&mut self, frame: &[u8], out: &mut [u8]) -> Result<(), FrameError> {
        if out.len() != self.output_len() {
            return Err(FrameError::Output {
                expected: self.output_len(),
                got: out.len(),
                height: self.height,
                width: self.width,
            });
        }
        let format = self.source.format;
        let corrupt = |why| FrameError::Corrupt { format, why };
        let s = self.source;
        if format != PixelFormat::Mjpeg && frame.len() < s.min_frame_len() {
            return Err(corrupt(Corrupt::Short {
                got: frame.len(),
                needed: s.min_frame_len(),
                width: s.width,
                height: s.height,
                stride: s.row_stride(),
            }));
        }
        // A copy of the whole frame straight into `out` skips the intermediate RGB buffer
        // for the formats whose conversion cannot fail half-way.
        let whole = self.is_copy() && self.fit.output == [0, 0, self.width, self.height];
        match format {
            PixelFormat::Rgb24 | PixelFormat::Bgr24 => {
                self.place(Some(frame), s.row_stride(), out);
            }
            PixelFormat::Rgba if whole => rgba_to_rgb(frame, s, out),
            PixelFormat::Rgba => {
                rgba_to_rgb(frame, s, &mut self.rgb);
                self.place(None, s.width * CHANNELS, out);
            }
            PixelFormat::Yuyv if whole => yuyv_to_rgb(frame, s, out).map_err(corrupt)?,
            PixelFormat::Yuyv => {
                yuyv_to_rgb(frame, s, &mut self.rgb).map_err(corrupt)?;
                self.place(None, s.width * CHANNELS, out);
            }
            PixelFormat::Mjpeg => {
                // Into the converter's buffer first: a frame that fails half-way never
                // reaches `out`.
                decode_jpeg(frame, s, self.jpeg, &mut self.rgb).map_err(corrupt)?;
                self.place(None, s.width * CHANNELS, out);
            }
        }
        if format == PixelFormat::Bgr24 {
            for px in out.chunks_exact_mut(CHANNELS) {
                px.swap(0, 2);
            }
        }
        Ok(())
    }

    /// Fits a 3-byte-per-pixel image (`stride` bytes per row; `None`: the converter's RGB
    /// buffer) into `out`, black around it.
    fn place(&mut self, src: Option<&[u8]>, stride: usize, out: &mut [u8]) {
        let src = src.unwrap_or(&self.rgb);
        let [x0, y0, dw, dh] = self.fit.output;
        let out_stride = self.width * CHANNELS;
        if [x0, y0, dw, dh] != [0, 0, self.width, self.height] {
            out[..y0 * out_stride].fill(0);
            out[(y0 + dh) * out_stride..].fill(0);
            for row in out[y0 * out_stride..(y0 + dh) * out_stride].chunks_exact_mut(out_stride) {
                row[..x0 * CHANNELS].fill(0);
                row[(x0 + dw) * CHANNELS..].fill(0);
            }
        }
        self.resampler.run(
            src,
            stride,
            out,
            (y0 * self.width + x0) * CHANNELS,
            out_stride,
        );
    }
}

/// The source box and output rectangle of a resize mode (module docs).
fn fit(
    sw: usize,
    sh: usize,
    height: usize,
    width: usize,
    resize: ResizeMode,
) -> Result<Fit, SetupError> {
    let (swf, shf) = (sw as f64, sh as f64);
    let full = [0.0, 0.0, swf, shf];
    Ok(match resize {
        ResizeMode::Stretch => Fit {
            source: full,
            output: [0, 0, width, height],
        },
        ResizeMode::Crop => {
            // PIL's ImageOps.fit (bleed 0, centering 0.5), then its box as a C float.
            let (live_ratio, out_ratio) = (swf / shf, width as f64 / height as f64);
            let (cw, ch) = if live_ratio == out_ratio {
                (swf, shf)
            } else if live_ratio >= out_ratio {
                (out_ratio * shf, shf)
            } else {
                (swf, swf / out_ratio)
            };
            let (left, top) = ((swf - cw) * 0.5, (shf - ch) * 0.5);
            let f = |v: f64| f64::from(v as f32);
            let (l, t, r, b) = (f(left), f(top), f(left + cw), f(top + ch));
            Fit {
                source: [l, t, r - l, b - t],
                output: [0, 0, width, height],
            }
        }
        ResizeMode::Pad => {
            // openpi's _resize_with_pad_pil.
            if (sw, sh) == (width, height) {
                Fit {
                    source: full,
                    output: [0, 0, width, height],
                }
            } else {
                let ratio = (swf / width as f64).max(shf / height as f64);
                let rh = (shf / ratio) as usize;
                let rw = (swf / ratio) as usize;
                if rw == 0 || rh == 0 {
                    return Err(SetupError::NothingLeft {
                        sw,
                        sh,
                        height,
                        width,
                        rw,
                        rh,
                    });
                }
                let pad_h = ((height as f64 - rh as f64) / 2.0).max(0.0) as usize;
                let pad_w = ((width as f64 - rw as f64) / 2.0).max(0.0) as usize;
                Fit {
                    source: full,
                    output: [pad_w, pad_h, rw, rh],
                }
            }
        }
    })
}

fn rgba_to_rgb(frame: &[u8], s: SourceFormat, out: &mut [u8]) {
    let (stride, row_bytes) = (s.row_stride(), s.row_bytes());
    for (y, dst) in out.chunks_exact_mut(s.width * CHANNELS).enumerate() {
        let src = &frame[y * stride..][..row_bytes];
        for (d, p) in dst.chunks_exact_mut(CHANNELS).zip(src.chunks_exact(4)) {
            d.copy_from_slice(&p[..3]);
        }
    }
}

fn yuyv_to_rgb(frame: &[u8], s: SourceFormat, out: &mut [u8]) -> Result<(), Corrupt> {
    let range = match s.yuv_range {
        YuvRange::Limited => yuvutils_rs::YuvRange::Limited,
        YuvRange::Full => yuvutils_rs::YuvRange::Full,
    };
    let (stride, row_bytes, out_row) = (s.row_stride(), s.row_bytes(), s.width * CHANNELS);
    let convert = |yuy: &[u8], rows: usize, out: &mut [u8]| {
        let image = YuvPackedImage {
            yuy,
            yuy_stride: row_bytes as u32,
            width: s.width as u32,
            height: rows as u32,
        };
        yuvutils_rs::yuyv422_to_rgb(&image, out, out_row as u32, range, YuvStandardMatrix::Bt601)
            .map_err(|e| Corrupt::Decode(format!("YUYV converter: {e}")))
    };
    if stride == row_bytes {
        convert(&frame[..row_bytes * s.height], s.height, out)
    } else {
        // yuvutils wants tightly packed rows: one call per row.
        for (y, dst) in out.chunks_exact_mut(out_row).enumerate() {
            convert(&frame[y * stride..][..row_bytes], 1, dst)?;
        }
        Ok(())
    }
}

/// Decodes a whole JPEG of the configured size into `rgb`, or says why not.
fn decode_jpeg(
    frame: &[u8],
    s: SourceFormat,
    options: DecoderOptions,
    rgb: &mut [u8],
) -> Result<(), Corrupt> {
    if frame.is_empty() {
        return Err(Corrupt::Empty);
    }
    if !frame.starts_with(&[0xFF, 0xD8]) {
        return Err(Corrupt::NotJpeg);
    }
    // Some UVC cameras pad the frame with zeros after the end-of-image marker.
    let len = frame.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    let data = &frame[..len];
    if len < 4 || !data.ends_with(&[0xFF, 0xD9]) {
        return Err(Corrupt::Truncated { len });
    }
    let decoded = catch_unwind(AssertUnwindSafe(|| {
        let mut decoder = JpegDecoder::new_with_options(ZCursor::new(data), options);
        decoder
            .decode_headers()
            .map_err(|e| Corrupt::Decode(e.to_string()))?;
        let (width, height) = decoder
            .dimensions()
            .ok_or_else(|| Corrupt::Decode("no image size after the headers".into()))?;
        if (width, height) != (s.width, s.height) {
            return Err(Corrupt::Size {
                width,
                height,
                expected_width: s.width,
                expected_height: s.height,
            });
        }
        if decoder.output_buffer_size() != Some(rgb.len()) {
            return Err(Corrupt::Decode(format!(
                "the decoder would write {:?} bytes, not {} ({:?} output)",
                decoder.output_buffer_size(),
                rgb.len(),
                decoder.output_colorspace()
            )));
        }
        decoder
            .decode_into(rgb)
            .map_err(|e| Corrupt::Decode(e.to_string()))
    }));
    decoded.unwrap_or(Err(Corrupt::Panicked))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conv(sw: usize, sh: usize, h: usize, w: usize, mode: ResizeMode) -> FrameConverter {
        FrameConverter::new(SourceFormat::new(PixelFormat::Rgb24, sw, sh), h, w, mode).unwrap()
    }

    #[test]
    fn pad_places_like_openpi() {
        // 640x480 into 64x64: ratio 10, 64x48 at (0, 8).
        assert_eq!(
            conv(640, 480, 64, 64, ResizeMode::Pad).fit().output,
            [0, 8, 64, 48]
        );
        // 100x30 into 64x64: ratio 1.5625, int(19.2) = 19 rows, int(22.5) = 22 above.
        assert_eq!(
            conv(100, 30, 64, 64, ResizeMode::Pad).fit().output,
            [0, 22, 64, 19]
        );
        // Smaller than the output: scaled up to fit (openpi resizes up too).
        assert_eq!(
            conv(32, 16, 64, 64, ResizeMode::Pad).fit().output,
            [0, 16, 64, 32]
        );
        assert!(matches!(
            FrameConverter::new(
                SourceFormat::new(PixelFormat::Rgb24, 4000, 1),
                64,
                64,
                ResizeMode::Pad
            ),
            Err(SetupError::NothingLeft { .. })
        ));
    }

    #[test]
    fn crop_takes_the_centre_box() {
        let f = conv(640, 480, 64, 64, ResizeMode::Crop).fit();
        assert_eq!(f.source, [80.0, 0.0, 480.0, 480.0]);
        assert_eq!(f.output, [0, 0, 64, 64]);
        let f = conv(480, 640, 48, 64, ResizeMode::Crop).fit();
        assert_eq!(f.source, [0.0, 140.0, 480.0, 360.0]);
    }

    #[test]
    fn same_size_and_unscaled_boxes_copy() {
        for mode in ResizeMode::ALL {
            assert!(conv(64, 64, 64, 64, mode).is_copy(), "{mode}");
        }
        assert!(conv(64, 48, 64, 64, ResizeMode::Pad).is_copy());
        assert!(conv(80, 64, 64, 64, ResizeMode::Crop).is_copy());
        assert!(!conv(640, 480, 64, 64, ResizeMode::Stretch).is_copy());
    }

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (n, m) in [(640, 64), (480, 64), (64, 640), (7, 3), (3, 7)] {
            let a = Axis::bilinear(n, 0.0, n as f64, m);
            for o in 0..m {
                let (start, k) = a.taps(o);
                assert!(start + k.len() <= n);
                let sum: i32 = k.iter().sum();
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= k.len() as i32,
                    "{n}->{m}"
                );
            }
        }
    }

    #[test]
    fn a_constant_image_stays_constant_in_every_mode() {
        let frame = [7u8, 100, 250].repeat(50 * 30);
        for mode in ResizeMode::ALL {
            let mut c = conv(50, 30, 16, 20, mode);
            let mut out = vec![1u8; c.output_len()];
            c.convert(&frame, &mut out).unwrap();
            let [x0, y0, w, h] = c.fit().output;
            for y in 0..16 {
                for x in 0..20 {
                    let px = &out[(y * 20 + x) * 3..][..3];
                    let inside = (x0..x0 + w).contains(&x) && (y0..y0 + h).contains(&y);
                    assert_eq!(
                        px,
                        if inside { &[7, 100, 250] } else { &[0, 0, 0] },
                        "{mode}"
                    );
                }
            }
        }
    }

    #[test]
    fn bgr_and_rgba_come_out_as_rgb_and_strides_are_honoured() {
        let (w, h) = (6, 4);
        let stride = 3 * w + 5;
        let mut bgr = vec![0xEEu8; stride * h];
        let mut rgba = vec![0u8; 4 * w * h];
        for y in 0..h {
            for x in 0..w {
                let (r, g, b) = ((x * 40) as u8, (y * 60) as u8, 9);
                bgr[y * stride + 3 * x..][..3].copy_from_slice(&[b, g, r]);
                rgba[(y * w + x) * 4..][..4].copy_from_slice(&[r, g, b, 200]);
            }
        }
        let mut expected = vec![0u8; w * h * 3];
        for (px, src) in expected.chunks_exact_mut(3).zip(rgba.chunks_exact(4)) {
            px.copy_from_slice(&src[..3]);
        }
        for mode in ResizeMode::ALL {
            let s = SourceFormat::new(PixelFormat::Bgr24, w, h).with_stride(stride);
            let mut c = FrameConverter::new(s, h, w, mode).unwrap();
            let mut out = vec![0u8; c.output_len()];
            c.convert(&bgr, &mut out).unwrap();
            assert_eq!(out, expected);
            let s = SourceFormat::new(PixelFormat::Rgba, w, h);
            let mut c = FrameConverter::new(s, h, w, mode).unwrap();
            c.convert(&rgba, &mut out).unwrap();
            assert_eq!(out, expected);
        }
    }

    #[test]
    fn bad_setups_and_frames_are_errors_that_say_why() {
        let s = SourceFormat::new(PixelFormat::Yuyv, 7, 4);
        assert_eq!(
            FrameConverter::new(s, 4, 4, ResizeMode::Stretch).unwrap_err(),
            SetupError::OddYuyvWidth { width: 7 }
        );
        let s = SourceFormat::new(PixelFormat::Yuyv, 8, 4).with_stride(10);
        assert!(matches!(
            FrameConverter::new(s, 4, 4, ResizeMode::Stretch),
            Err(SetupError::Stride { .. })
        ));
        let s = SourceFormat::new(PixelFormat::Rgb24, 0, 4);
        assert!(FrameConverter::new(s, 4, 4, ResizeMode::Stretch).is_err());
        let s = SourceFormat::new(PixelFormat::Rgb24, 8, 4);
        assert!(FrameConverter::new(s, 0, 4, ResizeMode::Stretch).is_err());

        let mut c = FrameConverter::new(
            SourceFormat::new(PixelFormat::Yuyv, 8, 4),
            4,
            4,
            ResizeMode::Stretch,
        )
        .unwrap();
        let mut out = vec![5u8; 48];
        let e = c.convert(&[0; 63], &mut out).unwrap_err();
        assert!(e.is_corrupt());
        assert!(e.to_string().contains("63 bytes"), "{e}");
        assert!(c
            .convert(&[0; 64], &mut out[..47])
            .unwrap_err()
            .to_string()
            .contains("47"));
        assert_eq!(out, vec![5u8; 48]);

        let mut c = FrameConverter::new(
            SourceFormat::new(PixelFormat::Mjpeg, 8, 8),
            4,
            4,
            ResizeMode::Stretch,
        )
        .unwrap();
        for (frame, want) in [
            (&b""[..], "empty"),
            (&b"\x89PNG\r\n\x1a\n"[..], "FF D8"),
            (&b"\xFF\xD8\xFF\xE0\x00\x10JFIF"[..], "truncated"),
            (&b"\xFF\xD8\xFF\xD9\x00\x00"[..], "corrupt mjpeg frame"),
            (&b"\xFF\xD8\x01\x02\x03\xFF\xD9"[..], "corrupt mjpeg frame"),
        ] {
            let e = c.convert(frame, &mut out).unwrap_err();
            assert!(e.is_corrupt() && e.to_string().contains(want), "{e}");
        }
        assert_eq!(out, vec![5u8; 48]);
    }

    #[test]
    fn names_parse_back() {
        for f in PixelFormat::ALL {
            assert_eq!(f.as_str().parse::<PixelFormat>(), Ok(f));
        }
        assert_eq!("mjpg".parse::<PixelFormat>(), Ok(PixelFormat::Mjpeg));
        assert!("nv12".parse::<PixelFormat>().unwrap_err().contains("yuyv"));
        for m in ResizeMode::ALL {
            assert_eq!(m.as_str().parse::<ResizeMode>(), Ok(m));
        }
        assert!("fit".parse::<ResizeMode>().unwrap_err().contains("\"pad\""));
    }
}
