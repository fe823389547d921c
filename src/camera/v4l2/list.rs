//! What V4L2 cameras this machine has (`mowam-run cameras`): each `/dev/videoN`, its stable
//! names under `/dev/v4l/by-id` and `/dev/v4l/by-path`, and what it can deliver: per pixel
//! format, its frame sizes and per size its frame rates.

use std::{
    fmt, fs, io,
    os::fd::{AsRawFd, RawFd},
    path::{Path, PathBuf},
};

use super::{
    device::open_node,
    negotiate::{fps_of, show_fps, FourCc},
    sys::{self, ioctl, Plain},
};

/// Formats, sizes and rates enumerated per device at most (a guard against a driver that
/// never says "no more").
const MAX_ENTRIES: u32 = 256;

/// One `/dev/videoN` node.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    /// The node, e.g. `/dev/video0`.
    pub path: PathBuf,
    /// Every link in `/dev/v4l/by-id` and `/dev/v4l/by-path` that points at it, by-id first
    /// (they survive replugging and renumbering; by-id needs a camera with a serial number).
    pub stable_names: Vec<PathBuf>,
    /// What the device reports, or why it could not be read and what to do.
    pub details: Result<DeviceDetails, String>,
}

impl DeviceInfo {
    /// The path to put in `source = "v4l2:..."`: the first stable name, else the node.
    pub fn source_path(&self) -> &Path {
        self.stable_names.first().unwrap_or(&self.path)
    }
}

/// What a readable device reports.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceDetails {
    /// The kernel driver (`uvcvideo`, `tegra-video`, ...).
    pub driver: String,
    /// The device's name.
    pub card: String,
    /// Where it is attached (`usb-0000:00:14.0-2`).
    pub bus_info: String,
    /// Whether this node captures video with streaming I/O (a UVC camera also has a metadata
    /// node, which does not).
    pub capture: bool,
    /// The pixel formats it offers (empty for a node that is not a capture node).
    pub formats: Vec<FormatInfo>,
}

/// One pixel format a device offers.
#[derive(Debug, Clone, PartialEq)]
pub struct FormatInfo {
    /// Its code.
    pub fourcc: FourCc,
    /// The driver's description (`Motion-JPEG`).
    pub description: String,
    /// Converted in software by libv4l rather than delivered by the driver.
    pub emulated: bool,
    /// Its frame sizes.
    pub sizes: Vec<SizeInfo>,
}

/// A frame size and its rates.
#[derive(Debug, Clone, PartialEq)]
pub struct SizeInfo {
    /// The size (or range of sizes).
    pub size: FrameSize,
    /// The rates at that size (at the largest size, for a range).
    pub rates: FrameRates,
}

/// Frame sizes as a driver lists them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSize {
    /// One size.
    Discrete {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// Any size in a range (a step of 1 is V4L2's "continuous").
    Stepwise {
        /// Smallest width.
        min_width: u32,
        /// Largest width.
        max_width: u32,
        /// Width step.
        step_width: u32,
        /// Smallest height.
        min_height: u32,
        /// Largest height.
        max_height: u32,
        /// Height step.
        step_height: u32,
    },
}

impl FrameSize {
    /// The largest size it allows.
    pub fn largest(&self) -> (u32, u32) {
        match *self {
            FrameSize::Discrete { width, height } => (width, height),
            FrameSize::Stepwise {
                max_width,
                max_height,
                ..
            } => (max_width, max_height),
        }
    }

    /// Whether `width × height` is one of its sizes.
    pub fn allows(&self, width: u32, height: u32) -> bool {
        let on = |v: u32, min: u32, max: u32, step: u32| {
            (min..=max).contains(&v) && (v - min).is_multiple_of(step.max(1))
        };
        match *self {
            FrameSize::Discrete {
                width: w,
                height: h,
            } => (w, h) == (width, height),
            FrameSize::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => {
                on(width, min_width, max_width, step_width)
                    && on(height, min_height, max_height, step_height)
            }
        }
    }
}

impl fmt::Display for FrameSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            FrameSize::Discrete { width, height } => write!(f, "{width}x{height}"),
            FrameSize::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => write!(
                f,
                "{min_width}..{max_width} (step {step_width}) x {min_height}..{max_height} (step {step_height})"
            ),
        }
    }
}

/// Frame rates as a driver lists them.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameRates {
    /// These rates, frames per second, as listed.
    Discrete(Vec<f64>),
    /// Any rate in a range, frames per second.
    Range {
        /// Slowest.
        min_fps: f64,
        /// Fastest.
        max_fps: f64,
    },
    /// The driver does not list its rates.
    Unlisted,
}

impl fmt::Display for FrameRates {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameRates::Discrete(rates) => {
                let shown: Vec<String> = rates.iter().map(|&r| show_fps(r)).collect();
                write!(f, "{} fps", shown.join(", "))
            }
            FrameRates::Range { min_fps, max_fps } => {
                write!(f, "{} to {} fps", show_fps(*min_fps), show_fps(*max_fps))
            }
            FrameRates::Unlisted => f.write_str("rates not listed"),
        }
    }
}

/// Every `/dev/videoN` node, in number order, with what it reports.
pub fn list_devices() -> Vec<DeviceInfo> {
    list_devices_under(Path::new("/dev"))
}

/// [`list_devices`] with another `/dev` (tests).
pub(crate) fn list_devices_under(dev: &Path) -> Vec<DeviceInfo> {
    let mut nodes: Vec<(u32, PathBuf)> = fs::read_dir(dev)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let name = entry.file_name();
            let n = name.to_str()?.strip_prefix("video")?.parse().ok()?;
            Some((n, entry.path()))
        })
        .collect();
    nodes.sort();
    let links = stable_links(dev);
    nodes
        .into_iter()
        .map(|(_, path)| {
            let target = fs::canonicalize(&path).unwrap_or_else(|_| path.clone());
            let stable_names = links
                .iter()
                .filter(|(_, t)| *t == target)
                .map(|(link, _)| link.clone())
                .collect();
            let details = probe(&path);
            DeviceInfo {
                path,
                stable_names,
                details,
            }
        })
        .collect()
}

/// `(link, canonical target)` for every entry of `v4l/by-id` then `v4l/by-path`, each sorted.
fn stable_links(dev: &Path) -> Vec<(PathBuf, PathBuf)> {
    let mut all = Vec::new();
    for dir in ["by-id", "by-path"] {
        let mut links: Vec<(PathBuf, PathBuf)> = fs::read_dir(dev.join("v4l").join(dir))
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let target = fs::canonicalize(e.path()).ok()?;
                Some((e.path(), target))
            })
            .collect();
        links.sort();
        all.extend(links);
    }
    all
}

/// Opens a node and reads what it can do.
fn probe(path: &Path) -> Result<DeviceDetails, String> {
    let file = open_node(path).map_err(|e| open_problem(&e))?;
    let fd = file.as_raw_fd();
    let mut cap = sys::Capability::zeroed();
    ioctl(fd, sys::VIDIOC_QUERYCAP, &mut cap).map_err(|e| match e.raw_os_error() {
        Some(libc::ENOTTY) | Some(libc::EINVAL) => "not a V4L2 device".to_string(),
        _ => format!("VIDIOC_QUERYCAP failed: {e}"),
    })?;
    let caps = cap.node_caps();
    let capture = caps & sys::CAP_VIDEO_CAPTURE != 0 && caps & sys::CAP_STREAMING != 0;
    Ok(DeviceDetails {
        driver: sys::c_text(&cap.driver),
        card: sys::c_text(&cap.card),
        bus_info: sys::c_text(&cap.bus_info),
        capture,
        formats: if capture {
            enumerate_formats(fd)
        } else {
            Vec::new()
        },
    })
}

/// Why a node could not be opened, and what to do.
pub(crate) fn open_problem(e: &io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::EACCES) | Some(libc::EPERM) => {
            "permission denied: add yourself to the video group (`sudo usermod -aG video $USER`, then log in again), or install packaging/udev/99-mowam.rules".to_string()
        }
        Some(libc::ENOENT) | Some(libc::ENODEV) | Some(libc::ENXIO) => {
            "no such device; is the camera plugged in? `mowam-run cameras` lists what is there"
                .to_string()
        }
        Some(libc::EBUSY) => "busy: another program holds it".to_string(),
        _ => format!("cannot open it: {e}"),
    }
}

/// Every capture format of an open device with its sizes and rates.
pub(crate) fn enumerate_formats(fd: RawFd) -> Vec<FormatInfo> {
    let mut formats = Vec::new();
    for index in 0..MAX_ENTRIES {
        let mut d = sys::FmtDesc::zeroed();
        d.index = index;
        d.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        if ioctl(fd, sys::VIDIOC_ENUM_FMT, &mut d).is_err() {
            break;
        }
        formats.push(FormatInfo {
            fourcc: FourCc(d.pixelformat),
            description: sys::c_text(&d.description),
            emulated: d.flags & sys::FMT_FLAG_EMULATED != 0,
            sizes: enumerate_sizes(fd, d.pixelformat),
        });
    }
    formats
}

fn enumerate_sizes(fd: RawFd, pixel_format: u32) -> Vec<SizeInfo> {
    let mut sizes = Vec::new();
    for index in 0..MAX_ENTRIES {
        let mut s = sys::FrmSizeEnum::zeroed();
        s.index = index;
        s.pixel_format = pixel_format;
        if ioctl(fd, sys::VIDIOC_ENUM_FRAMESIZES, &mut s).is_err() {
            break;
        }
        let size = if s.type_ == sys::FRM_TYPE_DISCRETE {
            let d = s.discrete();
            FrameSize::Discrete {
                width: d.width,
                height: d.height,
            }
        } else {
            let w = s.stepwise();
            FrameSize::Stepwise {
                min_width: w.min_width,
                max_width: w.max_width,
                step_width: w.step_width,
                min_height: w.min_height,
                max_height: w.max_height,
                step_height: w.step_height,
            }
        };
        let (width, height) = size.largest();
        sizes.push(SizeInfo {
            size,
            rates: enumerate_rates(fd, pixel_format, width, height),
        });
        if s.type_ != sys::FRM_TYPE_DISCRETE {
            // A range is the only entry.
            break;
        }
    }
    sizes
}

/// The rates of one format at one size.
pub(crate) fn enumerate_rates(fd: RawFd, pixel_format: u32, width: u32, height: u32) -> FrameRates {
    let mut rates = Vec::new();
    for index in 0..MAX_ENTRIES {
        let mut i = sys::FrmIvalEnum::zeroed();
        i.index = index;
        i.pixel_format = pixel_format;
        i.width = width;
        i.height = height;
        if ioctl(fd, sys::VIDIOC_ENUM_FRAMEINTERVALS, &mut i).is_err() {
            break;
        }
        if i.type_ == sys::FRM_TYPE_DISCRETE {
            rates.extend(fps_of(i.discrete()));
        } else {
            // min interval = fastest rate.
            let w = i.stepwise();
            return match (fps_of(w.max), fps_of(w.min)) {
                (Some(min_fps), Some(max_fps)) => FrameRates::Range { min_fps, max_fps },
                _ => FrameRates::Unlisted,
            };
        }
    }
    if rates.is_empty() {
        FrameRates::Unlisted
    } else {
        FrameRates::Discrete(rates)
    }
}

/// One line of what a device offers, for error messages:
/// `mjpeg 640x480 1280x720; yuyv 640x480; H264 (not convertible) 1920x1080`.
pub(crate) fn offers(formats: &[FormatInfo]) -> String {
    if formats.is_empty() {
        return "no formats listed".into();
    }
    let one = |f: &FormatInfo| {
        let name = match f.fourcc.pixel_format() {
            Some(p) => p.to_string(),
            None => format!("{} (not convertible)", f.fourcc),
        };
        let sizes: Vec<String> = f.sizes.iter().map(|s| s.size.to_string()).collect();
        if sizes.is_empty() {
            name
        } else {
            format!("{name} {}", sizes.join(" "))
        }
    };
    formats.iter().map(one).collect::<Vec<_>>().join("; ")
}

impl fmt::Display for DeviceInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let details = match &self.details {
            Ok(d) => d,
            Err(why) => {
                writeln!(f, "{}", self.path.display())?;
                for name in &self.stable_names {
                    writeln!(f, "  also {}", name.display())?;
                }
                return writeln!(f, "  cannot read it: {why}");
            }
        };
        writeln!(
            f,
            "{}  {} ({}, {})",
            self.path.display(),
            details.card,
            details.driver,
            details.bus_info
        )?;
        if !details.capture {
            for name in &self.stable_names {
                writeln!(f, "  also {}", name.display())?;
            }
            return writeln!(
                f,
                "  not a video capture node (a camera's metadata or output node); use its capture node"
            );
        }
        writeln!(f, "  source = \"v4l2:{}\"", self.source_path().display())?;
        for name in self.stable_names.iter().skip(1) {
            writeln!(f, "  also {}", name.display())?;
        }
        if self.stable_names.is_empty() {
            writeln!(
                f,
                "  (no stable name: the number can change on replug; see packaging/udev/99-mowam.rules)"
            )?;
        }
        if details.formats.is_empty() {
            writeln!(f, "  no formats listed")?;
        }
        for format in &details.formats {
            let emulated = if format.emulated { ", emulated" } else { "" };
            match format.fourcc.pixel_format() {
                Some(p) => writeln!(
                    f,
                    "  format = \"{p}\"  ({}, {}{emulated})",
                    format.fourcc, format.description
                )?,
                None => writeln!(
                    f,
                    "  {} ({}{emulated}): mowam cannot convert this format",
                    format.fourcc, format.description
                )?,
            }
            for s in &format.sizes {
                match s.size {
                    FrameSize::Discrete { width, height } => {
                        writeln!(f, "    width = {width}, height = {height}  ({})", s.rates)?
                    }
                    range => writeln!(f, "    {range}  ({} at the largest)", s.rates)?,
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nodes_are_listed_in_number_order_with_their_links_and_problems() {
        let dev = tempfile::tempdir().unwrap();
        for n in ["video10", "video2", "video0", "videoX", "vbi0"] {
            fs::write(dev.path().join(n), b"").unwrap();
        }
        let by_id = dev.path().join("v4l/by-id");
        let by_path = dev.path().join("v4l/by-path");
        fs::create_dir_all(&by_id).unwrap();
        fs::create_dir_all(&by_path).unwrap();
        std::os::unix::fs::symlink("../../video2", by_id.join("usb-cam-video-index0")).unwrap();
        std::os::unix::fs::symlink("../../video2", by_path.join("pci-0-usb-video-index0")).unwrap();
        let list = list_devices_under(dev.path());
        let names: Vec<_> = list.iter().map(|d| d.path.file_name().unwrap()).collect();
        assert_eq!(names, ["video0", "video2", "video10"]);
        assert_eq!(
            list[1].stable_names,
            [
                by_id.join("usb-cam-video-index0"),
                by_path.join("pci-0-usb-video-index0")
            ]
        );
        assert_eq!(list[1].source_path(), by_id.join("usb-cam-video-index0"));
        assert!(list[0].stable_names.is_empty());
        // A regular file is no V4L2 device.
        assert_eq!(list[0].details, Err("not a V4L2 device".to_string()));
        let text = list[1].to_string();
        assert!(
            text.contains("not a V4L2 device") && text.contains("also"),
            "{text}"
        );
    }

    #[test]
    fn a_listing_shows_what_to_write_in_the_config() {
        let info = DeviceInfo {
            path: "/dev/video0".into(),
            stable_names: vec!["/dev/v4l/by-id/usb-cam-video-index0".into()],
            details: Ok(DeviceDetails {
                driver: "uvcvideo".into(),
                card: "Cam".into(),
                bus_info: "usb-1".into(),
                capture: true,
                formats: vec![
                    FormatInfo {
                        fourcc: FourCc(sys::PIX_FMT_MJPEG),
                        description: "Motion-JPEG".into(),
                        emulated: false,
                        sizes: vec![SizeInfo {
                            size: FrameSize::Discrete {
                                width: 640,
                                height: 480,
                            },
                            rates: FrameRates::Discrete(vec![30.0, 7.5]),
                        }],
                    },
                    FormatInfo {
                        fourcc: FourCc(sys::fourcc(b"H264")),
                        description: "H.264".into(),
                        emulated: false,
                        sizes: vec![],
                    },
                ],
            }),
        };
        let text = info.to_string();
        assert!(
            text.contains("source = \"v4l2:/dev/v4l/by-id/usb-cam-video-index0\""),
            "{text}"
        );
        assert!(
            text.contains("format = \"mjpeg\"  (MJPG, Motion-JPEG)"),
            "{text}"
        );
        assert!(
            text.contains("width = 640, height = 480  (30, 7.5 fps)"),
            "{text}"
        );
        assert!(
            text.contains("H264 (H.264): mowam cannot convert"),
            "{text}"
        );
        let DeviceInfo { details: Ok(d), .. } = &info else {
            unreachable!()
        };
        assert_eq!(offers(&d.formats), "mjpeg 640x480; H264 (not convertible)");
        let step = FrameSize::Stepwise {
            min_width: 16,
            max_width: 1920,
            step_width: 8,
            min_height: 16,
            max_height: 1080,
            step_height: 2,
        };
        assert!(step.allows(640, 480) && !step.allows(641, 480) && !step.allows(8, 480));
        assert_eq!(step.largest(), (1920, 1080));
    }
}
