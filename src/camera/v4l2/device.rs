//! [`V4l2Source`]: one V4L2 capture device streaming into driver buffers mapped at open.

use std::{
    fs::File,
    io,
    os::{
        fd::{AsRawFd, RawFd},
        unix::fs::OpenOptionsExt,
    },
    path::{Path, PathBuf},
    ptr::NonNull,
    sync::Arc,
    time::Duration,
};

use super::{
    list::{self, FormatInfo},
    negotiate::{self, show_fps, FourCc},
    stream::{self, Dequeued, SequenceTracker, TimestampSource},
    sys::{self, ioctl, Plain},
};
use crate::{
    camera::{
        config::CaptureRequest,
        convert::{FrameConverter, PixelFormat, ResizeMode, SourceFormat, YuvRange},
        source::{monotonic_ns, CameraError, FrameStamp, MonotonicMap, SourceCounters, ViewSource},
    },
    rt::Clock,
};

/// Driver buffers when the request names none.
const DEFAULT_BUFFERS: u32 = 4;

/// `V4L2_COLORSPACE_JPEG`: full-range Y'CbCr when the quantization is left at its default.
const COLORSPACE_JPEG: u32 = 7;

/// Opens a V4L2 node the way every caller here does: read-write (streaming needs it),
/// non-blocking (waits are `poll`s with a timeout), close-on-exec.
pub(crate) fn open_node(path: &Path) -> io::Result<File> {
    File::options()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
}

/// One driver buffer mapped into this process.
#[derive(Debug)]
struct Mapping {
    ptr: NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is owned by one `Mapping` (never aliased by another Rust value) and is
// plain shared memory, valid from any thread until `munmap` in `drop`.
unsafe impl Send for Mapping {}

impl Mapping {
    /// Maps buffer `b` (from `VIDIOC_QUERYBUF`) of `fd` read-only.
    fn new(fd: RawFd, b: &sys::Buffer) -> io::Result<Mapping> {
        let len = b.length as usize;
        // SAFETY: a fresh shared read-only mapping chosen by the kernel (no address given), of
        // the length and at the offset the driver reported for this buffer; nothing else in
        // the process is touched.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_SHARED,
                fd,
                b.mmap_offset() as libc::off_t,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        let ptr =
            NonNull::new(ptr.cast::<u8>()).ok_or_else(|| io::Error::other("mmap gave NULL"))?;
        Ok(Mapping { ptr, len })
    }

    /// The first `len` bytes (at most the mapping).
    ///
    /// # Safety
    /// The buffer must be dequeued (the driver does not write to it) while the slice lives.
    unsafe fn frame(&self, len: usize) -> &[u8] {
        // SAFETY: `ptr` is a live mapping of `self.len` readable bytes; the caller guarantees
        // the driver leaves them alone while the borrow of `self` lasts.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), len.min(self.len)) }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the region `mmap` returned; nothing borrows it (`frame`
        // borrows `self`).
        unsafe {
            libc::munmap(self.ptr.as_ptr().cast(), self.len);
        }
    }
}

/// A V4L2 capture device (USB UVC cameras, capture cards) streaming with MMAP buffers: the
/// format, size and rate are negotiated and every buffer is mapped when it is opened, so
/// [`ViewSource::next_frame`] only polls, dequeues, converts and queues again.
#[derive(Debug)]
pub struct V4l2Source {
    view: String,
    path: PathBuf,
    card: String,
    // Declared before `file`: unmapped before the descriptor closes.
    maps: Vec<Mapping>,
    file: File,
    streaming: bool,
    converter: FrameConverter,
    fourcc: FourCc,
    period: Option<Duration>,
    /// What the last buffer's timestamp flags said (from `VIDIOC_QUERYBUF` until a frame came).
    timestamps: TimestampSource,
    clock_map: MonotonicMap,
    sequence: SequenceTracker,
    counters: SourceCounters,
}

impl V4l2Source {
    /// Opens `device` for `view`, sets the format, size and rate in `request` (keeping the
    /// device's current setting for what it does not name), maps `request.buffers` (default 4)
    /// driver buffers and starts streaming. Frames are fitted to `height × width` by `resize`
    /// (the bundle's observation size and mode).
    ///
    /// A driver that substitutes another format, size or rate for the one requested is a
    /// [`CameraError::Config`] naming what was asked and what the device offers; so is a node
    /// that is not a V4L2 capture device. A missing or unreadable device is a
    /// [`CameraError::Device`].
    pub fn open(
        view: &str,
        device: &Path,
        request: &CaptureRequest,
        height: usize,
        width: usize,
        resize: ResizeMode,
    ) -> Result<V4l2Source, CameraError> {
        let shown = device.display();
        let config = |message: String| CameraError::Config {
            view: view.to_string(),
            message,
        };
        let file = open_node(device).map_err(|e| CameraError::Device {
            view: view.to_string(),
            source_name: shown.to_string(),
            message: list::open_problem(&e),
        })?;
        let fd = file.as_raw_fd();
        let failed = |request: &str, e: io::Error| ioctl_error(view, device, request, &e);

        let mut cap = sys::Capability::zeroed();
        ioctl(fd, sys::VIDIOC_QUERYCAP, &mut cap).map_err(|e| match e.raw_os_error() {
            Some(libc::ENOTTY) | Some(libc::EINVAL) => config(format!(
                "{shown} is not a V4L2 device (VIDIOC_QUERYCAP: {e}); `mowam-run cameras` lists the cameras"
            )),
            _ => failed("VIDIOC_QUERYCAP", e),
        })?;
        let caps = cap.node_caps();
        let card = sys::c_text(&cap.card);
        if caps & sys::CAP_VIDEO_CAPTURE == 0 {
            return Err(config(if caps & sys::CAP_VIDEO_CAPTURE_MPLANE != 0 {
                format!("{shown} ({card}) is a multi-planar capture device, which the v4l2 source does not read; use a gst: pipeline")
            } else {
                format!("{shown} ({card}) is not a video capture node (a UVC camera also has a metadata node); `mowam-run cameras` lists the capture nodes")
            }));
        }
        if caps & sys::CAP_STREAMING == 0 {
            return Err(config(format!(
                "{shown} ({card}) does not support streaming I/O, which the v4l2 source needs"
            )));
        }
        let formats = list::enumerate_formats(fd);
        let offers = || list::offers(&formats);

        let mut fmt = sys::Format::zeroed();
        fmt.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        ioctl(fd, sys::VIDIOC_G_FMT, &mut fmt).map_err(|e| failed("VIDIOC_G_FMT", e))?;
        let asked = negotiate::wanted(request, &fmt.pix())
            .map_err(|m| config(format!("{shown}: {m}; it offers {}", offers())))?;
        fmt.set_pix(asked);
        ioctl(fd, sys::VIDIOC_S_FMT, &mut fmt).map_err(|e| match e.raw_os_error() {
            Some(libc::EINVAL) => config(format!(
                "{shown} refused {} (VIDIOC_S_FMT: {e}); it offers {}",
                negotiate::show(&asked),
                offers()
            )),
            _ => failed("VIDIOC_S_FMT", e),
        })?;
        let got = fmt.pix();
        let format = negotiate::check(request, &asked, &got)
            .map_err(|m| config(format!("{shown}: {m}; it offers {}", offers())))?;

        let converter = FrameConverter::new(source_format(format, &got), height, width, resize)
            .map_err(|e| config(format!("{shown}: {}: {e}", negotiate::show(&got))))?;
        let period = set_rate(view, device, fd, request.fps, &got, &formats)?;

        let mut source = V4l2Source {
            view: view.to_string(),
            path: device.to_path_buf(),
            card,
            maps: Vec::new(),
            file,
            streaming: false,
            converter,
            fourcc: FourCc(got.pixelformat),
            period,
            timestamps: TimestampSource::Dequeue,
            clock_map: MonotonicMap::default(),
            sequence: SequenceTracker::default(),
            counters: SourceCounters::default(),
        };
        // On an error from here `Drop` stops the stream and unmaps what was mapped.
        source.start(request.buffers.unwrap_or(DEFAULT_BUFFERS))?;
        Ok(source)
    }

    /// Requests, maps and queues the buffers, then starts streaming.
    fn start(&mut self, count: u32) -> Result<(), CameraError> {
        let fd = self.file.as_raw_fd();
        let mut req = sys::RequestBuffers::zeroed();
        req.count = count;
        req.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        req.memory = sys::MEMORY_MMAP;
        ioctl(fd, sys::VIDIOC_REQBUFS, &mut req).map_err(|e| match e.raw_os_error() {
            Some(libc::EINVAL) => CameraError::Config {
                view: self.view.clone(),
                message: format!(
                    "{} does not support MMAP streaming (VIDIOC_REQBUFS: {e})",
                    self.path.display()
                ),
            },
            _ => self.error("VIDIOC_REQBUFS", &e),
        })?;
        if req.count == 0 {
            return Err(self.device_error(format!(
                "VIDIOC_REQBUFS gave no buffers (asked for {count})"
            )));
        }
        self.maps.reserve_exact(req.count as usize);
        for index in 0..req.count {
            let mut b = sys::Buffer::mmap_capture(index);
            ioctl(fd, sys::VIDIOC_QUERYBUF, &mut b)
                .map_err(|e| self.error("VIDIOC_QUERYBUF", &e))?;
            if index == 0 {
                self.timestamps = TimestampSource::of(b.flags);
            }
            let map = Mapping::new(fd, &b).map_err(|e| self.error("mmap", &e))?;
            self.maps.push(map);
        }
        for index in 0..req.count {
            self.queue(index)?;
        }
        let mut kind = sys::BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        ioctl(fd, sys::VIDIOC_STREAMON, &mut kind)
            .map_err(|e| self.error("VIDIOC_STREAMON", &e))?;
        self.streaming = true;
        Ok(())
    }

    /// Gives buffer `index` back to the driver.
    fn queue(&self, index: u32) -> Result<(), CameraError> {
        let mut b = sys::Buffer::mmap_capture(index);
        ioctl(self.file.as_raw_fd(), sys::VIDIOC_QBUF, &mut b)
            .map_err(|e| self.error("VIDIOC_QBUF", &e))
    }

    /// Dequeues every buffer the driver has filled, queueing all but the newest usable one
    /// again at once, and counts sequence gaps and buffers the driver flagged as damaged.
    fn drain(&mut self) -> Result<Option<Dequeued>, CameraError> {
        let fd = self.file.as_raw_fd();
        let mut kept: Option<Dequeued> = None;
        loop {
            let mut b = sys::Buffer::mmap_capture(0);
            match ioctl(fd, sys::VIDIOC_DQBUF, &mut b) {
                Ok(()) => {}
                Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => return Ok(kept),
                Err(e) => return Err(self.error("VIDIOC_DQBUF", &e)),
            }
            let dequeued_ns = monotonic_ns();
            if b.index as usize >= self.maps.len() {
                return Err(self.device_error(format!(
                    "the driver returned buffer {} of {}",
                    b.index,
                    self.maps.len()
                )));
            }
            let (number, dropped) = self.sequence.observe(b.sequence);
            self.counters.dropped += dropped;
            let choice = stream::choose(
                kept,
                Dequeued {
                    index: b.index,
                    bytesused: b.bytesused,
                    flags: b.flags,
                    driver_ns: stream::timeval_ns(b.timestamp),
                    dequeued_ns,
                    sequence: number,
                },
            );
            if choice.released_corrupt {
                self.counters.corrupt += 1;
            }
            if let Some(old) = choice.release {
                self.queue(old.index)?;
            }
            kept = choice.keep;
        }
    }

    /// Converts a dequeued buffer into `out` and queues it again; `None` when it was corrupt
    /// (counted).
    fn deliver(&mut self, b: Dequeued, out: &mut [u8]) -> Result<Option<FrameStamp>, CameraError> {
        let map = &self.maps[b.index as usize];
        let converted = if b.bytesused as usize > map.len {
            None
        } else {
            // SAFETY: `b` was dequeued and is queued again only below, after the last use of
            // the slice.
            let frame = unsafe { map.frame(b.bytesused as usize) };
            Some(self.converter.convert(frame, out))
        };
        self.queue(b.index)?;
        match converted {
            Some(Ok(())) => {
                self.counters.delivered += 1;
                self.timestamps = TimestampSource::of(b.flags);
                Ok(Some(FrameStamp {
                    exposure: self.clock_map.to_pipeline(stream::exposure_ns(&b)),
                    sequence: b.sequence,
                }))
            }
            Some(Err(e)) if !e.is_corrupt() => Err(CameraError::Config {
                view: self.view.clone(),
                message: e.to_string(),
            }),
            Some(Err(e)) => {
                self.counters.corrupt += 1;
                tracing::debug!(view = %self.view, error = %e, "corrupt frame skipped");
                Ok(None)
            }
            None => {
                self.counters.corrupt += 1;
                tracing::debug!(view = %self.view, bytesused = b.bytesused, "frame larger than its buffer skipped");
                Ok(None)
            }
        }
    }

    /// Waits up to `timeout_ns` for the device to have a buffer; whether it reported an error
    /// condition (unplugged, stream stopped).
    fn wait(&self, timeout_ns: i128) -> Result<bool, CameraError> {
        let mut pfd = libc::pollfd {
            fd: self.file.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // Rounded up: a 0.4 ms wait must not become a busy poll of 0 ms.
        let ms = ((timeout_ns + 999_999) / 1_000_000).clamp(0, i128::from(libc::c_int::MAX));
        // SAFETY: one live, exclusive pollfd, and the count says one.
        let rc = unsafe { libc::poll(&mut pfd, 1, ms as libc::c_int) };
        if rc < 0 {
            let e = io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EINTR) {
                return Ok(false);
            }
            return Err(self.error("poll", &e));
        }
        Ok(pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0)
    }

    fn device_error(&self, message: String) -> CameraError {
        CameraError::Device {
            view: self.view.clone(),
            source_name: self.path.display().to_string(),
            message,
        }
    }

    fn error(&self, request: &str, e: &io::Error) -> CameraError {
        ioctl_error(&self.view, &self.path, request, e)
    }
}

/// A failed call on an open device as an error for `view`.
fn ioctl_error(view: &str, device: &Path, request: &str, e: &io::Error) -> CameraError {
    let message = match e.raw_os_error() {
        Some(libc::ENODEV) | Some(libc::EIO) | Some(libc::ENXIO) => {
            format!("the device went away (unplugged?) ({request}: {e})")
        }
        Some(libc::EBUSY) => format!(
            "busy: another program is streaming from it ({request}: {e}); `fuser {}` names it",
            device.display()
        ),
        _ => format!("{request} failed: {e}"),
    };
    CameraError::Device {
        view: view.to_string(),
        source_name: device.display().to_string(),
        message,
    }
}

/// The converter's view of a negotiated driver format.
fn source_format(format: PixelFormat, pix: &sys::PixFormat) -> SourceFormat {
    let stride = if format == PixelFormat::Mjpeg {
        0
    } else {
        pix.bytesperline as usize
    };
    // V4L2_MAP_QUANTIZATION_DEFAULT: Y'CbCr is limited range unless the colorspace is JPEG.
    let full = pix.quantization == sys::QUANTIZATION_FULL_RANGE
        || (pix.quantization == 0 && pix.colorspace == COLORSPACE_JPEG);
    SourceFormat::new(format, pix.width as usize, pix.height as usize)
        .with_stride(stride)
        .with_yuv_range(if full {
            YuvRange::Full
        } else {
            YuvRange::Limited
        })
}

/// Sets the requested rate (refusing a device that picks another), or reads the current one;
/// returns the frame period when the device reports one.
fn set_rate(
    view: &str,
    device: &Path,
    fd: RawFd,
    fps: Option<f64>,
    got: &sys::PixFormat,
    formats: &[FormatInfo],
) -> Result<Option<Duration>, CameraError> {
    let mut parm = sys::StreamParm::zeroed();
    parm.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    let current = ioctl(fd, sys::VIDIOC_G_PARM, &mut parm)
        .ok()
        .map(|()| parm.capture());
    let period = |t: sys::Fract| negotiate::fps_of(t).map(|f| Duration::from_secs_f64(1.0 / f));
    let Some(fps) = fps else {
        return Ok(current.and_then(|c| period(c.timeperframe)));
    };
    let offered = || {
        formats
            .iter()
            .filter(|f| f.fourcc.0 == got.pixelformat)
            .flat_map(|f| &f.sizes)
            .find(|s| s.size.allows(got.width, got.height))
            .map_or_else(|| "rates not listed".to_string(), |s| s.rates.to_string())
    };
    let settable = current.is_some_and(|c| c.capability & sys::CAP_TIMEPERFRAME != 0);
    if !settable {
        // Not an error: some drivers (and capture cards) run at a fixed rate and say so only
        // this way.
        tracing::warn!(
            "camera {view}: {} cannot set its frame rate; asked for {} fps, it offers {}",
            device.display(),
            show_fps(fps),
            offered()
        );
        return Ok(current.and_then(|c| period(c.timeperframe)));
    }
    let mut capture = current.unwrap_or_else(|| parm.capture());
    capture.timeperframe = negotiate::time_per_frame(fps);
    parm.set_capture(capture);
    ioctl(fd, sys::VIDIOC_S_PARM, &mut parm).map_err(|e| match e.raw_os_error() {
        Some(libc::EINVAL) => CameraError::Config {
            view: view.to_string(),
            message: format!(
                "{} refused {} fps at {} (VIDIOC_S_PARM: {e}); at that size it offers {}",
                device.display(),
                show_fps(fps),
                negotiate::show(got),
                offered()
            ),
        },
        _ => ioctl_error(view, device, "VIDIOC_S_PARM", &e),
    })?;
    let mut set = parm.capture().timeperframe;
    if negotiate::fps_of(set).is_none() {
        // A driver that does not write the result back: ask again.
        parm.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        ioctl(fd, sys::VIDIOC_G_PARM, &mut parm)
            .map_err(|e| ioctl_error(view, device, "VIDIOC_G_PARM", &e))?;
        set = parm.capture().timeperframe;
    }
    match negotiate::fps_of(set) {
        Some(now) if negotiate::rate_matches(fps, now) => Ok(period(set)),
        now => Err(CameraError::Config {
            view: view.to_string(),
            message: format!(
                "{}: asked for {} fps at {}, the device set {}; at that size it offers {}",
                device.display(),
                show_fps(fps),
                negotiate::show(got),
                now.map_or_else(|| "no rate".to_string(), |r| format!("{} fps", show_fps(r))),
                offered()
            ),
        }),
    }
}

impl ViewSource for V4l2Source {
    fn is_jpeg(&self) -> bool {
        self.converter.source().format == PixelFormat::Mjpeg
    }

    fn next_frame(
        &mut self,
        out: &mut [u8],
        timeout: Duration,
    ) -> Result<Option<FrameStamp>, CameraError> {
        if out.len() != self.converter.output_len() {
            return Err(CameraError::Config {
                view: self.view.clone(),
                message: format!(
                    "output buffer holds {} bytes, but a {}x{} RGB image is {}",
                    out.len(),
                    self.converter.height(),
                    self.converter.width(),
                    self.converter.output_len()
                ),
            });
        }
        let deadline = monotonic_ns() + timeout.as_nanos() as i128;
        loop {
            if let Some(b) = self.drain()? {
                match self.deliver(b, out)? {
                    Some(stamp) => return Ok(Some(stamp)),
                    // Corrupt: wait for the next one within the same deadline.
                    None => continue,
                }
            }
            let left = deadline - monotonic_ns();
            if left <= 0 {
                return Ok(None);
            }
            if self.wait(left)? {
                // An error condition with nothing to dequeue: DQBUF would not fail on a
                // non-blocking fd in every driver, so say what poll said.
                if let Some(b) = self.drain()? {
                    if let Some(stamp) = self.deliver(b, out)? {
                        return Ok(Some(stamp));
                    }
                    continue;
                }
                return Err(self.device_error(
                    "the device went away (unplugged?) (poll reported an error)".to_string(),
                ));
            }
        }
    }

    fn attach(&mut self, clock: &Arc<dyn Clock>) -> Result<(), CameraError> {
        self.clock_map = MonotonicMap::sample(clock.as_ref());
        // Frames exposed before the episode began are not its observations.
        if let Some(b) = self.drain()? {
            self.queue(b.index)?;
        }
        Ok(())
    }

    fn frame_period(&self) -> Option<Duration> {
        self.period
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        let s = self.converter.source();
        let rate = self.period.map_or_else(
            || "rate unknown".to_string(),
            |p| format!("{} fps", show_fps(1.0 / p.as_secs_f64())),
        );
        let name = match self.fourcc.pixel_format() {
            Some(PixelFormat::Mjpeg) if self.fourcc.0 == sys::PIX_FMT_JPEG => {
                "mjpeg (JPEG)".to_string()
            }
            Some(p) => p.to_string(),
            None => self.fourcc.to_string(),
        };
        format!(
            "v4l2 {} ({}): {name} {}x{} @ {rate}, {} buffers, {}",
            self.path.display(),
            self.card,
            s.width,
            s.height,
            self.maps.len(),
            self.timestamps.describe()
        )
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        if self.streaming {
            let mut kind = sys::BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            // Nothing to do about a failure (an unplugged device): closing frees it anyway.
            let _ = ioctl(self.file.as_raw_fd(), sys::VIDIOC_STREAMOFF, &mut kind);
        }
        // Unmap before the descriptor closes (the field order does the same; this says so).
        self.maps.clear();
    }
}
