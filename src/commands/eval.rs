//! `mowam-run eval`: success rates per task for several candidate counts K, in and out of
//! distribution, and motion accuracy (ADE), through the same closed loop as `run --fast`
//! (virtual time, a fixed inference delay, fixed seeds: the same request gives the same
//! numbers on any machine).

use std::{fmt::Write, path::PathBuf};

use super::eval_select::{selection, Diagnostics, Oracle, Select, SnapshotArm};
use crate::{
    bundle::{Bundle, Language},
    engine::{Engine, EngineConfig},
    pipeline::{self, PipelineConfig, PipelineError, PipelineSpec, Producer, SafetyConfig},
    plan::{PolicySource, PolicySpec},
    policy::{ChunkPolicy, ChunkRequest, Noise, Observation, Policy},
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

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// Tasks (each must be one of the bundle's instructions).
    pub tasks: Vec<Task>,
    /// Episodes per task, K and scene set.
    pub episodes: u32,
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
    /// Median over episodes of the best progress: closest approach to the reach point, or
    /// furthest push toward +y (m).
    pub median_best_progress_m: f64,
    /// Mean tick of first success over successful episodes.
    pub mean_success_tick: Option<f64>,
    /// ADE (px) of the predicted motion vs the executed keypoints, mean over probes.
    pub motion_ade_px: f64,
    /// ADE (px) of the actions projected through the camera vs the executed keypoints.
    pub action_proj_ade_px: f64,
    /// Motion probes averaged (two per episode).
    pub probes: u32,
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

/// Runs the evaluation; returns the table (and writes the JSON when asked).
pub fn run(req: &EvalRequest, engine_config: EngineConfig) -> Result<String, crate::Error> {
    let bad = |m: String| crate::Error::from(TaskError::Request(m));
    if req.tasks.is_empty()
        || req.episodes == 0
        || req.candidates.is_empty()
        || req.select.is_empty()
    {
        return Err(bad(
            "eval needs at least one --task, --episodes of at least 1, at least one K in --candidates and one --select".into(),
        ));
    }
    // Before any episode runs: the results must have somewhere to go.
    if let Some(path) = &req.json {
        crate::output::check_file("--json", path)?;
    }
    let bundle = Bundle::open(&req.model)?;
    let m = bundle.manifest.clone();
    let motion_view = m
        .motion
        .views
        .first()
        .and_then(|v| m.observation.views.iter().position(|o| o == v))
        .ok_or_else(|| {
            bad("the bundle's first motion view is not one of its observation views".into())
        })?;
    if m.motion.views.first().map(String::as_str) != Some("agentview") {
        return Err(bad(format!(
            "motion accuracy needs a fixed camera as the first motion view; this bundle's is {:?}",
            m.motion.views.first()
        )));
    }
    let mut languages = Vec::new();
    for task in &req.tasks {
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
    let mut notes: Vec<String> = Vec::new();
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
    let scene = crate::plan::sim_config(&bundle, rate, 0, &crate::config::Config::default())?;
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
            let first = req.tasks.first().map_or("", |t| t.text());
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
    // Ctrl-C ends the evaluation after the episode in progress; the rows so far are reported.
    let _ = crate::record::interrupt_flag();
    let sets: Vec<(&'static str, Perturbation)> = if req.ood {
        vec![("id", Perturbation::default()), ("ood", OOD)]
    } else {
        vec![("id", Perturbation::default())]
    };
    let started = std::time::Instant::now();
    let mut rows = Vec::new();
    for (task, lang) in req.tasks.iter().zip(&languages) {
        // A server is told the instruction when it connects; one probe policy per task.
        let mut probe_policy = source.open(task.text())?;
        for &(set, perturbation) in &sets {
            let config = SimConfig {
                perturbation,
                ..scene.clone()
            };
            for &k in &req.candidates {
                // With one candidate every rule picks it: one row.
                let selects: &[Select] = if k == 1 {
                    &req.select[..1]
                } else {
                    &req.select
                };
                for &select in selects {
                    if crate::record::interrupted() {
                        break;
                    }
                    rows.push(evaluate(
                        req,
                        &source,
                        &mut *probe_policy,
                        *task,
                        lang,
                        set,
                        &config,
                        (k, select),
                        &spec,
                        motion_view,
                    )?);
                }
            }
        }
    }
    rows.retain(|r| r.episodes > 0);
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
        "\n{} episodes in {:.0} s wall (virtual time, inference delay fixed at {} steps, {} transition)",
        rows.iter().map(|r| r.episodes).sum::<u32>(),
        started.elapsed().as_secs_f64(),
        req.delay_steps,
        spec.config.transition
    );
    if let Some(path) = &req.json {
        let doc = serde_json::json!({
            "model": m.name,
            "episodes": req.episodes,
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

#[allow(clippy::too_many_arguments)]
fn evaluate(
    req: &EvalRequest,
    source: &PolicySource,
    probe_policy: &mut dyn ChunkPolicy,
    task: Task,
    lang: &Language,
    set: &'static str,
    config: &SimConfig,
    (k, select): (usize, Select),
    spec: &PipelineSpec,
    motion_view: usize,
) -> Result<EvalRow, crate::Error> {
    let diag = std::sync::Arc::new(std::sync::Mutex::new(Diagnostics::default()));
    let mut successes = 0u32;
    let mut outcomes = Vec::new();
    let mut ticks = Vec::new();
    let mut best = Vec::new();
    let (mut motion_ade, mut proj_ade, mut probes) = (0.0, 0.0, 0u32);
    let mut ran = 0u32;
    for i in 0..req.episodes {
        if crate::record::interrupted() {
            break;
        }
        let seed = req.seed + u64::from(i);
        // A fresh producer per episode: no inpainting from the previous episode's chunk,
        // and the same noise for episode i whatever ran before it.
        let policy = source.open(task.text())?;
        let mut producer = Producer::new(policy, lang.clone(), k, spec.config.transition, seed)?;
        let (io, mut cameras) = sim_pair(config.clone(), seed).map_err(TaskError::from)?;

        // Motion probes: at the reset state, and after some expert steps.
        let mut probe_sim = io.sim().clone();
        let mut expert = Expert::new(task, &probe_sim, seed)?;
        for step in 0..=PROBE_LATE_STEP {
            if step == 0 || step == PROBE_LATE_STEP {
                let (a, b) =
                    match probe(probe_policy, lang, k, seed ^ step, &probe_sim, motion_view) {
                        Err(crate::Error::Policy(crate::policy::PolicyError::Interrupted)) => {
                            (f64::NAN, f64::NAN)
                        }
                        r => r?,
                    };
                if a.is_finite() && b.is_finite() {
                    motion_ade += a;
                    proj_ade += b;
                    probes += 1;
                }
            }
            let action = expert.act(&probe_sim);
            probe_sim.apply_action(&action).map_err(TaskError::from)?;
        }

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
            producer = producer.with_selection(selection(select, task, oracle, seed, diag.clone()));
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
            || done.done_tick().is_some() || crate::record::interrupted(),
        );
        if crate::record::interrupted() {
            // An episode cut short says nothing about the policy: it is not counted.
            break;
        }
        result.map_err(|e| match e {
            PipelineError::Policy(p) => crate::Error::from(p),
            other => crate::Error::from(other),
        })?;
        ran += 1;
        outcomes.push(done.done_tick().is_some());
        if let Some(t) = done.done_tick() {
            successes += 1;
            ticks.push(t as f64);
        }
        best.push(done.best_progress());
    }
    let n = f64::from(probes.max(1));
    let d = diag.lock().map(|d| *d).unwrap_or_default();
    Ok(EvalRow {
        task: task.text().to_string(),
        set,
        candidates: k,
        select: if k == 1 { ANY } else { select.as_str() },
        verifier_spearman: (d.chunks > 0).then(|| d.spearman_sum / f64::from(d.chunks)),
        verifier_pair_auc: (d.pairs > 0).then(|| d.pairs_right / d.pairs as f64),
        scored_chunks: d.chunks,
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
    })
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
            "| {} | {} | {} | {} | {}/{} ({:.0} %, {:.0}–{:.0} %) | {} | {} | {} | {:.3} | {:.2} | {:.2} |",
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
            r.motion_ade_px,
            r.action_proj_ade_px
        );
    }
    s
}
