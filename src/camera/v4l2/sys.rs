//! The slice of `<linux/videodev2.h>` this source uses, written out by hand (no bindgen, so the
//! aarch64 cross-build needs no kernel headers or libclang).
//!
//! Every ioctl request number is computed from its argument type with the kernel's
//! `_IOR`/`_IOW`/`_IOWR` encoding and `size_of`, so a struct laid out wrong changes its number
//! and the driver refuses the call (`ENOTTY`) instead of reading past it. The unit tests pin the
//! numbers to the 64-bit Linux values and `tests/camera_v4l2.rs` compares sizes and offsets with
//! the C header itself.

#![allow(
    dead_code,
    reason = "FFI mirrors: every field is there for the layout, not all are read"
)]

use std::{fmt::Write as _, io, marker::PhantomData, mem::size_of, os::fd::RawFd};

/// `V4L2_BUF_TYPE_VIDEO_CAPTURE`.
pub(crate) const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
/// `V4L2_MEMORY_MMAP`.
pub(crate) const MEMORY_MMAP: u32 = 1;

/// `V4L2_CAP_VIDEO_CAPTURE`: single-planar capture.
pub(crate) const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
/// `V4L2_CAP_VIDEO_CAPTURE_MPLANE`: multi-planar capture (not supported here; named in errors).
pub(crate) const CAP_VIDEO_CAPTURE_MPLANE: u32 = 0x0000_1000;
/// `V4L2_CAP_STREAMING`: streaming I/O (MMAP/USERPTR/DMABUF).
pub(crate) const CAP_STREAMING: u32 = 0x0400_0000;
/// `V4L2_CAP_DEVICE_CAPS`: `device_caps` describes this node (`capabilities` the whole device).
pub(crate) const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
/// `V4L2_CAP_TIMEPERFRAME` (in `v4l2_captureparm.capability`): the rate can be set.
pub(crate) const CAP_TIMEPERFRAME: u32 = 0x1000;

/// `V4L2_BUF_FLAG_ERROR`: the driver says the data is damaged.
pub(crate) const BUF_FLAG_ERROR: u32 = 0x0000_0040;
/// `V4L2_BUF_FLAG_TIMESTAMP_MASK`.
pub(crate) const BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`: the timestamp is CLOCK_MONOTONIC.
pub(crate) const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;
/// `V4L2_BUF_FLAG_TIMESTAMP_COPY`: the timestamp was copied from an output buffer (m2m).
pub(crate) const BUF_FLAG_TIMESTAMP_COPY: u32 = 0x0000_4000;
/// `V4L2_BUF_FLAG_TSTAMP_SRC_MASK`.
pub(crate) const BUF_FLAG_TSTAMP_SRC_MASK: u32 = 0x0007_0000;
/// `V4L2_BUF_FLAG_TSTAMP_SRC_SOE`: taken at the start of exposure (else at the end of frame).
pub(crate) const BUF_FLAG_TSTAMP_SRC_SOE: u32 = 0x0001_0000;

/// `V4L2_FMT_FLAG_COMPRESSED`.
pub(crate) const FMT_FLAG_COMPRESSED: u32 = 0x0001;
/// `V4L2_FMT_FLAG_EMULATED`: converted in software by libv4l (not by the driver).
pub(crate) const FMT_FLAG_EMULATED: u32 = 0x0002;

/// `V4L2_FRMSIZE_TYPE_DISCRETE` (also `V4L2_FRMIVAL_TYPE_DISCRETE`).
pub(crate) const FRM_TYPE_DISCRETE: u32 = 1;
/// `V4L2_FRMSIZE_TYPE_CONTINUOUS` (also `V4L2_FRMIVAL_TYPE_CONTINUOUS`).
pub(crate) const FRM_TYPE_CONTINUOUS: u32 = 2;
/// `V4L2_FRMSIZE_TYPE_STEPWISE` (also `V4L2_FRMIVAL_TYPE_STEPWISE`).
pub(crate) const FRM_TYPE_STEPWISE: u32 = 3;

/// `V4L2_QUANTIZATION_FULL_RANGE`.
pub(crate) const QUANTIZATION_FULL_RANGE: u32 = 1;

/// `v4l2_fourcc(a, b, c, d)`: little-endian characters.
pub(crate) const fn fourcc(code: &[u8; 4]) -> u32 {
    u32::from_le_bytes(*code)
}

/// `V4L2_PIX_FMT_MJPEG`.
pub(crate) const PIX_FMT_MJPEG: u32 = fourcc(b"MJPG");
/// `V4L2_PIX_FMT_JPEG`: JPEG frames too (some cameras name them so).
pub(crate) const PIX_FMT_JPEG: u32 = fourcc(b"JPEG");
/// `V4L2_PIX_FMT_YUYV`.
pub(crate) const PIX_FMT_YUYV: u32 = fourcc(b"YUYV");
/// `V4L2_PIX_FMT_RGB24`.
pub(crate) const PIX_FMT_RGB24: u32 = fourcc(b"RGB3");
/// `V4L2_PIX_FMT_BGR24`.
pub(crate) const PIX_FMT_BGR24: u32 = fourcc(b"BGR3");
/// `V4L2_PIX_FMT_RGBA32`: bytes R, G, B, A.
pub(crate) const PIX_FMT_RGBA32: u32 = fourcc(b"AB24");

/// `struct v4l2_capability` (104 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct Capability {
    pub(crate) driver: [u8; 16],
    pub(crate) card: [u8; 32],
    pub(crate) bus_info: [u8; 32],
    pub(crate) version: u32,
    pub(crate) capabilities: u32,
    pub(crate) device_caps: u32,
    pub(crate) reserved: [u32; 3],
}

impl Capability {
    /// What this node can do: `device_caps` when the driver fills it in.
    pub(crate) fn node_caps(&self) -> u32 {
        if self.capabilities & CAP_DEVICE_CAPS != 0 {
            self.device_caps
        } else {
            self.capabilities
        }
    }
}

/// `struct v4l2_fmtdesc` (64 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FmtDesc {
    pub(crate) index: u32,
    pub(crate) type_: u32,
    pub(crate) flags: u32,
    pub(crate) description: [u8; 32],
    pub(crate) pixelformat: u32,
    pub(crate) mbus_code: u32,
    pub(crate) reserved: [u32; 3],
}

/// `struct v4l2_pix_format` (48 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub(crate) struct PixFormat {
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) pixelformat: u32,
    pub(crate) field: u32,
    pub(crate) bytesperline: u32,
    pub(crate) sizeimage: u32,
    pub(crate) colorspace: u32,
    pub(crate) priv_: u32,
    pub(crate) flags: u32,
    pub(crate) ycbcr_enc: u32,
    pub(crate) quantization: u32,
    pub(crate) xfer_func: u32,
}

/// The `fmt` union of `struct v4l2_format`: 200 bytes, pointer-aligned because one member
/// (`v4l2_window`) holds pointers.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) union FormatUnion {
    pub(crate) pix: PixFormat,
    pub(crate) raw_data: [u8; 200],
    align: [usize; 0],
}

/// `struct v4l2_format` (208 bytes on 64-bit).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct Format {
    pub(crate) type_: u32,
    pub(crate) fmt: FormatUnion,
}

impl Format {
    /// The single-planar pixel format (the member a capture type uses).
    pub(crate) fn pix(&self) -> PixFormat {
        // SAFETY: every member of the union is plain integers, so any bytes are a valid
        // `PixFormat`; the struct starts zeroed and the kernel fills `pix` for capture types.
        unsafe { self.fmt.pix }
    }

    /// Sets the single-planar pixel format.
    pub(crate) fn set_pix(&mut self, pix: PixFormat) {
        self.fmt.pix = pix;
    }
}

/// `struct v4l2_requestbuffers` (20 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct RequestBuffers {
    pub(crate) count: u32,
    pub(crate) type_: u32,
    pub(crate) memory: u32,
    pub(crate) capabilities: u32,
    pub(crate) flags: u8,
    pub(crate) reserved: [u8; 3],
}

/// `struct v4l2_timecode` (16 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct Timecode {
    pub(crate) type_: u32,
    pub(crate) flags: u32,
    pub(crate) frames: u8,
    pub(crate) seconds: u8,
    pub(crate) minutes: u8,
    pub(crate) hours: u8,
    pub(crate) userbits: [u8; 4],
}

/// The `m` union of `struct v4l2_buffer`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) union BufferM {
    pub(crate) offset: u32,
    pub(crate) userptr: libc::c_ulong,
    pub(crate) planes: usize,
    pub(crate) fd: i32,
}

/// `struct v4l2_buffer` (88 bytes on 64-bit).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct Buffer {
    pub(crate) index: u32,
    pub(crate) type_: u32,
    pub(crate) bytesused: u32,
    pub(crate) flags: u32,
    pub(crate) field: u32,
    pub(crate) timestamp: libc::timeval,
    pub(crate) timecode: Timecode,
    pub(crate) sequence: u32,
    pub(crate) memory: u32,
    pub(crate) m: BufferM,
    pub(crate) length: u32,
    pub(crate) reserved2: u32,
    pub(crate) request_fd: i32,
}

impl Buffer {
    /// A capture buffer descriptor for MMAP streaming, `index` for QUERYBUF/QBUF.
    pub(crate) fn mmap_capture(index: u32) -> Buffer {
        let mut b = Buffer::zeroed();
        b.index = index;
        b.type_ = BUF_TYPE_VIDEO_CAPTURE;
        b.memory = MEMORY_MMAP;
        b
    }

    /// The offset to pass to `mmap` (the `m.offset` member for MMAP buffers).
    pub(crate) fn mmap_offset(&self) -> u32 {
        // SAFETY: every member is an integer, so reading `offset` (the union's first 4 bytes)
        // is always defined; for MMAP buffers it is the member the driver fills.
        unsafe { self.m.offset }
    }
}

/// `struct v4l2_frmsize_discrete`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FrmSizeDiscrete {
    pub(crate) width: u32,
    pub(crate) height: u32,
}

/// `struct v4l2_frmsize_stepwise`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FrmSizeStepwise {
    pub(crate) min_width: u32,
    pub(crate) max_width: u32,
    pub(crate) step_width: u32,
    pub(crate) min_height: u32,
    pub(crate) max_height: u32,
    pub(crate) step_height: u32,
}

/// The anonymous size union of `struct v4l2_frmsizeenum`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) union FrmSizeUnion {
    pub(crate) discrete: FrmSizeDiscrete,
    pub(crate) stepwise: FrmSizeStepwise,
}

/// `struct v4l2_frmsizeenum` (44 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FrmSizeEnum {
    pub(crate) index: u32,
    pub(crate) pixel_format: u32,
    pub(crate) type_: u32,
    pub(crate) size: FrmSizeUnion,
    pub(crate) reserved: [u32; 2],
}

impl FrmSizeEnum {
    /// The size as discrete (only meaningful when `type_` says so).
    pub(crate) fn discrete(&self) -> FrmSizeDiscrete {
        // SAFETY: both members are plain `u32`s, so any bytes are valid for either.
        unsafe { self.size.discrete }
    }

    /// The size as stepwise (only meaningful when `type_` says so).
    pub(crate) fn stepwise(&self) -> FrmSizeStepwise {
        // SAFETY: both members are plain `u32`s, so any bytes are valid for either.
        unsafe { self.size.stepwise }
    }
}

/// `struct v4l2_fract`: a time per frame in seconds, `numerator / denominator`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Fract {
    pub(crate) numerator: u32,
    pub(crate) denominator: u32,
}

/// `struct v4l2_frmival_stepwise`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FrmIvalStepwise {
    pub(crate) min: Fract,
    pub(crate) max: Fract,
    pub(crate) step: Fract,
}

/// The anonymous interval union of `struct v4l2_frmivalenum`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) union FrmIvalUnion {
    pub(crate) discrete: Fract,
    pub(crate) stepwise: FrmIvalStepwise,
}

/// `struct v4l2_frmivalenum` (52 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct FrmIvalEnum {
    pub(crate) index: u32,
    pub(crate) pixel_format: u32,
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) type_: u32,
    pub(crate) ival: FrmIvalUnion,
    pub(crate) reserved: [u32; 2],
}

impl FrmIvalEnum {
    /// The interval as discrete (only meaningful when `type_` says so).
    pub(crate) fn discrete(&self) -> Fract {
        // SAFETY: every member is plain `u32`s, so any bytes are valid for either.
        unsafe { self.ival.discrete }
    }

    /// The interval as stepwise (only meaningful when `type_` says so).
    pub(crate) fn stepwise(&self) -> FrmIvalStepwise {
        // SAFETY: every member is plain `u32`s, so any bytes are valid for either.
        unsafe { self.ival.stepwise }
    }
}

/// `struct v4l2_captureparm` (40 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct CaptureParm {
    pub(crate) capability: u32,
    pub(crate) capturemode: u32,
    pub(crate) timeperframe: Fract,
    pub(crate) extendedmode: u32,
    pub(crate) readbuffers: u32,
    pub(crate) reserved: [u32; 4],
}

/// The `parm` union of `struct v4l2_streamparm` (200 bytes, 4-aligned).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) union StreamParmUnion {
    pub(crate) capture: CaptureParm,
    pub(crate) raw_data: [u8; 200],
}

/// `struct v4l2_streamparm` (204 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct StreamParm {
    pub(crate) type_: u32,
    pub(crate) parm: StreamParmUnion,
}

impl StreamParm {
    /// The capture member (what a capture type uses).
    pub(crate) fn capture(&self) -> CaptureParm {
        // SAFETY: every member is plain integers, so any bytes are a valid `CaptureParm`.
        unsafe { self.parm.capture }
    }

    /// Sets the capture member.
    pub(crate) fn set_capture(&mut self, capture: CaptureParm) {
        self.parm.capture = capture;
    }
}

/// A `repr(C)` struct of integers (and unions and arrays of them) for which all-zero bytes are
/// a valid value, as every V4L2 argument struct is.
///
/// # Safety
/// Implement only for types whose every bit pattern of zeros is valid.
pub(crate) unsafe trait Plain: Copy + Sized {
    /// All zeros: how every V4L2 argument starts (the reserved fields must be zero).
    fn zeroed() -> Self {
        // SAFETY: the trait's contract: all-zero bytes are a valid value of `Self`.
        unsafe { std::mem::zeroed() }
    }
}

macro_rules! plain {
    ($($t:ty),*) => {$(
        // SAFETY: a repr(C) struct of integers, integer arrays, `timeval` and unions of those
        // (no references, no enums, no `bool`): zero bytes are valid.
        unsafe impl Plain for $t {}
    )*};
}
plain!(
    Capability,
    FmtDesc,
    Format,
    RequestBuffers,
    Buffer,
    FrmSizeEnum,
    FrmIvalEnum,
    StreamParm
);
// SAFETY: a C `int`; zero is valid.
unsafe impl Plain for libc::c_int {}

/// `_IOC_NRBITS` etc. of the generic encoding (x86, arm, aarch64, riscv); powerpc, mips and
/// sparc use 3 direction bits, 13 size bits and other direction values.
#[cfg(not(any(
    target_arch = "powerpc",
    target_arch = "powerpc64",
    target_arch = "mips",
    target_arch = "mips64",
    target_arch = "sparc",
    target_arch = "sparc64"
)))]
mod ioc {
    pub(super) const SIZE_BITS: u32 = 14;
    pub(super) const WRITE: u64 = 1;
    pub(super) const READ: u64 = 2;
}
#[cfg(any(
    target_arch = "powerpc",
    target_arch = "powerpc64",
    target_arch = "mips",
    target_arch = "mips64",
    target_arch = "sparc",
    target_arch = "sparc64"
))]
mod ioc {
    pub(super) const SIZE_BITS: u32 = 13;
    pub(super) const WRITE: u64 = 4;
    pub(super) const READ: u64 = 2;
}

/// An ioctl request whose argument is a `T`: the number carries `size_of::<T>()`, which is how
/// many bytes the kernel copies in and out of the pointer it is given.
pub(crate) struct Request<T> {
    /// The request number.
    pub(crate) nr: u64,
    /// The name, for messages.
    pub(crate) name: &'static str,
    arg: PhantomData<fn(&mut T)>,
}

// Not derived: a derive would require `T: Clone`.
impl<T> Clone for Request<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Request<T> {}

/// `_IOC(dir, 'V', nr, sizeof(T))`.
const fn ioc<T>(dir: u64, nr: u8, name: &'static str) -> Request<T> {
    let size = size_of::<T>() as u64;
    // A struct too large for the size field would silently alias another request.
    assert!(size < (1 << ioc::SIZE_BITS));
    Request {
        nr: (dir << (16 + ioc::SIZE_BITS)) | (size << 16) | ((b'V' as u64) << 8) | nr as u64,
        name,
        arg: PhantomData,
    }
}

/// `VIDIOC_QUERYCAP`: `_IOR('V', 0, struct v4l2_capability)`.
pub(crate) const VIDIOC_QUERYCAP: Request<Capability> = ioc(ioc::READ, 0, "VIDIOC_QUERYCAP");
/// `VIDIOC_ENUM_FMT`: `_IOWR('V', 2, struct v4l2_fmtdesc)`.
pub(crate) const VIDIOC_ENUM_FMT: Request<FmtDesc> =
    ioc(ioc::READ | ioc::WRITE, 2, "VIDIOC_ENUM_FMT");
/// `VIDIOC_G_FMT`: `_IOWR('V', 4, struct v4l2_format)`.
pub(crate) const VIDIOC_G_FMT: Request<Format> = ioc(ioc::READ | ioc::WRITE, 4, "VIDIOC_G_FMT");
/// `VIDIOC_S_FMT`: `_IOWR('V', 5, struct v4l2_format)`.
pub(crate) const VIDIOC_S_FMT: Request<Format> = ioc(ioc::READ | ioc::WRITE, 5, "VIDIOC_S_FMT");
/// `VIDIOC_REQBUFS`: `_IOWR('V', 8, struct v4l2_requestbuffers)`.
pub(crate) const VIDIOC_REQBUFS: Request<RequestBuffers> =
    ioc(ioc::READ | ioc::WRITE, 8, "VIDIOC_REQBUFS");
/// `VIDIOC_QUERYBUF`: `_IOWR('V', 9, struct v4l2_buffer)`.
pub(crate) const VIDIOC_QUERYBUF: Request<Buffer> =
    ioc(ioc::READ | ioc::WRITE, 9, "VIDIOC_QUERYBUF");
/// `VIDIOC_QBUF`: `_IOWR('V', 15, struct v4l2_buffer)`.
pub(crate) const VIDIOC_QBUF: Request<Buffer> = ioc(ioc::READ | ioc::WRITE, 15, "VIDIOC_QBUF");
/// `VIDIOC_DQBUF`: `_IOWR('V', 17, struct v4l2_buffer)`.
pub(crate) const VIDIOC_DQBUF: Request<Buffer> = ioc(ioc::READ | ioc::WRITE, 17, "VIDIOC_DQBUF");
/// `VIDIOC_STREAMON`: `_IOW('V', 18, int)`.
pub(crate) const VIDIOC_STREAMON: Request<libc::c_int> = ioc(ioc::WRITE, 18, "VIDIOC_STREAMON");
/// `VIDIOC_STREAMOFF`: `_IOW('V', 19, int)`.
pub(crate) const VIDIOC_STREAMOFF: Request<libc::c_int> = ioc(ioc::WRITE, 19, "VIDIOC_STREAMOFF");
/// `VIDIOC_G_PARM`: `_IOWR('V', 21, struct v4l2_streamparm)`.
pub(crate) const VIDIOC_G_PARM: Request<StreamParm> =
    ioc(ioc::READ | ioc::WRITE, 21, "VIDIOC_G_PARM");
/// `VIDIOC_S_PARM`: `_IOWR('V', 22, struct v4l2_streamparm)`.
pub(crate) const VIDIOC_S_PARM: Request<StreamParm> =
    ioc(ioc::READ | ioc::WRITE, 22, "VIDIOC_S_PARM");
/// `VIDIOC_ENUM_FRAMESIZES`: `_IOWR('V', 74, struct v4l2_frmsizeenum)`.
pub(crate) const VIDIOC_ENUM_FRAMESIZES: Request<FrmSizeEnum> =
    ioc(ioc::READ | ioc::WRITE, 74, "VIDIOC_ENUM_FRAMESIZES");
/// `VIDIOC_ENUM_FRAMEINTERVALS`: `_IOWR('V', 75, struct v4l2_frmivalenum)`.
pub(crate) const VIDIOC_ENUM_FRAMEINTERVALS: Request<FrmIvalEnum> =
    ioc(ioc::READ | ioc::WRITE, 75, "VIDIOC_ENUM_FRAMEINTERVALS");

/// Runs one ioctl on `fd`, retrying on `EINTR`. Allocates nothing (an OS error is a code).
pub(crate) fn ioctl<T: Plain>(fd: RawFd, request: Request<T>, arg: &mut T) -> io::Result<()> {
    loop {
        // SAFETY: `arg` is a live, exclusive `T`, and the request number encodes
        // `size_of::<T>()` (see `ioc`), which is exactly what the kernel copies from and back
        // into the pointer; a `fd` that is not a V4L2 device just fails with ENOTTY.
        let rc = unsafe { libc::ioctl(fd, request.nr as libc::Ioctl, arg as *mut T) };
        if rc != -1 {
            return Ok(());
        }
        let e = io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::EINTR) {
            return Err(e);
        }
    }
}

/// A fixed-size C string field as text (up to the first NUL).
pub(crate) fn c_text(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).trim().to_string()
}

/// Sizes, offsets and request numbers as `name value` lines, in the same spelling as the C
/// program in `tests/camera_v4l2.rs` prints them from `<linux/videodev2.h>`.
pub(crate) fn layout_report() -> String {
    use std::mem::offset_of;
    let mut s = String::new();
    let mut line = |name: &str, value: u64| {
        let _ = writeln!(s, "{name} {value:#x}");
    };
    line("sizeof(v4l2_capability)", size_of::<Capability>() as u64);
    line(
        "v4l2_capability.capabilities",
        offset_of!(Capability, capabilities) as u64,
    );
    line(
        "v4l2_capability.device_caps",
        offset_of!(Capability, device_caps) as u64,
    );
    line("sizeof(v4l2_fmtdesc)", size_of::<FmtDesc>() as u64);
    line(
        "v4l2_fmtdesc.description",
        offset_of!(FmtDesc, description) as u64,
    );
    line(
        "v4l2_fmtdesc.pixelformat",
        offset_of!(FmtDesc, pixelformat) as u64,
    );
    line("sizeof(v4l2_pix_format)", size_of::<PixFormat>() as u64);
    line(
        "v4l2_pix_format.bytesperline",
        offset_of!(PixFormat, bytesperline) as u64,
    );
    line(
        "v4l2_pix_format.quantization",
        offset_of!(PixFormat, quantization) as u64,
    );
    line("sizeof(v4l2_format)", size_of::<Format>() as u64);
    line("v4l2_format.fmt", offset_of!(Format, fmt) as u64);
    line(
        "sizeof(v4l2_requestbuffers)",
        size_of::<RequestBuffers>() as u64,
    );
    line(
        "v4l2_requestbuffers.capabilities",
        offset_of!(RequestBuffers, capabilities) as u64,
    );
    line("sizeof(v4l2_buffer)", size_of::<Buffer>() as u64);
    line("v4l2_buffer.flags", offset_of!(Buffer, flags) as u64);
    line(
        "v4l2_buffer.timestamp",
        offset_of!(Buffer, timestamp) as u64,
    );
    line("v4l2_buffer.sequence", offset_of!(Buffer, sequence) as u64);
    line("v4l2_buffer.m", offset_of!(Buffer, m) as u64);
    line("v4l2_buffer.length", offset_of!(Buffer, length) as u64);
    line(
        "v4l2_buffer.request_fd",
        offset_of!(Buffer, request_fd) as u64,
    );
    line("sizeof(v4l2_frmsizeenum)", size_of::<FrmSizeEnum>() as u64);
    line(
        "v4l2_frmsizeenum.discrete",
        offset_of!(FrmSizeEnum, size) as u64,
    );
    line(
        "v4l2_frmsizeenum.reserved",
        offset_of!(FrmSizeEnum, reserved) as u64,
    );
    line("sizeof(v4l2_frmivalenum)", size_of::<FrmIvalEnum>() as u64);
    line(
        "v4l2_frmivalenum.discrete",
        offset_of!(FrmIvalEnum, ival) as u64,
    );
    line(
        "v4l2_frmivalenum.reserved",
        offset_of!(FrmIvalEnum, reserved) as u64,
    );
    line("sizeof(v4l2_streamparm)", size_of::<StreamParm>() as u64);
    line("v4l2_streamparm.parm", offset_of!(StreamParm, parm) as u64);
    line("sizeof(v4l2_captureparm)", size_of::<CaptureParm>() as u64);
    line(
        "v4l2_captureparm.timeperframe",
        offset_of!(CaptureParm, timeperframe) as u64,
    );
    for (name, nr) in request_numbers() {
        line(name, nr);
    }
    for (name, value) in [
        ("V4L2_PIX_FMT_MJPEG", PIX_FMT_MJPEG),
        ("V4L2_PIX_FMT_JPEG", PIX_FMT_JPEG),
        ("V4L2_PIX_FMT_YUYV", PIX_FMT_YUYV),
        ("V4L2_PIX_FMT_RGB24", PIX_FMT_RGB24),
        ("V4L2_PIX_FMT_BGR24", PIX_FMT_BGR24),
        ("V4L2_PIX_FMT_RGBA32", PIX_FMT_RGBA32),
        ("V4L2_CAP_VIDEO_CAPTURE", CAP_VIDEO_CAPTURE),
        ("V4L2_CAP_VIDEO_CAPTURE_MPLANE", CAP_VIDEO_CAPTURE_MPLANE),
        ("V4L2_CAP_STREAMING", CAP_STREAMING),
        ("V4L2_CAP_DEVICE_CAPS", CAP_DEVICE_CAPS),
        ("V4L2_CAP_TIMEPERFRAME", CAP_TIMEPERFRAME),
        ("V4L2_BUF_FLAG_ERROR", BUF_FLAG_ERROR),
        ("V4L2_BUF_FLAG_TIMESTAMP_MASK", BUF_FLAG_TIMESTAMP_MASK),
        (
            "V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC",
            BUF_FLAG_TIMESTAMP_MONOTONIC,
        ),
        ("V4L2_BUF_FLAG_TIMESTAMP_COPY", BUF_FLAG_TIMESTAMP_COPY),
        ("V4L2_BUF_FLAG_TSTAMP_SRC_MASK", BUF_FLAG_TSTAMP_SRC_MASK),
        ("V4L2_BUF_FLAG_TSTAMP_SRC_SOE", BUF_FLAG_TSTAMP_SRC_SOE),
        ("V4L2_FMT_FLAG_COMPRESSED", FMT_FLAG_COMPRESSED),
        ("V4L2_FMT_FLAG_EMULATED", FMT_FLAG_EMULATED),
        ("V4L2_FRMSIZE_TYPE_DISCRETE", FRM_TYPE_DISCRETE),
        ("V4L2_FRMSIZE_TYPE_CONTINUOUS", FRM_TYPE_CONTINUOUS),
        ("V4L2_FRMSIZE_TYPE_STEPWISE", FRM_TYPE_STEPWISE),
        ("V4L2_QUANTIZATION_FULL_RANGE", QUANTIZATION_FULL_RANGE),
        ("V4L2_BUF_TYPE_VIDEO_CAPTURE", BUF_TYPE_VIDEO_CAPTURE),
        ("V4L2_MEMORY_MMAP", MEMORY_MMAP),
    ] {
        line(name, u64::from(value));
    }
    s
}

/// Every request number, by its C name.
fn request_numbers() -> [(&'static str, u64); 14] {
    [
        (VIDIOC_QUERYCAP.name, VIDIOC_QUERYCAP.nr),
        (VIDIOC_ENUM_FMT.name, VIDIOC_ENUM_FMT.nr),
        (VIDIOC_G_FMT.name, VIDIOC_G_FMT.nr),
        (VIDIOC_S_FMT.name, VIDIOC_S_FMT.nr),
        (VIDIOC_REQBUFS.name, VIDIOC_REQBUFS.nr),
        (VIDIOC_QUERYBUF.name, VIDIOC_QUERYBUF.nr),
        (VIDIOC_QBUF.name, VIDIOC_QBUF.nr),
        (VIDIOC_DQBUF.name, VIDIOC_DQBUF.nr),
        (VIDIOC_STREAMON.name, VIDIOC_STREAMON.nr),
        (VIDIOC_STREAMOFF.name, VIDIOC_STREAMOFF.nr),
        (VIDIOC_G_PARM.name, VIDIOC_G_PARM.nr),
        (VIDIOC_S_PARM.name, VIDIOC_S_PARM.nr),
        (VIDIOC_ENUM_FRAMESIZES.name, VIDIOC_ENUM_FRAMESIZES.nr),
        (
            VIDIOC_ENUM_FRAMEINTERVALS.name,
            VIDIOC_ENUM_FRAMEINTERVALS.nr,
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_pointer_width = "64")]
    #[test]
    fn request_numbers_are_the_64_bit_linux_values() {
        let known: [(&str, u64); 14] = [
            ("VIDIOC_QUERYCAP", 0x8068_5600),
            ("VIDIOC_ENUM_FMT", 0xc040_5602),
            ("VIDIOC_G_FMT", 0xc0d0_5604),
            ("VIDIOC_S_FMT", 0xc0d0_5605),
            ("VIDIOC_REQBUFS", 0xc014_5608),
            ("VIDIOC_QUERYBUF", 0xc058_5609),
            ("VIDIOC_QBUF", 0xc058_560f),
            ("VIDIOC_DQBUF", 0xc058_5611),
            ("VIDIOC_STREAMON", 0x4004_5612),
            ("VIDIOC_STREAMOFF", 0x4004_5613),
            ("VIDIOC_G_PARM", 0xc0cc_5615),
            ("VIDIOC_S_PARM", 0xc0cc_5616),
            ("VIDIOC_ENUM_FRAMESIZES", 0xc02c_564a),
            ("VIDIOC_ENUM_FRAMEINTERVALS", 0xc034_564b),
        ];
        for ((name, nr), (want_name, want)) in request_numbers().into_iter().zip(known) {
            assert_eq!(name, want_name);
            assert_eq!(nr, want, "{name}: {nr:#x}, the kernel's is {want:#x}");
        }
    }

    #[cfg(target_pointer_width = "64")]
    #[test]
    fn structs_have_the_64_bit_sizes() {
        assert_eq!(size_of::<Capability>(), 104);
        assert_eq!(size_of::<FmtDesc>(), 64);
        assert_eq!(size_of::<PixFormat>(), 48);
        assert_eq!(size_of::<Format>(), 208);
        assert_eq!(size_of::<RequestBuffers>(), 20);
        assert_eq!(size_of::<Buffer>(), 88);
        assert_eq!(std::mem::offset_of!(Buffer, timestamp), 24);
        assert_eq!(std::mem::offset_of!(Buffer, m), 64);
        assert_eq!(size_of::<FrmSizeEnum>(), 44);
        assert_eq!(size_of::<FrmIvalEnum>(), 52);
        assert_eq!(size_of::<StreamParm>(), 204);
    }

    #[test]
    fn fourccs_read_as_their_letters() {
        assert_eq!(PIX_FMT_MJPEG, 0x4750_4a4d);
        assert_eq!(PIX_FMT_YUYV, 0x5659_5559);
        assert_eq!(c_text(b"uvcvideo\0\0\0junk"), "uvcvideo");
    }
}
