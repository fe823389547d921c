//! One camera's video: raw RGB frames piped into the `ffmpeg` command-line tool, encoded
//! lossless (H.264 RGB, `libx264rgb -qp 0`), so a decoder gives back exactly the frames
//! written.

use std::{
    io::Write,
    path::{Path, PathBuf},
    process::{Child, ChildStdin, Command, Stdio},
};

use super::DatasetError;

/// Environment variable naming the ffmpeg executable (default: `ffmpeg` on `PATH`).
pub const FFMPEG_ENV: &str = "MOWAM_FFMPEG";

/// The codec name the videos' streams carry (`info.json` `video.codec`).
pub const VIDEO_CODEC: &str = "h264";

/// How the missing tool is named to the user.
const INSTALL: &str = "install it (Debian/Ubuntu: `apt-get install ffmpeg`; scripts/setup.sh installs it) or name the executable in MOWAM_FFMPEG";

fn ffmpeg_program() -> PathBuf {
    std::env::var_os(FFMPEG_ENV)
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from("ffmpeg"), PathBuf::from)
}

/// An ffmpeg process encoding one camera's frames to an `.mp4`.
pub(crate) struct VideoEncoder {
    path: PathBuf,
    log: PathBuf,
    child: Option<Child>,
    stdin: Option<ChildStdin>,
    frame_bytes: usize,
    frames: usize,
}

impl VideoEncoder {
    /// Starts ffmpeg writing `path` from `width × height` RGB frames at `fps`; its messages go
    /// to `log`.
    pub(super) fn start(
        path: &Path,
        log: &Path,
        width: usize,
        height: usize,
        fps: u32,
    ) -> Result<Self, DatasetError> {
        let program = ffmpeg_program();
        let log_file = std::fs::File::create(log).map_err(|e| DatasetError::write(log, e))?;
        let mut child = Command::new(&program)
            .args(["-hide_banner", "-nostats", "-loglevel", "error"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-framerate", &fps.to_string()])
            .args(["-i", "pipe:0", "-an"])
            // Lossless RGB H.264; a keyframe every other frame and no B-frames, so a reader
            // seeks anywhere cheaply and presentation times are the frame times exactly.
            .args(["-c:v", "libx264rgb", "-qp", "0", "-pix_fmt", "rgb24"])
            .args(["-g", "2", "-bf", "0"])
            .args(["-movflags", "+faststart", "-y"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log_file))
            .spawn()
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::NotFound {
                    DatasetError::Ffmpeg(format!(
                        "the camera videos are encoded with the `ffmpeg` command-line tool, and {} was not found: {INSTALL}",
                        program.display()
                    ))
                } else {
                    DatasetError::Ffmpeg(format!("cannot start {}: {e}", program.display()))
                }
            })?;
        let stdin = child.stdin.take();
        Ok(Self {
            path: path.to_owned(),
            log: log.to_owned(),
            child: Some(child),
            stdin,
            frame_bytes: width * height * 3,
            frames: 0,
        })
    }

    /// Appends one frame (`height × width × 3` bytes, RGB).
    pub(super) fn push(&mut self, frame: &[u8]) -> Result<(), DatasetError> {
        if frame.len() != self.frame_bytes {
            return Err(DatasetError::write(
                &self.path,
                format!(
                    "a frame of {} bytes, {} expected",
                    frame.len(),
                    self.frame_bytes
                ),
            ));
        }
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(DatasetError::write(&self.path, "the encoder was closed"));
        };
        if let Err(e) = stdin.write_all(frame) {
            // ffmpeg went away: say what it said.
            self.stdin = None;
            let status = self.child.as_mut().and_then(|c| c.wait().ok());
            return Err(self.failure(&format!("{e}"), status));
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes the input and waits for ffmpeg to finish the file.
    pub(super) fn finish(mut self) -> Result<usize, DatasetError> {
        drop(self.stdin.take());
        let status = self.child.take().map(|mut c| c.wait());
        match status {
            Some(Ok(s)) if s.success() => Ok(self.frames),
            Some(Ok(s)) => Err(self.failure("it failed", Some(s))),
            Some(Err(e)) => Err(self.failure(&e.to_string(), None)),
            None => Err(DatasetError::write(&self.path, "the encoder was closed")),
        }
    }

    fn failure(&self, what: &str, status: Option<std::process::ExitStatus>) -> DatasetError {
        let said = std::fs::read_to_string(&self.log).unwrap_or_default();
        let said = said.trim();
        DatasetError::Ffmpeg(format!(
            "ffmpeg encoding {} stopped ({what}{}){}",
            self.path.display(),
            status.map_or(String::new(), |s| format!(", {s}")),
            if said.is_empty() {
                String::new()
            } else {
                format!(": {}", said.lines().take(5).collect::<Vec<_>>().join("; "))
            }
        ))
    }
}

impl Drop for VideoEncoder {
    fn drop(&mut self) {
        // Abandoned (an error elsewhere): stop ffmpeg rather than leave it waiting.
        drop(self.stdin.take());
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
