//! The USB-serial latency timer: FTDI-style adapters hold received bytes for up to this many
//! milliseconds (16 by default) before passing them to the host, which caps a request/response
//! loop near 60 Hz. Linux exposes it as
//! `/sys/bus/usb-serial/devices/<ttyUSBn>/latency_timer`; CDC-ACM devices have none.

use std::path::{Path, PathBuf};

/// Above this (ms) the link warns.
pub const LATENCY_TIMER_WARN_MS: u32 = 2;

/// Where Linux lists USB-serial devices.
const SYSFS_USB_SERIAL: &str = "/sys/bus/usb-serial/devices";

/// The tty name behind a device path (`/dev/mowam-arm` → `ttyUSB0` when it is a symlink to
/// it), or `None` when the path does not exist.
pub fn tty_name(path: &Path) -> Option<String> {
    let real: PathBuf = std::fs::canonicalize(path).ok()?;
    real.file_name()?.to_str().map(str::to_string)
}

/// Parses the contents of a `latency_timer` file (milliseconds, one line).
pub fn parse_latency_timer(text: &str) -> Option<u32> {
    text.trim().parse().ok()
}

/// Reads `<sysfs_root>/<tty>/latency_timer`; `None` when the device has no such timer.
pub fn read_latency_timer(sysfs_root: &Path, tty: &str) -> Option<u32> {
    let text = std::fs::read_to_string(sysfs_root.join(tty).join("latency_timer")).ok()?;
    parse_latency_timer(&text)
}

/// A warning when `path` is a USB-serial adapter whose latency timer is above
/// [`LATENCY_TIMER_WARN_MS`], with the command that fixes it; `None` otherwise.
pub fn latency_timer_warning(path: &Path) -> Option<String> {
    warning_in(Path::new(SYSFS_USB_SERIAL), path)
}

fn warning_in(sysfs_root: &Path, path: &Path) -> Option<String> {
    let tty = tty_name(path)?;
    let ms = read_latency_timer(sysfs_root, &tty)?;
    (ms > LATENCY_TIMER_WARN_MS).then(|| {
        let max_hz = 1000 / ms.max(1);
        format!(
            "{} is USB-serial adapter {tty} with a {ms} ms latency timer: every reply waits up to \
             {ms} ms, so request/response tops out near {max_hz} Hz. Set it to 1 ms: \
             `echo 1 | sudo tee {}/{tty}/latency_timer` (or a udev rule with ATTR{{latency_timer}}=\"1\")",
            path.display(),
            sysfs_root.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_sysfs_format() {
        assert_eq!(parse_latency_timer("16\n"), Some(16));
        assert_eq!(parse_latency_timer(" 1 "), Some(1));
        assert_eq!(parse_latency_timer("fast"), None);
        assert_eq!(parse_latency_timer(""), None);
    }

    #[test]
    fn warns_for_a_slow_adapter_through_a_symlink_only() {
        let tmp = tempfile::tempdir().unwrap();
        let sys = tmp.path().join("sys");
        let dev = tmp.path().join("dev");
        std::fs::create_dir_all(sys.join("ttyUSB3")).unwrap();
        std::fs::create_dir_all(sys.join("ttyUSB4")).unwrap();
        std::fs::create_dir_all(&dev).unwrap();
        std::fs::write(sys.join("ttyUSB3/latency_timer"), "16\n").unwrap();
        std::fs::write(sys.join("ttyUSB4/latency_timer"), "1\n").unwrap();
        for name in ["ttyUSB3", "ttyUSB4", "ttyACM0"] {
            std::fs::write(dev.join(name), "").unwrap();
        }
        std::os::unix::fs::symlink(dev.join("ttyUSB3"), dev.join("mowam-arm")).unwrap();

        let w = warning_in(&sys, &dev.join("mowam-arm")).expect("a warning");
        assert!(
            w.contains("ttyUSB3") && w.contains("16 ms") && w.contains("62 Hz"),
            "{w}"
        );
        assert_eq!(read_latency_timer(&sys, "ttyUSB3"), Some(16));
        assert_eq!(warning_in(&sys, &dev.join("ttyUSB4")), None, "1 ms is fine");
        assert_eq!(warning_in(&sys, &dev.join("ttyACM0")), None, "no timer");
        assert_eq!(warning_in(&sys, &dev.join("missing")), None);
    }
}
