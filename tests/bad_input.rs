//! Bad input, class by class, through the real binary: each case exits with the documented
//! code and a message naming the problem, never a panic. Most cases fail before any graph is
//! loaded; the few that need ONNX Runtime use the tiny bundle.

mod common;

use std::{
    path::Path,
    process::{Command, Stdio},
};

use common::*;

/// Runs `cmd` and checks it exits `code` with an `error:` message holding every needle.
#[track_caller]
fn fails(cmd: &mut Command, code: i32, needles: &[&str]) -> String {
    let (got, _, err) = run(cmd);
    assert_eq!(got, code, "exit {got}, expected {code}:\n{err}");
    assert!(err.contains("error: "), "no error line:\n{err}");
    for n in needles {
        assert!(err.contains(n), "the message does not name {n:?}:\n{err}");
    }
    err
}

fn write_config(dir: &Path, text: &str) -> std::path::PathBuf {
    let path = dir.join("robot.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Every float that becomes a duration (flags, config keys, bundle keys): out-of-range values
/// are refused with the flag or key and the range, before anything starts.
#[test]
fn floats_that_become_durations_are_checked_where_they_are_read() {
    let emulate = |flag: &str, value: &str| {
        let mut c = mowam_run();
        // `--flag=value`, so that negative values are values, not flags.
        c.args(["emulate-controller", "--pty", "--duration", "1"])
            .arg(format!("{flag}={value}"));
        c
    };
    for (flag, value, range) in [
        ("--feedback-hz", "1e-300", "0.1 to 10000.0 Hz"),
        ("--feedback-hz", "NaN", "0.1 to 10000.0 Hz"),
        ("--tick-hz", "1e300", "1.0 to 10000.0 Hz"),
        ("--delay-ms", "1e300", "0.0 to 10000.0"),
        ("--delay-ms", "-1", "0.0 to 10000.0"),
    ] {
        fails(&mut emulate(flag, value), 2, &[flag, range]);
    }
    fails(
        mowam_run().args(["emulate-controller", "--pty", "--duration=-5"]),
        2,
        &["--duration", "positive"],
    );

    let tmp = tempfile::tempdir().unwrap();
    let run_with = |config: &Path, model: &Path| {
        let mut c = mowam_run();
        c.arg("--config")
            .arg(config)
            .args(["run", "--fast", "--quiet", "--duration", "1", "--model"])
            .arg(model);
        c
    };
    for (text, needles) in [
        (
            "[pipeline]\nmax_observation_age = 1e300\n",
            &["max_observation_age", "3600000.0"][..],
        ),
        (
            "[pipeline]\nmax_observation_age = -3\n",
            &["max_observation_age", "positive"][..],
        ),
        (
            "[robot]\nrate_hz = 1e-300\n",
            &["[robot] rate_hz", "1e-300", "between 0.001 and 100000 Hz"][..],
        ),
    ] {
        let config = write_config(tmp.path(), text);
        fails(&mut run_with(&config, &tiny()), 2, needles);
    }
    // The same rate in the bundle's manifest makes the bundle invalid, for every command.
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| t.replace("rate_hz = 20.0", "rate_hz = 1e-300"));
    let config = write_config(tmp.path(), "");
    fails(
        &mut run_with(&config, &b),
        3,
        &["control.rate_hz", "between 0.001 and 100000 Hz"],
    );
    fails(
        mowam_run().args(["inspect", "--model"]).arg(&b),
        3,
        &["control.rate_hz"],
    );
    fails(
        mowam_run()
            .args(["run", "--fast", "--duration", "1e300", "--model"])
            .arg(tiny()),
        2,
        &["--duration", "at most 1e15 steps"],
    );
}

/// A pipe whose read end is already closed: the child's first write to it fails with EPIPE.
fn closed_pipe() -> Stdio {
    use std::os::fd::{FromRawFd, OwnedFd};
    let mut fds = [0; 2];
    // SAFETY: `pipe2` fills both slots with fresh descriptors on success; each is owned
    // once. Close-on-exec, so children other tests spawn meanwhile do not hold the reader.
    assert_eq!(
        unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) },
        0,
        "pipe2"
    );
    let (reader, writer) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    drop(reader);
    writer.into()
}

fn dev_full() -> Stdio {
    std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .expect("/dev/full")
        .into()
}

/// Exit code and stderr of `cmd` with the given stdout and stderr.
fn status_with(cmd: &mut Command, stdout: Stdio, stderr: Stdio) -> (i32, String) {
    let out = cmd.stdout(stdout).stderr(stderr).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    let code = out.status.code().unwrap_or(-1);
    assert!(
        code != 101 && !err.contains("panicked"),
        "mowam-run panicked (exit {code}):\n{err}"
    );
    (code, err)
}

/// Standard output closed by its reader, or on a full device, and a stderr that cannot be
/// written: no panic; a closed pipe ends quietly with 0, a full stdout is exit 2 naming it,
/// and an error whose message cannot be written still exits with its own code.
#[test]
fn output_that_cannot_be_written_never_panics() {
    let inspect = || {
        let mut c = mowam_run();
        c.args(["inspect", "--model"]).arg(tiny());
        c
    };
    let (code, err) = status_with(&mut inspect(), closed_pipe(), Stdio::piped());
    assert_eq!(
        code, 0,
        "a closed pipe is the reader's choice, not an error:\n{err}"
    );
    assert!(err.is_empty(), "nothing to say about a closed pipe:\n{err}");
    // The same through a shell pipeline, as a user types it (pipefail: mowam-run's status).
    let out = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "set -o pipefail; '{}' inspect --model '{}' | head -1 >/dev/null",
            env!("CARGO_BIN_EXE_mowam-run"),
            tiny().display()
        ))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && !err.contains("panicked"),
        "{:?}\n{err}",
        out.status
    );

    let (code, err) = status_with(&mut inspect(), dev_full(), Stdio::piped());
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("error: cannot write to standard output") && err.contains("No space left"),
        "{err}"
    );

    // The emulator's announcements: a closed pipe stops it at once (exit 0, not after its
    // 60 s), a full stdout is exit 2.
    let emulate = || {
        let mut c = mowam_run();
        c.args(["emulate-controller", "--pty", "--duration", "60"]);
        c
    };
    let started = std::time::Instant::now();
    let (code, err) = status_with(&mut emulate(), closed_pipe(), Stdio::piped());
    assert_eq!(code, 0, "{err}");
    assert!(
        started.elapsed() < std::time::Duration::from_secs(50),
        "the emulator kept running with nobody reading"
    );
    let (code, err) = status_with(&mut emulate(), dev_full(), Stdio::piped());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot write to standard output"), "{err}");

    // Errors whose message cannot be written: the code still tells.
    let (code, _) = status_with(mowam_run().arg("inspect"), Stdio::null(), dev_full());
    assert_eq!(code, 2);
    let (code, _) = status_with(&mut inspect(), dev_full(), dev_full());
    assert_eq!(code, 2);
    let (code, _) = status_with(
        mowam_run().args(["inspect", "--model", "/nonexistent"]),
        Stdio::null(),
        dev_full(),
    );
    assert_eq!(code, 3);
    let (code, _) = status_with(mowam_run().arg("--bogus"), Stdio::null(), dev_full());
    assert_eq!(code, 2);
    // Log lines and progress on an unwritable stderr are dropped, not fatal.
    let (code, _) = status_with(
        mowam_run().args(["--log", "trace", "doctor"]),
        Stdio::null(),
        dev_full(),
    );
    assert_eq!(code, 0);
    let (code, _) = status_with(
        mowam_run()
            .args([
                "profile", "-k", "1", "--iters", "1", "--warmup", "0", "--model",
            ])
            .arg(tiny()),
        Stdio::null(),
        dev_full(),
    );
    assert_eq!(code, 0);
}

/// Usage errors of every command are the documented "bad input" (2), never 1; an engine
/// setting that cannot work is 2 naming the flag; a graph ONNX Runtime cannot load is an
/// invalid bundle (3) naming the graph and the operator.
#[test]
fn every_refusal_has_a_documented_exit_code() {
    fails(
        mowam_run().arg("inspect"),
        2,
        &["no bundle given", "--model"],
    );
    fails(
        mowam_run().args(["engines", "build"]),
        2,
        &["no bundle given"],
    );
    fails(
        mowam_run()
            .args(["infer", "--obs", "o.npz", "--out", "x.npz", "--model"])
            .arg(tiny()),
        2,
        &["no language given", "--instruction"],
    );
    for (flag, value) in [("--corrupt", "2"), ("--drop", "-0.5"), ("--tick-hz", "0")] {
        fails(
            mowam_run()
                .args(["emulate-controller", "--pty"])
                .arg(format!("{flag}={value}")),
            2,
            &[flag],
        );
    }
    fails(
        mowam_run().args([
            "emulate-controller",
            "--pty",
            "--tick-hz",
            "100",
            "--feedback-hz",
            "500",
        ]),
        2,
        &["--feedback-hz", "--tick-hz"],
    );
    // clap's own usage errors.
    fails(mowam_run().arg("--bogus"), 2, &["--bogus"]);
    fails(mowam_run().args(["emulate-controller"]), 2, &["--pty"]);
    // CUDA graph replay cannot be correct with per-step buffers: refused, with the reason.
    fails(
        mowam_run().args(["--cuda-graph", "doctor"]),
        2,
        &["cuda_graph is not supported", "stale inputs"],
    );
    for flag in ["--intra-threads", "--inter-threads"] {
        fails(
            mowam_run().args([flag, "0", "doctor"]),
            2,
            &[flag, "at least 1"],
        );
        fails(
            mowam_run().args([flag, "100000", "doctor"]),
            2,
            &[flag, "at most 256"],
        );
    }

    // An operator ONNX Runtime does not know: the verifier's one Squeeze renamed (same
    // length, so the protobuf stays well-formed and only the operator is wrong).
    let (_t, b) = copy_tiny();
    let path = b.join("verifier.onnx");
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(7)
        .position(|w| w == b"Squeeze")
        .expect("the tiny verifier has a Squeeze node");
    bytes[at..at + 7].copy_from_slice(b"Sqveeze");
    std::fs::write(&path, bytes).unwrap();
    refresh_checksum(&b, "verifier.onnx");
    fails(
        mowam_run()
            .args(["infer", "--instruction", "pick up the red cube", "-k", "1"])
            .arg("--obs")
            .arg(sample("mowam-tiny-obs.npz"))
            .arg("--out")
            .arg(b.join("out.npz"))
            .arg("--model")
            .arg(&b),
        3,
        &["verifier.onnx", "Sqveeze"],
    );
    assert!(!b.join("out.npz").exists());
}

/// Values that used to be accepted silently or replaced: refused, naming the key and range.
#[test]
fn settings_that_cannot_work_are_refused_not_replaced() {
    fails(
        mowam_run()
            .args(["--log", "mowam=[[[", "inspect", "--model"])
            .arg(tiny()),
        2,
        &["--log", "mowam=[[[", "not a log filter"],
    );
    fails(
        mowam_run()
            .env("RUST_LOG", "=nope=")
            .args(["inspect", "--model"])
            .arg(tiny()),
        2,
        &["RUST_LOG", "=nope="],
    );
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |config: &Path, extra: &[&str]| {
        let mut c = mowam_run();
        c.arg("--config")
            .arg(config)
            .args(["run", "--fast", "--quiet", "--duration", "1", "--model"])
            .arg(tiny())
            .args(extra);
        c
    };
    for (text, extra, needles) in [
        (
            "[pipeline]\nblend_steps = 0\n",
            &[][..],
            &["blend_steps is 0", "1 to 22"][..],
        ),
        (
            "[robot]\nstate_frame_base = [nan, 0, 0]\n",
            &[],
            &["robot.state_frame_base", "finite"],
        ),
        (
            "[pipeline]\nsimulated_delay_steps = 4294967295\n",
            &[],
            &["[pipeline] simulated_delay_steps = 4294967295"],
        ),
        (
            "[pipeline]\nblend_steps = 1000\ntransition = \"blend\"\n",
            &[],
            &["blend_steps is 1000", "1 to 22"],
        ),
        (
            "[pipeline]\nblend_steps = 30\n",
            &["--transition", "blend"],
            &["blend_steps is 30"],
        ),
        (
            "[pipeline]\nrequest_margin = 4000000000\n",
            &[],
            &["request_margin", "0 to 32"],
        ),
    ] {
        let config = write_config(tmp.path(), text);
        fails(&mut run_with(&config, extra), 2, needles);
    }
    // Too short to run a single step: the message says the shortest that runs.
    fails(
        mowam_run()
            .args(["run", "--fast", "--duration", "0.01", "--model"])
            .arg(tiny()),
        2,
        &["--duration", "0 control steps", "at least 0.05 s"],
    );
    // A config that never ends is refused after its cap, not read into memory.
    fails(
        mowam_run().args(["--config", "/dev/zero", "doctor"]),
        2,
        &["/dev/zero", "larger than 1024 KiB"],
    );
}

/// The README's exit-code table is the error type's list, row for row, and `--help` shows
/// it; `mowam::Error`'s own tests check the list against `exit_code`.
#[test]
fn the_readme_exit_code_table_is_the_error_types() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let start = readme
        .find("\nExit codes")
        .expect("README has an `Exit codes` section");
    let rows: Vec<(i32, String)> = readme[start..]
        .lines()
        .skip_while(|l| !l.starts_with("|---"))
        .skip(1)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split(" | ").map(str::trim).collect();
            assert_eq!(cells.len(), 2, "a row of two cells: {l}");
            (cells[0].parse().expect("a code"), cells[1].to_string())
        })
        .collect();
    let expected: Vec<(i32, String)> = mowam::Error::EXIT_CODES
        .iter()
        .map(|&(c, m)| (c, m.to_string()))
        .collect();
    assert_eq!(
        rows, expected,
        "README's exit-code table differs from mowam::Error::EXIT_CODES"
    );
    let (code, help, _) = run(mowam_run().arg("--help"));
    assert_eq!(code, 0);
    for (c, m) in mowam::Error::EXIT_CODES {
        assert!(
            help.contains(&format!("{c:>3}  {m}")),
            "--help lacks code {c}:\n{help}"
        );
    }
}
