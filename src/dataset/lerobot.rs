//! The LeRobot v3.0 writer: `meta/info.json`, `meta/tasks.parquet`,
//! `meta/episodes/chunk-000/file-000.parquet`, `meta/stats.json`,
//! `data/chunk-000/file-000.parquet` and one `videos/observation.images.<view>/chunk-000/file-000.mp4`
//! per camera, all episodes in one file each (docs/lerobot.md).

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use ndarray::{Array2, Array5, Axis};
use serde_json::{json, Value};

use super::{
    parquet_table::{Column, Table},
    video::{VideoEncoder, VIDEO_CODEC},
    DatasetError,
};

/// The LeRobot dataset format version written (`info.json` `codebase_version`).
pub const CODEBASE_VERSION: &str = "v3.0";

/// Names of the runtime's 8 state components (docs/dataset.md, `state`).
pub const STATE_NAMES: [&str; 8] = [
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_rx",
    "tcp_ry",
    "tcp_rz",
    "finger_left",
    "finger_right",
];

/// Names of the 7 action components (docs/dataset.md, `action`).
pub const ACTION_NAMES: [&str; 7] = [
    "delta_x", "delta_y", "delta_z", "delta_rx", "delta_ry", "delta_rz", "gripper",
];

/// Files per chunk directory (`info.json` `chunks_size`; LeRobot's default).
const CHUNKS_SIZE: u64 = 1000;

/// What every episode of a dataset shares.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    /// Frames per second (`info.json` `fps`): frame t is at t / fps s.
    pub fps: u32,
    /// Camera views, in order; each becomes `observation.images.<view>`.
    pub views: Vec<String>,
    /// Image height, pixels.
    pub height: usize,
    /// Image width, pixels.
    pub width: usize,
    /// One name per state component.
    pub state_names: Vec<String>,
    /// One name per action component.
    pub action_names: Vec<String>,
    /// `info.json` `robot_type`.
    pub robot_type: Option<String>,
}

impl DatasetSpec {
    /// Names for a vector of `n`: `known` when it has `n` entries, else `<prefix>_<i>`.
    pub fn names(known: &[&str], n: usize, prefix: &str) -> Vec<String> {
        if known.len() == n {
            known.iter().map(|s| s.to_string()).collect()
        } else {
            (0..n).map(|i| format!("{prefix}_{i}")).collect()
        }
    }
}

/// One episode: per frame t the state and images before action t, and action t.
#[derive(Debug, Clone)]
pub struct EpisodeFrames {
    /// The instruction (LeRobot `task`).
    pub task: String,
    /// float32 `[T, state]`.
    pub state: Array2<f32>,
    /// float32 `[T, action]`.
    pub action: Array2<f32>,
    /// uint8 `[T, views, height, width, 3]`, RGB.
    pub images: Array5<u8>,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// The dataset directory.
    pub out: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frame rows written.
    pub frames: usize,
    /// Distinct tasks, in task_index order.
    pub tasks: Vec<String>,
    /// Frames per second.
    pub fps: u32,
    /// Camera keys (`observation.images.<view>`).
    pub video_keys: Vec<String>,
}

/// Running sums for `stats.json`, per component.
#[derive(Debug, Clone)]
struct Moments {
    min: Vec<f64>,
    max: Vec<f64>,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    count: u64,
}

impl Moments {
    fn new(n: usize) -> Self {
        Self {
            min: vec![f64::INFINITY; n],
            max: vec![f64::NEG_INFINITY; n],
            sum: vec![0.0; n],
            sum_sq: vec![0.0; n],
            count: 0,
        }
    }

    fn add(&mut self, row: impl IntoIterator<Item = f64>) {
        for (i, v) in row.into_iter().enumerate().take(self.sum.len()) {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
            self.sum[i] += v;
            self.sum_sq[i] += v * v;
        }
        self.count += 1;
    }

    /// `{min, max, mean, std, count}`; `wrap` shapes each per-component list (images: [3,1,1]).
    fn json(&self, wrap: fn(Vec<f64>) -> Value) -> Value {
        let n = self.count.max(1) as f64;
        let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| (s / n - m * m).max(0.0).sqrt())
            .collect();
        json!({
            "min": wrap(self.min.iter().copied().map(finite).collect()),
            "max": wrap(self.max.iter().copied().map(finite).collect()),
            "mean": wrap(mean),
            "std": wrap(std),
            "count": [self.count],
        })
    }
}

/// Writes a LeRobot v3.0 dataset into a temporary directory beside `out` and renames it into
/// place in [`finish`](Self::finish); dropped unfinished, it removes everything it wrote and
/// leaves `out` as it was.
pub struct LeRobotWriter {
    spec: DatasetSpec,
    out: PathBuf,
    tmp: PathBuf,
    replace: bool,
    finished: bool,
    encoders: Vec<VideoEncoder>,
    // Frame rows.
    state: Vec<f32>,
    action: Vec<f32>,
    timestamp: Vec<f32>,
    frame_index: Vec<i64>,
    episode_index: Vec<i64>,
    task_index: Vec<i64>,
    // Episode rows: (task, first frame, length).
    episodes: Vec<(String, usize, usize)>,
    tasks: Vec<String>,
    state_stats: Moments,
    action_stats: Moments,
    image_stats: Vec<Moments>,
}

fn video_key(view: &str) -> String {
    format!("observation.images.{view}")
}

fn chunk_file(dir: &str, ext: &str) -> String {
    format!("{dir}/chunk-000/file-000.{ext}")
}

impl LeRobotWriter {
    /// Starts a dataset at `out`, which must not exist unless `replace` (then it is replaced
    /// only when the new dataset is complete). Starts one ffmpeg per view.
    pub fn create(out: &Path, spec: DatasetSpec, replace: bool) -> Result<Self, DatasetError> {
        check_spec(&spec)?;
        check_out(out, replace)?;
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "dataset".into());
        let tmp = unique(&parent, &format!(".{name}.tmp"));
        std::fs::create_dir(&tmp).map_err(|e| DatasetError::write(&tmp, e))?;
        let mut w = Self {
            state_stats: Moments::new(spec.state_names.len()),
            action_stats: Moments::new(spec.action_names.len()),
            image_stats: vec![Moments::new(3); spec.views.len()],
            spec,
            out: out.to_path_buf(),
            tmp,
            replace,
            finished: false,
            encoders: Vec::new(),
            state: Vec::new(),
            action: Vec::new(),
            timestamp: Vec::new(),
            frame_index: Vec::new(),
            episode_index: Vec::new(),
            task_index: Vec::new(),
            episodes: Vec::new(),
            tasks: Vec::new(),
        };
        for dir in ["meta/episodes/chunk-000", "data/chunk-000", ".ffmpeg"] {
            let d = w.tmp.join(dir);
            std::fs::create_dir_all(&d).map_err(|e| DatasetError::write(&d, e))?;
        }
        for view in w.spec.views.clone() {
            let dir = w.tmp.join(format!("videos/{}/chunk-000", video_key(&view)));
            std::fs::create_dir_all(&dir).map_err(|e| DatasetError::write(&dir, e))?;
            let enc = VideoEncoder::start(
                &dir.join("file-000.mp4"),
                &w.tmp.join(format!(".ffmpeg/{view}.log")),
                w.spec.width,
                w.spec.height,
                w.spec.fps,
            )?;
            w.encoders.push(enc);
        }
        Ok(w)
    }

    /// The dataset's settings.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// Episodes added so far.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Appends one episode (at least one frame; shapes as the spec says).
    pub fn add_episode(&mut self, e: &EpisodeFrames) -> Result<(), DatasetError> {
        let s = &self.spec;
        let t = e.state.nrows();
        let want_images = [t, s.views.len(), s.height, s.width, 3];
        let bad = |what: String| {
            DatasetError::Request(format!(
                "episode {} cannot be written: {what}",
                self.episodes.len()
            ))
        };
        if t == 0 {
            return Err(bad("it has no frames".into()));
        }
        if e.state.ncols() != s.state_names.len() {
            return Err(bad(format!(
                "its state has {} components, the dataset {}",
                e.state.ncols(),
                s.state_names.len()
            )));
        }
        if e.action.dim() != (t, s.action_names.len()) {
            return Err(bad(format!(
                "its action is {:?}, [{t}, {}] expected",
                e.action.shape(),
                s.action_names.len()
            )));
        }
        if e.images.shape() != want_images {
            return Err(bad(format!(
                "its images are {:?}, {want_images:?} expected",
                e.images.shape()
            )));
        }
        if e.task.is_empty() {
            return Err(bad("its task is empty".into()));
        }
        let task = match self.tasks.iter().position(|x| *x == e.task) {
            Some(i) => i,
            None => {
                self.tasks.push(e.task.clone());
                self.tasks.len() - 1
            }
        };
        for (v, enc) in self.encoders.iter_mut().enumerate() {
            let stats = &mut self.image_stats[v];
            for frame in e.images.index_axis(Axis(1), v).outer_iter() {
                let pixels = frame.as_standard_layout();
                let bytes = pixels.as_slice().unwrap_or_default();
                enc.push(bytes)?;
                // Per-channel moments of the frame, in 0..1 as LeRobot's image stats.
                let mut sum = [0.0f64; 3];
                let mut sq = [0.0f64; 3];
                let mut lo = [255u8; 3];
                let mut hi = [0u8; 3];
                for px in bytes.chunks_exact(3) {
                    for (c, &x) in px.iter().enumerate() {
                        sum[c] += f64::from(x);
                        sq[c] += f64::from(x) * f64::from(x);
                        lo[c] = lo[c].min(x);
                        hi[c] = hi[c].max(x);
                    }
                }
                let n = (bytes.len() / 3).max(1) as f64;
                for (c, (l, h)) in lo.iter().zip(&hi).enumerate() {
                    stats.min[c] = stats.min[c].min(f64::from(*l) / 255.0);
                    stats.max[c] = stats.max[c].max(f64::from(*h) / 255.0);
                    stats.sum[c] += sum[c] / n / 255.0;
                    stats.sum_sq[c] += sq[c] / n / (255.0 * 255.0);
                }
                stats.count += 1;
            }
        }
        let first = self.timestamp.len();
        let episode = self.episodes.len() as i64;
        for i in 0..t {
            self.state.extend(e.state.row(i).iter());
            self.action.extend(e.action.row(i).iter());
            self.state_stats
                .add(e.state.row(i).iter().map(|&x| f64::from(x)));
            self.action_stats
                .add(e.action.row(i).iter().map(|&x| f64::from(x)));
            self.timestamp.push((i as f64 / f64::from(s.fps)) as f32);
            self.frame_index.push(i as i64);
            self.episode_index.push(episode);
            self.task_index.push(task as i64);
        }
        self.episodes.push((e.task.clone(), first, t));
        Ok(())
    }

    /// Finishes the videos, writes the tables and metadata, and renames the dataset into
    /// place (replacing `out` when asked to).
    pub fn finish(mut self) -> Result<ExportSummary, DatasetError> {
        if self.episodes.is_empty() {
            return Err(DatasetError::Request(
                "nothing to write: no episode has any frame".into(),
            ));
        }
        let frames = self.timestamp.len();
        for enc in std::mem::take(&mut self.encoders) {
            let n = enc.finish()?;
            if n != frames {
                return Err(DatasetError::Ffmpeg(format!(
                    "a video got {n} frames, {frames} expected"
                )));
            }
        }
        let _ = std::fs::remove_dir_all(self.tmp.join(".ffmpeg"));
        self.write_data()?;
        self.write_episodes()?;
        self.write_tasks()?;
        self.write_json("meta/info.json", &self.info())?;
        self.write_json("meta/stats.json", &self.stats())?;
        sync_dir(&self.tmp);
        self.commit()?;
        self.finished = true;
        Ok(ExportSummary {
            out: self.out.clone(),
            episodes: self.episodes.len(),
            frames,
            tasks: self.tasks.clone(),
            fps: self.spec.fps,
            video_keys: self.spec.views.iter().map(|v| video_key(v)).collect(),
        })
    }

    fn write_data(&self) -> Result<(), DatasetError> {
        let mut t = Table::default();
        t.push(
            "observation.state",
            Column::ListF32 {
                values: self.state.clone(),
                width: self.spec.state_names.len(),
            },
        );
        t.push(
            "action",
            Column::ListF32 {
                values: self.action.clone(),
                width: self.spec.action_names.len(),
            },
        );
        t.push("timestamp", Column::F32(self.timestamp.clone()));
        t.push("frame_index", Column::I64(self.frame_index.clone()));
        t.push("episode_index", Column::I64(self.episode_index.clone()));
        t.push(
            "index",
            Column::I64((0..self.timestamp.len() as i64).collect()),
        );
        t.push("task_index", Column::I64(self.task_index.clone()));
        t.write(&self.tmp.join(chunk_file("data", "parquet")), Vec::new())
    }

    fn write_episodes(&self) -> Result<(), DatasetError> {
        let n = self.episodes.len();
        let zeros = || Column::I64(vec![0; n]);
        let fps = f64::from(self.spec.fps);
        let mut t = Table::default();
        t.push("episode_index", Column::I64((0..n as i64).collect()));
        t.push(
            "tasks",
            Column::ListStr(self.episodes.iter().map(|e| vec![e.0.clone()]).collect()),
        );
        t.push(
            "length",
            Column::I64(self.episodes.iter().map(|e| e.2 as i64).collect()),
        );
        t.push("data/chunk_index", zeros());
        t.push("data/file_index", zeros());
        t.push(
            "dataset_from_index",
            Column::I64(self.episodes.iter().map(|e| e.1 as i64).collect()),
        );
        t.push(
            "dataset_to_index",
            Column::I64(self.episodes.iter().map(|e| (e.1 + e.2) as i64).collect()),
        );
        for view in &self.spec.views {
            let key = video_key(view);
            t.push(format!("videos/{key}/chunk_index"), zeros());
            t.push(format!("videos/{key}/file_index"), zeros());
            t.push(
                format!("videos/{key}/from_timestamp"),
                Column::F64(self.episodes.iter().map(|e| e.1 as f64 / fps).collect()),
            );
            t.push(
                format!("videos/{key}/to_timestamp"),
                Column::F64(
                    self.episodes
                        .iter()
                        .map(|e| (e.1 + e.2) as f64 / fps)
                        .collect(),
                ),
            );
        }
        t.push("meta/episodes/chunk_index", zeros());
        t.push("meta/episodes/file_index", zeros());
        t.write(
            &self.tmp.join(chunk_file("meta/episodes", "parquet")),
            Vec::new(),
        )
    }

    fn write_tasks(&self) -> Result<(), DatasetError> {
        let mut t = Table::default();
        t.push(
            "task_index",
            Column::I64((0..self.tasks.len() as i64).collect()),
        );
        t.push("task", Column::Str(self.tasks.clone()));
        // pandas metadata, so `pd.read_parquet` makes `task` the index as LeRobot's own
        // tasks.parquet does (LeRobotDataset looks a task's text up as the index label).
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null},
            ],
            "creator": {"library": "mowam", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.0",
        });
        t.write(
            &self.tmp.join("meta/tasks.parquet"),
            vec![("pandas".into(), pandas.to_string())],
        )
    }

    fn info(&self) -> Value {
        let s = &self.spec;
        let mut features = serde_json::Map::new();
        for view in &s.views {
            features.insert(
                video_key(view),
                json!({
                    "dtype": "video",
                    "shape": [s.height, s.width, 3],
                    "names": ["height", "width", "channels"],
                    "info": {
                        "video.height": s.height,
                        "video.width": s.width,
                        "video.codec": VIDEO_CODEC,
                        "video.pix_fmt": "gbrp",
                        "video.is_depth_map": false,
                        "video.fps": s.fps,
                        "video.channels": 3,
                        "has_audio": false,
                    },
                }),
            );
        }
        features.insert(
            "observation.state".into(),
            json!({"dtype": "float32", "shape": [s.state_names.len()], "names": s.state_names}),
        );
        features.insert(
            "action".into(),
            json!({"dtype": "float32", "shape": [s.action_names.len()], "names": s.action_names}),
        );
        features.insert(
            "timestamp".into(),
            json!({"dtype": "float32", "shape": [1], "names": null}),
        );
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(
                k.into(),
                json!({"dtype": "int64", "shape": [1], "names": null}),
            );
        }
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": s.robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.timestamp.len(),
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": s.fps,
            "splits": {"train": format!("0:{}", self.episodes.len())},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features,
        })
    }

    fn stats(&self) -> Value {
        let plain: fn(Vec<f64>) -> Value = |v| json!(v);
        let image: fn(Vec<f64>) -> Value =
            |v| json!(v.into_iter().map(|x| vec![vec![x]]).collect::<Vec<_>>());
        let mut out = BTreeMap::new();
        out.insert(
            "observation.state".to_string(),
            self.state_stats.json(plain),
        );
        out.insert("action".to_string(), self.action_stats.json(plain));
        for (view, m) in self.spec.views.iter().zip(&self.image_stats) {
            out.insert(video_key(view), m.json(image));
        }
        let scalar = |values: &mut dyn Iterator<Item = f64>| {
            let mut m = Moments::new(1);
            for v in values {
                m.add([v]);
            }
            m.json(plain)
        };
        out.insert(
            "timestamp".into(),
            scalar(&mut self.timestamp.iter().map(|&x| f64::from(x))),
        );
        out.insert(
            "frame_index".into(),
            scalar(&mut self.frame_index.iter().map(|&x| x as f64)),
        );
        out.insert(
            "episode_index".into(),
            scalar(&mut self.episode_index.iter().map(|&x| x as f64)),
        );
        out.insert(
            "index".into(),
            scalar(&mut (0..self.timestamp.len()).map(|x| x as f64)),
        );
        out.insert(
            "task_index".into(),
            scalar(&mut self.task_index.iter().map(|&x| x as f64)),
        );
        json!(out)
    }

    fn write_json(&self, rel: &str, value: &Value) -> Result<(), DatasetError> {
        let path = self.tmp.join(rel);
        let text =
            serde_json::to_string_pretty(value).map_err(|e| DatasetError::write(&path, e))?;
        write_synced(&path, text.as_bytes())
    }

    /// Renames the finished directory into place; an existing `out` (replace) is moved aside
    /// first and removed after, or put back if the rename fails.
    fn commit(&self) -> Result<(), DatasetError> {
        let exists = std::fs::symlink_metadata(&self.out).is_ok();
        if exists && !self.replace {
            return Err(DatasetError::Request(format!(
                "{} appeared while the dataset was written; it is left as it is (the new one was discarded)",
                self.out.display()
            )));
        }
        if !exists {
            return std::fs::rename(&self.tmp, &self.out).map_err(|e| {
                DatasetError::write(&self.out, format!("cannot rename into place: {e}"))
            });
        }
        let parent = self.tmp.parent().unwrap_or(Path::new("."));
        let name = self
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let old = unique(parent, &format!(".{name}.old"));
        std::fs::rename(&self.out, &old).map_err(|e| {
            DatasetError::write(&self.out, format!("cannot move the old dataset aside: {e}"))
        })?;
        if let Err(e) = std::fs::rename(&self.tmp, &self.out) {
            let _ = std::fs::rename(&old, &self.out);
            return Err(DatasetError::write(
                &self.out,
                format!("cannot rename into place: {e}"),
            ));
        }
        if std::fs::symlink_metadata(&old).is_ok_and(|m| m.is_dir()) {
            let _ = std::fs::remove_dir_all(&old);
        } else {
            let _ = std::fs::remove_file(&old);
        }
        Ok(())
    }
}

impl Drop for LeRobotWriter {
    fn drop(&mut self) {
        if !self.finished {
            self.encoders.clear();
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

fn check_spec(s: &DatasetSpec) -> Result<(), DatasetError> {
    let bad = |m: String| Err(DatasetError::Request(m));
    if s.fps == 0 {
        return bad("the frame rate must be at least 1 fps (--fps)".into());
    }
    if s.views.is_empty() {
        return bad("a dataset needs at least one camera view".into());
    }
    if s.height == 0 || s.width == 0 || s.height > 8192 || s.width > 8192 {
        return bad(format!(
            "images of {}x{} pixels cannot be encoded",
            s.width, s.height
        ));
    }
    for v in &s.views {
        if v.is_empty()
            || !v
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-".contains(c))
        {
            return bad(format!(
                "camera view {v:?} cannot be a LeRobot feature key (letters, digits, _ and - only)"
            ));
        }
    }
    if s.state_names.is_empty() || s.action_names.is_empty() {
        return bad("state and action need at least one component each".into());
    }
    Ok(())
}

/// Refuses an existing `out` unless `replace`, and one that is not a directory in any case.
pub(crate) fn check_out(out: &Path, replace: bool) -> Result<(), DatasetError> {
    crate::output::check_dir("OUT", out)?;
    if std::fs::symlink_metadata(out).is_ok() {
        if !replace {
            return Err(DatasetError::Request(format!(
                "{} exists; choose a new output directory, or pass --force to replace it (it is replaced only once the new dataset is complete)",
                out.display()
            )));
        }
        if !out.is_dir() {
            return Err(DatasetError::Request(format!(
                "{} exists and is not a directory; --force replaces only a directory",
                out.display()
            )));
        }
    }
    Ok(())
}

/// `dir/<stem>-<pid>-<n>`, a name that does not exist yet.
fn unique(dir: &Path, stem: &str) -> PathBuf {
    let pid = std::process::id();
    (0u32..)
        .map(|n| dir.join(format!("{stem}-{pid}-{n}")))
        .find(|p| std::fs::symlink_metadata(p).is_err())
        .unwrap_or_else(|| dir.join(format!("{stem}-{pid}")))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(|e| DatasetError::write(path, e))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(|e| DatasetError::write(path, e))
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}
