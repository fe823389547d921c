//! `mowam-run eval --dump-candidates`: the verifier training records, through the real binary,
//! the simulator and ONNX Runtime on the committed mini bundle (one or two short reach
//! episodes per run).

mod common;

use std::path::{Path, PathBuf};

use common::{mowam_run, repo, run};
use ndarray::{Array0, Array1, Array2, Array3, Array4, ArrayD};
use ndarray_npy::{NpzReader, NpzWriter};

const TASK: &str = "reach the red cube";

fn mini() -> PathBuf {
    repo().join("models/mowam-mini")
}

/// `eval` on the mini bundle with one intra-op thread (the numbers do not depend on the
/// machine's core count); returns (exit code, stdout, stderr).
fn eval(args: &[&str], dump: &Path) -> (i32, String, String) {
    run(mowam_run()
        .args(["--intra-threads", "1", "eval", "--model"])
        .arg(mini())
        .args(["--task", TASK])
        .args(args)
        .arg("--dump-candidates")
        .arg(dump))
}

fn index(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("index.json")).unwrap()).unwrap()
}

/// One episode's file.
struct Dump {
    images: ArrayD<u8>,
    state: Array2<f32>,
    motion: ArrayD<f32>,
    actions: Array4<f32>,
    scores: Array2<f32>,
    outcomes: Array2<f64>,
    success: Array2<bool>,
    chosen: Array1<i64>,
    verifier_choice: Array1<i64>,
    chunk: Array1<i64>,
    tick: Array1<i64>,
    noise_seed: Array1<u64>,
    episode_seed: u64,
    instruction: String,
}

fn read(path: &Path) -> Dump {
    let mut npz = NpzReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let seed: Array0<u64> = npz.by_name("episode_seed").unwrap();
    let text: Array1<u8> = npz.by_name("instruction").unwrap();
    Dump {
        images: npz.by_name("images").unwrap(),
        state: npz.by_name("state").unwrap(),
        motion: npz.by_name("candidates_motion").unwrap(),
        actions: npz.by_name("candidates_action").unwrap(),
        scores: npz.by_name("scores").unwrap(),
        outcomes: npz.by_name("outcomes").unwrap(),
        success: npz.by_name("success").unwrap(),
        chosen: npz.by_name("chosen").unwrap(),
        verifier_choice: npz.by_name("verifier_choice").unwrap(),
        chunk: npz.by_name("chunk").unwrap(),
        tick: npz.by_name("tick").unwrap(),
        noise_seed: npz.by_name("noise_seed").unwrap(),
        episode_seed: seed.into_scalar(),
        instruction: String::from_utf8(text.to_vec()).unwrap(),
    }
}

/// `infer` on record `i`'s dumped observation with the chunk's noise seed: its candidates'
/// actions and the verifier's scores.
fn reinfer(d: &Dump, i: usize, k: usize, tmp: &Path) -> (Array3<f32>, Array1<f32>) {
    let obs = tmp.join(format!("obs{i}.npz"));
    let mut w = NpzWriter::new(std::fs::File::create(&obs).unwrap());
    let images = d.images.index_axis(ndarray::Axis(0), i).to_owned();
    w.add_array("images", &images).unwrap();
    w.add_array("state", &d.state.row(i).to_owned()).unwrap();
    w.finish().unwrap();
    let out = tmp.join(format!("chunk{i}.npz"));
    let (code, _, stderr) = run(mowam_run()
        .args(["--intra-threads", "1", "infer", "--model"])
        .arg(mini())
        .arg("--obs")
        .arg(&obs)
        .args(["--instruction", TASK, "--candidates", &k.to_string()])
        .args(["--seed", &d.noise_seed[i].to_string(), "--out"])
        .arg(&out));
    assert_eq!(code, 0, "{stderr}");
    let mut npz = NpzReader::new(std::fs::File::open(&out).unwrap()).unwrap();
    (
        npz.by_name("candidates_action").unwrap(),
        npz.by_name("scores").unwrap(),
    )
}

#[test]
fn dump_holds_what_the_policy_saw_and_the_oracle_scored() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("dump");
    let json = tmp.path().join("eval.json");
    // `switch`: no inpainting guidance, so the dumped observation and the chunk's noise seed
    // alone determine its candidates (below).
    let (code, stdout, stderr) = run(mowam_run()
        .args(["--intra-threads", "1", "eval", "--model"])
        .arg(mini())
        .args([
            "--task",
            TASK,
            "--episodes",
            "1",
            "--seed",
            "5",
            "--jobs",
            "1",
        ])
        .args(["--candidates", "1,2", "--select", "oracle"])
        .args(["--delay-steps", "0", "--transition", "switch", "--json"])
        .arg(&json)
        .arg("--dump-candidates")
        .arg(&dir));
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("dumped     "), "{stdout}");
    let idx = index(&dir);
    assert_eq!(idx["format"], 1);
    assert_eq!(idx["complete"], true);
    assert_eq!(idx["delay_steps"], 0);
    assert_eq!(idx["transition"], "switch");
    assert_eq!(idx["motion_views"], serde_json::json!(["agentview"]));
    // The K = 1 row has no candidates to score: one file, the K = 2 row's.
    let episodes = idx["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 1, "{idx}");
    let e = &episodes[0];
    assert_eq!(
        (
            e["task"].as_str(),
            e["candidates"].as_u64(),
            e["seed"].as_u64()
        ),
        (Some(TASK), Some(2), Some(5))
    );
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|f| f.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let file = e["file"].as_str().unwrap();
    assert_eq!(file, "reach-red-cube_id_k2_oracle_seed5.npz");
    assert_eq!(names.len(), 2, "no temporary files left: {names:?}");
    let d = read(&dir.join(file));

    // Shapes are the bundle's: V = 2 views of 64 x 64, state 8, H = 32, A = 7, Vm = 1.
    let n = d.chunk.len();
    assert_eq!(n as u64, e["chunks"].as_u64().unwrap());
    assert!(n >= 2, "the episode ran at least two chunks: {n}");
    assert_eq!(d.images.shape(), &[n, 2, 64, 64, 3]);
    assert_eq!(d.state.shape(), &[n, 8]);
    assert_eq!(d.motion.shape(), &[n, 2, 32, 1, 10]);
    assert_eq!(d.actions.shape(), &[n, 2, 32, 7]);
    for a in [d.scores.shape(), d.outcomes.shape(), d.success.shape()] {
        assert_eq!(a, &[n, 2]);
    }
    assert_eq!((d.episode_seed, d.instruction.as_str()), (5, TASK));
    assert_eq!(d.chunk.to_vec(), (0..n as i64).collect::<Vec<_>>());
    assert_eq!(d.tick[0], 0);
    assert!(
        d.tick.windows(2).into_iter().all(|w| w[0] < w[1]),
        "{:?}",
        d.tick
    );
    assert!(d
        .motion
        .iter()
        .chain(d.actions.iter())
        .all(|v| v.is_finite()));

    // Outcomes are the oracle's: under --select oracle the candidate that ran is the best
    // (the verifier's among equals), and the verifier's diagnostics in the eval JSON come
    // out of the dumped scores and outcomes exactly.
    let (mut pairs, mut right) = (0u64, 0.0f64);
    for i in 0..n {
        let o = d.outcomes.row(i);
        let best = o.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let v = d.verifier_choice[i] as usize;
        let want = if o[v] == best {
            v
        } else {
            o.iter().position(|&x| x == best).unwrap()
        };
        assert_eq!(d.chosen[i] as usize, want, "record {i}: {o:?}");
        let s = d.scores.row(i);
        let argmax = (0..2).fold(0, |b, j| if s[j] > s[b] { j } else { b });
        assert_eq!(
            v, argmax,
            "the verifier's choice is the first argmax of its scores"
        );
        for a in 0..2 {
            assert_eq!(d.success[[i, a]], o[a] > 500.0);
            for b in 0..2 {
                if o[a] > o[b] {
                    pairs += 1;
                    right += match s[a].total_cmp(&s[b]) {
                        std::cmp::Ordering::Greater => 1.0,
                        std::cmp::Ordering::Equal => 0.5,
                        std::cmp::Ordering::Less => 0.0,
                    };
                }
            }
        }
    }
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = &doc["rows"][1];
    assert_eq!(row["candidates"], 2, "{doc}");
    assert!(pairs > 0);
    let auc = row["verifier_pair_auc"].as_f64().unwrap();
    assert!(
        (auc - right / pairs as f64).abs() < 1e-12,
        "{auc} vs {right}/{pairs}"
    );
    // The last chunk's success is the episode's.
    assert_eq!(e["success"], d.success.row(n - 1).iter().any(|&s| s));

    // The dumped observation is the one the chunk was computed from: the same graphs on it,
    // with the chunk's noise, give the same candidates and scores. A frame of another moment
    // (the scene at reset, or after the chunk ran) would give other candidates.
    let frames_differ =
        d.images.index_axis(ndarray::Axis(0), 0) != d.images.index_axis(ndarray::Axis(0), n - 1);
    assert!(
        frames_differ,
        "the arm moved between the first and the last chunk"
    );
    for i in [1, n - 1] {
        let (actions, scores) = reinfer(&d, i, 2, tmp.path());
        let dumped = d.actions.index_axis(ndarray::Axis(0), i);
        let worst = actions
            .iter()
            .zip(dumped.iter())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst < 1e-5, "record {i}: candidates differ by {worst}");
        let worst = scores
            .iter()
            .zip(d.scores.row(i).iter())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst < 1e-4, "record {i}: scores differ by {worst}");
        // And the previous record's frame (one chunk earlier) does not reproduce them.
        let (other, _) = {
            let mut shifted = read(&dir.join(file));
            let prev = d.images.index_axis(ndarray::Axis(0), i - 1).to_owned();
            shifted
                .images
                .index_axis_mut(ndarray::Axis(0), i)
                .assign(&prev);
            reinfer(&shifted, i, 2, tmp.path())
        };
        let moved = other
            .iter()
            .zip(dumped.iter())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            moved > 1e-4,
            "record {i}: an earlier frame gives the same chunk"
        );
    }
}

#[test]
fn dump_is_the_same_for_any_number_of_jobs() {
    // Each episode its own file, the index in seed order: how episodes are spread over
    // workers changes nothing (inpainting, the default transition, included).
    let tmp = tempfile::tempdir().unwrap();
    let args = |jobs: &'static str| {
        [
            "--episodes",
            "2",
            "--seed",
            "40",
            "--candidates",
            "2",
            "--select",
            "verifier",
            "--delay-steps",
            "0",
            "--jobs",
            jobs,
        ]
    };
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    for (dir, jobs) in [(&one, "1"), (&two, "2")] {
        let (code, _, stderr) = eval(&args(jobs), dir);
        assert_eq!(code, 0, "{stderr}");
    }
    let (a, b) = (index(&one), index(&two));
    assert_eq!(a, b);
    let episodes = a["episodes"].as_array().unwrap();
    let seeds: Vec<u64> = episodes
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [40, 41]);
    for e in episodes {
        let file = e["file"].as_str().unwrap();
        let (x, y) = (read(&one.join(file)), read(&two.join(file)));
        assert_eq!(x.images, y.images, "{file}");
        assert_eq!(x.state, y.state, "{file}");
        assert_eq!(x.motion, y.motion, "{file}");
        assert_eq!(x.actions, y.actions, "{file}");
        assert_eq!(x.scores, y.scores, "{file}");
        assert_eq!(x.outcomes, y.outcomes, "{file}");
        assert_eq!(x.chosen, y.chosen, "{file}");
        assert_eq!(x.tick, y.tick, "{file}");
        // --select verifier: the verifier's choice runs.
        assert_eq!(x.chosen, x.verifier_choice, "{file}");
    }
}

#[test]
fn dump_refuses_a_used_directory_k1_only_and_a_delay() {
    let tmp = tempfile::tempdir().unwrap();
    let used = tmp.path().join("used");
    std::fs::create_dir(&used).unwrap();
    std::fs::write(used.join("keep.txt"), "mine").unwrap();
    let base = ["--episodes", "1", "--candidates", "2", "--select", "oracle"];
    let (code, _, stderr) = eval(&[&base[..], &["--delay-steps", "0"]].concat(), &used);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("not empty"), "{stderr}");
    assert_eq!(
        std::fs::read_to_string(used.join("keep.txt")).unwrap(),
        "mine"
    );
    assert_eq!(std::fs::read_dir(&used).unwrap().count(), 1);

    let fresh = tmp.path().join("fresh");
    let (code, _, stderr) = eval(
        &["--episodes", "1", "--candidates", "1", "--delay-steps", "0"],
        &fresh,
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("K > 1"), "{stderr}");
    // The default delay (2 steps) would score rows from a state they do not run from.
    let (code, _, stderr) = eval(&base, &fresh);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("--delay-steps 0"), "{stderr}");
    assert!(!fresh.exists(), "nothing is created for a refused request");
}
