//! Bad files and output paths, by class (issue 14): every class is tried at each place it can
//! enter, through the real binary, asserting the exit code and that the message names the
//! problem. Helpers: tests/files_support.

mod common;
mod files_support;

use std::{
    path::{Path, PathBuf},
    process::Command,
    time::Duration,
};

use common::{copy_tiny, edit_manifest, mowam_run, refresh_checksum, repo, sample, tiny};
use files_support::*;

const LIMIT: Duration = Duration::from_secs(120);
const TASK: &str = "pick up the red cube";

fn infer(obs: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = mowam_run();
    c.args(["infer", "--model"])
        .arg(tiny())
        .arg("--obs")
        .arg(obs)
        .arg("--out")
        .arg(out)
        .args(extra);
    if !extra.contains(&"--lang") {
        c.args(["--instruction", TASK]);
    }
    c
}

fn expect(o: &Outcome, code: i32, words: &[&str], what: &str) {
    o.assert_clean(what);
    assert_eq!(o.code, Some(code), "{what}: {}", o.stderr);
    for w in words {
        assert!(o.stderr.contains(w), "{what}: no {w:?} in\n{}", o.stderr);
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn floats(n: usize) -> Vec<u8> {
    vec![0u8; 4 * n]
}

/// Class: a header claiming terabytes. Each reader (observation, noise, --lang .npy/.npz, a
/// bundle's instruction file) refuses it from the sizes alone; an allocation would abort.
#[test]
fn claimed_shapes_beyond_the_file_are_refused_before_anything_is_allocated() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let out = d.join("out.npz");
    let huge_images = npy("|u1", "(2000, 1000, 1000, 1000)", &[0; 64]);

    let mut obs = tiny_obs_members();
    obs[0].1 = huge_images.clone();
    let f = write(d, "obs_huge.npz", &npz(&obs, false));
    let o = run_bounded(&mut infer(&f, &out, &[]), LIMIT, None);
    expect(
        &o,
        2,
        &[
            "obs_huge.npz",
            "`images`",
            "claims shape [2000, 1000, 1000, 1000]",
        ],
        "observation",
    );

    // Deflated, with a directory entry that claims far more than the member can inflate to.
    let mut bytes = npz(&tiny_obs_members(), true);
    set_zip_uncompressed_size(&mut bytes, 0xffff_fff0);
    let f = write(d, "obs_dir.npz", &bytes);
    let o = run_bounded(&mut infer(&f, &out, &[]), LIMIT, None);
    expect(
        &o,
        2,
        &["obs_dir.npz", "more than deflate can produce"],
        "zip directory",
    );

    let obs_ok = write(d, "obs.npz", &npz(&tiny_obs_members(), false));
    let noise = npz(
        &[
            ("action.npy", npy("<f4", "(1000000000, 32, 7)", &floats(8))),
            ("motion.npy", npy("<f4", "(1, 32, 1, 10)", &floats(320))),
        ],
        false,
    );
    let f = write(d, "noise.npz", &noise);
    let o = run_bounded(
        &mut infer(&obs_ok, &out, &["--noise", f.to_str().unwrap()]),
        LIMIT,
        None,
    );
    expect(
        &o,
        2,
        &["noise.npz", "`action`", "claims shape [1000000000, 32, 7]"],
        "noise",
    );

    let f = write(d, "lang.npy", &npy("<f4", "(100000000, 10000)", &floats(4)));
    let o = run_bounded(
        &mut infer(&obs_ok, &out, &["--lang", f.to_str().unwrap()]),
        LIMIT,
        None,
    );
    expect(
        &o,
        2,
        &["lang.npy", "claims shape [100000000, 10000]"],
        "--lang .npy",
    );

    let lang = npz(
        &[
            ("lang.npy", npy("<f4", "(16, 64)", &floats(16 * 64))),
            ("mask.npy", npy("|b1", "(4000000000000,)", &[1; 16])),
        ],
        false,
    );
    let f = write(d, "lang.npz", &lang);
    let o = run_bounded(
        &mut infer(&obs_ok, &out, &["--lang", f.to_str().unwrap()]),
        LIMIT,
        None,
    );
    expect(
        &o,
        2,
        &["lang.npz", "`mask`", "claims shape [4000000000000]"],
        "--lang .npz",
    );
    assert!(!out.exists() && leftovers(d).is_empty());

    // A bundle's own instruction file, checksummed so that only its header lies.
    let (_t, b) = copy_tiny();
    let file = "instructions/pick_up_the_red_cube.npy";
    std::fs::write(b.join(file), npy("<f4", "(100000000, 100000)", &floats(4))).unwrap();
    refresh_checksum(&b, file);
    let o = run_bounded(
        mowam_run().args(["inspect", "--model"]).arg(&b),
        LIMIT,
        None,
    );
    expect(
        &o,
        3,
        &[file, "claims shape [100000000, 100000]"],
        "instruction file",
    );
}

/// Class: how an `.npz` was saved. Deflated members (np.savez_compressed) give the same
/// chunk as stored ones; other compression methods are named.
#[test]
fn compressed_npz_inputs_are_read_and_other_methods_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let noise = sample("mowam-tiny-noise-k4.npz");
    let mut outs = Vec::new();
    for deflate in [false, true] {
        let obs = write(
            d,
            &format!("obs{deflate}.npz"),
            &npz(&tiny_obs_members(), deflate),
        );
        let lang = write(
            d,
            &format!("lang{deflate}.npz"),
            &npz(
                &[
                    ("lang.npy", npy("<f4", "(16, 64)", &floats(16 * 64))),
                    ("mask.npy", npy("|b1", "(16,)", &[1; 16])),
                ],
                deflate,
            ),
        );
        let out = d.join(format!("out{deflate}.npz"));
        let o = run_bounded(
            &mut infer(
                &obs,
                &out,
                &[
                    "--lang",
                    lang.to_str().unwrap(),
                    "--noise",
                    noise.to_str().unwrap(),
                ],
            ),
            LIMIT,
            None,
        );
        expect(&o, 0, &[], &format!("deflate {deflate}"));
        outs.push(std::fs::read(out).unwrap());
    }
    assert_eq!(outs[0], outs[1], "a deflated input gives the same chunk");

    let mut bytes = npz(&tiny_obs_members(), false);
    set_zip_method(&mut bytes, 12);
    let f = write(d, "obs_bzip2.npz", &bytes);
    let o = run_bounded(&mut infer(&f, &d.join("o.npz"), &[]), LIMIT, None);
    expect(
        &o,
        2,
        &[
            "obs_bzip2.npz",
            "member images.npy",
            "compression method 12 (bzip2)",
        ],
        "bzip2",
    );
    // An archive without the array says what it has, or that it has nothing.
    let f = write(d, "empty.npz", &npz(&[], false));
    let o = run_bounded(&mut infer(&f, &d.join("o.npz"), &[]), LIMIT, None);
    expect(&o, 2, &["has no array `images` (it has: nothing)"], "empty");
}

/// Class: manifest numbers the runtime cannot serve (a run without end, sizes without
/// bound), and a manifest that is not a small file. The committed bundles stay within them.
#[test]
fn manifest_numbers_beyond_the_runtime_bounds_are_refused() {
    for bundle in ["mowam-tiny", "mowam-mini"] {
        let o = run_bounded(
            mowam_run()
                .args(["inspect", "--model"])
                .arg(repo().join("models").join(bundle)),
            LIMIT,
            None,
        );
        expect(&o, 0, &[], bundle);
    }
    let cases: &[(&str, &str, &[&str])] = &[
        (
            "steps = 10",
            "steps = 100000",
            &["sampler.steps", "between 1 and 1000"],
        ),
        (
            "rate_hz = 20.0",
            "rate_hz = 1e-300",
            &["control.rate_hz", "0.001"],
        ),
        (
            "height = 64",
            "height = 100000",
            &["observation.height", "4096"],
        ),
        (
            "horizon = 32",
            "horizon = 100000",
            &["action.horizon", "1024"],
        ),
        (
            "tokens = 16",
            "tokens = 1000000",
            &["language", "4096 tokens"],
        ),
        (
            "time_scale = 1000.0",
            "time_scale = 1e300",
            &["sampler.time_scale"],
        ),
    ];
    for (from, to, words) in cases {
        let (_t, b) = copy_tiny();
        edit_manifest(&b, |t| {
            assert!(t.contains(from), "{from}");
            t.replacen(from, to, 1)
        });
        let o = run_bounded(
            mowam_run().args(["inspect", "--model"]).arg(&b),
            LIMIT,
            None,
        );
        expect(&o, 3, words, to);
    }
    let (_t, b) = copy_tiny();
    edit_manifest(&b, |t| format!("{t}\n#{}", "x".repeat(2 << 20)));
    let o = run_bounded(
        mowam_run().args(["inspect", "--model"]).arg(&b),
        LIMIT,
        None,
    );
    expect(
        &o,
        3,
        &["mowam.toml", "larger than 1024 KiB"],
        "huge manifest",
    );
}

/// Class: late validation. Every output path and value is refused before any work; a bundle
/// that does not exist proves it (its error would come first otherwise).
#[test]
fn outputs_and_values_are_checked_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let dir = d.to_str().unwrap();
    let file = write(d, "file", b"x");
    let file = file.to_str().unwrap();
    let missing = d.join("no/such/dir/x.json");
    let missing = missing.to_str().unwrap();
    let nowhere = "/nonexistent-bundle";
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec!["run", "--model", nowhere, "--fast", "--trace", dir],
            vec!["--trace", "is a directory"],
        ),
        (
            vec!["run", "--model", nowhere, "--record", dir],
            vec!["--record", "is a directory"],
        ),
        (
            vec!["run", "--model", nowhere, "--record", "/proc/x.mcap"],
            vec!["--record", "cannot create files in /proc"],
        ),
        (
            vec!["run", "--model", nowhere, "--record", "/dev/null"],
            vec!["--record", "not a regular file"],
        ),
        (
            vec!["run", "--model", nowhere, "--trace", missing],
            vec!["--trace", "does not exist"],
        ),
        (
            vec!["run", "--model", nowhere, "--ort-profile", file],
            vec!["--ort-profile", "not a directory"],
        ),
        (
            vec!["run", "--model", nowhere, "--latency-budget=-5"],
            vec!["--latency-budget", "positive"],
        ),
        (
            vec!["profile", "--model", nowhere, "--json", dir],
            vec!["--json", "is a directory"],
        ),
        (
            vec!["profile", "--model", nowhere, "--trace", missing],
            vec!["--trace", "does not exist"],
        ),
        (
            vec!["profile", "--model", nowhere, "--latency-budget=-5"],
            vec!["--latency-budget"],
        ),
        (
            vec![
                "infer",
                "--model",
                nowhere,
                "--obs",
                file,
                "--instruction",
                TASK,
                "--out",
                dir,
            ],
            vec!["--out", "is a directory"],
        ),
        (
            vec![
                "eval",
                "--model",
                nowhere,
                "--task",
                "reach-red-cube",
                "--json",
                dir,
            ],
            vec!["--json", "is a directory"],
        ),
        (
            vec![
                "eval",
                "--model",
                nowhere,
                "--task",
                "reach-red-cube",
                "--json",
                missing,
            ],
            vec!["--json", "does not exist"],
        ),
        (
            vec!["collect", "--task", "reach-red-cube", "--out", file],
            vec!["--out", "not a directory"],
        ),
        (
            vec![
                "collect",
                "--task",
                "reach-red-cube",
                "--out",
                "/proc/mowam-new",
            ],
            vec!["--out", "cannot create files in /proc"],
        ),
    ];
    for (args, words) in cases {
        let o = run_bounded(mowam_run().args(&args), LIMIT, None);
        expect(&o, 2, &words, &args.join(" "));
    }
    assert!(leftovers(d).is_empty());
}

/// Class: files destroyed by an output. An input given as the output (by name, symlink or
/// hard link) is refused, and so is an existing recording without --force.
#[test]
fn outputs_never_destroy_inputs_or_recordings() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let obs = write(d, "obs.npz", &npz(&tiny_obs_members(), false));
    let before = std::fs::read(&obs).unwrap();
    std::os::unix::fs::symlink(&obs, d.join("link.npz")).unwrap();
    std::fs::hard_link(&obs, d.join("hard.npz")).unwrap();
    for out in ["obs.npz", "link.npz", "hard.npz"] {
        let o = run_bounded(&mut infer(&obs, &d.join(out), &[]), LIMIT, None);
        expect(&o, 2, &["--out", "same file as --obs"], out);
    }
    assert_eq!(std::fs::read(&obs).unwrap(), before);

    let rec = write(d, "run.mcap", b"keep me");
    let run = |force: bool| {
        let mut c = mowam_run();
        c.args(["run", "--model"])
            .arg(tiny())
            .args(["--fast", "--duration", "0.5", "--quiet", "--record"])
            .arg(&rec);
        if force {
            c.arg("--force");
        }
        run_bounded(&mut c, LIMIT, None)
    };
    expect(
        &run(false),
        2,
        &["--record", "already exists", "--force"],
        "no --force",
    );
    assert_eq!(std::fs::read(&rec).unwrap(), b"keep me");
    expect(&run(true), 0, &[], "--force");
    assert!(mowam::record::read_recording(&rec).unwrap().complete);
}

/// Class: a full disk (a file-size limit here). Outputs appear whole or not at all, the old
/// file stays, nothing but the error is printed; collect's meta.json says the dataset is
/// incomplete; a recording keeps what was written and says so.
#[test]
fn a_full_disk_leaves_whole_files_or_none_and_one_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let obs = write(d, "obs.npz", &npz(&tiny_obs_members(), false));

    let out = write(d, "out.npz", b"old result");
    let o = run_bounded(&mut infer(&obs, &out, &[]), LIMIT, Some(1500));
    expect(
        &o,
        2,
        &["--out", "out.npz", "writing failed"],
        "infer --out",
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"old result");

    let trace = d.join("t.json");
    let o = run_bounded(
        mowam_run()
            .args(["run", "--model"])
            .arg(tiny())
            .args(["--fast", "--duration", "1", "--quiet", "--trace"])
            .arg(&trace),
        LIMIT,
        Some(2000),
    );
    expect(
        &o,
        2,
        &["--trace", "t.json", "writing failed"],
        "run --trace",
    );
    assert!(!trace.exists());

    let json = d.join("p.json");
    let o = run_bounded(
        mowam_run()
            .args(["profile", "--model"])
            .arg(tiny())
            .args([
                "-k", "1", "--iters", "1", "--warmup", "0", "--quiet", "--json",
            ])
            .arg(&json),
        LIMIT,
        Some(300),
    );
    expect(
        &o,
        2,
        &["--json", "p.json", "writing failed"],
        "profile --json",
    );
    assert!(!json.exists());

    let data = d.join("data");
    let o = run_bounded(
        mowam_run()
            .args([
                "collect",
                "--task",
                "reach-red-cube",
                "--episodes",
                "2",
                "--out",
            ])
            .arg(&data),
        LIMIT,
        Some(200_000),
    );
    expect(&o, 2, &["episode_00000.npz", "writing failed"], "collect");
    let names: Vec<String> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["meta.json".to_string()], "no partial episode");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["complete"], false);
    assert_eq!(meta["episodes"].as_array().unwrap().len(), 0);

    let rec = d.join("r.mcap");
    // The trained bundle: the tiny one's random actions would stop the run on tracking.
    let o = run_bounded(
        mowam_run()
            .args(["run", "--fast", "--duration", "20", "--quiet", "--record"])
            .arg(&rec),
        LIMIT,
        Some(60_000),
    );
    expect(
        &o,
        2,
        &["r.mcap", "is incomplete", "readable"],
        "run --record",
    );
    let read = mowam::record::read_recording(&rec).unwrap();
    assert!(!read.complete && !read.messages.is_empty(), "{read:?}");
    assert!(leftovers(d).is_empty() && leftovers(&data).is_empty());
}

/// Class: long loops and Ctrl-C. A virtual-time run, an evaluation, a collection and a
/// profile sweep that would each take hours stop soon after SIGINT, saying so.
#[test]
fn sigint_stops_every_long_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut cases: Vec<(Command, i32, &str)> = Vec::new();
    let mut c = mowam_run();
    c.args(["run", "--model"])
        .arg(tiny())
        .args(["--fast", "--duration", "100000", "--quiet"]);
    cases.push((c, 0, "stopped    by interrupt"));
    let mut c = mowam_run();
    c.args([
        "eval",
        "--task",
        "reach-red-cube",
        "--episodes",
        "1000",
        "--candidates",
        "1",
    ]);
    cases.push((c, 0, "stopped    by interrupt"));
    let mut c = mowam_run();
    c.args([
        "collect",
        "--task",
        "reach-red-cube",
        "--episodes",
        "1000",
        "--out",
    ])
    .arg(&data);
    cases.push((c, 0, "stopped    by interrupt"));
    let mut c = mowam_run();
    c.args(["profile", "--model"]).arg(tiny()).args([
        "-k",
        "1",
        "--iters",
        "100000000",
        "--warmup",
        "0",
        "--quiet",
    ]);
    cases.push((c, 2, "stopped by interrupt before any"));
    for (mut cmd, code, words) in cases {
        cmd.stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
        let mut child = cmd.spawn().unwrap();
        let pid = child.id();
        // Drain both pipes as the child writes, so a chatty child never blocks on a full pipe
        // (which would look like a child that ignored the signal).
        let drain = |r: Option<Box<dyn std::io::Read + Send>>| {
            std::thread::spawn(move || {
                let mut text = String::new();
                if let Some(mut r) = r {
                    let _ = r.read_to_string(&mut text);
                }
                text
            })
        };
        let out_reader = drain(child.stdout.take().map(|p| Box::new(p) as _));
        let err_reader = drain(child.stderr.take().map(|p| Box::new(p) as _));
        assert!(
            common::wait_until(LIMIT, || common::catches_sigint(pid)),
            "{cmd:?} never installed its SIGINT handler"
        );
        let signalled = std::time::Instant::now();
        // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
        unsafe { libc::kill(pid as i32, libc::SIGINT) };
        let ended = common::wait_until(LIMIT, || child.try_wait().unwrap().is_some());
        if !ended {
            let _ = child.kill();
        }
        let status = child.wait().unwrap();
        let took = signalled.elapsed();
        let (stdout, stderr) = (out_reader.join().unwrap(), err_reader.join().unwrap());
        assert!(
            ended,
            "{cmd:?} ignored SIGINT for {took:?}\n{stdout}\n{stderr}"
        );
        assert_eq!(status.code(), Some(code), "{cmd:?}\n{stdout}\n{stderr}");
        assert!(
            stdout.contains(words) || stderr.contains(words),
            "{cmd:?}: no {words:?}\n{stdout}\n{stderr}"
        );
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["complete"], false);
    for e in meta["episodes"].as_array().unwrap() {
        assert!(data.join(e["file"].as_str().unwrap()).is_file(), "{e}");
    }
}
