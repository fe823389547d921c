//! The emulator's end of the serial line: a pseudo-terminal pair it creates (the host opens
//! the slave, or a symlink to it), or a real device. "Unplugging" closes the pair (the host
//! sees a hang-up, the slave path disappears) and "replugging" makes a new one behind the same
//! symlink, as udev does for a USB device.

use std::{
    io::{self, Read, Write},
    path::{Path, PathBuf},
    time::Duration,
};

use serialport::{SerialPort, TTYPort};

use super::EmulatorError;

/// Where the emulated controller is attached.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EmulatorPort {
    /// A new pseudo-terminal pair; the host opens its slave. With `link`, a symlink at that
    /// path points at the slave and follows it across unplug/replug.
    Pty {
        /// Symlink to keep pointing at the current slave.
        link: Option<PathBuf>,
    },
    /// A serial device (e.g. one end of a null-modem cable or a USB-serial adapter).
    Device {
        /// The device.
        path: PathBuf,
        /// Line rate.
        baud: u32,
    },
}

/// An attached line.
pub(crate) struct Line {
    spec: EmulatorPort,
    port: Option<Box<dyn SerialPort>>,
    /// Our own handle on the slave: with it the master never reads EIO while no host has the
    /// slave open, and bytes for an absent host are dropped by the host's flush on open.
    _slave: Option<TTYPort>,
    slave_path: PathBuf,
    /// Deaf and mute (a device "unplugged" by the emulator itself).
    muted: bool,
}

impl Line {
    pub(crate) fn attach(spec: EmulatorPort) -> Result<Self, EmulatorError> {
        let mut line = Self {
            spec,
            port: None,
            _slave: None,
            slave_path: PathBuf::new(),
            muted: false,
        };
        line.plug()?;
        Ok(line)
    }

    /// The path the host should open.
    pub(crate) fn host_path(&self) -> PathBuf {
        match &self.spec {
            EmulatorPort::Pty { link: Some(link) } => link.clone(),
            EmulatorPort::Pty { link: None } => self.slave_path.clone(),
            EmulatorPort::Device { path, .. } => path.clone(),
        }
    }

    /// The pseudo-terminal slave now (empty for a device).
    pub(crate) fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// The device's line rate (`None` for a pseudo-terminal, which has none of its own).
    pub(crate) fn baud(&self) -> Option<u32> {
        match &self.spec {
            EmulatorPort::Device { baud, .. } => Some(*baud),
            EmulatorPort::Pty { .. } => None,
        }
    }

    pub(crate) fn is_plugged(&self) -> bool {
        self.port.is_some() && !self.muted
    }

    /// Connects (again).
    pub(crate) fn plug(&mut self) -> Result<(), EmulatorError> {
        match &self.spec {
            EmulatorPort::Pty { link } => {
                // pair() takes neither TIOCEXCL nor a flock on the slave, so the host can
                // still open it exclusively while we hold it.
                let (master, slave) = TTYPort::pair().map_err(EmulatorError::Pty)?;
                let name = slave
                    .name()
                    .ok_or_else(|| EmulatorError::Config("the pty slave has no name".into()))?;
                self.slave_path = PathBuf::from(name);
                if let Some(link) = link {
                    point_link(link, &self.slave_path)?;
                }
                self.port = Some(Box::new(master));
                self._slave = Some(slave);
            }
            EmulatorPort::Device { path, baud } => {
                if self.port.is_none() {
                    let port = serialport::new(path.to_string_lossy(), *baud)
                        .timeout(Duration::from_millis(1))
                        .open()
                        .map_err(|error| EmulatorError::Open {
                            path: path.clone(),
                            error,
                        })?;
                    self.port = Some(port);
                }
                self.muted = false;
            }
        }
        Ok(())
    }

    /// Disconnects: a pty pair is closed (and its symlink removed); a device goes deaf and mute.
    pub(crate) fn unplug(&mut self) {
        match &self.spec {
            EmulatorPort::Pty { link } => {
                if let Some(link) = link {
                    remove_link(link);
                }
                self.port = None;
                self._slave = None;
            }
            EmulatorPort::Device { .. } => self.muted = true,
        }
    }

    /// Reads what arrives within `timeout` (sleeps it away when unplugged). Bytes that reach
    /// a muted device are read and thrown away, as on a cut cable.
    pub(crate) fn read(&mut self, buf: &mut [u8], timeout: Duration) -> usize {
        let Some(port) = self.port.as_mut() else {
            std::thread::sleep(timeout);
            return 0;
        };
        let _ = port.set_timeout(timeout);
        match port.read(buf) {
            Ok(n) if !self.muted => n,
            Ok(_) => 0,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => 0,
            Err(_) => {
                // EIO/hang-up and the like: nothing to read now; wait out the slot.
                std::thread::sleep(timeout);
                0
            }
        }
    }

    /// Writes a frame; false when it could not go out (unplugged, or nobody drains the line).
    pub(crate) fn write(&mut self, bytes: &[u8]) -> bool {
        if self.muted {
            return false;
        }
        let Some(port) = self.port.as_mut() else {
            return false;
        };
        let _ = port.set_timeout(Duration::from_millis(2));
        port.write_all(bytes).is_ok()
    }
}

impl Drop for Line {
    fn drop(&mut self) {
        if let EmulatorPort::Pty { link: Some(link) } = &self.spec {
            remove_link(link);
        }
    }
}

/// Whether `path` is a symbolic link (and so ours to replace or remove: the emulator never
/// touches a regular file, a directory or a device someone put there).
fn is_symlink(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink())
}

/// Removes `link` if it is a symbolic link.
fn remove_link(link: &Path) {
    if is_symlink(link) {
        let _ = std::fs::remove_file(link);
    }
}

/// Points `link` at `target`, replacing an existing symbolic link atomically. Anything else
/// at `link` is refused, never deleted.
fn point_link(link: &Path, target: &Path) -> Result<(), EmulatorError> {
    let err = |error| EmulatorError::Link {
        link: link.to_path_buf(),
        error,
    };
    if std::fs::symlink_metadata(link).is_ok() && !is_symlink(link) {
        return Err(err(io::Error::new(
            io::ErrorKind::AlreadyExists,
            "it exists and is not a symbolic link; the emulator replaces only its own links: choose another --link path or remove it",
        )));
    }
    let mut tmp = link.as_os_str().to_owned();
    tmp.push(".mowam-tmp");
    let tmp = PathBuf::from(tmp);
    remove_link(&tmp);
    std::os::unix::fs::symlink(target, &tmp).map_err(err)?;
    std::fs::rename(&tmp, link).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_path_that_is_not_a_symlink_is_refused_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("mowam-arm");
        std::fs::write(&file, b"someone's data").unwrap();
        let e = point_link(&file, Path::new("/dev/null")).unwrap_err();
        assert!(e.to_string().contains("not a symbolic link"), "{e}");
        assert_eq!(std::fs::read(&file).unwrap(), b"someone's data");
        remove_link(&file);
        assert!(file.exists(), "only links are removed");

        // A link of ours is replaced, then removed.
        let link = dir.path().join("arm-link");
        point_link(&link, Path::new("/dev/null")).unwrap();
        point_link(&link, Path::new("/dev/zero")).unwrap();
        assert_eq!(std::fs::read_link(&link).unwrap(), Path::new("/dev/zero"));
        remove_link(&link);
        assert!(!is_symlink(&link));
    }
}
