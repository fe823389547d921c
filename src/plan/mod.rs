//! How a run is put together, decided in one place.
//!
//! ```text
//!  RunRequest (flags + config file) ──► RunPlan::new ──► plan::start_up ──► episodes
//!     bundle, robot, K, seed,             timing, pipeline,   ONNX Runtime,       (commands/run)
//!     durations, overrides                safety, sim/twin,   placement, K budget,
//!                                         mode, steps, cores  recording
//! ```
//!
//! Every setting is resolved and checked by [`RunPlan::new`] before ONNX Runtime is loaded;
//! `run`, `eval` and `profile` take their timing, pipeline spec and simulator configuration
//! from the same functions here, so the commands cannot drift apart.

mod cameras;
mod policy;
mod robot;
mod startup;

use std::path::PathBuf;

pub use cameras::{open_source, CameraPlan};
pub use policy::{PolicySource, PolicySpec};
pub use robot::{Connected, RobotSpec};
pub use startup::{
    profile_operators_into, profile_section, start_up, Recording, Started, BUDGET_CANDIDATES,
};

use crate::{
    bundle::{Bundle, Language, Manifest},
    config::Config,
    pipeline::{PipelineConfig, PipelineError, PipelineSpec, SafetyConfig, Timing, Transition},
    rt::CorePlan,
    sim::SimConfig,
};

/// Inference delay assumed in virtual time when nothing else is given (control steps).
pub const DEFAULT_DELAY_STEPS: u32 = 2;

/// What the user asked `run` for: flags over the config file.
#[derive(Debug, Clone)]
pub struct RunRequest {
    /// Bundle directory.
    pub model: PathBuf,
    /// The robot to drive.
    pub robot: RobotSpec,
    /// Where chunks come from.
    pub policy: PolicySpec,
    /// `--cameras SOURCE`: every view from this source (overrides `[cameras.<view>]`).
    pub cameras: Option<crate::camera::SourceSpec>,
    /// Candidates per chunk.
    pub candidates: usize,
    /// Instruction text (default: the bundle's first).
    pub instruction: Option<String>,
    /// Episodes to run.
    pub episodes: u32,
    /// Seconds of control per episode (infinite: until stopped).
    pub duration_s: f64,
    /// Overrides `[pipeline] transition`.
    pub transition: Option<Transition>,
    /// MCAP file to record to (overrides `[record] path`).
    pub record: Option<PathBuf>,
    /// Replace an existing recording file (`--force`); without it one is refused.
    pub force: bool,
    /// Serve the run live to Foxglove on this address (`--live [ADDR]`, overrides
    /// `[record] live`).
    pub live: Option<String>,
    /// Virtual time, as fast as possible (evaluation) instead of real time.
    pub fast: bool,
    /// Inference delay in virtual time (overrides `[pipeline] simulated_delay_steps`).
    pub delay_steps: Option<u32>,
    /// Seed for noise and scenes.
    pub seed: u64,
    /// Print progress while running.
    pub progress: bool,
    /// Robot, safety, pipeline and record settings from the config file.
    pub config: Config,
    /// Pick K as the largest of [`BUDGET_CANDIDATES`] whose p99 chunk latency fits (ms).
    pub latency_budget: Option<f64>,
    /// Chrome/Perfetto trace of every stage.
    pub trace: Option<PathBuf>,
    /// Folder for ONNX Runtime's per-operator profiles.
    pub ort_profile: Option<PathBuf>,
}

impl RunRequest {
    /// A request for `model` with `mowam-run run`'s defaults: the simulated arm, one
    /// candidate, the bundle's first instruction, one 10 s episode in real time, seed 0, no
    /// recording, profiling or budget, no progress line, the default config.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        Self {
            model: model.into(),
            robot: RobotSpec::Sim,
            policy: PolicySpec::Local,
            cameras: None,
            candidates: 1,
            instruction: None,
            episodes: 1,
            duration_s: 10.0,
            transition: None,
            record: None,
            force: false,
            live: None,
            fast: false,
            delay_steps: None,
            seed: 0,
            progress: false,
            config: Config::default(),
            latency_budget: None,
            trace: None,
            ort_profile: None,
        }
    }
}

/// How time passes in a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Real time: four threads, the control thread on absolute deadlines.
    RealTime,
    /// Virtual time, single-threaded: a chunk requested at step `n` arrives at `n + delay`.
    Virtual {
        /// The fixed inference delay (control steps).
        delay_steps: u32,
    },
}

/// Control steps of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Steps {
    /// This many.
    Count(u64),
    /// Until stopped (SIGINT / SIGTERM).
    Forever,
}

impl Steps {
    /// As a step count (`u64::MAX` for ever).
    pub fn count(self) -> u64 {
        match self {
            Steps::Count(n) => n,
            Steps::Forever => u64::MAX,
        }
    }
}

impl std::fmt::Display for Steps {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Steps::Count(n) => write!(f, "{n}"),
            Steps::Forever => f.write_str("until stopped"),
        }
    }
}

/// A run, fully decided: what every episode of `run` is built from.
#[derive(Debug, Clone)]
pub struct RunPlan {
    /// The validated bundle.
    pub bundle: Bundle,
    /// The instruction's embedding.
    pub language: Language,
    /// The instruction's text.
    pub instruction: String,
    /// The robot.
    pub robot: RobotSpec,
    /// Where chunks come from.
    pub policy: PolicySpec,
    /// Where images come from.
    pub cameras: CameraPlan,
    /// Timing, pipeline settings, safety limits, dims, view names and cores.
    pub spec: PipelineSpec,
    /// Control rate (Hz).
    pub rate_hz: f64,
    /// Candidates per chunk (set by the budget at start-up when one is given).
    pub candidates: usize,
    /// Noise seed; episode `e` resets the scene with `seed + e`.
    pub seed: u64,
    /// Episodes.
    pub episodes: u32,
    /// Steps per episode.
    pub steps: Steps,
    /// Real or virtual time.
    pub mode: Mode,
    /// The simulated scene (sim robot) or the twin that renders stand-in images (serial).
    pub sim: SimConfig,
    /// MCAP file to record to.
    pub record: Option<PathBuf>,
    /// Live view address.
    pub live: Option<String>,
    /// Images with every Nth observation, for the file and the live view alike (0: none).
    pub image_every: u32,
    /// Print progress while running.
    pub progress: bool,
    /// `--latency-budget` (ms).
    pub latency_budget: Option<f64>,
    /// `--trace`.
    pub trace: Option<PathBuf>,
    /// `--ort-profile`.
    pub ort_profile: Option<PathBuf>,
}

fn config_err(e: impl Into<String>) -> crate::Error {
    PipelineError::Config(e.into()).into()
}

impl RunPlan {
    /// Resolves and checks everything `req` asks for (bundle, instruction, rate, steps,
    /// safety, pipeline, robot, simulator) without loading ONNX Runtime.
    pub fn new(req: &RunRequest) -> Result<Self, crate::Error> {
        let record = req
            .record
            .clone()
            .or_else(|| req.config.record.path.clone());
        // Values and output paths first: a typo must not cost a bundle check or a run.
        check_outputs(req, record.as_deref())?;
        let bundle = Bundle::open(&req.model)?;
        let (language, instruction) =
            crate::commands::instruction_language(&bundle, req.instruction.as_deref())?;
        let c = &req.config;
        let rate_hz = control_rate(&bundle.manifest, c.robot.rate_hz)?;
        let steps = episode_steps(req, rate_hz)?;
        let mut pipeline = c.pipeline.clone();
        if let Some(t) = req.transition {
            pipeline.transition = t;
        }
        // Named as the user gave it, for the messages.
        let delay_source = match (req.delay_steps, pipeline.simulated_delay_steps) {
            (Some(_), _) => "--delay-steps",
            (None, Some(_)) => "[pipeline] simulated_delay_steps",
            (None, None) => "the default inference delay",
        };
        let delay_steps = req
            .delay_steps
            .or(pipeline.simulated_delay_steps)
            .unwrap_or(DEFAULT_DELAY_STEPS);
        pipeline.simulated_delay_steps = Some(delay_steps);
        let mut spec = pipeline_spec(&bundle, rate_hz, pipeline, c.safety)?;
        spec.robot_role = req.robot.io_role();
        let mode = if req.fast {
            if !req.robot.follows_virtual_time() {
                return Err(config_err(
                    "--fast runs in virtual time, which a real controller cannot follow; drop --fast or use --robot sim",
                ));
            }
            crate::pipeline::schedule::check_horizons(
                delay_steps as usize,
                spec.timing.execute,
                spec.timing.horizon,
            )
            .map_err(|e| config_err(format!("{delay_source} = {delay_steps}: {e}")))?;
            Mode::Virtual { delay_steps }
        } else {
            Mode::RealTime
        };
        let sim = sim_config(&bundle, rate_hz, c.robot.sim_seed.unwrap_or(req.seed), c)?;
        let cameras = CameraPlan::resolve(
            &bundle,
            &c.cameras,
            req.cameras.as_ref(),
            matches!(mode, Mode::Virtual { .. }),
        )?;
        Ok(Self {
            bundle,
            language,
            instruction,
            robot: req.robot.clone(),
            policy: req.policy.clone(),
            cameras,
            spec,
            rate_hz,
            candidates: req.candidates,
            seed: req.seed,
            episodes: req.episodes,
            steps,
            mode,
            sim,
            record,
            live: req.live.clone().or_else(|| c.record.live.clone()),
            image_every: c.record.image_every.unwrap_or(10),
            progress: req.progress,
            latency_budget: req.latency_budget,
            trace: req.trace.clone(),
            ort_profile: req.ort_profile.clone(),
        })
    }
}

/// The control rate: the config's, else the bundle's; must be a positive number of Hz whose
/// period is a representable duration.
pub fn control_rate(manifest: &Manifest, configured: Option<f64>) -> Result<f64, crate::Error> {
    let (rate, key) = match configured {
        Some(r) => (r, "[robot] rate_hz of the config file"),
        None => (manifest.control.rate_hz, "the bundle's [control] rate_hz"),
    };
    // Below 1 mHz a period no longer means control; above 100 kHz no loop here keeps up.
    if !(rate.is_finite() && (1e-3..=1e5).contains(&rate)) {
        return Err(config_err(format!(
            "{key} is {rate:?}; give a control rate between 0.001 and 100000 Hz"
        )));
    }
    Ok(rate)
}

/// Control period and chunk geometry of `manifest` at `rate_hz` (checked by [`control_rate`]).
pub fn timing(manifest: &Manifest, rate_hz: f64) -> Timing {
    Timing {
        period: std::time::Duration::from_secs_f64(1.0 / rate_hz),
        execute: manifest.control.execute,
        horizon: manifest.action.horizon,
    }
}

/// The pipeline spec of `bundle`: timing at `rate_hz`, the given settings, the process's
/// core plan.
pub fn pipeline_spec(
    bundle: &Bundle,
    rate_hz: f64,
    config: PipelineConfig,
    safety: SafetyConfig,
) -> Result<PipelineSpec, crate::Error> {
    safety.validate().map_err(config_err)?;
    let m = &bundle.manifest;
    config
        .validate(m.control.execute, m.action.horizon)
        .map_err(config_err)?;
    Ok(PipelineSpec {
        timing: timing(m, rate_hz),
        config,
        safety,
        dims: bundle.dims,
        views: m.observation.views.clone(),
        motion_views: m.motion_views().to_vec(),
        cores: CorePlan::of_process().clone(),
        robot_role: crate::rt::ThreadRole::Worker,
    })
}

/// The simulator set up for `bundle` (its views and image size) with the config's cameras
/// and state frame, checked.
pub fn sim_config(
    bundle: &Bundle,
    rate_hz: f64,
    seed: u64,
    config: &Config,
) -> Result<SimConfig, crate::Error> {
    let m = &bundle.manifest;
    let sim = SimConfig {
        views: m.observation.views.clone(),
        height: m.observation.height,
        width: m.observation.width,
        rate_hz,
        seed,
        cameras: config.cameras.sim,
        state_frame_base: config.robot.state_frame_base.unwrap_or_default(),
        ..SimConfig::default()
    };
    sim.validate()
        .map_err(|e| config_err(format!("robot config: {e}")))?;
    Ok(sim)
}

/// Checks the run's output paths and `--latency-budget` before any work: each output must
/// be creatable, and an existing recording is replaced only with `--force`.
fn check_outputs(req: &RunRequest, record: Option<&std::path::Path>) -> Result<(), crate::Error> {
    if let Some(ms) = req.latency_budget {
        crate::profiling::check_budget(ms)?;
    }
    if let PolicySpec::Remote(_) = req.policy {
        let local_only = [
            (req.latency_budget.is_some(), "--latency-budget measures K on the local graphs; with a remote policy give --candidates"),
            (req.ort_profile.is_some(), "--ort-profile profiles local ONNX Runtime sessions; with a remote policy profile on the server (mowam-run profile there)"),
        ];
        if let Some((_, why)) = local_only.iter().find(|(set, _)| *set) {
            return Err(config_err(*why));
        }
    }
    if let Some(path) = record {
        crate::output::check_file("--record", path)?;
        if std::fs::metadata(path).is_ok_and(|m| !m.is_file()) {
            return Err(crate::output::OutputError {
                flag: "--record".into(),
                path: path.to_path_buf(),
                problem: "is not a regular file; an MCAP recording is written to a file (its writer seeks back to finish the header), give a file name".into(),
            }
            .into());
        }
        if !req.force && std::fs::symlink_metadata(path).is_ok_and(|m| m.is_file()) {
            return Err(crate::output::OutputError {
                flag: "--record".into(),
                path: path.to_path_buf(),
                problem: "already exists; pass --force to replace it, or choose a new file name"
                    .into(),
            }
            .into());
        }
    }
    if let Some(path) = &req.trace {
        crate::output::check_file("--trace", path)?;
    }
    if let Some(dir) = &req.ort_profile {
        crate::output::check_dir("--ort-profile", dir)?;
    }
    Ok(())
}

fn episode_steps(req: &RunRequest, rate: f64) -> Result<Steps, crate::Error> {
    if req.duration_s.is_nan() || req.duration_s <= 0.0 || req.episodes == 0 {
        return Err(config_err(
            "--duration must be positive (or `forever`) and --episodes at least 1",
        ));
    }
    if req.duration_s.is_infinite() {
        if req.fast {
            return Err(config_err(
                "--duration forever needs real time: in virtual time (--fast) the run would never end; give seconds",
            ));
        }
        if req.episodes > 1 {
            return Err(config_err(
                "--duration forever runs one episode until stopped; drop --episodes",
            ));
        }
        return Ok(Steps::Forever);
    }
    let steps = (req.duration_s * rate).round();
    if !(1.0..1e15).contains(&steps) {
        return Err(config_err(format!(
            "--duration {:?} s at {rate} Hz is {steps:?} control steps; give at least {:?} s (one step) and at most 1e15 steps",
            req.duration_s,
            1.0 / rate
        )));
    }
    Ok(Steps::Count(steps as u64))
}
