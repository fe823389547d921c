//! `mowam-run collect` and `mowam-run eval` through the real binary, the simulator and ONNX
//! Runtime (small episode counts; behaviour, not timing).

mod common;

use common::{copy_tiny, edit_manifest, mowam_run, repo, run, tiny};
use ndarray::{Array2, Array3, Array5};
use ndarray_npy::NpzReader;

fn mini() -> std::path::PathBuf {
    repo().join("models/mowam-mini")
}

#[test]
fn collect_writes_the_documented_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demos");
    let (code, stdout, stderr) = run(mowam_run()
        .args([
            "collect",
            "--task",
            "reach-red-cube",
            "--task",
            "push the blue block to the left",
        ])
        .args(["--episodes", "2", "--seed", "7", "--out"])
        .arg(&out));
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("wrote 4 episodes"), "{stdout}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["format"], 1);
    assert_eq!(meta["views"], serde_json::json!(["agentview", "wrist"]));
    let episodes = meta["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 4);
    let seeds: Vec<u64> = episodes
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [7, 8, 9, 10], "tasks must not share scenes");
    for e in episodes {
        assert_eq!(e["success"], true, "{e}");
        let steps = e["steps"].as_u64().unwrap() as usize;
        let mut npz =
            NpzReader::new(std::fs::File::open(out.join(e["file"].as_str().unwrap())).unwrap())
                .unwrap();
        let images: Array5<u8> = npz.by_name("images").unwrap();
        let state: Array2<f32> = npz.by_name("state").unwrap();
        let action: Array2<f32> = npz.by_name("action").unwrap();
        let motion: Array3<f32> = npz.by_name("motion").unwrap();
        let objects: Array3<f32> = npz.by_name("objects").unwrap();
        assert_eq!(images.shape(), &[steps, 2, 64, 64, 3]);
        assert_eq!(state.shape(), &[steps, 8]);
        assert_eq!(action.shape(), &[steps, 7]);
        assert_eq!(motion.shape(), &[steps, 2, 10]);
        assert_eq!(objects.shape(), &[steps + 1, 3, 3]);
        let gripper = if e["task"] == "reach the red cube" {
            -1.0
        } else {
            1.0
        };
        assert!(action.column(6).iter().all(|&g| g == gripper));
    }
    // The same request again is refused: the directory is not empty.
    let (code, _, stderr) = run(mowam_run()
        .args(["collect", "--task", "all", "--episodes", "1", "--out"])
        .arg(&out));
    assert_eq!(code, 2);
    assert!(stderr.contains("not empty"), "{stderr}");
}

#[test]
fn collect_names_the_known_tasks() {
    let tmp = tempfile::tempdir().unwrap();
    let (code, _, stderr) = run(mowam_run()
        .args(["collect", "--task", "stack the cups", "--out"])
        .arg(tmp.path().join("x")));
    assert_eq!(code, 2);
    assert!(
        stderr.contains("stack the cups") && stderr.contains("reach the green ball"),
        "{stderr}"
    );
}

fn eval_json(args: &[&str], json: &std::path::Path) -> serde_json::Value {
    let (code, stdout, stderr) = run(mowam_run()
        .arg("--intra-threads")
        .arg("1")
        .arg("eval")
        .arg("--model")
        .arg(mini())
        .args(args)
        .arg("--json")
        .arg(json));
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("| task | scenes | K |"), "{stdout}");
    serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap()
}

#[test]
fn eval_reports_every_k_and_scene_set_and_is_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let args = [
        "--task",
        "reach-red-cube",
        "--episodes",
        "2",
        "--candidates",
        "1,2",
        "--ood",
        "--seed",
        "100",
    ];
    let a = eval_json(&args, &tmp.path().join("a.json"));
    let rows = a["rows"].as_array().unwrap();
    let keys: Vec<(String, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["set"].as_str().unwrap().to_string(),
                r["candidates"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        keys,
        [
            ("id".into(), 1),
            ("id".into(), 2),
            ("ood".into(), 1),
            ("ood".into(), 2)
        ]
    );
    for r in rows {
        let rate = r["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
        assert_eq!(r["episodes"], 2);
        assert_eq!(r["probes"], 4);
        let ade = r["motion_ade_px"].as_f64().unwrap();
        assert!(ade.is_finite() && ade >= 0.0, "{r}");
        assert!(r["action_proj_ade_px"].as_f64().unwrap().is_finite());
    }
    // Virtual time, a fixed delay and fixed seeds: the same numbers again.
    let b = eval_json(&args, &tmp.path().join("b.json"));
    assert_eq!(a["rows"], b["rows"]);
}

#[test]
fn eval_runs_the_papers_setting_with_intervals_and_paired_tests() {
    // The paper executes synchronously and switches chunks: --delay-steps 0 --transition switch.
    let tmp = tempfile::tempdir().unwrap();
    let doc = eval_json(
        &[
            "--task",
            "reach-red-cube",
            "--episodes",
            "3",
            "--candidates",
            "1,2",
            "--transition",
            "switch",
            "--delay-steps",
            "0",
        ],
        &tmp.path().join("paper.json"),
    );
    assert_eq!(doc["transition"], "switch");
    assert_eq!(doc["delay_steps"], 0);
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        let outcomes: Vec<bool> = r["outcomes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o.as_bool().unwrap())
            .collect();
        assert_eq!(outcomes.len(), 3);
        assert_eq!(
            outcomes.iter().filter(|&&o| o).count() as u64,
            r["successes"].as_u64().unwrap()
        );
        let (lo, hi) = (
            r["success_ci95"][0].as_f64().unwrap(),
            r["success_ci95"][1].as_f64().unwrap(),
        );
        let rate = r["success_rate"].as_f64().unwrap();
        assert!(lo <= rate && rate <= hi && hi - lo > 0.2, "{r}");
    }
    // K = 1 is the reference; K = 2 is tested against it on the same scenes.
    assert!(rows[0]["paired"].is_null());
    let p = &rows[1]["paired"];
    assert_eq!(p["against_candidates"], 1);
    let discordant = p["only_this"].as_u64().unwrap() + p["only_other"].as_u64().unwrap();
    assert!(discordant <= 3);
    let pv = p["p_value"].as_f64().unwrap();
    assert!(pv > 0.0 && pv <= 1.0, "{p}");
}

#[test]
fn eval_controls_run_beside_the_verifier_with_its_diagnostics() {
    let tmp = tempfile::tempdir().unwrap();
    let doc = eval_json(
        &[
            "--task",
            "reach-red-cube",
            "--episodes",
            "2",
            "--candidates",
            "1,2",
            "--select",
            "verifier,first,random,oracle",
        ],
        &tmp.path().join("controls.json"),
    );
    let rows = doc["rows"].as_array().unwrap();
    let keys: Vec<(u64, &str)> = rows
        .iter()
        .map(|r| {
            (
                r["candidates"].as_u64().unwrap(),
                r["select"].as_str().unwrap(),
            )
        })
        .collect();
    // K = 1 runs once: every rule picks the only candidate.
    assert_eq!(
        keys,
        [
            (1, "any"),
            (2, "verifier"),
            (2, "first"),
            (2, "random"),
            (2, "oracle")
        ]
    );
    for r in &rows[1..] {
        // Reach outcomes are distances, never all equal: every chunk is scored.
        assert!(r["scored_chunks"].as_u64().unwrap() > 0, "{r}");
        let rho = r["verifier_spearman"].as_f64().unwrap();
        let auc = r["verifier_pair_auc"].as_f64().unwrap();
        assert!(
            (-1.0..=1.0).contains(&rho) && (0.0..=1.0).contains(&auc),
            "{r}"
        );
        assert_eq!(r["paired"]["against_candidates"], 1, "{r}");
    }
    assert!(rows[0]["verifier_spearman"].is_null());
}

#[test]
fn mini_reaches_the_red_cube_in_most_episodes() {
    // The committed policy's skill through the runtime (encoder, sampler, executor, safety,
    // simulator): a regression here means preprocessing, sampling or execution no longer
    // matches what the model was trained on. The model card has 50 scenes at K = 1, 4 and 8;
    // this checks the first 10 at K = 1 with a margin, as CPU kernels may differ in the last
    // bits between machines and a closed loop can amplify that.
    let tmp = tempfile::tempdir().unwrap();
    let r = eval_json(
        &[
            "--task",
            "reach-red-cube",
            "--episodes",
            "10",
            "--candidates",
            "1",
            "--seed",
            "0",
        ],
        &tmp.path().join("skill.json"),
    );
    let row = &r["rows"][0];
    assert_eq!(row["set"], "id");
    assert!(row["successes"].as_u64().unwrap() >= 8, "{row}");
}

#[test]
fn eval_gives_the_same_rows_for_any_number_of_jobs() {
    // Each episode has its own policy, scene and noise, and rows are reduced in seed order:
    // how episodes are spread over workers must not change a number (ticks, best progress,
    // ADE sums, the verifier's ρ / AUC, paired tests). K = 2 has diagnostics to compare.
    let tmp = tempfile::tempdir().unwrap();
    let args = |jobs: &'static str| {
        [
            "--task",
            "reach-red-cube",
            "--episodes",
            "3",
            "--candidates",
            "1,2",
            "--seed",
            "40",
            "--jobs",
            jobs,
        ]
    };
    let one = eval_json(&args("1"), &tmp.path().join("one.json"));
    let two = eval_json(&args("2"), &tmp.path().join("two.json"));
    assert_eq!(
        (one["jobs"].as_u64(), two["jobs"].as_u64()),
        (Some(1), Some(2))
    );
    let rows = one["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!(rows.iter().all(|r| r["episodes"] == 3), "{rows:?}");
    assert!(
        rows[1]["scored_chunks"].as_u64().unwrap() > 0,
        "{}",
        rows[1]
    );
    // The rows hold no wall time: they compare whole.
    assert_eq!(one["rows"], two["rows"]);
}

#[test]
fn eval_task_all_runs_the_tasks_the_bundle_has_instructions_for() {
    // The simulator has more tasks than mowam-mini was trained on (it has no instruction for
    // picking up the cube): `all` means the bundle's.
    let tmp = tempfile::tempdir().unwrap();
    let doc = eval_json(
        &["--task", "all", "--episodes", "1", "--candidates", "1"],
        &tmp.path().join("all.json"),
    );
    let tasks: Vec<&str> = doc["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["task"].as_str().unwrap())
        .collect();
    assert_eq!(
        tasks,
        [
            "reach the red cube",
            "push the blue block to the left",
            "reach the green ball"
        ]
    );
}

#[test]
fn eval_refuses_a_task_the_bundle_was_not_trained_for() {
    let (code, _, stderr) = run(mowam_run()
        .args([
            "eval",
            "--task",
            "reach-red-cube",
            "--episodes",
            "1",
            "--model",
        ])
        .arg(tiny()));
    assert_eq!(code, 2);
    assert!(
        stderr.contains("reach the red cube") && stderr.contains("pick up the red cube"),
        "{stderr}"
    );
}

#[test]
fn run_on_a_sim_task_prints_its_success_test() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("robot.toml");
    // A fixed delay makes --fast independent of how loaded the machine is.
    std::fs::write(&cfg, "[pipeline]\nsimulated_delay_steps = 2\n").unwrap();
    let (code, out, err) = run(mowam_run().arg("--config").arg(&cfg).args([
        "run",
        "--fast",
        "--quiet",
        "--duration",
        "5",
        "--episodes",
        "2",
    ]));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("mowam-mini on the simulated arm"), "{out}");
    assert_eq!(
        out.matches("  task             reach the red cube: ")
            .count(),
        2,
        "{out}"
    );
    assert!(
        out.contains("/2 episodes of \"reach the red cube\""),
        "{out}"
    );
    // An instruction that is not a sim task runs without a success test.
    let (_t, other) = copy_tiny();
    edit_manifest(&other, |t| {
        t.replacen(
            "text = \"pick up the red cube\"",
            "text = \"wave hello\"",
            1,
        )
    });
    let (code, out, err) = run(mowam_run()
        .arg("--config")
        .arg(&cfg)
        .args(["run", "--fast", "--quiet", "--duration", "1", "--model"])
        .arg(&other));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"wave hello\""), "{out}");
    assert!(!out.contains("success    "), "{out}");
}

/// Paired candidates: each candidate has its own noise stream, so `first` at K = 4 runs the
/// K = 1 candidate, and its episodes are the K = 1 episodes.
#[test]
fn the_first_of_k_candidates_is_the_single_candidate() {
    let tmp = tempfile::tempdir().unwrap();
    let doc = eval_json(
        &[
            "--task",
            "push the blue block to the left",
            "--episodes",
            "3",
            "--candidates",
            "1,4",
            "--select",
            "first",
            "--jobs",
            "1",
            "--seed",
            "700000",
        ],
        &tmp.path().join("e.json"),
    );
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{doc}");
    let (one, first) = (&rows[0], &rows[1]);
    assert_eq!(
        (one["candidates"].as_u64(), first["candidates"].as_u64()),
        (Some(1), Some(4))
    );
    assert_eq!(one["outcomes"], first["outcomes"], "{doc}");
    let best = |r: &serde_json::Value| r["median_best_progress_m"].as_f64().unwrap();
    // Same noise and graphs; only the batch size differs, which may round differently.
    assert!((best(one) - best(first)).abs() < 1e-4, "{doc}");
}
