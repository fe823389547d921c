//! `mowam-run collect`: scripted-expert demonstrations on the simulated arm, one `.npz` per
//! episode plus `meta.json` (schema: docs/dataset.md), or with `--format lerobot` a LeRobot
//! v3.0 dataset (docs/lerobot.md).

use std::{fmt::Write, path::PathBuf};

use ndarray::{Array2, Array3, Array4, Array5};
use ndarray_npy::NpzWriter;

use crate::{
    output::{AtomicFile, Latched},
    sim::{motion, SimArm, SimConfig, ViewKeypoints},
    tasks::{Expert, Task, TaskError, TaskMonitor},
};

/// Format version of the dataset written here (meta.json `format`).
pub const DATASET_FORMAT: u32 = 1;

/// The layout `collect` writes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum CollectFormat {
    /// `meta.json` + one `.npz` per episode (docs/dataset.md); the trainer reads it.
    #[default]
    Npz,
    /// A LeRobot v3.0 dataset (docs/lerobot.md), written whole when collection ends.
    Lerobot,
}

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectRequest {
    /// Tasks; `episodes` of each.
    pub tasks: Vec<Task>,
    /// Episodes per task.
    pub episodes: u32,
    /// Seed of the first episode of the first task; episode i of task j uses
    /// `seed + j * episodes + i`, so tasks never share a scene.
    pub seed: u64,
    /// Output directory (created; must be empty or absent).
    pub out: PathBuf,
    /// Image side (pixels) of both views.
    pub size: usize,
    /// Fraction of episodes that start from a random TCP position instead of home.
    pub random_start: f64,
    /// The layout written.
    pub format: CollectFormat,
}

/// Box (base frame, m) that random start positions are drawn from: above the objects.
pub const START_MIN: [f64; 3] = [0.3, -0.22, 0.15];
/// Upper corner of the random start box.
pub const START_MAX: [f64; 3] = [0.62, 0.22, 0.45];

/// Moves the arm (by IK, unrecorded) to a random TCP position in the start box with the
/// home orientation, with probability `p` drawn from `seed`. Starting away from home keeps
/// the arm's position from giving away where the demonstration goes: a policy must look.
pub fn random_start(sim: &mut SimArm, seed: u64, p: f64) -> Result<bool, TaskError> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x57a2_7000);
    if rng.random::<f64>() >= p {
        return Ok(false);
    }
    let t: [f64; 3] = std::array::from_fn(|i| rng.random_range(START_MIN[i]..=START_MAX[i]));
    let target = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::from(nalgebra::Vector3::from(t)),
        sim.tcp_pose().rotation,
    );
    let ik = crate::robot_model::kinematics::solve_ik(
        &sim.joints(),
        &target,
        &crate::robot_model::kinematics::IkOptions::default(),
    );
    if !ik.converged {
        return Ok(false);
    }
    sim.set_joints(ik.q)?;
    Ok(true)
}

/// One recorded episode, in memory.
#[derive(Debug, Clone)]
pub struct Episode {
    /// uint8 `[T, V, h, w, 3]`, the observation before each action.
    pub images: Array5<u8>,
    /// `[T, 8]` raw state before each action.
    pub state: Array2<f32>,
    /// `[T, 7]` executed action.
    pub action: Array2<f32>,
    /// `[T + 1, V, 3, 2]` left fingertip, right fingertip, palm pixels; index t is before
    /// action t, index T after the last.
    pub keypoints: Array4<f32>,
    /// `[T, V, 10]`: motion of step t + 1 (keypoints t to t + 1), the spec's layout.
    pub motion: Array3<f32>,
    /// `[T + 1, N, 3]` object centres (m, base frame).
    pub objects: Array3<f32>,
    /// First tick at which the success test held.
    pub success_tick: Option<u64>,
}

/// The simulator settings demonstrations and evaluation use (the bundle's views).
pub fn sim_config(size: usize, seed: u64) -> SimConfig {
    SimConfig {
        views: vec!["agentview".into(), "wrist".into()],
        height: size,
        width: size,
        seed,
        ..SimConfig::default()
    }
}

fn keypoints_row(kp: &[ViewKeypoints]) -> Vec<f32> {
    kp.iter()
        .flat_map(|k| [k.left, k.right, k.palm])
        .flatten()
        .collect()
}

/// Runs the expert for one episode of `task` from the scene of `seed`.
pub fn record_episode(
    task: Task,
    config: &SimConfig,
    seed: u64,
    start_away: f64,
) -> Result<Episode, TaskError> {
    let mut sim = SimArm::new(config.clone())?;
    sim.reset(seed);
    random_start(&mut sim, seed, start_away)?;
    let mut expert = Expert::new(task, &sim, seed)?;
    let mut monitor = TaskMonitor::new(task, &sim)?;
    let steps = task.episode_steps() as usize;
    let views = config.views.len();
    let (h, w) = (config.height, config.width);
    let n_obj = sim.objects().len();
    let mut images = Array5::<u8>::zeros((steps, views, h, w, 3));
    let mut state = Array2::<f32>::zeros((steps, crate::sim::STATE_DIM));
    let mut action = Array2::<f32>::zeros((steps, crate::sim::ACTION_DIM));
    let mut keypoints = Vec::with_capacity((steps + 1) * views * 6);
    let mut objects = Vec::with_capacity((steps + 1) * n_obj * 3);
    let push_objects = |sim: &SimArm, out: &mut Vec<f32>| {
        for o in sim.objects() {
            let c = o.pose.translation.vector;
            out.extend([c.x as f32, c.y as f32, c.z as f32]);
        }
    };
    let mut kps: Vec<Vec<ViewKeypoints>> = Vec::with_capacity(steps + 1);
    for t in 0..steps {
        let frame = images
            .index_axis_mut(ndarray::Axis(0), t)
            .into_slice()
            .ok_or_else(|| TaskError::Request("image buffer not contiguous".into()))?;
        sim.render(frame)?;
        state.row_mut(t).assign(&ndarray::arr1(&sim.state()));
        let kp = sim.keypoints();
        if kp.iter().any(|k| !k.valid) {
            return Err(TaskError::Request(format!(
                "episode seed {seed}: a keypoint left a camera's view at tick {t}; the camera settings cannot be used for demonstrations"
            )));
        }
        keypoints.extend(keypoints_row(&kp));
        kps.push(kp);
        push_objects(&sim, &mut objects);
        let a = expert.act(&sim);
        action.row_mut(t).assign(&ndarray::arr1(&a));
        sim.apply_action(&a)?;
        monitor.update(&sim);
    }
    let kp = sim.keypoints();
    keypoints.extend(keypoints_row(&kp));
    kps.push(kp);
    push_objects(&sim, &mut objects);
    let mut motions = Array3::<f32>::zeros((steps, views, 10));
    for (t, pair) in kps.windows(2).enumerate() {
        for (v, (prev, next)) in pair[0].iter().zip(&pair[1]).enumerate() {
            motions
                .slice_mut(ndarray::s![t, v, ..])
                .assign(&ndarray::arr1(&motion(prev, next)));
        }
    }
    let shape_err = |e: ndarray::ShapeError| TaskError::Request(e.to_string());
    Ok(Episode {
        images,
        state,
        action,
        keypoints: Array4::from_shape_vec((steps + 1, views, 3, 2), keypoints)
            .map_err(shape_err)?,
        motion: motions,
        objects: Array3::from_shape_vec((steps + 1, n_obj, 3), objects).map_err(shape_err)?,
        success_tick: monitor.done_at(),
    })
}

/// Writes one episode whole or not at all (a temporary file renamed into place).
fn write_episode(path: &std::path::Path, e: &Episode) -> Result<(), TaskError> {
    let mut out = AtomicFile::create("--out", path)?;
    let written = (|| -> Result<(), String> {
        // Errors are kept by the latch and reported once: the zip writer never sees one, so
        // it has nothing to print when dropped.
        let file = Latched::new(std::io::BufWriter::new(out.file()));
        let mut npz = NpzWriter::new(file);
        let add = |e: ndarray_npy::WriteNpzError| e.to_string();
        npz.add_array("images", &e.images).map_err(add)?;
        npz.add_array("state", &e.state).map_err(add)?;
        npz.add_array("action", &e.action).map_err(add)?;
        npz.add_array("keypoints", &e.keypoints).map_err(add)?;
        npz.add_array("motion", &e.motion).map_err(add)?;
        npz.add_array("objects", &e.objects).map_err(add)?;
        let file = npz.finish().map_err(add)?;
        file.into_result().map(drop).map_err(|e| e.to_string())
    })();
    if let Err(e) = written {
        return Err(out.write_error(&e).into());
    }
    Ok(out.commit()?)
}

/// Writes `meta.json` (atomically) with the episodes so far; `complete` is false until the
/// last one is written, so a dataset cut short says so.
fn write_meta(
    req: &CollectRequest,
    config: &SimConfig,
    entries: &[serde_json::Value],
    complete: bool,
) -> Result<(), TaskError> {
    let meta = serde_json::json!({
        "format": DATASET_FORMAT,
        "writer": "mowam-run collect",
        "complete": complete,
        "episodes_requested": req.episodes as usize * req.tasks.len(),
        "views": config.views,
        "height": config.height,
        "width": config.width,
        "rate_hz": config.rate_hz,
        "random_start": req.random_start,
        "state": "tcp xyz (m, base frame), tcp axis-angle (rad), left finger +w/2, right finger -w/2 (m)",
        "action": "delta tcp xyz (m), delta axis-angle (rad, base frame), gripper (-1 open, 1 closed)",
        "motion": "per view, keypoints t -> t+1: [dc_x, dc_y, ds_x, ds_y, dr_x, dr_y, s_x, s_y, r_x, r_y] (pixels)",
        "objects": config.objects.iter().map(|o| o.name.clone()).collect::<Vec<_>>(),
        "episodes": entries,
    });
    let text = serde_json::to_string_pretty(&meta).unwrap_or_default();
    crate::output::write_atomic("--out", &req.out.join("meta.json"), text.as_bytes())?;
    Ok(())
}

/// Collects the demonstrations; returns a summary.
pub fn run(req: &CollectRequest) -> Result<String, TaskError> {
    if req.tasks.is_empty() || req.episodes == 0 {
        return Err(TaskError::Request(
            "collect needs at least one --task and --episodes of at least 1".into(),
        ));
    }
    if !(0.0..=1.0).contains(&req.random_start) {
        return Err(TaskError::Request(format!(
            "--random-start {} must be a fraction in 0..=1",
            req.random_start
        )));
    }
    if !(8..=crate::sim::MAX_IMAGE_SIDE).contains(&req.size) {
        return Err(TaskError::Request(format!(
            "--size {} is out of range; use 8..=4096 pixels (the bundles use 64)",
            req.size
        )));
    }
    crate::output::check_dir("--out", &req.out)?;
    if req.out.exists()
        && std::fs::read_dir(&req.out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        return Err(TaskError::Request(format!(
            "{} exists and is not empty; choose a new --out directory",
            req.out.display()
        )));
    }
    if req.format == CollectFormat::Lerobot {
        return run_lerobot(req);
    }
    std::fs::create_dir_all(&req.out).map_err(|e| TaskError::Io {
        path: req.out.clone(),
        message: format!("cannot create: {e}"),
    })?;
    let config = sim_config(req.size, req.seed);
    let mut entries = Vec::new();
    let mut out = String::new();
    let mut index = 0usize;
    // Ctrl-C stops after the episode in progress; meta.json then lists what was written.
    let _ = crate::record::interrupt_flag();
    write_meta(req, &config, &entries, false)?;
    each_episode(req, &config, &mut out, |task, seed, e| {
        let file = format!("episode_{index:05}.npz");
        write_episode(&req.out.join(&file), &e)?;
        entries.push(serde_json::json!({
            "file": file,
            "task": task.text(),
            "seed": seed,
            "steps": e.action.nrows(),
            "success": e.success_tick.is_some(),
            "success_tick": e.success_tick,
        }));
        index += 1;
        write_meta(req, &config, &entries, false)
    })?;
    let complete = index == req.episodes as usize * req.tasks.len();
    write_meta(req, &config, &entries, complete)?;
    let _ = writeln!(out, "wrote {index} episodes to {}", req.out.display());
    if !complete {
        let _ = writeln!(
            out,
            "stopped    by interrupt: meta.json lists the {index} episodes written and says \"complete\": false"
        );
    }
    Ok(out)
}

/// Records every requested episode in order (episode *i* of the *j*-th task on scene seed
/// `seed + j·episodes + i`), handing each to `keep`, and writes each task's line to `out`.
/// Ctrl-C stops after the episode in progress.
fn each_episode(
    req: &CollectRequest,
    config: &SimConfig,
    out: &mut String,
    mut keep: impl FnMut(Task, u64, Episode) -> Result<(), TaskError>,
) -> Result<(), TaskError> {
    for (j, &task) in req.tasks.iter().enumerate() {
        let mut successes = 0;
        for i in 0..req.episodes {
            if crate::record::interrupted() {
                return Ok(());
            }
            let seed = req.seed + (j as u64) * u64::from(req.episodes) + u64::from(i);
            let e = record_episode(task, config, seed, req.random_start)?;
            successes += u32::from(e.success_tick.is_some());
            keep(task, seed, e)?;
        }
        let _ = writeln!(
            out,
            "{:<34} {} episodes, expert succeeded in {successes} ({:.0} %)",
            task.text(),
            req.episodes,
            100.0 * f64::from(successes) / f64::from(req.episodes)
        );
    }
    Ok(())
}

/// `--format lerobot`: every episode goes straight into a LeRobot v3.0 dataset, built in a
/// temporary directory beside `--out` and renamed into place when collection ends (after
/// Ctrl-C, with the episodes finished so far).
fn run_lerobot(req: &CollectRequest) -> Result<String, TaskError> {
    use crate::dataset::{DatasetSpec, EpisodeFrames, LeRobotWriter, ACTION_NAMES, STATE_NAMES};
    let config = sim_config(req.size, req.seed);
    let fps = config.rate_hz.round();
    if (config.rate_hz - fps).abs() > 1e-9 || fps < 1.0 {
        return Err(TaskError::Request(format!(
            "the simulator's rate {} Hz is not a whole number of frames per second",
            config.rate_hz
        )));
    }
    let spec = DatasetSpec {
        fps: fps as u32,
        views: config.views.clone(),
        height: config.height,
        width: config.width,
        state_names: DatasetSpec::names(&STATE_NAMES, crate::sim::STATE_DIM, "state"),
        action_names: DatasetSpec::names(&ACTION_NAMES, crate::sim::ACTION_DIM, "action"),
        robot_type: Some(crate::dataset::COLLECT_ROBOT.into()),
    };
    // `--out` is absent or an empty directory (checked by the caller): replacing it is safe.
    let mut writer = LeRobotWriter::create(&req.out, spec, req.out.exists())?;
    let _ = crate::record::interrupt_flag();
    let mut out = String::new();
    each_episode(req, &config, &mut out, |task, _, e| {
        Ok(writer.add_episode(&EpisodeFrames {
            task: task.text().to_string(),
            state: e.state,
            action: e.action,
            images: e.images,
        })?)
    })?;
    let written = writer.episodes();
    if written == 0 {
        let _ = writeln!(
            out,
            "stopped    by interrupt before the first episode; nothing written"
        );
        return Ok(out);
    }
    let summary = writer.finish()?;
    let _ = writeln!(
        out,
        "wrote {} episodes ({} frames) as a LeRobot {} dataset to {}",
        summary.episodes,
        summary.frames,
        crate::dataset::CODEBASE_VERSION,
        req.out.display()
    );
    if written < req.episodes as usize * req.tasks.len() {
        let _ = writeln!(
            out,
            "stopped    by interrupt: the dataset holds the {written} episodes finished"
        );
    }
    Ok(out)
}
