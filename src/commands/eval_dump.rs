//! `eval --dump-candidates DIR`: every chunk with K > 1 that the oracle scored, as a training
//! record for a verifier (schema: docs/dataset.md, "Candidate dumps").
//!
//! The observation is taken where the policy gets it: [`CapturePolicy`] wraps the episode's
//! policy and keeps a copy of each request's observation, so the record holds exactly what
//! the encoder saw, not a render of the scene at another moment. The oracle's selection
//! ([`super::eval_select::selection`]) then adds the chunk, its outcomes and the pick to the
//! episode's [`Recorder`]; at the end of the episode the records are written as one `.npz`
//! (named by task, scene set, K, rule and seed, so no two workers ever share a file), and
//! `eval` writes `index.json` last, in seed order, the same for any `--jobs`.

use std::{
    path::{Path, PathBuf},
    sync::{Arc, Mutex},
};

use ndarray::{Array1, Array2, Array3, Array4, ArrayD, IxDyn};
use ndarray_npy::NpzWriter;

use crate::{
    bundle::Dims,
    output::{AtomicFile, Latched},
    policy::{Chunk, ChunkPolicy, ChunkRequest, Noise, PolicyError},
    sim::STATE_DIM,
    tasks::{Task, TaskError},
};

/// Version of the dump layout (`format` in `index.json`).
pub const DUMP_FORMAT: u32 = 1;

/// The index file written last into the dump directory.
pub const INDEX: &str = "index.json";

/// Checks the dump settings before any episode runs: a K > 1 to dump, no inference delay
/// (see below), and `dir` new or empty, which it then creates.
pub fn prepare(dir: &Path, candidates: &[usize], delay_steps: u32) -> Result<(), TaskError> {
    if !candidates.iter().any(|&k| k > 1) {
        return Err(TaskError::Request(
            "--dump-candidates records the chunks the oracle scores, and only K > 1 has candidates to score; add a K > 1 to --candidates".into(),
        ));
    }
    // With a delay the executor starts a chunk `delay` steps after its observation, from a
    // state that neither the observation nor the oracle's copy of the simulator shows (the
    // oracle plays the rows from the observed state): the outcomes would not be the chunk's.
    if delay_steps != 0 {
        return Err(TaskError::Request(format!(
            "--dump-candidates needs --delay-steps 0 (given {delay_steps}): with a delay a chunk's rows run from a later state than the one it was observed and scored at, so its outcomes would not be its own"
        )));
    }
    crate::output::check_dir("--dump-candidates", dir)?;
    let non_empty = dir.exists()
        && std::fs::read_dir(dir)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true);
    if non_empty {
        return Err(TaskError::Request(format!(
            "--dump-candidates {} exists and is not empty; choose a new or empty directory (nothing is overwritten)",
            dir.display()
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| TaskError::Io {
        path: dir.to_path_buf(),
        message: format!("cannot create: {e}"),
    })
}

/// The file of one episode: `<task>_<set>_k<K>_<select>_seed<seed>.npz`.
pub fn file_name(task: Task, set: &str, k: usize, select: &str, seed: u64) -> String {
    let short = task.text().replace("the ", "").replace(' ', "-");
    format!("{short}_{set}_k{k}_{select}_seed{seed}.npz")
}

/// One observation handed to the policy.
struct Captured {
    images: Array4<u8>,
    state: Array1<f32>,
    /// Control step of the observation.
    tick: u64,
    /// The noise seed of the request (`None`: noise given as tensors).
    noise_seed: Option<u64>,
    /// Chunks the policy produced before this one in the episode.
    index: u64,
}

/// One scored chunk.
struct Record {
    obs: Captured,
    candidates_action: Array3<f32>,
    candidates_motion: Array4<f32>,
    scores: Option<Array1<f32>>,
    verifier_choice: usize,
    chosen: usize,
    outcomes: Vec<f64>,
}

#[derive(Default)]
struct State {
    /// The latest observation a chunk was produced for, until a record takes it.
    latest: Option<Captured>,
    /// Chunks produced so far.
    produced: u64,
    records: Vec<Record>,
    /// The first problem met while recording (reported when the episode ends).
    error: Option<String>,
}

/// The expected shape of every record of an episode.
#[derive(Debug, Clone, Copy)]
struct Shapes {
    views: usize,
    height: usize,
    width: usize,
    state_dim: usize,
    k: usize,
    horizon: usize,
    action_dim: usize,
    motion_views: usize,
}

/// One episode's records, shared by its [`CapturePolicy`] and its oracle selection.
#[derive(Clone)]
pub struct Recorder {
    state: Arc<Mutex<State>>,
    shapes: Shapes,
}

impl Recorder {
    /// A recorder for chunks of `k` candidates of a bundle with `dims`.
    pub fn new(dims: &Dims, k: usize) -> Self {
        Self {
            state: Arc::default(),
            shapes: Shapes {
                views: dims.views,
                height: dims.height,
                width: dims.width,
                state_dim: dims.state_dim,
                k,
                horizon: dims.horizon,
                action_dim: dims.action_dim,
                motion_views: dims.motion_views,
            },
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// `policy`, keeping a copy of every observation it produces a chunk for.
    pub fn capture(&self, policy: Box<dyn ChunkPolicy>) -> CapturePolicy {
        CapturePolicy {
            inner: policy,
            state: self.state.clone(),
        }
    }

    /// Adds `chunk` (before the selection replaced its action), the oracle's `outcomes` of its
    /// candidates, the candidate that runs, and the simulator state the oracle scored from
    /// (to check against the observation's).
    pub fn record(
        &self,
        chunk: &Chunk,
        outcomes: &[f64],
        chosen: usize,
        scored_from: Option<[f32; STATE_DIM]>,
    ) {
        let s = self.shapes;
        let mut st = self.lock();
        if st.error.is_some() {
            return;
        }
        let problem = match st.latest.take() {
            None => Err("no observation was captured for this chunk".to_string()),
            Some(obs) => {
                let want_motion = [s.k, s.horizon, s.motion_views, 10];
                if outcomes.len() != s.k {
                    Err(format!(
                        "the oracle scored {} of {} candidates",
                        outcomes.len(),
                        s.k
                    ))
                } else if chunk.candidates_action.dim() != (s.k, s.horizon, s.action_dim)
                    || chunk.candidates_motion.shape() != want_motion
                    || chunk.scores.as_ref().is_some_and(|x| x.len() != s.k)
                {
                    Err(format!(
                        "a chunk has candidates of shape {:?} (actions) and {:?} (motion); expected [{}, {}, {}] and {want_motion:?}",
                        chunk.candidates_action.shape(),
                        chunk.candidates_motion.shape(),
                        s.k,
                        s.horizon,
                        s.action_dim
                    ))
                } else if obs.images.dim() != (s.views, s.height, s.width, 3)
                    || obs.state.len() != s.state_dim
                {
                    Err(format!(
                        "an observation has images {:?} and state {:?}; expected [{}, {}, {}, 3] and [{}]",
                        obs.images.shape(),
                        obs.state.shape(),
                        s.views,
                        s.height,
                        s.width,
                        s.state_dim
                    ))
                } else if scored_from.is_some_and(|v| obs.state.as_slice() != Some(&v[..])) {
                    // The observation and the oracle's start must be the same moment.
                    Err(format!(
                        "the observation of the chunk at tick {} is not of the state the oracle scored from (state {:?} vs {:?})",
                        obs.tick,
                        obs.state.as_slice().unwrap_or(&[]),
                        scored_from.unwrap_or_default()
                    ))
                } else {
                    Ok(obs)
                }
            }
        };
        match problem {
            Ok(obs) => st.records.push(Record {
                obs,
                candidates_action: chunk.candidates_action.clone(),
                candidates_motion: chunk.candidates_motion.clone(),
                scores: chunk.scores.clone(),
                verifier_choice: chunk.chosen,
                chosen,
                outcomes: outcomes.to_vec(),
            }),
            Err(e) => st.error = Some(e),
        }
    }

    /// Writes the episode's records to `path` (whole or not at all: a temporary file renamed
    /// into place) and returns how many there are; a problem met while recording is the error.
    pub fn write(
        &self,
        path: &Path,
        instruction: &str,
        episode_seed: u64,
    ) -> Result<usize, TaskError> {
        let st = self.lock();
        if let Some(e) = &st.error {
            return Err(TaskError::Request(format!(
                "--dump-candidates: episode seed {episode_seed}: {e}"
            )));
        }
        let arrays = stack(&st.records, self.shapes)
            .map_err(|e| TaskError::Request(format!("--dump-candidates: {e}")))?;
        let mut out = AtomicFile::create("--dump-candidates", path)?;
        let written = (|| -> Result<(), String> {
            // Errors are kept by the latch and reported once (see collect's writer).
            let file = Latched::new(std::io::BufWriter::new(out.file()));
            let mut npz = NpzWriter::new(file);
            let add = |e: ndarray_npy::WriteNpzError| e.to_string();
            npz.add_array("images", &arrays.images).map_err(add)?;
            npz.add_array("state", &arrays.state).map_err(add)?;
            npz.add_array("candidates_motion", &arrays.candidates_motion)
                .map_err(add)?;
            npz.add_array("candidates_action", &arrays.candidates_action)
                .map_err(add)?;
            if let Some(scores) = &arrays.scores {
                npz.add_array("scores", scores).map_err(add)?;
            }
            npz.add_array("verifier_choice", &arrays.verifier_choice)
                .map_err(add)?;
            npz.add_array("chosen", &arrays.chosen).map_err(add)?;
            npz.add_array("outcomes", &arrays.outcomes).map_err(add)?;
            npz.add_array("success", &arrays.success).map_err(add)?;
            npz.add_array("chunk", &arrays.chunk).map_err(add)?;
            npz.add_array("tick", &arrays.tick).map_err(add)?;
            npz.add_array("noise_seed", &arrays.noise_seed)
                .map_err(add)?;
            npz.add_array("episode_seed", &ndarray::arr0(episode_seed))
                .map_err(add)?;
            npz.add_array(
                "instruction",
                &Array1::from(instruction.as_bytes().to_vec()),
            )
            .map_err(add)?;
            let file = npz.finish().map_err(add)?;
            file.into_result().map(drop).map_err(|e| e.to_string())
        })();
        if let Err(e) = written {
            return Err(out.write_error(&e).into());
        }
        out.commit()?;
        Ok(st.records.len())
    }
}

/// A success outcome is `SUCCESS + progress` (see [`super::eval_select`]); progress is metres,
/// far below half of it.
const SUCCESS_ABOVE: f64 = 500.0;

/// The episode's arrays, record axis first.
struct Arrays {
    images: ArrayD<u8>,
    state: Array2<f32>,
    candidates_motion: ArrayD<f32>,
    candidates_action: ArrayD<f32>,
    scores: Option<Array2<f32>>,
    verifier_choice: Array1<i64>,
    chosen: Array1<i64>,
    outcomes: Array2<f64>,
    success: Array2<bool>,
    chunk: Array1<i64>,
    tick: Array1<i64>,
    noise_seed: Array1<u64>,
}

fn stack(records: &[Record], s: Shapes) -> Result<Arrays, String> {
    let n = records.len();
    let shape_err = |e: ndarray::ShapeError| format!("stacking the records: {e}");
    let flat = |f: &dyn Fn(&Record) -> Vec<f32>| records.iter().flat_map(f).collect::<Vec<_>>();
    let images: Vec<u8> = records
        .iter()
        .flat_map(|r| r.obs.images.iter().copied())
        .collect();
    // Scores only when every chunk has them (the verifier ran on each).
    let scores = records
        .iter()
        .all(|r| r.scores.is_some())
        .then(|| {
            let v = flat(&|r| r.scores.as_ref().map_or(Vec::new(), |x| x.to_vec()));
            Array2::from_shape_vec((n, s.k), v)
        })
        .transpose()
        .map_err(shape_err)?;
    let outcomes: Vec<f64> = records
        .iter()
        .flat_map(|r| r.outcomes.iter().copied())
        .collect();
    let ints = |f: &dyn Fn(&Record) -> i64| records.iter().map(f).collect::<Array1<i64>>();
    Ok(Arrays {
        images: ArrayD::from_shape_vec(IxDyn(&[n, s.views, s.height, s.width, 3]), images)
            .map_err(shape_err)?,
        state: Array2::from_shape_vec((n, s.state_dim), flat(&|r| r.obs.state.to_vec()))
            .map_err(shape_err)?,
        candidates_motion: ArrayD::from_shape_vec(
            IxDyn(&[n, s.k, s.horizon, s.motion_views, 10]),
            flat(&|r| r.candidates_motion.iter().copied().collect()),
        )
        .map_err(shape_err)?,
        candidates_action: ArrayD::from_shape_vec(
            IxDyn(&[n, s.k, s.horizon, s.action_dim]),
            flat(&|r| r.candidates_action.iter().copied().collect()),
        )
        .map_err(shape_err)?,
        scores,
        verifier_choice: ints(&|r| r.verifier_choice as i64),
        chosen: ints(&|r| r.chosen as i64),
        success: Array2::from_shape_vec(
            (n, s.k),
            outcomes.iter().map(|&o| o > SUCCESS_ABOVE).collect(),
        )
        .map_err(shape_err)?,
        outcomes: Array2::from_shape_vec((n, s.k), outcomes).map_err(shape_err)?,
        chunk: ints(&|r| r.obs.index as i64),
        tick: ints(&|r| r.obs.tick as i64),
        noise_seed: records
            .iter()
            .map(|r| r.obs.noise_seed.unwrap_or(u64::MAX))
            .collect(),
    })
}

/// The episode's policy, keeping a copy of the observation of each chunk it produces.
pub struct CapturePolicy {
    inner: Box<dyn ChunkPolicy>,
    state: Arc<Mutex<State>>,
}

impl ChunkPolicy for CapturePolicy {
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        self.inner.check_candidates(k)
    }

    fn chunk(&mut self, req: &ChunkRequest<'_>) -> Result<Chunk, PolicyError> {
        let chunk = self.inner.chunk(req)?;
        // Only a chunk that came back counts (a remote policy may be asked again).
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let index = st.produced;
        st.produced += 1;
        st.latest = Some(Captured {
            images: req.obs.images.clone(),
            state: req.obs.state.clone(),
            tick: req.step,
            noise_seed: match req.noise {
                Noise::Seeded(s) => Some(*s),
                _ => None,
            },
            index,
        });
        Ok(chunk)
    }

    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> Array2<f32> {
        self.inner.actions_to_model(raw)
    }

    fn motion_to_model(&self, pixels: ndarray::ArrayView3<'_, f32>) -> Option<Array3<f32>> {
        self.inner.motion_to_model(pixels)
    }
}

/// One episode's file in `index.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DumpEntry {
    /// File name in the dump directory.
    pub file: String,
    /// Instruction.
    pub task: String,
    /// `id` or `ood`.
    pub set: &'static str,
    /// K.
    pub candidates: usize,
    /// The rule that chose the candidate that ran.
    pub select: &'static str,
    /// Scene seed.
    pub seed: u64,
    /// Records in the file.
    pub chunks: usize,
    /// Whether the episode succeeded.
    pub success: bool,
    /// Tick of the first success.
    pub success_tick: Option<u64>,
}

impl DumpEntry {
    /// The path of its file under `dir`.
    pub fn path(&self, dir: &Path) -> PathBuf {
        dir.join(&self.file)
    }
}

/// Writes `index.json` (atomically) into `dir`: `header`'s keys, then `complete` and the
/// episodes' entries in seed order.
pub fn write_index(
    dir: &Path,
    mut header: serde_json::Map<String, serde_json::Value>,
    entries: &[DumpEntry],
    complete: bool,
) -> Result<(), TaskError> {
    header.insert("format".into(), DUMP_FORMAT.into());
    header.insert("writer".into(), "mowam-run eval --dump-candidates".into());
    header.insert("complete".into(), complete.into());
    header.insert(
        "chunks".into(),
        entries.iter().map(|e| e.chunks).sum::<usize>().into(),
    );
    header.insert(
        "episodes".into(),
        serde_json::to_value(entries).unwrap_or_default(),
    );
    let text = serde_json::to_string_pretty(&header).unwrap_or_default();
    crate::output::write_atomic("--dump-candidates", &dir.join(INDEX), text.as_bytes())?;
    Ok(())
}
