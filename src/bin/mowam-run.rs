//! `mowam-run`: parses the command line, calls the library, maps errors to exit codes.

use std::{io::Write, path::PathBuf, process::ExitCode};

use clap::{Args, Parser, Subcommand};
use mowam::{
    bundle::Bundle,
    commands::{
        doctor, emulate, engines,
        infer::{self, InferRequest, LanguageChoice},
        inspect,
    },
    config::Config,
    engine::{EngineConfig, Fallback, IoBindingMode, Provider, ThreadPoolMode},
    profiling::Profiler,
};

#[derive(Parser)]
#[command(
    name = "mowam-run",
    version,
    about = "On-robot runtime for MoWAM World Action Models",
    after_help = exit_codes_help()
)]
struct Cli {
    #[command(flatten)]
    runtime: RuntimeArgs,
    /// `run`'s options, for `mowam-run [--model DIR] …` without the word `run`.
    #[command(flatten)]
    run: RunArgs,
    /// Log filter (e.g. `info`, `mowam=debug,ort=warn`); RUST_LOG, when set, wins.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Args)]
struct RuntimeArgs {
    /// TOML config file ([runtime], [model]); flags override it.
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Execution provider for every graph.
    #[arg(long, global = true, value_enum)]
    provider: Option<Provider>,
    /// Run on this provider instead when the requested one cannot run (logged as a warning).
    #[arg(long, global = true, value_enum)]
    fallback: Option<Fallback>,
    /// ONNX Runtime library (file, or folder holding libonnxruntime.so).
    #[arg(long, global = true, value_name = "PATH")]
    ort_lib: Option<PathBuf>,
    /// Threads within an operator.
    #[arg(long, global = true, value_name = "N")]
    intra_threads: Option<usize>,
    /// Threads across operators.
    #[arg(long, global = true, value_name = "N")]
    inter_threads: Option<usize>,
    /// One ONNX Runtime thread pool for the process (default) or one per session.
    #[arg(long, global = true, value_enum)]
    thread_pool: Option<ThreadPoolMode>,
    /// Whether idle pool threads spin before sleeping (default: on, off when --intra-threads
    /// exceeds the non-control cores).
    #[arg(long, global = true, value_name = "BOOL", value_parser = clap::builder::BoolishValueParser::new())]
    spin: Option<bool>,
    /// Skip the encoder on some chunks and reuse the previous keys/values: `off` (default),
    /// `every:N` (it runs on one chunk in N), `change:T[,max-age=N]` (it runs when the images'
    /// mean absolute difference exceeds T of 255, or after N reusing chunks).
    #[arg(long, global = true, value_name = "POLICY", value_parser = parse_encoder_reuse)]
    encoder_reuse: Option<mowam::policy::EncoderReuse>,
    /// GPU index for cuda / tensorrt.
    #[arg(long, global = true, value_name = "N")]
    device_id: Option<i32>,
    /// IoBinding between graphs: auto (on for cuda/tensorrt), on, off.
    #[arg(long, global = true, value_enum)]
    io_binding: Option<IoBindingMode>,
    /// Let TensorRT build missing engines at start-up (minutes on a Jetson) instead of refusing.
    #[arg(long, global = true)]
    allow_engine_build: bool,
    /// TensorRT engine cache root ([runtime.tensorrt] cache_dir).
    #[arg(long, global = true, value_name = "DIR")]
    engine_cache: Option<PathBuf>,
    /// TensorRT float16 kernels ([runtime.tensorrt] fp16).
    #[arg(long, global = true)]
    fp16: bool,
    /// TensorRT bfloat16 kernels ([runtime.tensorrt] bf16).
    #[arg(long, global = true)]
    bf16: bool,
    /// TensorRT int8 kernels ([runtime.tensorrt] int8; needs calibration).
    #[arg(long, global = true)]
    int8: bool,
    /// CUDA graph capture: refused with the reason (buffers change every step; see docs/jetson.md).
    #[arg(long, global = true)]
    cuda_graph: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Drive a robot in closed loop (the default): the built-in simulated arm unless told otherwise.
    Run(RunArgs),
    /// Produce one action chunk from an observation file.
    Infer(InferArgs),
    /// Feed a recording's observations back through the policy and compare the chunks with
    /// the recorded ones: bit-identical with the run's bundle on its machine and provider, or
    /// how another bundle's chunks differ (action ADE, motion ADE, choice agreement).
    Replay(ReplayArgs),
    /// Validate a bundle and describe its graphs, dims and instructions (no ONNX Runtime needed).
    Inspect {
        /// Bundle directory.
        #[arg(long, value_name = "DIR")]
        model: Option<PathBuf>,
    },
    /// Show the ONNX Runtime library found and which execution providers work here.
    Doctor,
    /// TensorRT engines: build them ahead of time so `run` never builds on the control path.
    #[command(subcommand)]
    Engines(EnginesCommand),
    /// Measure chunk and per-stage latency, runtime overhead and peak memory for each K.
    Profile(ProfileArgs),
    /// Emulate the arm's controller (firmware-bridge state machine on the simulated arm) on a
    /// serial device or a new pseudo-terminal, for `run --robot serial:PATH` without hardware.
    EmulateController(EmulateArgs),
    /// Record scripted-expert demonstrations on the simulated arm (schema: docs/dataset.md).
    Collect(CollectArgs),
    /// Write a collect directory or a `run --record` MCAP file as a LeRobot v3.0 dataset
    /// (parquet frames, lossless per-camera videos, metadata; docs/lerobot.md).
    ExportLerobot(ExportLerobotArgs),
    /// Success rates per task for several K, in and out of distribution, and motion ADE, on
    /// the simulated arm in virtual time.
    Eval(EvalArgs),
    /// Serve a bundle over openpi's websocket protocol, for `run --policy remote:` on a
    /// robot or any openpi client (docs/remote-policy.md).
    Serve(ServeArgs),
    /// Cameras: list the V4L2 devices with their formats, sizes and rates (and stable
    /// names), or `check` the configured sources (docs/cameras.md).
    Cameras(CamerasArgs),
}

#[derive(Args)]
struct CamerasArgs {
    #[command(subcommand)]
    what: Option<CamerasCommand>,
}

#[derive(Subcommand)]
enum CamerasCommand {
    /// List the V4L2 capture devices (the default).
    List,
    /// Open every `[cameras.<view>]` source of `--config FILE` (or `--cameras SOURCE` for
    /// every view) for a while and report fps, drops, exposure → buffer latency and the
    /// views' sync spread.
    Check {
        /// Bundle whose views and image size the cameras feed (default: [model] dir, else the
        /// committed mini bundle).
        #[arg(long, value_name = "DIR")]
        model: Option<PathBuf>,
        /// Every view's source (overrides the config's tables).
        #[arg(long, value_name = "SOURCE", value_parser = parse_camera_source)]
        cameras: Option<mowam::camera::SourceSpec>,
        /// How long to watch, seconds.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
}

#[derive(Args)]
struct ServeArgs {
    /// Bundle directory (default: [model] dir, else the committed mini bundle).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Address to listen on (0.0.0.0:PORT for every interface; port 0 picks a free one).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8000")]
    listen: String,
    /// File whose first line is the API key clients must send (`Authorization: Api-Key …`).
    #[arg(long, value_name = "FILE")]
    api_key_file: Option<PathBuf>,
    /// K for requests that do not say (`mowam/candidates`).
    #[arg(long, short = 'k', default_value_t = 1)]
    candidates: usize,
    /// Noise seed base for requests that give none: request n uses SEED + n.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Clients connected at once; more are refused (HTTP 503). Requests of connected
    /// clients queue for the one inference thread.
    #[arg(long, value_name = "N", default_value_t = 4)]
    max_clients: usize,
    /// Largest message a client may send (MiB).
    #[arg(long, value_name = "MIB", default_value_t = 64.0)]
    max_message_mb: f64,
}

#[derive(Args)]
struct EvalArgs {
    /// Bundle directory (default: [model] dir, else the committed mini bundle).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Task (instruction text or short name); repeat for several, or `all`: every simulator
    /// task the bundle has an instruction for.
    #[arg(long, required = true)]
    task: Vec<String>,
    /// Episodes per task, K and scene set (episode i is scene seed --seed + i).
    #[arg(long, default_value_t = mowam::commands::eval::DEFAULT_EPISODES)]
    episodes: u32,
    /// Episodes run at once, each with its own policy (default: one per CPU core for the
    /// local policy on the CPU, 1 on a GPU or with --policy remote:; at most the episode
    /// count). The results are the same for any N.
    #[arg(long, value_name = "N")]
    jobs: Option<usize>,
    /// Candidate counts to compare, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
    candidates: Vec<usize>,
    /// Also evaluate perturbed scenes (camera shift, lighting, colours).
    #[arg(long)]
    ood: bool,
    /// Scene seed of the first episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Inference delay assumed in virtual time, in control steps (0: synchronous, the
    /// paper's setting).
    #[arg(long, value_name = "STEPS", default_value_t = 2)]
    delay_steps: u32,
    /// How consecutive chunks join: `switch` (the paper's), `blend` or `inpaint`.
    #[arg(long, default_value = "inpaint")]
    transition: mowam::pipeline::Transition,
    /// Which candidate runs, comma-separated for several row sets: `verifier`, `first`,
    /// `random`, `oracle` (the best on a copy of the simulator: an upper bound).
    #[arg(long, value_delimiter = ',', default_value = "verifier")]
    select: Vec<mowam::commands::eval_select::Select>,
    /// Also write the results as JSON.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write a verifier training record for every chunk with K > 1 the oracle scored into
    /// DIR (new or empty): the observation the policy encoded, every candidate's motion (px)
    /// and actions, the verifier's scores, the pick and each candidate's oracle outcome; one
    /// .npz per episode and index.json (schema: docs/dataset.md, "Candidate dumps"). Needs
    /// --delay-steps 0.
    #[arg(long, value_name = "DIR")]
    dump_candidates: Option<PathBuf>,
    /// Where chunks come from: `local`, or `remote:ws://HOST:PORT[?…]` (as for `run`).
    #[arg(long, value_parser = parse_policy)]
    policy: Option<mowam::plan::PolicySpec>,
}

#[derive(Args)]
struct CollectArgs {
    /// Task (instruction text or short name such as reach-red-cube); repeat for several, or `all`.
    #[arg(long, required = true)]
    task: Vec<String>,
    /// Episodes per task.
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// Seed of the first episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (new or empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Image side in pixels.
    #[arg(long, default_value_t = 64)]
    size: usize,
    /// Fraction of episodes starting from a random arm position instead of home.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    random_start: f64,
    /// Dataset layout: `npz` (docs/dataset.md, what models/mowam_ref/train.py reads) or
    /// `lerobot` (LeRobot v3.0, docs/lerobot.md).
    #[arg(long, value_enum, default_value_t = mowam::commands::collect::CollectFormat::Npz)]
    format: mowam::commands::collect::CollectFormat,
}

#[derive(Args)]
struct ExportLerobotArgs {
    /// A `collect --out` directory or a `run --record` .mcap file.
    #[arg(value_name = "INPUT")]
    input: PathBuf,
    /// The dataset directory to write (new, unless --force).
    #[arg(value_name = "OUT")]
    out: PathBuf,
    /// Replace OUT if it exists (only once the new dataset is complete).
    #[arg(long)]
    force: bool,
    /// Frames per second (default: the collect rate_hz, or a recording's control rate over
    /// its image interval).
    #[arg(long, value_name = "N")]
    fps: Option<u32>,
    /// The instruction of a recorded run (needed when the recording does not hold it).
    #[arg(long, value_name = "TEXT")]
    task: Option<String>,
}

/// Seconds, or `forever`.
fn parse_duration(s: &str) -> Result<f64, String> {
    if s == "forever" {
        return Ok(f64::INFINITY);
    }
    s.parse::<f64>()
        .ok()
        .filter(|d| d.is_finite())
        .ok_or_else(|| format!("{s:?} is not a number of seconds or `forever`"))
}

fn parse_robot(s: &str) -> Result<mowam::plan::RobotSpec, String> {
    s.parse()
}

fn parse_camera_source(s: &str) -> Result<mowam::camera::SourceSpec, String> {
    s.parse()
}

fn parse_policy(s: &str) -> Result<mowam::plan::PolicySpec, String> {
    s.parse()
        .map_err(|e: mowam::remote::RemoteError| e.to_string())
}

/// Tasks named on the command line (`all` expands to every task).
fn parse_tasks(names: &[String]) -> anyhow::Result<Vec<mowam::tasks::Task>> {
    let mut tasks = Vec::new();
    for n in names {
        if n == "all" {
            tasks.extend(mowam::tasks::Task::ALL);
        } else {
            tasks.push(mowam::tasks::Task::parse(n).map_err(mowam::Error::from)?);
        }
    }
    Ok(tasks)
}

#[derive(Subcommand)]
enum EnginesCommand {
    /// Build and cache every engine of a bundle (TensorRT), with progress.
    Build {
        /// Bundle directory (default: [model] dir).
        #[arg(long, value_name = "DIR")]
        model: Option<PathBuf>,
        /// Largest K the engines accept (default: [runtime.tensorrt] candidates_max, 8).
        #[arg(long, value_name = "K")]
        candidates_max: Option<usize>,
    },
}

#[derive(Args)]
#[command(group = clap::ArgGroup::new("line").required(true).args(["port", "pty"]))]
struct EmulateArgs {
    /// Serial device to attach to (e.g. one end of a null-modem cable).
    #[arg(long, value_name = "PATH")]
    port: Option<PathBuf>,
    /// Create a pseudo-terminal pair and print the path to connect to.
    #[arg(long)]
    pty: bool,
    /// With --pty: keep a symlink at PATH pointing at the pseudo-terminal.
    #[arg(long, value_name = "PATH", requires = "pty")]
    link: Option<PathBuf>,
    /// Line rate of --port (a pseudo-terminal ignores it).
    #[arg(long, default_value_t = mowam::robot::serial::DEFAULT_BAUD)]
    baud: u32,
    /// Controller ticks per second.
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    tick_hz: f64,
    /// State feedback messages per second.
    #[arg(long, value_name = "HZ", default_value_t = 50.0)]
    feedback_hz: f64,
    /// Fault: probability that a byte has a bit flipped, both directions.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    corrupt: f64,
    /// Fault: probability that a frame is lost, both directions.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    drop: f64,
    /// Fault: extra latency of every frame, both directions.
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    delay_ms: f64,
    /// Seed of the scene and the faults.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
}

#[derive(Args, Default, PartialEq)]
struct RunArgs {
    /// Bundle directory (default: [model] dir, else the committed mini bundle).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// `sim`, or `serial:/dev/PATH[?baud=N&timeout_ms=T&give_up_ms=G]` for a controller on
    /// a serial line.
    #[arg(long, value_parser = parse_robot)]
    robot: Option<mowam::plan::RobotSpec>,
    /// Where chunks come from: `local` (the bundle's graphs, here) or
    /// `remote:ws://HOST:PORT[?api_key_file=F&timeout_ms=T&reconnect_ms=R]`, a policy server
    /// (`mowam-run serve`, or openpi's; docs/remote-policy.md).
    #[arg(long, value_parser = parse_policy)]
    policy: Option<mowam::plan::PolicySpec>,
    /// Every view's camera source (overrides `[cameras.<view>]`): `sim`, `replay:FILE.mcap`
    /// (an earlier recording's frames), `v4l2:/dev/PATH` or `gst:PIPELINE ! appsink`
    /// (docs/cameras.md).
    #[arg(long, value_name = "SOURCE", value_parser = parse_camera_source)]
    cameras: Option<mowam::camera::SourceSpec>,
    /// Candidates K per chunk.
    #[arg(long, short = 'k')]
    candidates: Option<usize>,
    /// Instruction text as listed in the bundle (default: its first).
    #[arg(long)]
    instruction: Option<String>,
    /// Episodes (the simulated scene is reset with a new seed for each).
    #[arg(long)]
    episodes: Option<u32>,
    /// Seconds of control per episode, or `forever` (until Ctrl-C / SIGINT / SIGTERM).
    #[arg(long, value_name = "S", value_parser = parse_duration)]
    duration: Option<f64>,
    /// Chunk hand-over: switch, blend or inpaint.
    #[arg(long, value_enum)]
    transition: Option<mowam::pipeline::Transition>,
    /// Record observations, chunks, actions and events to an MCAP file (opens in Foxglove).
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    /// Replace an existing recording file (without it, an existing file is refused).
    #[arg(long)]
    force: bool,
    /// Serve the run live to Foxglove (Open connection → Foxglove WebSocket) on HOST:PORT
    /// (default 127.0.0.1:8765): the recording's channels, with or without --record.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = mowam::record::DEFAULT_LIVE_ADDR)]
    live: Option<String>,
    /// As fast as possible in virtual time (evaluation), instead of real time.
    #[arg(long)]
    fast: bool,
    /// With --fast: inference delay assumed, in control steps (default [pipeline]
    /// simulated_delay_steps, else 2); fixed, so runs repeat exactly on any machine.
    #[arg(long, value_name = "STEPS", requires = "fast")]
    delay_steps: Option<u32>,
    /// Seed for noise and scenes.
    #[arg(long)]
    seed: Option<u64>,
    /// No live progress line.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    profiling: ProfilingArgs,
    /// Use the largest K in 1,2,4,…,32 whose p99 chunk latency fits MS (measured at start-up).
    #[arg(long, value_name = "MS", conflicts_with = "candidates")]
    latency_budget: Option<f64>,
}

#[derive(Args, Default, PartialEq)]
struct ProfilingArgs {
    /// Write a Chrome/Perfetto trace of every stage (open in ui.perfetto.dev).
    #[arg(long, value_name = "FILE.json")]
    trace: Option<PathBuf>,
    /// Profile every ONNX Runtime operator; files go to DIR, the top operators are printed.
    #[arg(long, value_name = "DIR", num_args = 0..=1, default_missing_value = "ort-profile")]
    ort_profile: Option<PathBuf>,
}

#[derive(Args)]
#[command(after_long_help = mowam::profiling::roofline::HELP)]
struct ProfileArgs {
    /// Bundle directory (default: [model] dir, else the committed tiny bundle).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Candidate counts to measure, increasing.
    #[arg(
        long,
        short = 'k',
        value_name = "LIST",
        default_value = "1,2,4,8,16,32"
    )]
    candidates: String,
    /// Measured chunks per K.
    #[arg(long, value_name = "N", default_value_t = 50)]
    iters: usize,
    /// Unmeasured chunks per K before those.
    #[arg(long, value_name = "W", default_value_t = 5)]
    warmup: usize,
    /// Instruction text as listed in the bundle (default: its first).
    #[arg(long)]
    instruction: Option<String>,
    /// Seed for noise and the simulated scene.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the results as JSON.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write latency and memory vs K as an SVG figure.
    #[arg(long, value_name = "FILE.svg")]
    plot: Option<PathBuf>,
    /// Report the largest K whose p99 chunk latency fits MS.
    #[arg(long, value_name = "MS")]
    latency_budget: Option<f64>,
    #[command(flatten)]
    profiling: ProfilingArgs,
    /// No progress lines.
    #[arg(long)]
    quiet: bool,
    /// Profile a policy server's round trips (`remote:ws://HOST:PORT[?…]`, as for `run`)
    /// instead of the local graphs.
    #[arg(long, value_parser = parse_policy)]
    policy: Option<mowam::plan::PolicySpec>,
    /// Another bundle to measure in the same run, after --model (repeat for more): a table
    /// of the bundles side by side and, with --plot, one line per bundle (the cost curve).
    #[arg(long, value_name = "DIR")]
    compare: Vec<PathBuf>,
    /// Time K > 1 of a bundle without a verifier as sampling K candidates and keeping the
    /// first (a run refuses K > 1 there: nothing can choose among them).
    #[arg(long)]
    unverified: bool,
}

#[derive(Args)]
struct InferArgs {
    /// Bundle directory.
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Observation: `images` uint8 [V,H,W,3], `state` float32 [state_dim] (raw units).
    #[arg(long, value_name = "OBS.npz")]
    obs: PathBuf,
    /// Instruction text as listed in the bundle.
    #[arg(long, conflicts_with = "lang")]
    instruction: Option<String>,
    /// Language embedding: float32 [L, D] .npy (or .npz with `lang` and `mask`).
    #[arg(long, value_name = "LANG.npy")]
    lang: Option<PathBuf>,
    /// Candidates K (taken from --noise when given).
    #[arg(long, short = 'k')]
    candidates: Option<usize>,
    /// Initial noise: `action` [K,H,A], `motion` [K,H,Vm,10].
    #[arg(long, value_name = "NOISE.npz")]
    noise: Option<PathBuf>,
    /// Seed for generated noise.
    #[arg(long)]
    seed: Option<u64>,
    /// Where to write the chunk.
    #[arg(long, value_name = "OUT.npz")]
    out: PathBuf,
}

#[derive(Args)]
struct ReplayArgs {
    /// A `run --record` file (recording format 2).
    #[arg(value_name = "RUN.mcap")]
    recording: PathBuf,
    /// Bundle to replay with (default: the one the run used, as recorded).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Also write the report as JSON.
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
}

/// The exit-code table for `--help`, from the list the README's table is checked against.
fn exit_codes_help() -> String {
    let mut s = String::from("Exit codes:");
    for (code, meaning) in mowam::Error::EXIT_CODES {
        s.push_str(&format!("\n  {code:>3}  {meaning}"));
    }
    s
}

fn main() -> ExitCode {
    // clap prints usage errors itself (ignoring a stderr it cannot write) and exits 2.
    let cli = Cli::parse();
    let result = init_tracing(&cli.log).and_then(|profiler| run(cli, &profiler));
    let err = match result.and_then(|report| write_stdout(&report)) {
        Ok(()) => return ExitCode::SUCCESS,
        Err(err) => err,
    };
    let typed = err.downcast_ref::<mowam::Error>();
    // A reader that went away (`| head`) is not a failure: stop quietly, as Unix tools do.
    if typed.is_some_and(mowam::Error::is_broken_pipe) {
        return ExitCode::SUCCESS;
    }
    // Every error the binary makes is typed; anything else is its own argument handling.
    let code = typed.map_or(2, mowam::Error::exit_code);
    // A stderr that cannot be written must not turn the error into a panic: the exit code
    // still says what happened.
    let _ = writeln!(std::io::stderr().lock(), "error: {err:#}");
    ExitCode::from(code as u8)
}

/// Writes the report to standard output; a closed or full stdout is an error, never a panic
/// (`print!` panics on both).
fn write_stdout(text: &str) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())
        .and_then(|()| out.flush())
        .map_err(|e| mowam::Error::Output(e).into())
}

/// Logging to stderr with the user's filter (RUST_LOG wins when set), and the stage profiler
/// (its own filter: the stage spans only, whatever the log level). A filter that does not
/// parse is refused rather than replaced, so asked-for logs are never silently missing.
fn init_tracing(flag: &str) -> anyhow::Result<Profiler> {
    use tracing_subscriber::{layer::SubscriberExt, util::SubscriberInitExt, Layer};
    let (filter, source) = match std::env::var("RUST_LOG") {
        Ok(f) if !f.is_empty() => (f, "RUST_LOG"),
        _ => (flag.to_string(), "--log"),
    };
    let filter = tracing_subscriber::EnvFilter::builder()
        .parse(&filter)
        .map_err(|e| {
            mowam::Error::Usage(format!(
                "{source} {filter:?} is not a log filter ({e}); give a level such as `info`, or directives such as `mowam=debug,ort=warn`"
            ))
        })?;
    let profiler = Profiler::new();
    mowam::profiling::install_global(profiler.clone());
    // A closed or full stderr drops log lines; tracing must not report that on stderr again.
    let logs = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .log_internal_errors(false)
        .with_filter(filter);
    tracing_subscriber::registry()
        .with(logs)
        .with(profiler.layer())
        .init();
    Ok(profiler)
}

/// A request the command line cannot make, as the exit code's "bad input" (2).
fn usage(message: &str) -> anyhow::Error {
    mowam::Error::Usage(message.to_string()).into()
}

fn run(cli: Cli, profiler: &Profiler) -> anyhow::Result<String> {
    let config = match &cli.runtime.config {
        Some(path) => Config::load(path).map_err(mowam::Error::from)?,
        None => Config::default(),
    };
    let engine = engine_config(&cli.runtime, config.runtime.clone());
    let model = |flag: Option<PathBuf>| {
        flag.or_else(|| config.model.dir.clone()).ok_or_else(|| {
            usage("no bundle given: pass --model DIR (or set [model] dir in --config)")
        })
    };
    let command = match cli.command {
        None => Command::Run(cli.run),
        Some(c) if cli.run == RunArgs::default() => c,
        // A run option before another command would be silently ignored: refuse it.
        Some(_) => {
            use clap::CommandFactory;
            Cli::command()
                .error(
                    clap::error::ErrorKind::ArgumentConflict,
                    "run options (such as --model or --robot) before a command belong to `run`; put them after the command they are for",
                )
                .exit()
        }
    };
    match command {
        Command::Run(a) => {
            let model = a
                .model
                .or_else(|| config.model.dir.clone())
                .unwrap_or_else(default_bundle);
            let stop = interrupt_flag()?;
            let req = mowam::commands::run::RunRequest {
                model,
                robot: a
                    .robot
                    .or_else(|| config.robot.kind.clone())
                    .unwrap_or(mowam::plan::RobotSpec::Sim),
                policy: a.policy.unwrap_or_default(),
                cameras: a.cameras,
                candidates: a.candidates.or(config.model.candidates).unwrap_or(1),
                instruction: a.instruction.or_else(|| config.model.instruction.clone()),
                episodes: a.episodes.unwrap_or(1),
                duration_s: a.duration.unwrap_or(10.0),
                transition: a.transition,
                record: a.record,
                force: a.force,
                live: a.live,
                fast: a.fast,
                delay_steps: a.delay_steps,
                seed: a.seed.or(config.model.seed).unwrap_or(0),
                progress: !a.quiet,
                config: config.clone(),
                latency_budget: a.latency_budget,
                trace: a.profiling.trace,
                ort_profile: a.profiling.ort_profile,
            };
            Ok(mowam::commands::run::run(&req, engine, stop)?)
        }
        Command::Profile(a) => {
            let req = mowam::commands::profile::ProfileRequest {
                model: a
                    .model
                    .or_else(|| config.model.dir.clone())
                    .unwrap_or_else(default_bundle),
                candidates: mowam::profiling::parse_candidates(&a.candidates)
                    .map_err(mowam::Error::from)?,
                iters: a.iters,
                warmup: a.warmup,
                instruction: a.instruction.or_else(|| config.model.instruction.clone()),
                seed: a.seed,
                json: a.json,
                plot: a.plot,
                trace: a.profiling.trace,
                ort_profile: a.profiling.ort_profile,
                latency_budget: a.latency_budget,
                progress: !a.quiet,
                policy: a.policy.unwrap_or_default(),
                compare: a.compare,
                unverified: a.unverified,
            };
            Ok(mowam::commands::profile::run(&req, engine, profiler)?)
        }
        Command::Inspect { model: m } => {
            let bundle = Bundle::open(model(m)?).map_err(mowam::Error::from)?;
            Ok(inspect::render(&bundle))
        }
        Command::Doctor => Ok(doctor::run(engine).map_err(mowam::Error::from)?),
        Command::Engines(EnginesCommand::Build {
            model: m,
            candidates_max,
        }) => {
            let req = engines::BuildRequest {
                model: model(m)?,
                candidates_max,
            };
            // Progress only: a stderr that cannot be written must not stop the build.
            Ok(engines::build(&req, engine, &|line| {
                let _ = writeln!(std::io::stderr().lock(), "{line}");
            })?)
        }
        Command::Eval(a) => {
            let req = mowam::commands::eval::EvalRequest {
                model: a
                    .model
                    .or_else(|| config.model.dir.clone())
                    .unwrap_or_else(default_bundle),
                tasks: mowam::commands::eval::EvalTasks::from_names(&a.task)
                    .map_err(mowam::Error::from)?,
                episodes: a.episodes,
                jobs: a.jobs,
                candidates: a.candidates,
                ood: a.ood,
                seed: a.seed,
                delay_steps: a.delay_steps,
                transition: a.transition,
                select: a.select,
                json: a.json,
                dump_candidates: a.dump_candidates,
                policy: a.policy.unwrap_or_default(),
            };
            Ok(mowam::commands::eval::run(&req, engine)?)
        }
        Command::Cameras(a) => {
            let text = match a.what.unwrap_or(CamerasCommand::List) {
                CamerasCommand::List => mowam::commands::cameras::list(),
                CamerasCommand::Check {
                    model,
                    cameras,
                    seconds,
                } => {
                    let model = model
                        .or_else(|| config.model.dir.clone())
                        .unwrap_or_else(default_bundle);
                    let stop = interrupt_flag()?;
                    mowam::commands::cameras::check(
                        &model,
                        &config,
                        cameras.as_ref(),
                        seconds,
                        &stop,
                    )?
                }
            };
            Ok(text)
        }
        Command::Serve(a) => {
            let req = mowam::commands::serve::ServeRequest {
                model: a
                    .model
                    .or_else(|| config.model.dir.clone())
                    .unwrap_or_else(default_bundle),
                listen: a.listen,
                api_key_file: a.api_key_file,
                candidates: a.candidates,
                seed: a.seed,
                max_clients: a.max_clients,
                max_message_mb: a.max_message_mb,
            };
            let stop = interrupt_flag()?;
            Ok(mowam::commands::serve::run(&req, engine, stop, |line| {
                // Flushed per line: whoever waits for "listening on" reads it at once.
                let mut out = std::io::stdout().lock();
                writeln!(out, "{line}").and_then(|()| out.flush())
            })?)
        }
        Command::Collect(a) => {
            let req = mowam::commands::collect::CollectRequest {
                tasks: parse_tasks(&a.task)?,
                episodes: a.episodes,
                seed: a.seed,
                out: a.out,
                size: a.size,
                random_start: a.random_start,
                format: a.format,
            };
            Ok(mowam::commands::collect::run(&req).map_err(mowam::Error::from)?)
        }
        Command::ExportLerobot(a) => {
            let req = mowam::dataset::ExportRequest {
                input: a.input,
                out: a.out,
                force: a.force,
                fps: a.fps,
                task: a.task,
            };
            Ok(mowam::commands::export_lerobot::run(&req).map_err(mowam::Error::from)?)
        }
        Command::EmulateController(a) => {
            let req = emulate::EmulateRequest {
                port: a.port,
                link: a.link,
                baud: a.baud,
                tick_hz: a.tick_hz,
                feedback_hz: a.feedback_hz,
                corrupt: a.corrupt,
                drop: a.drop,
                delay_ms: a.delay_ms,
                seed: a.seed,
                duration_s: a.duration,
            };
            // Options are checked before the handlers go in, so a bad one never waits.
            req.config()?;
            let stop = interrupt_flag()?;
            Ok(emulate::run(&req, &stop, |line| {
                // Flushed per line: whoever waits for "connect with" reads it at once.
                let mut out = std::io::stdout().lock();
                writeln!(out, "{line}").and_then(|()| out.flush())
            })?)
        }
        Command::Replay(a) => {
            let req = mowam::commands::replay::ReplayRequest {
                recording: a.recording,
                model: a.model,
                json: a.json,
            };
            Ok(mowam::commands::replay::run(&req, engine)?)
        }
        Command::Infer(a) => {
            let language = match (a.instruction, a.lang, config.model.instruction.clone()) {
                (Some(text), _, _) => LanguageChoice::Instruction(text),
                (None, Some(path), _) => LanguageChoice::File(path),
                (None, None, Some(text)) => LanguageChoice::Instruction(text),
                (None, None, None) => {
                    return Err(usage(
                        "no language given: pass --instruction TEXT or --lang LANG.npy",
                    ))
                }
            };
            let req = InferRequest {
                model: model(a.model)?,
                obs: a.obs,
                language,
                candidates: a.candidates.or(config.model.candidates),
                noise: a.noise,
                seed: a.seed.or(config.model.seed).unwrap_or(0),
                out: a.out,
            };
            Ok(infer::run(&req, engine)?)
        }
    }
}

/// Ctrl-C and SIGTERM as a flag the command polls.
fn interrupt_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    mowam::record::install_interrupt_flag()
        .map_err(|e| usage(&format!("cannot install the Ctrl-C handler: {e}")))
}

/// The committed mini bundle (trained on the simulated arm), so a bare `mowam-run` in a
/// checkout does a real job.
fn default_bundle() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/mowam-mini")
}

fn parse_encoder_reuse(s: &str) -> Result<mowam::policy::EncoderReuse, String> {
    s.parse()
}

fn engine_config(flags: &RuntimeArgs, mut from_file: EngineConfig) -> EngineConfig {
    if let Some(p) = flags.provider {
        from_file.provider = p;
    }
    if flags.fallback.is_some() {
        from_file.fallback = flags.fallback;
    }
    if flags.ort_lib.is_some() {
        from_file.ort_lib = flags.ort_lib.clone();
    }
    if flags.intra_threads.is_some() {
        from_file.intra_threads = flags.intra_threads;
    }
    if flags.inter_threads.is_some() {
        from_file.inter_threads = flags.inter_threads;
    }
    if let Some(m) = flags.thread_pool {
        from_file.thread_pool = m;
    }
    if flags.spin.is_some() {
        from_file.spin = flags.spin;
    }
    if let Some(r) = flags.encoder_reuse {
        from_file.encoder_reuse = r;
    }
    if let Some(d) = flags.device_id {
        from_file.device_id = d;
    }
    if let Some(m) = flags.io_binding {
        from_file.io_binding = m;
    }
    if flags.engine_cache.is_some() {
        from_file.tensorrt.cache_dir = flags.engine_cache.clone();
    }
    from_file.allow_engine_build |= flags.allow_engine_build;
    from_file.cuda_graph |= flags.cuda_graph;
    from_file.tensorrt.fp16 |= flags.fp16;
    from_file.tensorrt.bf16 |= flags.bf16;
    from_file.tensorrt.int8 |= flags.int8;
    from_file
}
