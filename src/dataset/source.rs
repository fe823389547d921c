//! What an export reads: a `mowam-run collect` directory (docs/dataset.md) or a
//! `run --record` MCAP recording (read through [`crate::record::read_recording`]).

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use base64::Engine as _;
use ndarray::{Array2, Array5, ArrayD, Ix2, Ix5};
use serde_json::Value;

use super::{
    lerobot::{check_out, DatasetSpec, EpisodeFrames, ExportSummary, LeRobotWriter},
    DatasetError, ACTION_NAMES, STATE_NAMES,
};
use crate::record::{read_recording, topics, RecordedMessage};

/// An export: `mowam-run export-lerobot INPUT OUT`.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportRequest {
    /// A collect directory or an `.mcap` recording.
    pub input: PathBuf,
    /// The dataset directory to write (new unless `force`).
    pub out: PathBuf,
    /// Replace an existing `out` (only once the new dataset is complete).
    pub force: bool,
    /// Frames per second, overriding what the input says (collect: `rate_hz`; a recording:
    /// its control rate over the steps between observations with images).
    pub fps: Option<u32>,
    /// The instruction, for a recording that does not hold it.
    pub task: Option<String>,
}

/// Which kind of input an export read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// A `mowam-run collect` directory.
    Collect,
    /// A `--record` MCAP file.
    Recording,
}

/// What [`export`] reports besides the summary.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    /// The dataset written.
    pub summary: ExportSummary,
    /// The input's kind.
    pub kind: InputKind,
    /// Notes for the user (an incomplete input, observations skipped, ...).
    pub notes: Vec<String>,
}

/// Exports `req.input` to a LeRobot v3.0 dataset at `req.out`.
pub fn export(req: &ExportRequest) -> Result<ExportReport, DatasetError> {
    if req.fps == Some(0) {
        return Err(DatasetError::Request(
            "--fps 0: the frame rate must be at least 1".into(),
        ));
    }
    check_out(&req.out, req.force)?;
    let input = &req.input;
    let meta = std::fs::metadata(input)
        .map_err(|e| DatasetError::input(input, format!("cannot be read: {e}")))?;
    // Writing the dataset over its own input (or a folder holding it) would destroy it.
    if let (Ok(i), Ok(o)) = (input.canonicalize(), req.out.canonicalize()) {
        if i.starts_with(&o) {
            return Err(DatasetError::Request(format!(
                "{} is (or holds) the input {}; replacing it would destroy the input; choose another output directory",
                req.out.display(),
                input.display()
            )));
        }
    }
    if meta.is_dir() {
        if req.task.is_some() {
            return Err(DatasetError::Request(
                "--task is for a recording; a collect directory names each episode's task in meta.json".into(),
            ));
        }
        export_collect(req)
    } else {
        export_recording(req)
    }
}

// ---------------------------------------------------------------------------------------
// collect directories

fn export_collect(req: &ExportRequest) -> Result<ExportReport, DatasetError> {
    let dir = &req.input;
    let meta_path = dir.join("meta.json");
    if !meta_path.is_file() {
        return Err(DatasetError::input(
            dir,
            "is neither a `mowam-run collect` directory (it has no meta.json) nor an MCAP recording; give a collect --out directory or a run --record file",
        ));
    }
    let bad = |what: String| DatasetError::input(&meta_path, what);
    let text =
        std::fs::read_to_string(&meta_path).map_err(|e| bad(format!("cannot be read: {e}")))?;
    let meta: Value = serde_json::from_str(&text)
        .map_err(|e| bad(format!("is not JSON ({e}); is this a collect directory?")))?;
    let format = meta.get("format").and_then(Value::as_u64);
    if format != Some(u64::from(crate::commands::collect::DATASET_FORMAT)) {
        return Err(bad(format!(
            "has format {}, this export reads format {} (docs/dataset.md)",
            meta.get("format")
                .map_or("none".to_string(), |f| f.to_string()),
            crate::commands::collect::DATASET_FORMAT
        )));
    }
    let views: Vec<String> = meta
        .get("views")
        .and_then(Value::as_array)
        .map(|v| {
            v.iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect()
        })
        .filter(|v: &Vec<String>| !v.is_empty())
        .ok_or_else(|| bad("has no `views` list".into()))?;
    let dim = |k: &str| {
        meta.get(k)
            .and_then(Value::as_u64)
            .and_then(|v| usize::try_from(v).ok())
            .filter(|&v| v > 0)
            .ok_or_else(|| bad(format!("has no positive `{k}`")))
    };
    let (height, width) = (dim("height")?, dim("width")?);
    let fps = match req.fps {
        Some(f) => f,
        None => {
            let rate = meta.get("rate_hz").and_then(Value::as_f64).unwrap_or(0.0);
            integral_fps(rate).ok_or_else(|| {
                bad(format!(
                    "`rate_hz` is {rate}, not a whole number of frames per second; pass --fps"
                ))
            })?
        }
    };
    let episodes = meta
        .get("episodes")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("has no `episodes` list".into()))?;
    if episodes.is_empty() {
        return Err(bad("lists no episodes; nothing to export".into()));
    }
    let mut notes = Vec::new();
    if meta.get("complete").and_then(Value::as_bool) != Some(true) {
        notes.push(format!(
            "{} says \"complete\": false (collection was cut short); exported the {} episodes it lists",
            meta_path.display(),
            episodes.len()
        ));
    }
    let mut writer: Option<LeRobotWriter> = None;
    for (i, e) in episodes.iter().enumerate() {
        let file = e
            .get("file")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(format!("episode {i} has no `file`")))?;
        // A listed file is a plain name inside the directory, never a path out of it.
        if file.contains('/') || file.contains('\\') || file.starts_with('.') {
            return Err(bad(format!(
                "episode {i} names file {file:?}, not a file in the directory"
            )));
        }
        let task = e
            .get("task")
            .and_then(Value::as_str)
            .filter(|t| !t.is_empty())
            .ok_or_else(|| bad(format!("episode {i} has no `task`")))?;
        let frames = read_collect_episode(&dir.join(file), task, views.len(), height, width)?;
        let w = match writer.as_mut() {
            Some(w) => w,
            None => {
                let spec = DatasetSpec {
                    fps,
                    views: views.clone(),
                    height,
                    width,
                    state_names: DatasetSpec::names(&STATE_NAMES, frames.state.ncols(), "state"),
                    action_names: DatasetSpec::names(
                        &ACTION_NAMES,
                        frames.action.ncols(),
                        "action",
                    ),
                    robot_type: Some(COLLECT_ROBOT.into()),
                };
                writer.insert(LeRobotWriter::create(&req.out, spec, req.force)?)
            }
        };
        w.add_episode(&frames).map_err(|e| match e {
            // A shape that does not fit is the file's fault; ffmpeg or disk trouble is not.
            DatasetError::Request(m) => DatasetError::input(dir.join(file), m),
            other => other,
        })?;
    }
    let Some(writer) = writer else {
        return Err(bad("lists no episodes; nothing to export".into()));
    };
    Ok(ExportReport {
        summary: writer.finish()?,
        kind: InputKind::Collect,
        notes,
    })
}

/// `robot_type` of datasets from the simulator.
pub const COLLECT_ROBOT: &str = "mowam_sim_panda";

fn integral_fps(rate: f64) -> Option<u32> {
    let r = rate.round();
    ((rate - r).abs() < 1e-6 && (1.0..=1000.0).contains(&r)).then_some(r as u32)
}

fn read_collect_episode(
    path: &Path,
    task: &str,
    views: usize,
    height: usize,
    width: usize,
) -> Result<EpisodeFrames, DatasetError> {
    let mut npz = crate::npz::Npz::open(path).map_err(|e| DatasetError::input(path, e.problem))?;
    let images_check = move |shape: &[usize]| {
        if shape.len() == 5 && shape[1..] == [views, height, width, 3] {
            Ok(())
        } else {
            Err(format!(
                "has shape {shape:?}, [T, {views}, {height}, {width}, 3] expected (meta.json's views, height, width)"
            ))
        }
    };
    let images: ArrayD<u8> = npz
        .array("images", "uint8 [T, V, h, w, 3]", Some(&images_check))
        .map_err(|e| DatasetError::input(path, e.problem))?;
    let t = images.shape()[0];
    let rows = move |shape: &[usize]| {
        if shape.len() == 2 && shape[0] == t && shape[1] > 0 {
            Ok(())
        } else {
            Err(format!(
                "has shape {shape:?}, [{t}, n] expected (T from `images`)"
            ))
        }
    };
    let state: ArrayD<f32> = npz
        .array("state", "float32 [T, 8]", Some(&rows))
        .map_err(|e| DatasetError::input(path, e.problem))?;
    let action: ArrayD<f32> = npz
        .array("action", "float32 [T, 7]", Some(&rows))
        .map_err(|e| DatasetError::input(path, e.problem))?;
    let shape = |e: ndarray::ShapeError| DatasetError::input(path, e.to_string());
    Ok(EpisodeFrames {
        task: task.to_string(),
        state: state.into_dimensionality::<Ix2>().map_err(shape)?,
        action: action.into_dimensionality::<Ix2>().map_err(shape)?,
        images: images.into_dimensionality::<Ix5>().map_err(shape)?,
    })
}

// ---------------------------------------------------------------------------------------
// recordings

/// One observation of a recording, with its images when it has them.
struct Obs {
    step: u64,
    log_time: u64,
    state: Vec<f32>,
    exposures: Vec<u64>,
    /// (view, width, height, rgb pixels)
    images: Vec<(String, usize, usize, Vec<u8>)>,
}

/// A recording's observations and actions, split into episodes.
#[derive(Default)]
struct RecEpisode {
    obs: Vec<Obs>,
    /// Per step, the action sent to the arm; `None` where the arm held.
    actions: BTreeMap<u64, Option<Vec<f32>>>,
}

fn export_recording(req: &ExportRequest) -> Result<ExportReport, DatasetError> {
    let path = &req.input;
    let rec = read_recording(path).map_err(|e| DatasetError::input(path, e.to_string()))?;
    let mut notes = Vec::new();
    if !rec.complete {
        notes.push(format!(
            "{} is not a finished recording ({}); exported what it holds",
            path.display(),
            rec.stopped_early
                .as_deref()
                .unwrap_or("no summary or end magic")
        ));
    }
    if !rec.channels.contains_key(topics::OBSERVATION_STATE)
        && !rec
            .messages
            .iter()
            .any(|m| m.topic == topics::OBSERVATION_STATE)
    {
        return Err(DatasetError::input(
            path,
            if rec.messages.is_empty() {
                "holds no messages (a recording cut short before its first flush?); nothing to export".to_string()
            } else {
                format!(
                    "has no {} topic: it is not a mowam-run recording",
                    topics::OBSERVATION_STATE
                )
            },
        ));
    }
    let episodes = split_episodes(path, &rec.messages)?;
    let recorded_task = rec
        .metadata
        .get("mowam.policy")
        .and_then(|m| m.get("instruction"))
        .filter(|s| !s.is_empty())
        .cloned()
        .or_else(|| recorded_task(&rec.messages));
    let task = match (&req.task, &recorded_task) {
        (Some(t), _) if t.trim().is_empty() => {
            return Err(DatasetError::Request("--task is empty; give the instruction text".into()))
        }
        (Some(t), Some(r)) if t != r => {
            notes.push(format!(
                "--task {t:?} used; the recording says the run's instruction was {r:?}"
            ));
            t.clone()
        }
        (Some(t), _) => t.clone(),
        (None, Some(r)) => r.clone(),
        (None, None) => {
            return Err(DatasetError::Request(format!(
                "{} does not hold the run's instruction; pass it with --task TEXT (the instruction the run was given, e.g. --task \"reach the red cube\")",
                path.display()
            )))
        }
    };

    // The views: those of the first observation that has images, in its order.
    let Some(first) = episodes
        .iter()
        .flat_map(|e| &e.obs)
        .find(|o| !o.images.is_empty())
    else {
        return Err(DatasetError::input(
            path,
            "has no camera images (record with `[record] image_every = 1`, or any value > 0, to export a run)",
        ));
    };
    let views: Vec<String> = first.images.iter().map(|i| i.0.clone()).collect();
    let (width, height) = (first.images[0].1, first.images[0].2);
    let state_dim = first.state.len();

    // Rows: observations with an image of every view (at the first one's size) and a
    // recorded action at their step.
    let mut rows_per_episode = Vec::new();
    let mut image_steps = Vec::new();
    let (mut no_image, mut no_action, mut held) = (0usize, 0usize, 0usize);
    for e in &episodes {
        let mut rows = Vec::new();
        let mut steps = Vec::new();
        for o in &e.obs {
            let complete = views.iter().all(|v| {
                o.images
                    .iter()
                    .any(|i| &i.0 == v && i.1 == width && i.2 == height)
            });
            if !complete {
                no_image += 1;
                continue;
            }
            steps.push(o.step);
            if o.state.len() != state_dim {
                return Err(DatasetError::input(
                    path,
                    format!(
                        "the observation at step {} has {} state values, the first one {state_dim}: a recording of another bundle's dims in the same file?",
                        o.step,
                        o.state.len()
                    ),
                ));
            }
            match e.actions.get(&o.step) {
                Some(Some(a)) => rows.push((o, a)),
                Some(None) => held += 1,
                None => no_action += 1,
            }
        }
        rows_per_episode.push(rows);
        image_steps.push(steps);
    }
    let Some(action_dim) = rows_per_episode.iter().flatten().map(|r| r.1.len()).next() else {
        return Err(DatasetError::input(
            path,
            "has no observation with images of every view and an action at its step; nothing to export",
        ));
    };
    if action_dim == 0 {
        return Err(DatasetError::input(path, "its actions are empty"));
    }
    if no_image > 0 {
        notes.push(format!(
            "{no_image} observations without images of every view are not rows (the recording keeps images every `[record] image_every` observations)"
        ));
    }
    if held > 0 {
        notes.push(format!(
            "{held} observations with images at steps where the arm held (no action executed) were left out"
        ));
    }
    if no_action > 0 {
        notes.push(format!(
            "{no_action} observations with images but no recorded action at their step were left out"
        ));
    }
    let fps = match req.fps {
        Some(f) => f,
        None => recording_fps(path, &episodes, &image_steps)?,
    };
    let spec = DatasetSpec {
        fps,
        views: views.clone(),
        height,
        width,
        state_names: DatasetSpec::names(&STATE_NAMES, state_dim, "state"),
        action_names: DatasetSpec::names(&ACTION_NAMES, action_dim, "action"),
        robot_type: Some(RECORDING_ROBOT.into()),
    };
    let mut writer = LeRobotWriter::create(&req.out, spec, req.force)?;
    let frame = height * width * 3;
    for rows in rows_per_episode.iter().filter(|r| !r.is_empty()) {
        let t = rows.len();
        let mut state = Array2::<f32>::zeros((t, state_dim));
        let mut action = Array2::<f32>::zeros((t, action_dim));
        let mut images = Array5::<u8>::zeros((t, views.len(), height, width, 3));
        for (i, (o, a)) in rows.iter().enumerate() {
            if a.len() != action_dim {
                return Err(DatasetError::input(
                    path,
                    format!(
                        "the action at step {} has {} values, the first one {action_dim}",
                        o.step,
                        a.len()
                    ),
                ));
            }
            state
                .row_mut(i)
                .assign(&ndarray::ArrayView1::from(&o.state[..]));
            action.row_mut(i).assign(&ndarray::ArrayView1::from(&a[..]));
            for (v, view) in views.iter().enumerate() {
                let Some(img) = o.images.iter().find(|x| &x.0 == view) else {
                    continue;
                };
                let mut dst = images.slice_mut(ndarray::s![i, v, .., .., ..]);
                if let Some(d) = dst.as_slice_mut() {
                    d.copy_from_slice(&img.3[..frame]);
                }
            }
        }
        writer.add_episode(&EpisodeFrames {
            task: task.clone(),
            state,
            action,
            images,
        })?;
    }
    Ok(ExportReport {
        summary: writer.finish()?,
        kind: InputKind::Recording,
        notes,
    })
}

/// `robot_type` of datasets from recordings (the simulated or a serial arm; the recording
/// does not say which).
pub const RECORDING_ROBOT: &str = "mowam_panda";

/// The instruction, if the recording's summary holds one (`instruction` or `task`); recordings
/// since format 2 name it in their `mowam.policy` metadata instead.
fn recorded_task(messages: &[RecordedMessage]) -> Option<String> {
    messages
        .iter()
        .filter(|m| m.topic == topics::SUMMARY)
        .find_map(|m| {
            ["instruction", "task"].iter().find_map(|k| {
                m.data
                    .get(*k)
                    .and_then(Value::as_str)
                    .filter(|s| !s.is_empty())
                    .map(String::from)
            })
        })
}

/// Splits the observations and actions into episodes: each episode's steps start again
/// from 0, so a step that does not increase starts the next one (per topic; episodes run
/// one after another, so their records never interleave in the file).
fn split_episodes(
    path: &Path,
    messages: &[RecordedMessage],
) -> Result<Vec<RecEpisode>, DatasetError> {
    let bad = |what: String| DatasetError::input(path, what);
    let mut episodes: Vec<RecEpisode> = Vec::new();
    let mut obs_episode = 0usize;
    let mut last_obs: Option<u64> = None;
    let mut act_episode = 0usize;
    let mut last_act: Option<u64> = None;
    let ensure = |episodes: &mut Vec<RecEpisode>, i: usize| {
        while episodes.len() <= i {
            episodes.push(RecEpisode::default());
        }
    };
    for (n, m) in messages.iter().enumerate() {
        let at = |what: &str| bad(format!("message {n} on {}: {what}", m.topic));
        if m.topic == topics::OBSERVATION_STATE {
            let step = m
                .data
                .get("step")
                .and_then(Value::as_u64)
                .ok_or_else(|| at("no step"))?;
            if last_obs.is_some_and(|l| step <= l) {
                obs_episode += 1;
            }
            last_obs = Some(step);
            let state = floats(m.data.get("state")).ok_or_else(|| at("no state (numbers)"))?;
            let exposures = m
                .data
                .get("frames")
                .and_then(Value::as_array)
                .map(|f| {
                    f.iter()
                        .filter_map(|x| x.get("exposure_ns").and_then(Value::as_u64))
                        .collect()
                })
                .unwrap_or_default();
            ensure(&mut episodes, obs_episode);
            episodes[obs_episode].obs.push(Obs {
                step,
                log_time: m.log_time,
                state,
                exposures,
                images: Vec::new(),
            });
        } else if let Some(view) = m
            .topic
            .strip_prefix(topics::CAMERA_PREFIX)
            .filter(|v| !v.is_empty() && !v.contains('/'))
        {
            // `/mowam/camera/<view>` only: deeper topics (annotations) are not images.
            // An image belongs to the observation just before it with its log time, or whose
            // frame of some view has its exposure as timestamp.
            let stamp = stamp_ns(&m.data);
            let Some(o) = episodes.get_mut(obs_episode).and_then(|e| e.obs.last_mut()) else {
                continue;
            };
            if o.log_time != m.log_time && !stamp.is_some_and(|s| o.exposures.contains(&s)) {
                continue;
            }
            if o.images.iter().any(|i| i.0 == view) {
                continue;
            }
            let image = decode_image(&m.data).map_err(|w| at(&w))?;
            o.images.push((view.to_string(), image.0, image.1, image.2));
        } else if m.topic == topics::ACTION {
            let step = m
                .data
                .get("step")
                .and_then(Value::as_u64)
                .ok_or_else(|| at("no step"))?;
            if last_act.is_some_and(|l| step <= l) {
                act_episode += 1;
            }
            last_act = Some(step);
            let action = floats(m.data.get("action")).ok_or_else(|| at("no action (numbers)"))?;
            // A hold (`source: hold`, no values) sends the arm no action.
            let held =
                action.is_empty() || m.data.get("source").and_then(Value::as_str) == Some("hold");
            ensure(&mut episodes, act_episode);
            episodes[act_episode]
                .actions
                .insert(step, (!held).then_some(action));
        }
    }
    if obs_episode != act_episode && last_act.is_some() {
        return Err(bad(format!(
            "its observations fall into {} episodes but its actions into {}; the file is not one whole run",
            obs_episode + 1,
            act_episode + 1
        )));
    }
    Ok(episodes)
}

/// The dataset's rate: the control rate (steps per second of log time) over the usual step
/// gap between observations with images (`[record] image_every` observations apart).
fn recording_fps(
    path: &Path,
    episodes: &[RecEpisode],
    image_steps: &[Vec<u64>],
) -> Result<u32, DatasetError> {
    let mut ns_per_step = Vec::new();
    for e in episodes {
        for w in e.obs.windows(2) {
            let (ds, dt) = (
                w[1].step.saturating_sub(w[0].step),
                w[1].log_time.saturating_sub(w[0].log_time),
            );
            if ds > 0 && dt > 0 {
                ns_per_step.push(dt as f64 / ds as f64);
            }
        }
    }
    let mut gaps: BTreeMap<u64, usize> = BTreeMap::new();
    for steps in image_steps {
        for w in steps.windows(2) {
            *gaps.entry(w[1].saturating_sub(w[0])).or_default() += 1;
        }
    }
    let every = gaps
        .iter()
        .max_by_key(|(gap, n)| (**n, std::cmp::Reverse(**gap)))
        .map_or(1, |(gap, _)| (*gap).max(1));
    ns_per_step.sort_by(f64::total_cmp);
    let Some(&median) = ns_per_step.get(ns_per_step.len() / 2) else {
        return Err(DatasetError::input(
            path,
            "has too few observations to tell its rate; pass --fps",
        ));
    };
    let fps = 1e9 / median / every as f64;
    integral_fps((fps * 1000.0).round() / 1000.0)
        .or_else(|| (fps.round() >= 1.0 && (fps - fps.round()).abs() < 0.05).then_some(fps.round() as u32))
        .ok_or_else(|| {
            DatasetError::input(
                path,
                format!(
                    "its rows are {fps:.3} per second (control rate {:.3} Hz, images every {every} steps), not a whole number; pass --fps",
                    1e9 / median
                ),
            )
        })
}

fn floats(v: Option<&Value>) -> Option<Vec<f32>> {
    v?.as_array()?
        .iter()
        .map(|x| {
            x.as_f64()
                .map(|f| f as f32)
                .or(x.is_null().then_some(f32::NAN))
        })
        .collect()
}

fn stamp_ns(d: &Value) -> Option<u64> {
    let t = d.get("timestamp")?;
    let sec = t.get("sec")?.as_u64()?;
    let nsec = t.get("nsec")?.as_u64()?;
    sec.checked_mul(1_000_000_000)?.checked_add(nsec)
}

/// A `foxglove.RawImage` body as (width, height, RGB pixels).
fn decode_image(d: &Value) -> Result<(usize, usize, Vec<u8>), String> {
    let encoding = d.get("encoding").and_then(Value::as_str).unwrap_or("");
    if encoding != "rgb8" {
        return Err(format!("image encoding {encoding:?}, only rgb8 is read"));
    }
    let dim = |k: &str| {
        d.get(k)
            .and_then(Value::as_u64)
            .and_then(|v| usize::try_from(v).ok())
            .filter(|&v| (1..=8192).contains(&v))
            .ok_or_else(|| format!("no usable {k}"))
    };
    let (w, h) = (dim("width")?, dim("height")?);
    let step = d
        .get("step")
        .and_then(Value::as_u64)
        .and_then(|v| usize::try_from(v).ok())
        .unwrap_or(w * 3);
    if step < w * 3 {
        return Err(format!("row step {step} is shorter than {w} RGB pixels"));
    }
    let data = d
        .get("data")
        .and_then(Value::as_str)
        .and_then(|s| base64::engine::general_purpose::STANDARD.decode(s).ok())
        .ok_or("data is not base64")?;
    let needed = step
        .checked_mul(h - 1)
        .and_then(|n| n.checked_add(w * 3))
        .ok_or_else(|| format!("row step {step} is not a usable size"))?;
    if data.len() < needed {
        return Err(format!(
            "data holds {} bytes, {h} rows of {step} expected",
            data.len()
        ));
    }
    let mut pixels = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        pixels.extend_from_slice(&data[row * step..row * step + w * 3]);
    }
    Ok((w, h, pixels))
}
