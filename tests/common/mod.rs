//! Shared helpers for the integration tests: the committed tiny bundle, the real binary, and
//! the Python tooling in `.venv` (installed by `scripts/setup.sh`).
#![allow(dead_code)]

use std::{
    path::{Path, PathBuf},
    process::{Command, Output},
    time::{Duration, Instant},
};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn tiny() -> PathBuf {
    repo().join("models/mowam-tiny")
}

pub fn sample(name: &str) -> PathBuf {
    repo().join("models/samples").join(name)
}

pub fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run scripts/setup.sh (the README's test command does)",
        p.display()
    );
    p
}

/// The real `mowam-run` binary.
pub fn mowam_run() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mowam-run"));
    c.env_remove("ORT_DYLIB_PATH").env_remove("RUST_LOG");
    c
}

/// Runs the binary and returns (exit code, stdout, stderr), failing the test on a panic.
pub fn run(cmd: &mut Command) -> (i32, String, String) {
    let out: Output = cmd.output().expect("spawn mowam-run");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let code = out.status.code().unwrap_or(-1);
    assert!(
        code != 101 && !stderr.contains("panicked"),
        "mowam-run panicked (exit {code}):\n{stderr}"
    );
    (code, stdout, stderr)
}

/// Copies the tiny bundle into a fresh temporary directory.
pub fn copy_tiny() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join("bundle");
    copy_dir(&tiny(), &dst);
    (tmp, dst)
}

pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        let to = dst.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &to);
        } else {
            std::fs::copy(entry.path(), to).unwrap();
        }
    }
}

/// A copy of the tiny bundle with one defect applied by `models/mowam_ref/mutate_bundle.py`
/// (checksums rewritten so that only that defect remains).
pub fn mutated(case: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join("bundle");
    let out = Command::new(python())
        .current_dir(repo().join("models"))
        .args(["-m", "mowam_ref.mutate_bundle", "--bundle"])
        .arg(tiny())
        .arg("--out")
        .arg(&dst)
        .args(["--case", case])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "mutate_bundle {case} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (tmp, dst)
}

/// Rewrites `mowam.toml` of a bundle with `edit`.
pub fn edit_manifest(bundle: &Path, edit: impl FnOnce(String) -> String) {
    let path = bundle.join("mowam.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, edit(text)).unwrap();
}

/// Sets the manifest checksum of `file` to the file's real digest.
pub fn refresh_checksum(bundle: &Path, file: &str) {
    let digest = mowam::bundle::sha256_file(&bundle.join(file)).unwrap();
    edit_manifest(bundle, |text| {
        text.lines()
            .map(|l| {
                if l.starts_with(&format!("\"{file}\"")) {
                    format!("\"{file}\" = \"{digest}\"")
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
}

/// Reads a running `mowam-run run`'s stderr (started without `--quiet`, stderr piped) until its
/// progress line reports at least `steps` control steps: an event, however long start-up
/// takes on this machine. Returns the reader (keep draining it) and what was read.
#[allow(dead_code)]
pub fn wait_for_progress(
    child: &mut std::process::Child,
    steps: u64,
) -> (std::io::BufReader<std::process::ChildStderr>, String) {
    use std::io::BufRead;
    let mut stderr = std::io::BufReader::new(child.stderr.take().expect("stderr piped"));
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "the run ended before it made progress:\n{seen}"
        );
        seen.push_str(&line);
        let done = line
            .trim()
            .strip_prefix("step")
            .and_then(|r| r.trim().split('/').next())
            .and_then(|n| n.trim().parse::<u64>().ok());
        if done.is_some_and(|n| n >= steps) {
            return (stderr, seen);
        }
    }
}

/// Polls `cond` until it holds or `timeout` has passed, and says whether it held: a wait for
/// an event, however long the machine takes, with the deadline only to fail a test that
/// would otherwise hang. Pass or fail depends on the condition alone; the short pause
/// between polls only spares the CPU.
#[must_use]
pub fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Whether process `pid` has a SIGINT handler installed (SigCgt in /proc): the moment from
/// which a SIGINT is a request to stop, not a kill.
pub fn catches_sigint(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("SigCgt:"))
                .and_then(|h| u64::from_str_radix(h.trim(), 16).ok())
        })
        .is_some_and(|mask| mask & (1 << (libc::SIGINT - 1)) != 0)
}

/// Every array of an `.npz` (as `mowam-run infer --out` writes), sorted by name, as f64:
/// `chosen` from int64, the rest from float32.
pub fn npz_arrays(path: &Path) -> Vec<(String, ndarray::ArrayD<f64>)> {
    let mut npz = ndarray_npy::NpzReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut names = npz.names().unwrap();
    names.sort();
    names
        .into_iter()
        .map(|n| {
            let key = n.trim_end_matches(".npy").to_string();
            let v: ndarray::ArrayD<f64> = if key == "chosen" {
                npz.by_name::<ndarray::OwnedRepr<i64>, _>(&n)
                    .unwrap()
                    .mapv(|x| x as f64)
            } else {
                npz.by_name::<ndarray::OwnedRepr<f32>, _>(&n)
                    .unwrap()
                    .mapv(|x| x as f64)
            };
            (key, v)
        })
        .collect()
}
