//! What tests/bad_files.rs and tests/fuzz_inputs.rs share: running the binary with a bound on
//! its wall time (and optionally a file-size limit that stands in for a full disk), and
//! building `.npy`/`.npz` bytes by hand, including ones whose headers lie.
#![allow(dead_code)]

use std::{
    io::Read,
    path::Path,
    process::{Command, Stdio},
    time::{Duration, Instant},
};

/// How a bounded run ended.
#[derive(Debug)]
pub struct Outcome {
    /// Exit code; `None` when killed by a signal.
    pub code: Option<i32>,
    /// The signal that ended it.
    pub signal: Option<i32>,
    pub stdout: String,
    pub stderr: String,
    pub wall: Duration,
}

impl Outcome {
    /// Fails the test on a panic, an abort or another signal, or an undocumented exit code.
    pub fn assert_clean(&self, what: &str) {
        assert!(
            self.signal.is_none(),
            "{what}: killed by signal {:?} (abort?)\n{}",
            self.signal,
            self.stderr
        );
        assert!(
            self.code != Some(101) && !self.stderr.contains("panicked"),
            "{what}: panicked\n{}",
            self.stderr
        );
        assert!(
            matches!(self.code, Some(0 | 2 | 3 | 4 | 5 | 6)),
            "{what}: exit {:?} is not a documented exit code\n{}",
            self.code,
            self.stderr
        );
        assert!(
            !self.stderr.contains("ZipWriter drop failed"),
            "{what}: the zip writer printed on its own\n{}",
            self.stderr
        );
    }
}

/// Runs `cmd` to its end, killing it (and failing the test) after `limit`. With `fsize`, the
/// child may write files of at most that many bytes (RLIMIT_FSIZE, SIGXFSZ ignored): a write
/// past it fails as on a full disk.
pub fn run_bounded(cmd: &mut Command, limit: Duration, fsize: Option<u64>) -> Outcome {
    cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
    if let Some(bytes) = fsize {
        use std::os::unix::process::CommandExt;
        // SAFETY: only async-signal-safe calls (setrlimit, signal) between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                let lim = libc::rlimit {
                    rlim_cur: bytes,
                    rlim_max: bytes,
                };
                if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                Ok(())
            });
        }
    }
    let started = Instant::now();
    let mut child = cmd.spawn().expect("spawn mowam-run");
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = out.read_to_end(&mut s);
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = err.read_to_end(&mut s);
        s
    });
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{cmd:?} did not end within {limit:?} (a hang)");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let wall = started.elapsed();
    use std::os::unix::process::ExitStatusExt;
    Outcome {
        code: status.code(),
        signal: status.signal(),
        stdout: String::from_utf8_lossy(&t_out.join().unwrap()).into_owned(),
        stderr: String::from_utf8_lossy(&t_err.join().unwrap()).into_owned(),
        wall,
    }
}

/// An `.npy` file: `descr`, the shape as Python writes it (`"(2, 3)"`), and raw data.
pub fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while (h.len() + 11) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    out.extend(data);
    out
}

/// An `.npz` of stored (or deflated) members.
pub fn npz(members: &[(&str, Vec<u8>)], deflate: bool) -> Vec<u8> {
    use std::io::Write;
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut buf);
        let method = if deflate {
            zip::CompressionMethod::Deflated
        } else {
            zip::CompressionMethod::Stored
        };
        let opts = zip::write::SimpleFileOptions::default().compression_method(method);
        for (name, bytes) in members {
            z.start_file(*name, opts).unwrap();
            z.write_all(bytes).unwrap();
        }
        z.finish().unwrap();
    }
    buf.into_inner()
}

/// Sets every zip member's compression method (local and central headers) to `method`.
pub fn set_zip_method(bytes: &mut [u8], method: u16) {
    for i in 0..bytes.len().saturating_sub(12) {
        let at = match &bytes[i..i + 4] {
            b"PK\x03\x04" => i + 8,
            b"PK\x01\x02" => i + 10,
            _ => continue,
        };
        bytes[at..at + 2].copy_from_slice(&method.to_le_bytes());
    }
}

/// Sets the uncompressed size of every member in the central directory to `size`.
pub fn set_zip_uncompressed_size(bytes: &mut [u8], size: u32) {
    for i in 0..bytes.len().saturating_sub(28) {
        if &bytes[i..i + 4] == b"PK\x01\x02" {
            bytes[i + 24..i + 28].copy_from_slice(&size.to_le_bytes());
        }
    }
}

/// The observation arrays the tiny bundle takes: zero images, its state offset.
pub fn tiny_obs_members() -> Vec<(&'static str, Vec<u8>)> {
    let state: Vec<u8> = [-0.05f32, 0.02, 1.05, 3.05, -0.05, 0.0, 0.025, -0.025]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    vec![
        (
            "images.npy",
            npy("|u1", "(2, 64, 64, 3)", &vec![0u8; 2 * 64 * 64 * 3]),
        ),
        ("state.npy", npy("<f4", "(8,)", &state)),
    ]
}

/// Files in `dir` whose name says they are unfinished outputs.
pub fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(".partial-") || n.contains(".probe-"))
                .collect()
        })
        .unwrap_or_default()
}

/// xorshift64*: a fixed-seed generator, so every run feeds the same inputs.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}
