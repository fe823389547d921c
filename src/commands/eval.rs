//! `mowam-run eval`: success rates per task for several candidate counts K, in and out of
//! distribution, and motion accuracy (ADE), through the same closed loop as `run --fast`
//! (virtual time, a fixed inference delay, fixed seeds: the same request gives the same
//! numbers on any machine).

use std::{
    fmt::Write,
    path::PathBuf,
    sync::{
        atomic::{AtomicUsize, Ordering},
        Arc, Mutex,
    },
};

use super::{
    eval_dump::{self, DumpEntry, Recorder},
    eval_select::{selection, Diagnostics, Oracle, Select, SnapshotArm},
};
use crate::{
    bundle::{Bundle, Language},
    engine::{Engine, EngineConfig, Provider},
    pipeline::{self, PipelineConfig, PipelineError, PipelineSpec, Producer, SafetyConfig},
    plan::{PolicySource, PolicySpec},
    policy::{ChunkPolicy, ChunkRequest, Noise, Observation, Policy, PolicyError},
    robot::sim::sim_pair,
    sim::{Perturbation, SimArm, SimConfig},
    tasks::{accuracy, Expert, Task, TaskError, WatchedArm},
};

/// The out-of-distribution scene changes: camera shift, light direction and brightness,
/// object colours (each drawn uniformly in ± this at every reset).
pub const OOD: Perturbation = Perturbation {
    camera_position_m: 0.04,
    light_angle_rad: 0.6,
    brightness: 0.3,
    object_colour: 0.25,
};

/// Expert steps before the second motion probe of an episode (a state mid-way to the goal).
const PROBE_LATE_STEP: u64 = 20;

/// Episodes per row when the command line does not say: enough for a success-rate interval
/// of about ±7 points at 50 % (the headline rows).
pub const DEFAULT_EPISODES: u32 = 200;

/// Which tasks to evaluate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EvalTasks {
    /// Every simulator task the bundle has an instruction for (`--task all`), in
    /// [`Task::ALL`]'s order.
    Bundle,
    /// These, in this order; each must be one of the bundle's instructions.
    Named(Vec<Task>),
}

impl EvalTasks {
    /// `--task` values: instruction texts or short names, or `all` alone.
    pub fn from_names(names: &[String]) -> Result<Self, TaskError> {
        if names.iter().any(|n| n == "all") {
            if names.len() > 1 {
                return Err(TaskError::Request(
                    "--task all already means every task of the bundle; give it alone".into(),
                ));
            }
            return Ok(EvalTasks::Bundle);
        }
        names
            .iter()
            .map(|n| Task::parse(n))
            .collect::<Result<_, _>>()
            .map(EvalTasks::Named)
    }

    /// The tasks for `bundle`: for [`EvalTasks::Bundle`], those whose text is exactly one of
    /// its instructions (an instruction that is no simulator task is skipped); an error if
    /// there are none.
    pub fn resolve(&self, bundle: &Bundle) -> Result<Vec<Task>, TaskError> {
        match self {
            EvalTasks::Named(tasks) => Ok(tasks.clone()),
            EvalTasks::Bundle => {
                let tasks: Vec<Task> = Task::ALL
                    .into_iter()
                    .filter(|t| bundle.instruction(t.text()).is_some())
                    .collect();
                if tasks.is_empty() {
                    let known: Vec<String> = Task::ALL
                        .iter()
                        .map(|t| format!("{:?}", t.text()))
                        .collect();
                    return Err(TaskError::Request(format!(
                        "--task all: {} has no instruction that is a simulator task; it lists: {}; the simulator's tasks are: {}",
                        bundle.manifest.name,
                        bundle.instruction_list(),
                        known.join(", ")
                    )));
                }
                Ok(tasks)
            }
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// Tasks.
    pub tasks: EvalTasks,
    /// Episodes per task, K and scene set ([`DEFAULT_EPISODES`] on the command line).
    pub episodes: u32,
    /// Episodes run at once, each worker with its own policies; `None`: one per CPU core for
    /// the local policy on the CPU, else 1. At most the number of episodes. The results do
    /// not depend on it.
    pub jobs: Option<usize>,
    /// Candidate counts to compare.
    pub candidates: Vec<usize>,
    /// Also run the perturbed (out-of-distribution) scenes.
    pub ood: bool,
    /// Episode i uses scene seed `seed + i` (the same scenes for every K).
    pub seed: u64,
    /// Inference delay assumed in virtual time (control steps; 0 = synchronous, as the paper
    /// executes).
    pub delay_steps: u32,
    /// How consecutive chunks join (the paper's setting is `switch` with 0 delay).
    pub transition: crate::pipeline::Transition,
    /// How the candidate that runs is chosen, one row set per entry (K = 1 rows run once).
    pub select: Vec<Select>,
    /// Write the results as JSON here.
    pub json: Option<PathBuf>,
    /// Write every chunk the oracle scored (K > 1) as a verifier training record into this
    /// new or empty directory ([`eval_dump`]; needs `delay_steps` 0).
    pub dump_candidates: Option<PathBuf>,
    /// Where chunks come from (the same scenes and noise either way).
    pub policy: crate::plan::PolicySpec,
}

/// Results for one task, scene set and K.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalRow {
    /// Instruction.
    pub task: String,
    /// `id` or `ood`.
    pub set: &'static str,
    /// Candidates per chunk.
    pub candidates: usize,
    /// How the candidate that ran was chosen (`verifier`, `first`, `random`, `oracle`; all
    /// the same for K = 1).
    pub select: &'static str,
    /// Mean over chunks of Spearman's correlation between the verifier's scores and the
    /// candidates' outcomes on a copy of the simulator (K > 1 with a verifier).
    pub verifier_spearman: Option<f64>,
    /// Share of candidate pairs with different outcomes the verifier ordered right.
    pub verifier_pair_auc: Option<f64>,
    /// Chunks behind `verifier_spearman`.
    pub scored_chunks: u32,
    /// Episodes run.
    pub episodes: u32,
    /// Episodes whose success test held at some tick.
    pub successes: u32,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95 % Wilson score interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Success per episode, in scene order (episode i is scene seed `seed + i` in every row).
    pub outcomes: Vec<bool>,
    /// McNemar's exact test against the row of the same task and scenes with the first K
    /// asked for (`None` for that row itself).
    pub paired: Option<Paired>,
    /// Median over episodes of the best progress: closest approach to the reach point,
    /// furthest push toward +y, or highest lift (m).
    pub median_best_progress_m: f64,
    /// Mean tick of first success over successful episodes.
    pub mean_success_tick: Option<f64>,
    /// ADE (px) of the predicted motion vs the executed keypoints, mean over probes.
    pub motion_ade_px: f64,
    /// ADE (px) of the actions projected through the camera vs the executed keypoints.
    pub action_proj_ade_px: f64,
    /// Motion probes averaged (two per episode).
    pub probes: u32,
    /// Share of chunks that reused the previous chunk's encoder pass (`--encoder-reuse`);
    /// `None` when reuse is off.
    pub encoder_reused_share: Option<f64>,
}

/// The selection label of a K = 1 row (every rule picks the only candidate).
const ANY: &str = "any";

/// A paired comparison of two rows on the same scenes.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Paired {
    /// K of the row compared against.
    pub against_candidates: usize,
    /// Scenes this row solved and the other did not.
    pub only_this: u32,
    /// Scenes the other row solved and this one did not.
    pub only_other: u32,
    /// Two-sided exact McNemar p-value.
    pub p_value: f64,
}

/// Fills each row's paired test against the row of its task and scene set with `k_ref`.
fn pair_rows(rows: &mut [EvalRow], k_ref: usize) {
    let refs: Vec<(String, &'static str, &'static str, Vec<bool>)> = rows
        .iter()
        .filter(|r| r.candidates == k_ref)
        .map(|r| (r.task.clone(), r.set, r.select, r.outcomes.clone()))
        .collect();
    for r in rows.iter_mut().filter(|r| r.candidates != k_ref) {
        // Against the same selection at k_ref, or the single K = 1 row.
        if let Some((_, _, _, other)) = refs
            .iter()
            .find(|(t, s, sel, _)| *t == r.task && *s == r.set && (*sel == r.select || *sel == ANY))
        {
            let (only_this, only_other, p_value) =
                crate::tasks::stats::mcnemar_exact(&r.outcomes, other);
            r.paired = Some(Paired {
                against_candidates: k_ref,
                only_this,
                only_other,
                p_value,
            });
        }
    }
}

fn observe(sim: &mut SimArm) -> Result<Observation, TaskError> {
    let mut images = ndarray::Array4::<u8>::zeros((
        sim.config().views.len(),
        sim.config().height,
        sim.config().width,
        3,
    ));
    let buf = images
        .as_slice_mut()
        .ok_or_else(|| TaskError::Request("image buffer not contiguous".into()))?;
    sim.render(buf)?;
    Ok(Observation {
        images,
        state: ndarray::Array1::from(sim.state().to_vec()),
    })
}

/// One chunk from `sim`'s current state, executed open loop on a copy of the sim: ADE of
/// the predicted motion and of the projected actions against the executed keypoints.
fn probe(
    policy: &mut dyn ChunkPolicy,
    lang: &Language,
    k: usize,
    seed: u64,
    sim: &SimArm,
    view: usize,
) -> Result<(f64, f64), crate::Error> {
    let mut sim = sim.clone();
    let obs = observe(&mut sim)?;
    let chunk = policy.chunk(&ChunkRequest {
        obs: &obs,
        lang,
        candidates: k,
        noise: &Noise::Seeded(seed),
        guidance: None,
        step: 0,
    })?;
    if chunk.motion.shape()[1] == 0 {
        // A server that gives actions only: there is no motion to score.
        return Ok((f64::NAN, f64::NAN));
    }
    let now = sim.keypoints()[view];
    let camera = sim
        .camera(view)
        .ok_or_else(|| TaskError::Request(format!("the sim has no view {view}")))?;
    let (tcp, width) = (sim.tcp_pose(), sim.gripper_width());
    let motion: Vec<[f32; 10]> = (0..chunk.motion.shape()[0])
        .map(|t| std::array::from_fn(|c| chunk.motion[[t, 0, c]]))
        .collect();
    let actions: Vec<[f32; 7]> = chunk
        .action
        .rows()
        .into_iter()
        .map(|r| std::array::from_fn(|c| r[c]))
        .collect();
    let mut executed = Vec::with_capacity(actions.len());
    for a in &actions {
        sim.apply_action(a).map_err(TaskError::from)?;
        executed.push(accuracy::as_triple(&sim.keypoints()[view]));
    }
    let predicted = accuracy::keypoints_from_motion(&now, &motion);
    let projected = accuracy::keypoints_from_actions(&tcp, width, &actions, sim.dt(), &camera);
    Ok((
        accuracy::ade(&predicted, &executed),
        accuracy::ade(&projected, &executed),
    ))
}

/// One row's scenes and selection.
struct RowPlan {
    /// Index into the resolved tasks.
    task: usize,
    set: &'static str,
    config: SimConfig,
    k: usize,
    select: Select,
}

/// What one episode gave, reduced into its row in seed order.
struct EpisodeResult {
    done_tick: Option<u64>,
    best_progress: f64,
    /// (motion ADE, Action-Proj. ADE) of each probe with both finite, in probe order.
    probes: Vec<(f64, f64)>,
    diag: Diagnostics,
    /// The episode's `--dump-candidates` file, when it wrote one.
    dump: Option<DumpEntry>,
    /// Chunks produced, and how many of them reused an encoder pass.
    chunks: (u32, u32),
}

/// Counts the chunks a policy produces and those that reused an encoder pass.
struct CountChunks {
    inner: Box<dyn ChunkPolicy>,
    counts: Arc<Mutex<(u32, u32)>>,
}

impl ChunkPolicy for CountChunks {
    fn check_candidates(&self, k: usize) -> Result<(), PolicyError> {
        self.inner.check_candidates(k)
    }
    fn chunk(&mut self, req: &ChunkRequest<'_>) -> Result<crate::policy::Chunk, PolicyError> {
        let chunk = self.inner.chunk(req)?;
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        c.0 += 1;
        c.1 += u32::from(chunk.timing.encoder_reused);
        Ok(chunk)
    }
    fn actions_to_model(&self, raw: ndarray::ArrayView2<'_, f32>) -> ndarray::Array2<f32> {
        self.inner.actions_to_model(raw)
    }
    fn motion_to_model(
        &self,
        pixels: ndarray::ArrayView3<'_, f32>,
    ) -> Option<ndarray::Array3<f32>> {
        self.inner.motion_to_model(pixels)
    }
}

/// A job's end.
enum Slot {
    Ran(EpisodeResult),
    /// Cut short (Ctrl-C, or a worker's error at an earlier seed): not counted.
    Stopped,
    Failed(crate::Error),
}

/// What every worker reads.
struct Shared<'a> {
    req: &'a EvalRequest,
    source: &'a PolicySource,
    tasks: &'a [Task],
    languages: &'a [Language],
    rows: &'a [RowPlan],
    spec: &'a PipelineSpec,
    /// The view motion ADE is measured in; `None` (an action-only bundle): no probes.
    motion_view: Option<usize>,
}

/// The default `--jobs`: one per core for the local CPU policy. A GPU holds one set of
/// sessions per job and a server limits its clients, so those stay sequential unless asked.
fn default_jobs(req: &EvalRequest, engine_config: &EngineConfig) -> usize {
    match (&req.policy, engine_config.provider) {
        (PolicySpec::Local, Provider::Cpu) => {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        }
        _ => 1,
    }
}

/// Runs the evaluation; returns the table (and writes the JSON when asked).
pub fn run(req: &EvalRequest, mut engine_config: EngineConfig) -> Result<String, crate::Error> {
    req.policy.check_engine(&engine_config)?;
    let reuse = engine_config.encoder_reuse != crate::policy::EncoderReuse::Off;
    let bad = |m: String| crate::Error::from(TaskError::Request(m));
    if matches!(&req.tasks, EvalTasks::Named(t) if t.is_empty())
        || req.episodes == 0
        || req.candidates.is_empty()
        || req.select.is_empty()
        || req.jobs == Some(0)
    {
        return Err(bad(
            "eval needs at least one --task, --episodes of at least 1, at least one K in --candidates, one --select and --jobs of at least 1".into(),
        ));
    }
    // Before any episode runs: the results must have somewhere to go.
    if let Some(path) = &req.json {
        crate::output::check_file("--json", path)?;
    }
    let bundle = Bundle::open(&req.model)?;
    let m = bundle.manifest.clone();
    let tasks = req.tasks.resolve(&bundle)?;
    let mut notes: Vec<String> = Vec::new();
    let motion_view = match m.motion_views().first() {
        None => {
            notes
                .push("motion     none: an action-only bundle, so no motion probes (ADE -)".into());
            None
        }
        Some(v) if v != "agentview" => {
            return Err(bad(format!(
            "motion accuracy needs a fixed camera as the first motion view; this bundle's is {v:?}"
        )))
        }
        Some(v) => Some(
            m.observation
                .views
                .iter()
                .position(|o| o == v)
                .ok_or_else(|| {
                    bad("the bundle's first motion view is not one of its observation views".into())
                })?,
        ),
    };
    let mut languages = Vec::new();
    for task in &tasks {
        let ins = bundle.instruction(task.text()).ok_or_else(|| {
            bad(format!(
                "task {:?} is not an instruction of {}; it lists: {}",
                task.text(),
                m.name,
                bundle.instruction_list()
            ))
        })?;
        languages.push(ins.language.clone());
    }
    for &k in &req.candidates {
        if k == 0 || (k > 1 && m.graphs.verifier.is_none()) {
            return Err(bad(format!(
                "K = {k} cannot run: K must be at least 1, and K > 1 needs a verifier graph"
            )));
        }
    }
    let rate = crate::plan::control_rate(&m, None)?;
    let mut spec = crate::plan::pipeline_spec(
        &bundle,
        rate,
        PipelineConfig {
            simulated_delay_steps: Some(req.delay_steps),
            transition: req.transition,
            ..PipelineConfig::default()
        },
        SafetyConfig::default(),
    )?;
    pipeline::schedule::check_horizons(
        req.delay_steps as usize,
        spec.timing.execute,
        spec.timing.horizon,
    )
    .map_err(|e| crate::Error::from(PipelineError::Config(e)))?;
    if let Some(dir) = &req.dump_candidates {
        eval_dump::prepare(dir, &req.candidates, req.delay_steps)?;
    }
    let scene = crate::plan::sim_config(&bundle, rate, 0, &crate::config::Config::default())?;
    let sets: Vec<(&'static str, Perturbation)> = if req.ood {
        vec![("id", Perturbation::default()), ("ood", OOD)]
    } else {
        vec![("id", Perturbation::default())]
    };
    let mut rows = Vec::new();
    for task in 0..tasks.len() {
        for &(set, perturbation) in &sets {
            for &k in &req.candidates {
                // With one candidate every rule picks it: one row.
                let selects: &[Select] = if k == 1 {
                    &req.select[..1]
                } else {
                    &req.select
                };
                for &select in selects {
                    rows.push(RowPlan {
                        task,
                        set,
                        config: SimConfig {
                            perturbation,
                            ..scene.clone()
                        },
                        k,
                        select,
                    });
                }
            }
        }
    }
    let total = rows.len() * req.episodes as usize;
    let jobs = req
        .jobs
        .unwrap_or_else(|| default_jobs(req, &engine_config))
        .clamp(1, total.max(1));
    if jobs > 1 && engine_config.intra_threads.is_none() {
        // ONNX Runtime has one intra-op pool for the process, shared by every session, and
        // each job's own thread works in it too: jobs + (pool − 1) threads should fit the
        // cores one job's pool would have had.
        let cores = crate::rt::CorePlan::of_process().others.len();
        engine_config.intra_threads = Some((cores + 1).saturating_sub(jobs).max(1));
    }
    let source = match &req.policy {
        PolicySpec::Local => {
            let engine = Engine::load(engine_config)?;
            let k_max = req.candidates.iter().copied().max().unwrap_or(1);
            let placement = super::placement::gpu_check(&bundle, &engine, k_max)?;
            notes.extend(placement.lines().map(str::to_string));
            let mut probe_policy = Policy::load(bundle.clone(), &engine)?;
            if let (Some(&k_max), Some(lang)) = (req.candidates.iter().max(), languages.first()) {
                probe_policy.check_candidates(k_max)?;
                let (io, _) = sim_pair(scene.clone(), req.seed).map_err(TaskError::from)?;
                let obs = observe(&mut io.sim().clone())?;
                crate::profiling::memory::check_candidates_fit(
                    &mut probe_policy,
                    &obs,
                    lang,
                    k_max,
                )?;
            }
            PolicySource::local(bundle.clone(), engine)
        }
        PolicySpec::Remote(remote) => {
            let source = PolicySource::remote(
                bundle.clone(),
                remote.clone(),
                crate::remote::RemoteMonitor::new(),
            );
            let first = tasks.first().map_or("", |t| t.text());
            let probe = crate::remote::RemotePolicy::connect(
                remote,
                &bundle,
                first,
                crate::remote::RemoteMonitor::new(),
            )?;
            if probe.info().mowam.is_none() {
                if req.candidates != [1] {
                    return Err(bad(format!(
                        "{} is not a mowam server (actions only): evaluate it with --candidates 1",
                        remote.url
                    )));
                }
                // Inpainting needs the mowam guidance keys.
                spec.config.transition = crate::pipeline::Transition::Switch;
                notes.push(format!(
                    "policy     {} is not a mowam server: actions only, K = 1, chunks switch, no motion ADE",
                    remote.url
                ));
            }
            source
        }
    };
    // Ctrl-C ends the evaluation after the episodes in progress; the rows so far are reported.
    let _ = crate::record::interrupt_flag();
    let started = std::time::Instant::now();
    let shared = Shared {
        req,
        source: &source,
        tasks: &tasks,
        languages: &languages,
        rows: &rows,
        spec: &spec,
        motion_view,
    };
    let (slots, jobs) = run_jobs(&shared, jobs);
    // The first error in seed order, whatever finished first: the same one for any --jobs.
    let mut per_row: Vec<Vec<EpisodeResult>> = rows.iter().map(|_| Vec::new()).collect();
    let mut cut = vec![false; rows.len()];
    for (j, slot) in slots.into_iter().enumerate() {
        let r = j / req.episodes as usize;
        match slot {
            Some(Slot::Failed(e)) => return Err(e),
            // Only a prefix in seed order counts, so the rows of a task stay paired.
            Some(Slot::Ran(e)) if !cut[r] => per_row[r].push(e),
            Some(Slot::Ran(e)) => {
                // Ran on another worker past the cut: its dump is not counted either, so the
                // directory holds what a sequential run would have written.
                if let (Some(dir), Some(d)) = (&req.dump_candidates, &e.dump) {
                    let _ = std::fs::remove_file(d.path(dir));
                }
                cut[r] = true;
            }
            _ => cut[r] = true,
        }
    }
    let dumped: Vec<DumpEntry> = per_row
        .iter()
        .flatten()
        .filter_map(|e| e.dump.clone())
        .collect();
    let mut rows: Vec<EvalRow> = rows
        .iter()
        .zip(&per_row)
        .filter(|(_, eps)| !eps.is_empty())
        .map(|(plan, eps)| reduce(tasks[plan.task], plan, eps, reuse))
        .collect();
    if let Some(&k_ref) = req.candidates.first() {
        pair_rows(&mut rows, k_ref);
    }
    let interrupted = crate::record::interrupted();
    let mut out = notes.iter().map(|n| format!("{n}\n")).collect::<String>();
    out.push_str(&render(req, &m.name, &rows));
    if interrupted {
        let _ = writeln!(
            out,
            "\nstopped    by interrupt: the rows above hold the episodes that ran"
        );
    }
    let _ = writeln!(
        out,
        "\n{} episodes in {:.0} s wall on {jobs} job{} (virtual time, inference delay fixed at {} steps, {} transition)",
        rows.iter().map(|r| r.episodes).sum::<u32>(),
        started.elapsed().as_secs_f64(),
        if jobs == 1 { "" } else { "s" },
        req.delay_steps,
        spec.config.transition
    );
    if let Some(dir) = &req.dump_candidates {
        let expected = rows.iter().filter(|r| r.candidates > 1).count() * req.episodes as usize;
        let header = dump_header(req, &bundle, &spec);
        eval_dump::write_index(dir, header, &dumped, dumped.len() == expected)?;
        let _ = writeln!(
            out,
            "dumped     {} chunks of {} episodes to {}",
            dumped.iter().map(|d| d.chunks).sum::<usize>(),
            dumped.len(),
            dir.display()
        );
    }
    if let Some(path) = &req.json {
        let doc = serde_json::json!({
            "model": m.name,
            "episodes": req.episodes,
            "jobs": jobs,
            "seed": req.seed,
            "delay_steps": req.delay_steps,
            "transition": spec.config.transition.to_string(),
            "select": req.select,
            "ood_perturbation": {
                "camera_position_m": OOD.camera_position_m,
                "light_angle_rad": OOD.light_angle_rad,
                "brightness": OOD.brightness,
                "object_colour": OOD.object_colour,
            },
            "rows": rows,
            "interrupted": interrupted,
        });
        let text = serde_json::to_string_pretty(&doc).unwrap_or_default();
        crate::output::write_atomic("--json", path, text.as_bytes())?;
        let _ = writeln!(out, "wrote {}", path.display());
    }
    Ok(out)
}

/// Runs every row's episodes (job `j` is row `j / episodes`, episode `j % episodes`) on
/// up to `jobs` workers taking jobs in order; returns each job's end (`None`: never started)
/// and how many workers ran.
fn run_jobs(sh: &Shared<'_>, jobs: usize) -> (Vec<Option<Slot>>, usize) {
    let total = sh.rows.len() * sh.req.episodes as usize;
    let next = AtomicUsize::new(0);
    // The lowest job that failed: later jobs stop, earlier ones finish, so the error reported
    // is the one a sequential run would have hit first.
    let first_failed = AtomicUsize::new(usize::MAX);
    let worker = || work(sh, &next, &first_failed);
    let ends: Vec<Vec<(usize, Slot)>> = if jobs == 1 {
        // Today's sequential run, on this thread.
        vec![worker()]
    } else {
        std::thread::scope(|s| {
            // A worker the system will not start is just one fewer: the results are the same.
            let workers: Vec<_> = (0..jobs)
                .filter_map(|w| {
                    std::thread::Builder::new()
                        .name(format!("mowam-eval-{w}"))
                        .spawn_scoped(s, worker)
                        .ok()
                })
                .collect();
            if workers.is_empty() {
                return vec![worker()];
            }
            workers
                .into_iter()
                .map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        })
    };
    let ran = ends.len();
    let mut slots: Vec<Option<Slot>> = (0..total).map(|_| None).collect();
    for (j, slot) in ends.into_iter().flatten() {
        slots[j] = Some(slot);
    }
    (slots, ran)
}

/// Stops the other workers when this one panics (the panic is passed on at the join).
struct StopOthersOnPanic<'a>(&'a AtomicUsize);

impl Drop for StopOthersOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(0, Ordering::Relaxed);
        }
    }
}

/// One worker: takes the next job until none are left, Ctrl-C, or an earlier job failed.
fn work(sh: &Shared<'_>, next: &AtomicUsize, first_failed: &AtomicUsize) -> Vec<(usize, Slot)> {
    let _guard = StopOthersOnPanic(first_failed);
    let episodes = sh.req.episodes as usize;
    let total = sh.rows.len() * episodes;
    // One probe policy per task and worker (a server is told the instruction when it
    // connects); probes never run through the episode's own producer.
    let mut probes: Vec<Option<Box<dyn ChunkPolicy>>> = sh.tasks.iter().map(|_| None).collect();
    let mut ends = Vec::new();
    while !crate::record::interrupted() {
        let j = next.fetch_add(1, Ordering::Relaxed);
        if j >= total || j > first_failed.load(Ordering::Relaxed) {
            break;
        }
        let row = &sh.rows[j / episodes];
        let i = (j % episodes) as u32;
        let stop = || crate::record::interrupted() || first_failed.load(Ordering::Relaxed) < j;
        let probe_policy = match (&mut probes[row.task], sh.motion_view) {
            (_, None) => Ok(None),
            (Some(p), _) => Ok(Some(p)),
            (empty, _) => sh
                .source
                .open(sh.tasks[row.task].text())
                .map(|p| Some(empty.insert(p))),
        };
        let result = probe_policy.map_err(crate::Error::from).and_then(|p| {
            // Coerced here: a `'static` object behind `&mut` would borrow `probes` for good.
            let p = p.map(|p| -> &mut dyn ChunkPolicy { &mut **p });
            episode(sh, p, row, i, &stop)
        });
        let slot = match result {
            Ok(Some(e)) => Slot::Ran(e),
            Ok(None) | Err(crate::Error::Policy(PolicyError::Interrupted)) => Slot::Stopped,
            Err(e) => {
                first_failed.fetch_min(j, Ordering::Relaxed);
                Slot::Failed(e)
            }
        };
        ends.push((j, slot));
    }
    ends
}

/// Episode `i` of `row`, probing motion with `probe_policy` when there is one; `None` when
/// `stop` cut it short.
fn episode(
    sh: &Shared<'_>,
    probe_policy: Option<&mut dyn ChunkPolicy>,
    row: &RowPlan,
    i: u32,
    stop: &dyn Fn() -> bool,
) -> Result<Option<EpisodeResult>, crate::Error> {
    let (req, spec) = (sh.req, sh.spec);
    let (task, lang, k) = (sh.tasks[row.task], &sh.languages[row.task], row.k);
    let seed = req.seed + u64::from(i);
    // A fresh producer per episode: no inpainting from the previous episode's chunk,
    // and the same noise for episode i whatever ran before it.
    let policy = sh.source.open(task.text())?;
    // The dump takes each chunk's observation where the policy gets it.
    let recorder = (k > 1 && req.dump_candidates.is_some()).then(|| Recorder::new(&spec.dims, k));
    let policy = match &recorder {
        Some(r) => Box::new(r.capture(policy)),
        None => policy,
    };
    let counts = Arc::new(Mutex::new((0u32, 0u32)));
    let policy: Box<dyn ChunkPolicy> = Box::new(CountChunks {
        inner: policy,
        counts: counts.clone(),
    });
    let mut producer = Producer::new(policy, lang.clone(), k, spec.config.transition, seed)?;
    let (io, mut cameras) = sim_pair(row.config.clone(), seed).map_err(TaskError::from)?;

    // Motion probes: at the reset state, and after some expert steps.
    let mut probes = Vec::with_capacity(2);
    if let (Some(probe_policy), Some(view)) = (probe_policy, sh.motion_view) {
        let mut probe_sim = io.sim().clone();
        let mut expert = Expert::new(task, &probe_sim, seed)?;
        for step in 0..=PROBE_LATE_STEP {
            if step == 0 || step == PROBE_LATE_STEP {
                let (a, b) = match probe(probe_policy, lang, k, seed ^ step, &probe_sim, view) {
                    Err(crate::Error::Policy(PolicyError::Interrupted)) => (f64::NAN, f64::NAN),
                    r => r?,
                };
                if a.is_finite() && b.is_finite() {
                    probes.push((a, b));
                }
            }
            let action = expert.act(&probe_sim);
            probe_sim.apply_action(&action).map_err(TaskError::from)?;
        }
    }

    let diag = Arc::new(Mutex::new(Diagnostics::default()));
    let (scratch, monitor) = (
        io.sim().clone(),
        crate::tasks::TaskMonitor::new(task, io.sim())?,
    );
    let (watched, done) = WatchedArm::new(io, task)?;
    let (mut arm, latest) = SnapshotArm::new(watched);
    if k > 1 {
        let oracle = Oracle {
            scratch,
            monitor,
            latest,
            delay: req.delay_steps as usize,
            execute: spec.timing.execute,
        };
        producer = producer.with_selection(selection(
            row.select,
            oracle,
            seed,
            diag.clone(),
            recorder.clone(),
        ));
    }
    // The episode ends at success: the rest would not change the result.
    let result = pipeline::run_fast(
        &mut producer,
        &mut arm,
        &mut cameras,
        spec,
        req.delay_steps,
        task.episode_steps(),
        None,
        |_, _, _, _| {},
        || done.done_tick().is_some() || stop(),
    );
    if stop() {
        // An episode cut short says nothing about the policy: it is not counted.
        return Ok(None);
    }
    result.map_err(|e| match e {
        PipelineError::Policy(p) => crate::Error::from(p),
        other => crate::Error::from(other),
    })?;
    drop(producer);
    let diag = std::mem::take(&mut *diag.lock().unwrap_or_else(|p| p.into_inner()));
    let dump = match (&recorder, &req.dump_candidates) {
        (Some(r), Some(dir)) => {
            let file = eval_dump::file_name(task, row.set, k, row.select.as_str(), seed);
            let chunks = r.write(&dir.join(&file), task.text(), seed)?;
            Some(DumpEntry {
                file,
                task: task.text().to_string(),
                set: row.set,
                candidates: k,
                select: row.select.as_str(),
                seed,
                chunks,
                success: done.done_tick().is_some(),
                success_tick: done.done_tick(),
            })
        }
        _ => None,
    };
    let chunks = *counts.lock().unwrap_or_else(|p| p.into_inner());
    Ok(Some(EpisodeResult {
        done_tick: done.done_tick(),
        best_progress: done.best_progress(),
        probes,
        diag,
        dump,
        chunks,
    }))
}

/// A row from its episodes, in seed order: every sum runs in that order, so the row is the
/// same whichever worker ran which episode.
fn reduce(task: Task, plan: &RowPlan, eps: &[EpisodeResult], reuse: bool) -> EvalRow {
    let ran = eps.len() as u32;
    let outcomes: Vec<bool> = eps.iter().map(|e| e.done_tick.is_some()).collect();
    let successes = outcomes.iter().filter(|&&o| o).count() as u32;
    let ticks: Vec<f64> = eps
        .iter()
        .filter_map(|e| e.done_tick)
        .map(|t| t as f64)
        .collect();
    let mut best: Vec<f64> = eps.iter().map(|e| e.best_progress).collect();
    let (mut motion_ade, mut proj_ade, mut probes) = (0.0, 0.0, 0u32);
    for &(a, b) in eps.iter().flat_map(|e| &e.probes) {
        motion_ade += a;
        proj_ade += b;
        probes += 1;
    }
    let mut d = Diagnostics::default();
    for e in eps {
        d.add(&e.diag);
    }
    let chunks = d.spearman.len() as u32;
    let n = f64::from(probes.max(1));
    EvalRow {
        task: task.text().to_string(),
        set: plan.set,
        candidates: plan.k,
        select: if plan.k == 1 {
            ANY
        } else {
            plan.select.as_str()
        },
        verifier_spearman: (chunks > 0)
            .then(|| d.spearman.iter().fold(0.0, |s, r| s + r) / f64::from(chunks)),
        verifier_pair_auc: (d.pairs > 0).then(|| d.pairs_right / d.pairs as f64),
        scored_chunks: chunks,
        episodes: ran,
        successes,
        success_rate: f64::from(successes) / f64::from(ran.max(1)),
        success_ci95: crate::tasks::stats::wilson95(successes, ran),
        outcomes,
        paired: None,
        median_best_progress_m: median(&mut best),
        mean_success_tick: (!ticks.is_empty())
            .then(|| ticks.iter().sum::<f64>() / ticks.len() as f64),
        motion_ade_px: if probes > 0 { motion_ade / n } else { f64::NAN },
        action_proj_ade_px: if probes > 0 { proj_ade / n } else { f64::NAN },
        probes,
        encoder_reused_share: reuse.then(|| {
            let (all, reused) = eps.iter().fold((0u64, 0u64), |(a, r), e| {
                (a + u64::from(e.chunks.0), r + u64::from(e.chunks.1))
            });
            reused as f64 / all.max(1) as f64
        }),
    }
}

/// What `index.json` says about the whole dump: the bundle, its dims and units, and the
/// evaluation's settings.
fn dump_header(
    req: &EvalRequest,
    bundle: &Bundle,
    spec: &PipelineSpec,
) -> serde_json::Map<String, serde_json::Value> {
    let m = &bundle.manifest;
    let d = &spec.dims;
    let affine: Vec<serde_json::Value> = m.motion.as_ref().map_or(Vec::new(), |mo| {
        (0..d.motion_views)
            .map(|v| {
                let (offset, scale) = mo.affine(v);
                serde_json::json!({ "offset": offset, "scale": scale })
            })
            .collect()
    });
    let doc = serde_json::json!({
        "model": m.name,
        "model_dir": req.model.display().to_string(),
        "views": m.observation.views,
        "height": d.height,
        "width": d.width,
        "state_dim": d.state_dim,
        "action_dim": d.action_dim,
        "horizon": d.horizon,
        "motion_views": m.motion_views(),
        "motion_affine": affine,
        "execute": spec.timing.execute,
        "rate_hz": 1.0 / spec.timing.period.as_secs_f64(),
        "seed": req.seed,
        "episodes_per_row": req.episodes,
        "delay_steps": req.delay_steps,
        "transition": spec.config.transition.to_string(),
        "outcome": "per candidate: the task's staged value after its rows 0..execute played open loop on a copy of the simulator at the observed state (metres; reach: minus the TCP's distance to the reach point; push: the block's displacement toward +y minus half the TCP's distance to its push side; pick: minus the TCP's distance to the grasp point while the cube is not held, 1 + its lift while it is), plus 1000 when the task's success test held during them",
    });
    match doc {
        serde_json::Value::Object(map) => map,
        _ => serde_json::Map::new(),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn render(req: &EvalRequest, name: &str, rows: &[EvalRow]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "eval       {name}, {} episodes per row, scene seeds {}..{}",
        req.episodes,
        req.seed,
        req.seed + u64::from(req.episodes) - 1
    );
    let _ = writeln!(
        s,
        "\n| task | scenes | K | select | success (95 % CI) | paired vs K = {} | verifier ρ / AUC | mean steps to success | median best (m) | motion ADE (px) | Action-Proj. ADE (px) |",
        req.candidates.first().copied().unwrap_or(1)
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let [lo, hi] = r.success_ci95;
        let paired = r.paired.as_ref().map_or("-".to_string(), |p| {
            format!("+{} −{}, p = {:.3}", p.only_this, p.only_other, p.p_value)
        });
        let diag = match (r.verifier_spearman, r.verifier_pair_auc) {
            (Some(rho), Some(auc)) => format!("{rho:.2} / {auc:.2}"),
            _ => "-".to_string(),
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {}/{} ({:.0} %, {:.0}–{:.0} %) | {} | {} | {} | {:.3} | {} | {} |",
            r.task,
            r.set.to_uppercase(),
            r.candidates,
            r.select,
            r.successes,
            r.episodes,
            100.0 * r.success_rate,
            100.0 * lo,
            100.0 * hi,
            paired,
            diag,
            r.mean_success_tick
                .map_or("-".to_string(), |t| format!("{t:.0}")),
            r.median_best_progress_m,
            px(r.motion_ade_px),
            px(r.action_proj_ade_px)
        );
    }
    let reused: Vec<String> = rows
        .iter()
        .filter_map(|r| {
            r.encoder_reused_share
                .map(|x| format!("{} {}: {:.0} %", r.task, r.set.to_uppercase(), 100.0 * x))
        })
        .collect();
    if !reused.is_empty() {
        let _ = writeln!(
            s,
            "\nchunks that reused the previous encoder pass: {}",
            reused.join("; ")
        );
    }
    s
}

/// An ADE in pixels for the table; `-` where nothing was measured (an action-only bundle
/// has no motion to probe).
fn px(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "-".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_all_is_the_bundles_and_stands_alone() {
        let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            EvalTasks::from_names(&names(&["all"])).unwrap(),
            EvalTasks::Bundle
        );
        assert_eq!(
            EvalTasks::from_names(&names(&[
                "reach-red-cube",
                "push the blue block to the left"
            ]))
            .unwrap(),
            EvalTasks::Named(vec![Task::ReachRedCube, Task::PushBlueBlockLeft])
        );
        let e = EvalTasks::from_names(&names(&["all", "reach-red-cube"])).unwrap_err();
        assert!(e.to_string().contains("alone"), "{e}");
        assert!(EvalTasks::from_names(&names(&["stack the cups"])).is_err());
    }
}
