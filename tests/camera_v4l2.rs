//! The V4L2 source against the kernel's own header and whatever cameras this machine has.
//!
//! - The hand-written structs and ioctl numbers are compared with a C program compiled against
//!   `<linux/videodev2.h>` (needs `cc` and the header: Debian `gcc` and `linux-libc-dev`).
//! - Opening what is not a camera gives typed errors naming the view and the path.
//! - With a camera attached, ten frames are grabbed; without one, the listing must be empty.
#![cfg(target_os = "linux")]

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

use std::{collections::BTreeMap, path::Path, process::Command, sync::Arc, time::Duration};

use mowam::{
    camera::{
        convert::{PixelFormat, ResizeMode},
        v4l2::{self, FrameSize, V4l2Source},
        CameraError, CaptureRequest, ViewSource,
    },
    rt::{Clock, RealClock},
};

const HEADER: &str = "/usr/include/linux/videodev2.h";

/// `name value` lines as a map.
fn parse_report(text: &str) -> BTreeMap<String, u64> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (name, value) = l
                .rsplit_once(' ')
                .unwrap_or_else(|| panic!("bad line {l:?}"));
            let value = value.trim_start_matches("0x");
            let value = u64::from_str_radix(value, 16).unwrap_or_else(|e| panic!("{l:?}: {e}"));
            (name.to_string(), value)
        })
        .collect()
}

/// The C expression for one report name: `sizeof(x)`, `struct.field` or a constant.
fn c_expression(name: &str) -> String {
    if let Some(s) = name
        .strip_prefix("sizeof(")
        .and_then(|s| s.strip_suffix(')'))
    {
        format!("sizeof(struct {s})")
    } else if let Some((s, field)) = name.split_once('.') {
        format!("offsetof(struct {s}, {field})")
    } else {
        name.to_string()
    }
}

#[test]
fn structs_and_request_numbers_match_the_kernel_header() {
    assert!(
        Path::new(HEADER).exists(),
        "{HEADER} is missing: install the kernel headers (Debian/Ubuntu: `apt-get install linux-libc-dev`)"
    );
    let ours = v4l2::layout_report();
    let names: Vec<&str> = ours.lines().filter_map(|l| l.split(' ').next()).collect();
    assert!(names.len() > 40, "the report lists too little:\n{ours}");
    let mut program = String::from(
        "#include <stdio.h>\n#include <stddef.h>\n#include <linux/videodev2.h>\nint main(void) {\n",
    );
    for name in &names {
        program.push_str(&format!(
            "  printf(\"%s 0x%llx\\n\", \"{name}\", (unsigned long long)({}));\n",
            c_expression(name)
        ));
    }
    program.push_str("  return 0;\n}\n");
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("layout.c");
    let binary = dir.path().join("layout");
    std::fs::write(&source, &program).unwrap();
    let cc = Command::new("cc")
        .arg("-o")
        .arg(&binary)
        .arg(&source)
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run `cc` ({e}): install a C compiler (Debian/Ubuntu: `apt-get install gcc`)")
        });
    assert!(
        cc.status.success(),
        "cc failed on the layout program:\n{}\n{program}",
        String::from_utf8_lossy(&cc.stderr)
    );
    let run = Command::new(&binary).output().unwrap();
    assert!(run.status.success());
    let theirs = parse_report(&String::from_utf8(run.stdout).unwrap());
    let ours = parse_report(&ours);
    assert_eq!(ours.len(), names.len(), "duplicate names in the report");
    let wrong: Vec<String> = ours
        .iter()
        .filter(|(name, value)| theirs.get(*name) != Some(value))
        .map(|(name, value)| {
            let header = theirs
                .get(name)
                .map_or("nothing".to_string(), |v| format!("{v:#x}"));
            format!("{name}: ours {value:#x}, the header's {header}")
        })
        .collect();
    assert!(
        wrong.is_empty(),
        "layout differs from {HEADER}:\n{}",
        wrong.join("\n")
    );
}

fn open(view: &str, path: &str) -> Result<V4l2Source, CameraError> {
    V4l2Source::open(
        view,
        Path::new(path),
        &CaptureRequest::default(),
        96,
        128,
        ResizeMode::Stretch,
    )
}

#[test]
fn a_missing_device_is_a_device_error_naming_view_and_path() {
    let e = open("agentview", "/dev/mowam-no-such-camera").unwrap_err();
    assert!(
        matches!(&e, CameraError::Device { view, source_name, .. }
            if view == "agentview" && source_name == "/dev/mowam-no-such-camera"),
        "{e:?}"
    );
    let text = e.to_string();
    assert!(
        text.contains("agentview") && text.contains("/dev/mowam-no-such-camera"),
        "{text}"
    );
    assert!(
        text.contains("plugged in") && text.contains("mowam-run cameras"),
        "{text}"
    );
    assert!(!e.is_config());
}

#[test]
fn a_file_that_is_not_a_camera_is_a_config_error_naming_view_and_path() {
    let e = open("wrist", "/dev/null").unwrap_err();
    assert!(e.is_config(), "{e:?}");
    let text = e.to_string();
    assert!(
        text.contains("wrist") && text.contains("/dev/null") && text.contains("not a V4L2 device"),
        "{text}"
    );
}

/// A capture device to stream from, and what to ask it for.
struct Camera {
    device: v4l2::DeviceInfo,
    format: PixelFormat,
    /// The smallest discrete size, when it lists one.
    size: Option<(u32, u32)>,
}

/// The first capture device offering MJPEG or YUYV.
fn a_camera() -> Option<Camera> {
    for device in v4l2::list_devices() {
        let Ok(details) = &device.details else {
            continue;
        };
        if !details.capture {
            continue;
        }
        // YUYV first: its conversion allocates nothing, so the hot path can be checked too.
        for want in [PixelFormat::Yuyv, PixelFormat::Mjpeg] {
            let Some(format) = details
                .formats
                .iter()
                .find(|f| f.fourcc.pixel_format() == Some(want))
            else {
                continue;
            };
            // The smallest discrete size keeps USB bandwidth and decoding time low.
            let size = format
                .sizes
                .iter()
                .filter_map(|s| match s.size {
                    FrameSize::Discrete { width, height } => Some((width, height)),
                    FrameSize::Stepwise { .. } => None,
                })
                .filter(|&(w, _)| want != PixelFormat::Yuyv || w % 2 == 0)
                .min_by_key(|&(w, h)| w * h);
            return Some(Camera {
                device: device.clone(),
                format: want,
                size,
            });
        }
    }
    None
}

#[test]
fn cameras_on_this_machine_are_listed_and_stream() {
    let devices = v4l2::list_devices();
    let any_node = std::fs::read_dir("/dev").unwrap().flatten().any(|e| {
        e.file_name()
            .to_str()
            .and_then(|n| n.strip_prefix("video"))
            .is_some_and(|n| n.parse::<u32>().is_ok())
    });
    if !any_node {
        assert!(
            devices.is_empty(),
            "no /dev/video* here, yet listed: {devices:?}"
        );
        println!("no V4L2 device on this machine: nothing to stream from");
        return;
    }
    assert!(
        !devices.is_empty(),
        "/dev/video* exists but nothing was listed"
    );
    for d in &devices {
        print!("{d}");
    }
    let Some(Camera {
        device,
        format,
        size,
    }) = a_camera()
    else {
        println!("no capture device offering yuyv or mjpeg here: nothing to stream from");
        return;
    };
    let request = CaptureRequest {
        format: Some(format),
        width: size.map(|s| s.0 as usize),
        height: size.map(|s| s.1 as usize),
        ..CaptureRequest::default()
    };
    let path = device.source_path().to_path_buf();
    let mut source = match V4l2Source::open("test", &path, &request, 96, 128, ResizeMode::Pad) {
        Ok(s) => s,
        Err(e @ CameraError::Device { .. }) if e.to_string().contains("busy") => {
            println!(
                "{} is busy (another program streams from it): {e}",
                path.display()
            );
            return;
        }
        Err(e) => panic!("{}: {e}", path.display()),
    };
    println!("{}", source.describe());
    let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
    source.attach(&clock).unwrap();
    let mut out = vec![0u8; 96 * 128 * 3];
    let mut last: Option<(Duration, u64)> = None;
    let mut allocations = 0;
    for i in 0..10 {
        let before = counting_alloc::allocations();
        let stamp = source
            .next_frame(&mut out, Duration::from_secs(3))
            .unwrap()
            .unwrap_or_else(|| panic!("no frame {i} within 3 s from {}", path.display()));
        if i > 0 {
            allocations += counting_alloc::allocations() - before;
        }
        let now = clock.now();
        assert!(
            stamp.exposure <= now,
            "frame {i} exposed at {:?}, after now {now:?}",
            stamp.exposure
        );
        assert!(
            now - stamp.exposure < Duration::from_secs(1),
            "frame {i} exposed at {:?}, {:?} before now",
            stamp.exposure,
            now - stamp.exposure
        );
        if let Some((t, seq)) = last {
            assert!(
                stamp.exposure > t,
                "frame {i}: {:?} after {t:?}",
                stamp.exposure
            );
            assert!(
                stamp.sequence > seq,
                "frame {i}: sequence {} after {seq}",
                stamp.sequence
            );
        }
        last = Some((stamp.exposure, stamp.sequence));
    }
    let c = source.counters();
    println!("{c:?}");
    assert_eq!(c.delivered, 10);
    if format == PixelFormat::Yuyv {
        assert_eq!(allocations, 0, "next_frame allocated on a YUYV stream");
    }
}
