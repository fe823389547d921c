//! Fuzzing every input file kind through the real binary (issue 14): arbitrary bytes and
//! mutated valid files (truncations, flipped bytes, huge claimed shapes, lying zip
//! directories) as observation, noise and language files (.npy, .npz), the config file, the
//! bundle manifest and an ONNX graph, plus MCAP recordings through the reader (no command
//! reads MCAP). Each run must end by itself (bounded wall time), without a panic or a signal,
//! with a documented exit code, and leave no output behind when it failed.
//!
//! Deterministic: a fixed seed (xorshift), a fixed number of cases per kind. About 170
//! invocations of the binary.

mod common;
mod files_support;

use std::{
    path::{Path, PathBuf},
    process::Command,
    time::{Duration, Instant},
};

use common::{copy_dir, mowam_run, refresh_checksum, sample, tiny};
use files_support::*;

const LIMIT: Duration = Duration::from_secs(60);
const SEED: u64 = 0x6d6f_7761_6d14_0001;

/// A mutation of `base` chosen by `case`: random bytes, a truncation, flipped bytes, or the
/// kind's own hostile variant (`special`).
fn mutate(
    rng: &mut Rng,
    base: &[u8],
    case: usize,
    special: &dyn Fn(&mut Rng) -> Vec<u8>,
) -> Vec<u8> {
    match case % 4 {
        0 => {
            let n = rng.below(4096);
            (0..n).map(|_| rng.next() as u8).collect()
        }
        1 => base[..rng.below(base.len())].to_vec(),
        2 => {
            let mut b = base.to_vec();
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            b
        }
        _ => special(rng),
    }
}

/// A dimension from a few bytes to terabytes.
fn huge(rng: &mut Rng) -> u64 {
    1 << (20 + rng.below(24))
}

fn check(o: &Outcome, what: &str, out: Option<&Path>) {
    o.assert_clean(what);
    if let Some(out) = out {
        if o.code != Some(0) {
            assert!(!out.exists(), "{what}: failed but left {}", out.display());
        }
        let _ = std::fs::remove_file(out);
        assert!(
            leftovers(out.parent().unwrap()).is_empty(),
            "{what}: temporary files left"
        );
    }
}

/// A kind's own hostile variant of its file.
type Special = Box<dyn Fn(&mut Rng) -> Vec<u8>>;

struct Kind {
    name: &'static str,
    cases: usize,
    base: Vec<u8>,
    special: Special,
}

#[test]
fn arbitrary_and_mutated_input_files_never_panic_abort_or_hang() {
    let started = Instant::now();
    let mut rng = Rng(SEED);
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let out = d.join("out.npz");
    let obs_ok = sample("mowam-tiny-obs.npz");
    let lang_npz = tiny().join("instructions/push_the_blue_block_to_the_left.npz");

    let kinds = vec![
        Kind {
            name: "obs.npz",
            cases: 24,
            base: std::fs::read(&obs_ok).unwrap(),
            special: Box::new(|rng| {
                let mut m = tiny_obs_members();
                if rng.below(2) == 0 {
                    let shape = format!("({}, {}, 64, 3)", huge(rng), huge(rng));
                    m[0].1 = npy("|u1", &shape, &[0; 256]);
                    npz(&m, rng.below(2) == 0)
                } else {
                    let mut b = npz(&m, true);
                    set_zip_uncompressed_size(&mut b, rng.next() as u32);
                    b
                }
            }),
        },
        Kind {
            name: "noise.npz",
            cases: 20,
            base: std::fs::read(sample("mowam-tiny-noise-k1.npz")).unwrap(),
            special: Box::new(|rng| {
                let shape = format!("({}, 32, 7)", huge(rng));
                npz(
                    &[
                        ("action.npy", npy("<f4", &shape, &[0; 64])),
                        ("motion.npy", npy("<f4", "(1, 32, 1, 10)", &[0; 1280])),
                    ],
                    rng.below(2) == 0,
                )
            }),
        },
        Kind {
            name: "lang.npy",
            cases: 20,
            base: std::fs::read(tiny().join("instructions/pick_up_the_red_cube.npy")).unwrap(),
            special: Box::new(|rng| {
                npy("<f4", &format!("({}, {})", huge(rng), huge(rng)), &[0; 64])
            }),
        },
        Kind {
            name: "lang.npz",
            cases: 20,
            base: std::fs::read(&lang_npz).unwrap(),
            special: Box::new(|rng| {
                npz(
                    &[
                        ("lang.npy", npy("<f4", "(16, 64)", &[0; 4096])),
                        (
                            "mask.npy",
                            npy("|b1", &format!("({},)", huge(rng)), &[1; 16]),
                        ),
                    ],
                    rng.below(2) == 0,
                )
            }),
        },
    ];
    let mut runs = 0;
    for kind in &kinds {
        for case in 0..kind.cases {
            let bytes = mutate(&mut rng, &kind.base, case, &*kind.special);
            let f = d.join(kind.name);
            std::fs::write(&f, &bytes).unwrap();
            let mut c = mowam_run();
            c.args(["infer", "--model"])
                .arg(tiny())
                .arg("--out")
                .arg(&out);
            match kind.name {
                "obs.npz" => c
                    .arg("--obs")
                    .arg(&f)
                    .args(["--instruction", "pick up the red cube"]),
                "noise.npz" => c
                    .arg("--obs")
                    .arg(&obs_ok)
                    .arg("--noise")
                    .arg(&f)
                    .args(["--instruction", "pick up the red cube"]),
                _ => c.arg("--obs").arg(&obs_ok).arg("--lang").arg(&f),
            };
            let o = run_bounded(&mut c, LIMIT, None);
            check(&o, &format!("{} case {case}", kind.name), Some(&out));
            runs += 1;
        }
    }

    // The config file, through a command that reads nothing else of note.
    let config = b"[runtime]\nprovider = \"cpu\"\nintra_threads = 1\n[model]\ncandidates = 1\nseed = 3\n[robot]\nkind = \"sim\"\n".to_vec();
    for case in 0..20 {
        let bytes = mutate(&mut rng, &config, case, &|rng: &mut Rng| {
            // Numbers at the edges of what TOML holds.
            let v = [
                "1e308",
                "-1",
                "0",
                "nan",
                "inf",
                "18446744073709551616",
                "\"x\"",
            ];
            format!(
                "[runtime]\nintra_threads = {}\n[model]\ncandidates = {}\n",
                v[rng.below(v.len())],
                v[rng.below(v.len())]
            )
            .into_bytes()
        });
        let f = d.join("config.toml");
        std::fs::write(&f, &bytes).unwrap();
        let o = run_bounded(
            mowam_run()
                .args(["inspect", "--model"])
                .arg(tiny())
                .arg("--config")
                .arg(&f),
            LIMIT,
            None,
        );
        check(&o, &format!("config case {case}"), None);
        runs += 1;
    }

    // The manifest and a graph, in a copy of the tiny bundle (checksums refreshed, so the
    // graph's own parser is reached). A graph that still validates is also run.
    let manifest = std::fs::read(tiny().join("mowam.toml")).unwrap();
    let graph = std::fs::read(tiny().join("denoiser.onnx")).unwrap();
    for case in 0..40 {
        let b = d.join(format!("bundle{case}"));
        copy_dir(&tiny(), &b);
        let what = if case < 20 {
            let bytes = mutate(&mut rng, &manifest, case, &|rng: &mut Rng| {
                let text = String::from_utf8_lossy(&manifest).into_owned();
                let keys = [
                    "steps = 10",
                    "horizon = 32",
                    "height = 64",
                    "tokens = 16",
                    "dim = 64",
                ];
                let k = keys[rng.below(keys.len())];
                let (key, _) = k.split_once(" = ").unwrap();
                text.replacen(k, &format!("{key} = {}", rng.next()), 1)
                    .into_bytes()
            });
            std::fs::write(b.join("mowam.toml"), bytes).unwrap();
            format!("manifest case {case}")
        } else {
            let bytes = mutate(&mut rng, &graph, case, &|rng: &mut Rng| {
                // Weights changed in place: still a well-formed graph.
                let mut g = graph.clone();
                for _ in 0..64 {
                    let i = graph.len() / 2 + rng.below(graph.len() / 2);
                    g[i] = rng.next() as u8;
                }
                g
            });
            std::fs::write(b.join("denoiser.onnx"), bytes).unwrap();
            refresh_checksum(&b, "denoiser.onnx");
            format!("graph case {case}")
        };
        let o = run_bounded(
            mowam_run().args(["inspect", "--model"]).arg(&b),
            LIMIT,
            None,
        );
        check(&o, &what, None);
        runs += 1;
        if o.code == Some(0) && case >= 20 {
            let mut c = infer_cmd(&b, &obs_ok, &out);
            let o = run_bounded(&mut c, LIMIT, None);
            check(&o, &format!("{what}, infer"), Some(&out));
            runs += 1;
        }
        std::fs::remove_dir_all(&b).unwrap();
    }
    eprintln!(
        "{runs} runs of mowam-run in {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

fn infer_cmd(bundle: &Path, obs: &Path, out: &PathBuf) -> Command {
    let mut c = mowam_run();
    c.args(["infer", "--model"])
        .arg(bundle)
        .arg("--obs")
        .arg(obs)
        .args(["--instruction", "pick up the red cube", "--out"])
        .arg(out);
    c
}

/// MCAP recordings: no command reads them, so the reader is fuzzed in process, each case on
/// a thread with a deadline (a hang fails the test; a panic fails it too).
#[test]
fn the_recording_reader_survives_arbitrary_and_cut_files() {
    use mowam::record::{ActionSource, Images, Record, RecordOptions, Recorder};
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("base.mcap");
    let recorder = Recorder::create(
        &path,
        RecordOptions {
            image_every: 3,
            flush_interval: Duration::from_millis(1),
            ..RecordOptions::default()
        },
    )
    .unwrap();
    let sender = recorder.sender();
    for step in 0..200u64 {
        let a = Record::action(step, step * 1000, &[step as f32; 7], ActionSource::Hold).unwrap();
        let _ = sender.try_record(a);
        let _ = sender.record_observation(
            step,
            step * 1000,
            &[0.5; 8],
            vec![(step * 1000, step)],
            vec![],
            || {
                Some(Images {
                    views: vec!["agentview".into()],
                    height: 8,
                    width: 8,
                    data: vec![step as u8; 8 * 8 * 3],
                })
            },
        );
    }
    recorder.finish().unwrap();
    let base = std::fs::read(&path).unwrap();
    let whole = mowam::record::read_recording(&path).unwrap();
    assert!(whole.complete && !whole.messages.is_empty());

    let mut rng = Rng(SEED ^ 0x6d636170);
    for case in 0..1000 {
        let bytes = mutate(&mut rng, &base, case, &|rng: &mut Rng| {
            // A valid start, then garbage: a torn write.
            let mut b = base[..rng.below(base.len())].to_vec();
            b.extend((0..rng.below(512)).map(|_| rng.next() as u8));
            b
        });
        let f = tmp.path().join(format!("case{case}.mcap"));
        std::fs::write(&f, &bytes).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let g = f.clone();
        std::thread::spawn(move || {
            let _ = tx.send(mowam::record::read_recording(&g).map(|r| r.messages.len()));
        });
        let result = rx
            .recv_timeout(LIMIT)
            .unwrap_or_else(|e| panic!("case {case}: the reader hung or panicked ({e})"));
        // A cut-short file keeps what was before the cut.
        if case % 4 == 1 && bytes.len() > 1024 {
            assert!(result.is_ok(), "case {case}: {result:?}");
        }
        let _ = std::fs::remove_file(f);
    }
}
