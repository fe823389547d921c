//! The real binaries end to end: `mowam-run emulate-controller --pty` as a child process, and
//! `mowam-run run --robot serial:<its pty>` driving it in real time with the tiny bundle.

mod common;

use std::{
    io::{BufRead, BufReader},
    process::{Child, Stdio},
    sync::mpsc,
    time::{Duration, Instant},
};

use common::*;

/// The emulator, with its stdout lines arriving on a channel.
struct Emulator {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Emulator {
    fn start() -> (Self, String) {
        let mut child = mowam_run()
            .args(["emulate-controller", "--pty"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn the emulator");
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut emulator = Self { child, lines };
        let connect = emulator.wait_for("connect with:");
        let path = connect
            .split("serial:")
            .nth(1)
            .expect("a serial: path")
            .trim()
            .to_string();
        (emulator, path)
    }

    fn wait_for(&mut self, needle: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) if line.contains(needle) => return line,
                Ok(_) => {}
                Err(_) => panic!("the emulator never printed {needle:?}"),
            }
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn run_drives_the_emulated_controller_over_a_pty() {
    let (_emulator, path) = Emulator::start();
    assert!(path.starts_with("/dev/pts/"), "{path}");
    let (code, out, err) = run(mowam_run()
        .args(["run", "--duration", "3", "--quiet", "--robot"])
        .arg(format!("serial:{path}")));
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let chunks: u64 = out
        .lines()
        .find_map(|l| l.trim().strip_prefix("chunks"))
        .and_then(|l| l.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no chunks line:\n{out}"));
    assert!(chunks >= 2, "{out}");
    assert!(out.contains("on the controller at /dev/pts/"), "{out}");
    // A pty never corrupts bytes; a brief loss under a loaded machine is allowed, since the
    // run completed (exit 0) and the summary must report it.
    assert!(
        out.contains("lost ") && out.contains(" 0 rejected"),
        "{out}"
    );
    assert!(out.contains("setpoint→state"), "{out}");
    // The link and the thread sending its setpoints keep real time beside the control thread,
    // on the control core; inference stays off it.
    if !err.contains("not granted") {
        let threads = out
            .lines()
            .find_map(|l| l.trim().strip_prefix("threads"))
            .unwrap_or_else(|| panic!("no threads line:\n{out}"));
        let (rt, other) = threads.split_once(" | other: ").unwrap();
        for name in ["mowam-control", "mowam-robot", "mowam-serial"] {
            assert!(rt.contains(name), "{name} real-time: {threads}");
        }
        assert!(other.contains("mowam-infer"), "{threads}");
    }
    println!("{out}");
}

#[test]
fn killing_the_controller_mid_run_stops_with_a_clear_message() {
    let (mut emulator, path) = Emulator::start();
    let mut run_child = mowam_run()
        .args(["run", "--duration", "20", "--robot"])
        .arg(format!("serial:{path}?give_up_ms=1000"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn run");
    emulator.wait_for("session 1 opened");
    // Once the loop is under way (its progress line says so), pull the plug on the controller.
    let (mut rest, seen) = wait_for_progress(&mut run_child, 20);
    let killed = Instant::now();
    drop(emulator);
    let mut tail = String::new();
    std::io::Read::read_to_string(&mut rest, &mut tail).unwrap();
    let out = run_child.wait_with_output().unwrap();
    let stopped = killed.elapsed();
    let stderr = seen + &tail;
    let code = out.status.code().unwrap_or(-1);
    println!("exit {code} {stopped:?} after the kill:\n{stderr}");
    assert!(code != 0 && code != 101, "exit {code}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("did not come back") && stderr.contains(&path),
        "{stderr}"
    );
    assert!(
        stderr.contains("link: sent"),
        "counters with the message: {stderr}"
    );
    assert!(stopped < Duration::from_secs(10), "{stopped:?}");
}

/// A controller that never answers is a robot fault at start-up as it is mid-run: exit 6,
/// naming the device and how long the host tried.
#[test]
fn no_controller_at_start_up_is_a_robot_fault() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-such-arm");
    let (code, out, err) = run(mowam_run()
        .args(["run", "--duration", "1", "--quiet", "--robot"])
        .arg(format!("serial:{}?give_up_ms=300", missing.display())));
    assert_eq!(code, 6, "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("no controller answered") && err.contains("no-such-arm"),
        "{err}"
    );
}

/// Ctrl-C while the host is still handshaking with a controller that never answers (a pty
/// nobody answers on, give-up time ten minutes) stops the run at once, with nothing enabled.
#[test]
fn ctrl_c_while_connecting_stops_at_once() {
    use serialport::SerialPort;
    use std::io::Read;
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty");
    let path = slave.name().expect("pty name");
    master
        .set_timeout(Duration::from_millis(100))
        .expect("timeout");
    let mut child = mowam_run()
        .args(["run", "--duration", "5", "--quiet", "--robot"])
        .arg(format!("serial:{path}?give_up_ms=600000"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn run");
    // The host is in the handshake once a whole frame (its Hello) arrives on the line.
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut frames = 0;
    let mut buf = [0u8; 256];
    while frames < 2 && Instant::now() < deadline {
        if let Ok(n) = master.read(&mut buf) {
            frames += buf[..n].iter().filter(|&&b| b == 0).count();
        }
    }
    assert!(frames >= 2, "the host never sent its Hello");
    // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let signalled = Instant::now();
    let ended = wait_until(Duration::from_secs(30), || {
        child.try_wait().unwrap().is_some()
    });
    if !ended {
        let _ = child.kill();
    }
    let out = child.wait_with_output().unwrap();
    drop(slave);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        ended,
        "run ignored Ctrl-C while connecting\n{stdout}\n{stderr}"
    );
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("stopped    by interrupt; nothing was enabled"),
        "{stdout}\n{stderr}"
    );
    println!("stopped {:?} after Ctrl-C", signalled.elapsed());
}
