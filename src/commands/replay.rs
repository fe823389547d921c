//! `mowam-run replay RUN.mcap [--model DIR]`: feeds a recording's observations back through
//! the producer and compares the chunks with the recorded ones.
//!
//! Every chunk of a run (recording format 2) carries what the policy saw: its input state
//! (`mowam.Chunk.input_state`) and images (`/mowam/chunk/input/<view>`, at the chunk's log
//! time), its noise seed and the delay it was computed for; the `mowam.policy` metadata names
//! the bundle, instruction, K, seed, hand-over and encoder reuse. Replay rebuilds one producer
//! per episode (chunk ids restart at 1), asks it for each recorded chunk in order (so
//! inpainting sees the same previous chunk), and compares:
//!
//! - with the recorded bundle (same manifest digest): every chunk must be bit-identical on the
//!   same machine and provider; the report says which differ and by how much;
//! - with another bundle (`--model`): how the chunks differ — action ADE (mean L2 over the
//!   chunk's rows, raw units), motion ADE (mean pixel distance of the fingertips and palm
//!   rebuilt from the motion, from a common start), and how often the same candidate index
//!   was chosen — a regression test of a new model on recorded robot data.

use std::{collections::BTreeMap, fmt::Write, path::PathBuf};

use base64::Engine as _;
use ndarray::{Array1, Array4};
use serde_json::Value;

use crate::{
    bundle::Bundle,
    engine::{Engine, EngineConfig},
    pipeline::{Producer, Transition},
    policy::{EncoderReuse, Observation, Policy},
    record::{read_recording, topics, RecordedMessage},
    sim::ViewKeypoints,
    tasks::accuracy,
};

/// What `replay` is asked.
#[derive(Debug, Clone)]
pub struct ReplayRequest {
    /// The recording (`run --record`).
    pub recording: PathBuf,
    /// Bundle to replay with; default: the one the run used (`mowam.policy` metadata).
    pub model: Option<PathBuf>,
    /// Write the report as JSON here too.
    pub json: Option<PathBuf>,
}

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// The recording cannot be read.
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    /// The recording lacks what replay needs.
    #[error("{path}: {problem}")]
    Recording {
        /// The recording.
        path: PathBuf,
        /// What is missing or wrong, and what to do.
        problem: String,
    },
    /// The bundle does not take the recorded observations or gives other chunk sizes.
    #[error("{model} cannot replay {path}: {problem}")]
    Mismatch {
        /// The recording.
        path: PathBuf,
        /// The bundle.
        model: PathBuf,
        /// Which dims differ.
        problem: String,
    },
    /// The report file cannot be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
}

/// One recorded chunk with its input.
struct RecordedChunk {
    /// Episode markers seen before it (`/mowam/episode`).
    episode: u32,
    chunk_id: u64,
    noise_seed: u64,
    obs_step: u64,
    delay: u32,
    chosen: usize,
    scores: Vec<f32>,
    action: Vec<f32>,
    candidates_action: Vec<f32>,
    candidates_motion: Vec<f32>,
    motion: Vec<f32>,
    motion_views: usize,
    obs: Observation,
}

/// The outcome, chunk by chunk and overall.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayReport {
    /// Chunks in the recording.
    pub chunks: usize,
    /// Chunks computed again and compared.
    pub compared: usize,
    /// Chunks whose every candidate's actions, motion and scores match bit for bit.
    pub identical: usize,
    /// Chunks where the same candidate index was chosen.
    pub same_choice: usize,
    /// Mean action ADE of the executed candidate (raw units).
    pub action_ade: f64,
    /// Largest absolute action difference anywhere.
    pub max_action_diff: f64,
    /// Mean motion ADE of the executed candidate (pixels); NaN without motion.
    pub motion_ade: f64,
    /// Whether the bundle is the one the run used (same manifest digest).
    pub same_bundle: bool,
    /// Chunk ids that differ (the first 20).
    pub differing: Vec<u64>,
    /// Why the recording ends early (a run killed mid-write); `None` when it is whole.
    pub stopped_early: Option<String>,
}

/// Runs `replay`; returns the report text.
pub fn run(req: &ReplayRequest, mut engine_config: EngineConfig) -> Result<String, crate::Error> {
    let path = &req.recording;
    let rec_err = |problem: String| ReplayError::Recording {
        path: path.clone(),
        problem,
    };
    if let Some(j) = &req.json {
        crate::output::check_file("--json", j)?;
    }
    let recording = read_recording(path).map_err(ReplayError::from)?;
    if recording.format() < 2 {
        return Err(rec_err(
            "recorded by a mowam before recording format 2, whose chunks do not carry their inputs; record the run again to replay it".into(),
        )
        .into());
    }
    let meta = recording.metadata.get("mowam.policy").ok_or_else(|| {
        rec_err("has no mowam.policy metadata (not a `mowam-run run --record` file?)".into())
    })?;
    let get = |key: &str| {
        meta.get(key)
            .cloned()
            .ok_or_else(|| rec_err(format!("mowam.policy metadata lacks {key:?}")))
    };
    let model = match &req.model {
        Some(m) => m.clone(),
        None => PathBuf::from(get("model")?),
    };
    let bundle = Bundle::open(&model)?;
    let same_bundle = meta
        .get("model_digest")
        .is_some_and(|d| Some(d) == manifest_digest(&bundle).as_ref());
    let instruction = get("instruction")?;
    let candidates: usize = parse(&get("candidates")?, "candidates", path)?;
    let seed: u64 = parse(&get("seed")?, "seed", path)?;
    let transition = {
        let t = get("transition")?;
        <Transition as clap::ValueEnum>::from_str(&t, true).map_err(|_| {
            rec_err(format!(
                "mowam.policy metadata transition = {t:?} does not parse"
            ))
        })?
    };
    let reuse: EncoderReuse = parse(&get("encoder_reuse")?, "encoder_reuse", path)?;
    engine_config.encoder_reuse = reuse;
    let (language, _) = crate::commands::instruction_language(&bundle, Some(&instruction))?;

    let chunks = recorded_chunks(&recording.messages, &bundle, path, &model)?;
    if chunks.is_empty() {
        return Err(rec_err(
            "holds no chunk with its input (was the run recorded with this mowam, and did it produce a chunk?)".into(),
        )
        .into());
    }
    let engine = Engine::load(engine_config)?;
    let mut report = ReplayReport {
        chunks: chunks.len(),
        same_bundle,
        stopped_early: match (&recording.stopped_early, recording.complete) {
            (Some(why), _) => Some(why.clone()),
            (None, false) => {
                Some("no MCAP summary or footer (the run did not finish writing)".into())
            }
            (None, true) => None,
        },
        ..ReplayReport::default()
    };
    let (mut action_sum, mut motion_sum, mut motion_n) = (0.0, 0.0, 0usize);
    let mut producer: Option<Producer> = None;
    let (mut last_id, mut last_step, mut last_episode) = (0, 0, 0);
    for c in &chunks {
        // A new episode (its marker; or, in a file without markers, chunk ids or steps
        // starting again): a new producer, with no previous chunk to inpaint against.
        if producer.is_none()
            || c.episode != last_episode
            || c.chunk_id <= last_id
            || c.obs_step < last_step
        {
            let policy = Policy::load(bundle.clone(), &engine)?;
            producer = Some(Producer::new(
                policy,
                language.clone(),
                candidates,
                transition,
                seed,
            )?);
        }
        (last_id, last_step, last_episode) = (c.chunk_id, c.obs_step, c.episode);
        let Some(p) = producer.as_mut() else { continue };
        // The recorded noise seed (the producer's seed + the chunk's id when it ran).
        p.resume_at(c.noise_seed.wrapping_sub(seed));
        let got = p.produce(&c.obs, c.obs_step, c.delay, None)?;
        report.compared += 1;
        let g = &got.chunk;
        let g_action: Vec<f32> = g.action.iter().copied().collect();
        let g_cands: Vec<f32> = g.candidates_action.iter().copied().collect();
        let g_motion: Vec<f32> = g.motion.iter().copied().collect();
        let g_cmotion: Vec<f32> = if c.candidates_motion.is_empty() {
            Vec::new()
        } else {
            g.candidates_motion.iter().copied().collect()
        };
        let g_scores: Vec<f32> = g.scores.as_ref().map(|s| s.to_vec()).unwrap_or_default();
        let identical = bits_eq(&g_action, &c.action)
            && bits_eq(&g_cands, &c.candidates_action)
            && bits_eq(&g_motion, &c.motion)
            && bits_eq(&g_cmotion, &c.candidates_motion)
            && bits_eq(&g_scores, &c.scores)
            && g.chosen == c.chosen;
        if identical {
            report.identical += 1;
        } else if report.differing.len() < 20 {
            report.differing.push(c.chunk_id);
        }
        if g.chosen == c.chosen {
            report.same_choice += 1;
        }
        let a = bundle.dims.action_dim;
        let rows = g_action.len().min(c.action.len()) / a.max(1);
        let mut ade = 0.0;
        for r in 0..rows {
            let d: f64 = (0..a)
                .map(|j| f64::from(g_action[r * a + j] - c.action[r * a + j]).powi(2))
                .sum();
            ade += d.sqrt();
        }
        action_sum += ade / rows.max(1) as f64;
        for (x, y) in g_action.iter().zip(&c.action) {
            report.max_action_diff = report.max_action_diff.max(f64::from((x - y).abs()));
        }
        if let Some(m) = motion_ade(&g_motion, &c.motion, c.motion_views, bundle.dims.horizon) {
            motion_sum += m;
            motion_n += 1;
        }
    }
    report.action_ade = action_sum / report.compared.max(1) as f64;
    report.motion_ade = if motion_n == 0 {
        f64::NAN
    } else {
        motion_sum / motion_n as f64
    };
    if let Some(j) = &req.json {
        let text = serde_json::to_string_pretty(&report).unwrap_or_default();
        std::fs::write(j, text + "\n").map_err(|source| ReplayError::Write {
            path: j.clone(),
            source,
        })?;
    }
    Ok(describe(&report, path, &model))
}

fn describe(r: &ReplayReport, path: &std::path::Path, model: &std::path::Path) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "replay     {} with {} ({}): {} chunks",
        path.display(),
        model.display(),
        if r.same_bundle {
            "the bundle the run used"
        } else {
            "another bundle"
        },
        r.compared
    );
    let _ = writeln!(
        out,
        "identical  {}/{} chunks bit for bit (every candidate's actions, motion, scores and the choice)",
        r.identical, r.compared
    );
    let motion = if r.motion_ade.is_nan() {
        "n/a (no motion in common: an action-only bundle, or other motion views)".to_string()
    } else {
        format!("{:.3} px", r.motion_ade)
    };
    let _ = writeln!(
        out,
        "differ     action ADE {:.3e} (max |Δ| {:.3e}), motion ADE {motion}, same choice {}/{}",
        r.action_ade, r.max_action_diff, r.same_choice, r.compared
    );
    if let Some(why) = &r.stopped_early {
        let _ = writeln!(
            out,
            "incomplete the recording is cut short ({why}); the chunks before the cut were replayed"
        );
    }
    if r.same_bundle && r.identical < r.compared {
        let _ = writeln!(
            out,
            "note       with the same bundle, chunks differ on another machine or provider (reduction order); on the recording's machine and provider they must not: first differing chunks {:?}",
            r.differing
        );
    }
    out
}

/// The manifest's sha256: what `mowam.policy` `model_digest` records.
pub(crate) fn manifest_digest(bundle: &Bundle) -> Option<String> {
    crate::bundle::sha256_file(&bundle.dir.join(crate::bundle::MANIFEST_FILE)).ok()
}

fn parse<T: std::str::FromStr>(
    text: &str,
    key: &str,
    path: &std::path::Path,
) -> Result<T, ReplayError> {
    text.parse().map_err(|_| ReplayError::Recording {
        path: path.to_path_buf(),
        problem: format!("mowam.policy metadata {key} = {text:?} does not parse"),
    })
}

fn bits_eq(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Mean ADE over views of the fingertips and palm rebuilt from two motions `[H, Vm, 10]`
/// (pixels) from the same start; `None` without 10-value motion.
fn motion_ade(a: &[f32], b: &[f32], views: usize, horizon: usize) -> Option<f64> {
    if views == 0 || a.len() != b.len() || a.len() != horizon * views * 10 {
        return None;
    }
    let start = ViewKeypoints {
        left: [0.0; 2],
        right: [0.0; 2],
        palm: [0.0; 2],
        valid: true,
    };
    let rows = |m: &[f32], v: usize| -> Vec<[f32; 10]> {
        (0..horizon)
            .map(|h| {
                let base = (h * views + v) * 10;
                let mut r = [0.0; 10];
                r.copy_from_slice(&m[base..base + 10]);
                r
            })
            .collect()
    };
    let sum: f64 = (0..views)
        .map(|v| {
            accuracy::ade(
                &accuracy::keypoints_from_motion(&start, &rows(a, v)),
                &accuracy::keypoints_from_motion(&start, &rows(b, v)),
            )
        })
        .sum();
    Some(sum / views as f64)
}

/// The recorded chunks with their inputs, in file order, checked against the bundle's dims.
fn recorded_chunks(
    messages: &[RecordedMessage],
    bundle: &Bundle,
    path: &std::path::Path,
    model: &std::path::Path,
) -> Result<Vec<RecordedChunk>, ReplayError> {
    let d = &bundle.dims;
    let views = &bundle.manifest.observation.views;
    let mismatch = |problem: String| ReplayError::Mismatch {
        path: path.to_path_buf(),
        model: model.to_path_buf(),
        problem,
    };
    let mut out = Vec::new();
    let mut episode = 0u32;
    for (i, m) in messages.iter().enumerate() {
        if m.topic == topics::EPISODE {
            episode += 1;
            continue;
        }
        if m.topic != topics::CHUNK {
            continue;
        }
        // A chunk's input images follow it, written from the same record, with its log time.
        let inputs: BTreeMap<&str, &Value> = messages[i + 1..]
            .iter()
            .take_while(|x| {
                x.log_time == m.log_time && x.topic.starts_with(topics::CHUNK_INPUT_PREFIX)
            })
            .filter_map(|x| {
                x.topic
                    .strip_prefix(topics::CHUNK_INPUT_PREFIX)
                    .map(|v| (v, &x.data))
            })
            .collect();
        let c = &m.data;
        let u = |k: &str| c[k].as_u64().unwrap_or(0);
        let floats = |k: &str| flat(&c[k]);
        let chunk_id = u("chunk_id");
        let input_state = floats("input_state");
        if input_state.is_empty() && d.state_dim > 0 {
            continue; // recorded without its input
        }
        if input_state.len() != d.state_dim {
            return Err(mismatch(format!(
                "chunk {chunk_id} was computed from a state of {} values; the bundle takes state_dim {}",
                input_state.len(),
                d.state_dim
            )));
        }
        let (h, a) = (u("horizon") as usize, u("action_dim") as usize);
        if (h, a) != (d.horizon, d.action_dim) {
            return Err(mismatch(format!(
                "the recorded chunks are horizon {h} × action_dim {a}; the bundle gives {} × {}",
                d.horizon, d.action_dim
            )));
        }
        let mut images = Array4::<u8>::zeros((d.views, d.height, d.width, 3));
        for (v, view) in views.iter().enumerate() {
            let img = inputs.get(view.as_str()).ok_or_else(|| {
                mismatch(format!(
                    "chunk {chunk_id} has no input image for the bundle's view {view:?} (recorded views: {})",
                    recorded_views(messages)
                ))
            })?;
            let (w, hh) = (img["width"].as_u64(), img["height"].as_u64());
            if (w, hh) != (Some(d.width as u64), Some(d.height as u64)) {
                return Err(mismatch(format!(
                    "view {view:?} was recorded at {}×{}; the bundle takes {}×{}",
                    w.unwrap_or(0),
                    hh.unwrap_or(0),
                    d.width,
                    d.height
                )));
            }
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(img["data"].as_str().unwrap_or(""))
                .map_err(|e| mismatch(format!("view {view:?} image does not decode: {e}")))?;
            let mut slot = images.index_axis_mut(ndarray::Axis(0), v);
            let dst = slot
                .as_slice_mut()
                .ok_or_else(|| mismatch("image buffer".into()))?;
            if bytes.len() != dst.len() {
                return Err(mismatch(format!(
                    "view {view:?} image holds {} bytes, {} expected",
                    bytes.len(),
                    dst.len()
                )));
            }
            dst.copy_from_slice(&bytes);
        }
        out.push(RecordedChunk {
            episode,
            chunk_id,
            noise_seed: u("noise_seed"),
            obs_step: u("obs_step"),
            delay: u("delay_steps") as u32,
            chosen: u("chosen") as usize,
            scores: floats("scores"),
            action: floats("action"),
            candidates_action: floats("candidates_action"),
            candidates_motion: floats("candidates_motion"),
            motion: floats("motion"),
            motion_views: c["motion_views"].as_array().map_or(0, Vec::len),
            obs: Observation {
                images,
                state: Array1::from(input_state),
            },
        });
    }
    Ok(out)
}

fn recorded_views(messages: &[RecordedMessage]) -> String {
    let mut v: Vec<&str> = messages
        .iter()
        .filter_map(|m| m.topic.strip_prefix(topics::CHUNK_INPUT_PREFIX))
        .collect();
    v.sort_unstable();
    v.dedup();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

/// Every number in nested arrays, in order (`null`, a recorded NaN, as NaN).
fn flat(v: &Value) -> Vec<f32> {
    let mut out = Vec::new();
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            Value::Null => out.push(f32::NAN),
            x => out.push(x.as_f64().map_or(f32::NAN, |f| f as f32)),
        }
    }
    walk(v, &mut out);
    out
}
