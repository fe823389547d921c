//! Output files of every command, in one place.
//!
//! [`check_file`] / [`check_dir`] run before any work starts, so a bad `--json DIR` or an
//! unwritable `--trace` path is refused at once instead of after minutes of measuring.
//! [`AtomicFile`] writes under a temporary name in the target's directory and renames it into
//! place only when everything was written and synced: a full disk or an interrupted run leaves
//! the previous file (or none), never a truncated one.

use std::{
    fs::{self, File, OpenOptions},
    io::{self, Seek, SeekFrom, Write},
    path::{Path, PathBuf},
    sync::atomic::{AtomicU64, Ordering},
};

/// An output path that cannot be used, or an output that could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{}{}: {problem}", if flag.is_empty() { String::new() } else { format!("{flag} ") }, path.display())]
pub struct OutputError {
    /// The option that named the path (`--json`), or empty.
    pub flag: String,
    /// The path as given.
    pub path: PathBuf,
    /// What is wrong and what to do.
    pub problem: String,
}

impl From<OutputError> for crate::npz::NpzError {
    fn from(e: OutputError) -> Self {
        let path = if e.flag.is_empty() {
            e.path.display().to_string()
        } else {
            format!("{} {}", e.flag, e.path.display())
        };
        Self {
            path,
            problem: e.problem,
        }
    }
}

/// An unusable output is bad input (exit 2), reported like any other file problem.
impl From<OutputError> for crate::Error {
    fn from(e: OutputError) -> Self {
        crate::Error::Npz(e.into())
    }
}

fn error(flag: &str, path: &Path, problem: impl Into<String>) -> OutputError {
    OutputError {
        flag: flag.to_string(),
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// The directory a new file at `path` goes into (`.` for a bare file name).
fn parent_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

static PROBES: AtomicU64 = AtomicU64::new(0);

/// A name in `dir` that no other writer of this process uses.
fn scratch_name(dir: &Path, path: &Path, what: &str) -> PathBuf {
    let n = PROBES.fetch_add(1, Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    dir.join(format!(".{name}.{what}-{}-{n}", std::process::id()))
}

/// Checks that `dir` can hold new files: it exists, is a directory, and a file can be
/// created in it (which also catches read-only mounts, where permission bits do not tell).
fn check_writable_dir(flag: &str, path: &Path, dir: &Path) -> Result<(), OutputError> {
    match fs::metadata(dir) {
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Err(error(
                flag,
                path,
                format!(
                    "the directory {} does not exist; create it first",
                    dir.display()
                ),
            ))
        }
        Err(e) => {
            return Err(error(
                flag,
                path,
                format!("cannot use the directory {}: {e}", dir.display()),
            ))
        }
        Ok(m) if !m.is_dir() => {
            return Err(error(
                flag,
                path,
                format!("{} is not a directory", dir.display()),
            ))
        }
        Ok(_) => {}
    }
    let probe = scratch_name(dir, path, "probe");
    match OpenOptions::new().write(true).create_new(true).open(&probe) {
        Ok(f) => {
            drop(f);
            let _ = fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(error(
            flag,
            path,
            format!(
                "cannot create files in {}: {e}; choose a writable location",
                dir.display()
            ),
        )),
    }
}

/// Checks, before any work, that `path` can be written as an output file: not a directory,
/// in an existing, writable directory. An existing regular file is fine (it is replaced
/// whole when the output is complete).
pub fn check_file(flag: &str, path: &Path) -> Result<(), OutputError> {
    if path.as_os_str().is_empty() {
        return Err(error(flag, path, "is empty; give a file name"));
    }
    if let Ok(m) = fs::metadata(path) {
        if m.is_dir() {
            return Err(error(
                flag,
                path,
                "is a directory; give a file name inside it instead",
            ));
        }
        if !m.is_file() {
            #[cfg(unix)]
            {
                use std::os::unix::fs::FileTypeExt;
                // A pipe without a reader would block for ever; a block device is a disk.
                if !m.file_type().is_char_device() {
                    return Err(error(
                        flag,
                        path,
                        "is not a regular file (a pipe, socket or block device); give a file name",
                    ));
                }
            }
            // A character device (/dev/null) is written in place; it must be openable.
            return OpenOptions::new()
                .write(true)
                .open(path)
                .map(drop)
                .map_err(|e| error(flag, path, format!("cannot be opened for writing: {e}")));
        }
    }
    let target = resolve(path);
    check_writable_dir(flag, path, &parent_of(&target))
}

/// Checks, before any work, that `path` can be used as an output directory: an existing,
/// writable directory, or a new one whose parent exists and is writable.
pub fn check_dir(flag: &str, path: &Path) -> Result<(), OutputError> {
    if path.as_os_str().is_empty() {
        return Err(error(flag, path, "is empty; give a directory"));
    }
    match fs::metadata(path) {
        Ok(m) if m.is_dir() => check_writable_dir(flag, path, path),
        Ok(_) => Err(error(
            flag,
            path,
            "exists and is not a directory; give a directory",
        )),
        Err(_) => check_writable_dir(flag, path, &parent_of(path)),
    }
}

/// Refuses an output that is one of the inputs (same path, or the same file through a
/// symlink or hard link), which writing would destroy.
pub fn check_not_input(
    flag: &str,
    path: &Path,
    inputs: &[(&str, &Path)],
) -> Result<(), OutputError> {
    for (input_flag, input) in inputs {
        if same_file(path, input) {
            return Err(error(
                flag,
                path,
                format!(
                    "is the same file as {input_flag} {}; writing it would destroy the input; choose another output name",
                    input.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Whether `a` and `b` name the same existing file (device and inode).
pub fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (fs::metadata(a), fs::metadata(b)) {
            (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
    }
}

/// The file a write to `path` really replaces: a symlink's target, so the link survives.
fn resolve(path: &Path) -> PathBuf {
    match fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => path.canonicalize().unwrap_or_else(|_| path.into()),
        _ => path.to_path_buf(),
    }
}

/// An output file written under a temporary name and renamed into place by
/// [`commit`](Self::commit); dropped without a commit, it removes the temporary file and
/// leaves `path` as it was. Devices and pipes are written in place.
#[derive(Debug)]
pub struct AtomicFile {
    flag: String,
    path: PathBuf,
    target: PathBuf,
    /// `None` when writing in place (a device or pipe).
    tmp: Option<PathBuf>,
    file: Option<File>,
}

impl AtomicFile {
    /// Starts writing the output for `flag` at `path`.
    pub fn create(flag: &str, path: &Path) -> Result<Self, OutputError> {
        check_file(flag, path)?;
        let in_place = fs::metadata(path).is_ok_and(|m| !m.is_file());
        let target = resolve(path);
        let (tmp, file) = if in_place {
            let file = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(|e| error(flag, path, format!("cannot open for writing: {e}")))?;
            (None, file)
        } else {
            let tmp = scratch_name(&parent_of(&target), &target, "partial");
            let file = OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&tmp)
                .map_err(|e| error(flag, path, format!("cannot create {}: {e}", tmp.display())))?;
            (Some(tmp), file)
        };
        Ok(Self {
            flag: flag.to_string(),
            path: path.to_path_buf(),
            target,
            tmp,
            file: Some(file),
        })
    }

    /// The open file, to write into.
    pub fn file(&mut self) -> &mut File {
        self.file
            .as_mut()
            .expect("the file stays open until commit or drop")
    }

    /// The error for a failed write, saying that the old file (if any) is untouched.
    pub fn write_error(&self, e: &dyn std::fmt::Display) -> OutputError {
        error(
            &self.flag,
            &self.path,
            format!(
                "writing failed: {e}{}; {} was left as it was",
                if e.to_string().contains("No space") || e.to_string().contains("too large") {
                    " (the disk is full or a size limit was reached)"
                } else {
                    ""
                },
                self.path.display()
            ),
        )
    }

    /// Syncs the data and moves the file into place.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let file = self.file.take().expect("committed once");
        if let Err(e) = file.sync_all() {
            // Devices such as /dev/null cannot be synced; a regular file must be.
            if self.tmp.is_some() {
                return Err(self.write_error(&e));
            }
        }
        drop(file);
        if let Some(tmp) = self.tmp.take() {
            if let Err(e) = fs::rename(&tmp, &self.target) {
                let _ = fs::remove_file(&tmp);
                return Err(error(
                    &self.flag,
                    &self.path,
                    format!("cannot move the finished file into place: {e}"),
                ));
            }
        }
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        self.file.take();
        if let Some(tmp) = self.tmp.take() {
            let _ = fs::remove_file(tmp);
        }
    }
}

/// Writes `bytes` to `path` atomically (see [`AtomicFile`]).
pub fn write_atomic(flag: &str, path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    let mut out = AtomicFile::create(flag, path)?;
    if let Err(e) = out.file().write_all(bytes) {
        return Err(out.write_error(&e));
    }
    out.commit()
}

/// A writer that keeps the first error and then accepts everything without writing, so a
/// library writer on top of it (the zip writer of an `.npz`) never meets an error it would
/// report on its own — `ZipWriter`'s drop prints to stderr — and the caller reports the
/// kept error instead, once.
#[derive(Debug)]
pub struct Latched<W> {
    inner: W,
    error: Option<io::Error>,
    /// The position the writer on top believes in once writes are no longer passed on.
    pos: u64,
    len: u64,
}

impl<W: Write + Seek> Latched<W> {
    /// Wraps `inner`.
    pub fn new(inner: W) -> Self {
        Self {
            inner,
            error: None,
            pos: 0,
            len: 0,
        }
    }

    /// The first error, if any write, flush or seek failed; then `inner` is incomplete.
    pub fn into_result(mut self) -> Result<W, io::Error> {
        if self.error.is_none() {
            if let Err(e) = self.inner.flush() {
                self.error = Some(e);
            }
        }
        match self.error {
            Some(e) => Err(e),
            None => Ok(self.inner),
        }
    }

    fn failed(&mut self, e: io::Error) {
        if self.error.is_none() {
            self.error = Some(e);
        }
    }
}

impl<W: Write + Seek> Write for Latched<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.error.is_none() {
            if let Err(e) = self.inner.write_all(buf) {
                self.failed(e);
            }
        }
        self.pos += buf.len() as u64;
        self.len = self.len.max(self.pos);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        if self.error.is_none() {
            if let Err(e) = self.inner.flush() {
                self.failed(e);
            }
        }
        Ok(())
    }
}

impl<W: Write + Seek> Seek for Latched<W> {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let target = match to {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::End(d) => self.len.checked_add_signed(d),
            SeekFrom::Current(d) => self.pos.checked_add_signed(d),
        };
        let target = target.ok_or_else(|| io::Error::other("seek before the start"))?;
        if self.error.is_none() {
            if let Err(e) = self.inner.seek(SeekFrom::Start(target)) {
                self.failed(e);
            }
        }
        self.pos = target;
        Ok(target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directories_missing_parents_and_devices_are_told_apart() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        let e = check_file("--json", d).unwrap_err().to_string();
        assert!(
            e.starts_with("--json ") && e.contains("is a directory"),
            "{e}"
        );
        let e = check_file("--json", &d.join("no/such/x.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not exist"), "{e}");
        check_file("--json", &d.join("x.json")).unwrap();
        check_file("--json", Path::new("/dev/null")).unwrap();
        check_dir("--out", &d.join("new")).unwrap();
        std::fs::write(d.join("f"), b"x").unwrap();
        assert!(check_dir("--out", &d.join("f")).is_err());
        // Nothing of the probes is left behind.
        assert_eq!(std::fs::read_dir(d).unwrap().count(), 1);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_leaves_no_temporary() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("out.json");
        std::fs::write(&path, b"old").unwrap();
        {
            let mut f = AtomicFile::create("--json", &path).unwrap();
            f.file().write_all(b"new, half").unwrap();
            // Dropped without commit, as on an error path.
        }
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
        write_atomic("--json", &path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
    }

    #[test]
    fn the_same_file_is_found_through_links() {
        let tmp = tempfile::tempdir().unwrap();
        let a = tmp.path().join("a");
        std::fs::write(&a, b"x").unwrap();
        let hard = tmp.path().join("hard");
        std::fs::hard_link(&a, &hard).unwrap();
        assert!(same_file(&a, &hard));
        let e = check_not_input("--out", &hard, &[("--obs", &a)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("same file as --obs"), "{e}");
        assert!(!same_file(&a, &tmp.path().join("missing")));
    }

    #[test]
    fn a_latched_writer_keeps_the_first_error_and_never_returns_one() {
        #[derive(Debug)]
        struct Full(usize);
        impl Write for Full {
            fn write(&mut self, b: &[u8]) -> io::Result<usize> {
                if self.0 < b.len() {
                    return Err(io::Error::from_raw_os_error(28));
                }
                self.0 -= b.len();
                Ok(b.len())
            }
            fn flush(&mut self) -> io::Result<()> {
                Ok(())
            }
        }
        impl Seek for Full {
            fn seek(&mut self, _: SeekFrom) -> io::Result<u64> {
                Ok(0)
            }
        }
        let mut w = Latched::new(Full(4));
        w.write_all(b"abc").unwrap();
        w.write_all(b"defgh").unwrap();
        w.seek(SeekFrom::Start(1)).unwrap();
        w.write_all(b"x").unwrap();
        let e = w.into_result().unwrap_err();
        assert_eq!(e.raw_os_error(), Some(28));
    }
}
