//! What the runtime's knobs do to chunk latency on the same graphs: ONNX Runtime's one global
//! thread pool against a pool per session, the pool's size, idle spinning, and encoder reuse.
//!
//! ONNX Runtime's thread pool is fixed once per process, so each configuration runs in a child
//! process (this binary again, `MOWAM_BENCH_CHILD` set). The parent runs every configuration
//! once per round, rounds interleaved, so drift on a shared machine hits all of them alike,
//! and prints each one's mean and p50 chunk latency and CPU time per chunk (every thread of
//! the process: what spinning costs) as ratios to the first configuration. As in a run, the
//! chunks are produced on a worker thread on the non-control cores (all cores but the last),
//! so on a 2-core machine every configuration has one core for inference.
//!
//!     cargo bench --bench chunk_options
//!     MOWAM_BENCH_BUNDLES=models/mowam-tiny MOWAM_BENCH_K=1 cargo bench --bench chunk_options
//!
//! Environment: `MOWAM_BENCH_BUNDLES` (comma-separated bundle dirs, default the mini and tiny
//! bundles), `MOWAM_BENCH_K` (default 1,8), `MOWAM_BENCH_ROUNDS` (default 3),
//! `MOWAM_BENCH_CHUNKS` (measured chunks per child, default 20).

use std::{
    path::PathBuf,
    process::Command,
    time::{Duration, Instant},
};

use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig, ThreadPoolMode},
    policy::{EncoderReuse, Noise, Observation, Policy},
};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

/// One configuration: how the child sets up its engine.
#[derive(Clone)]
struct Setup {
    label: &'static str,
    pool: ThreadPoolMode,
    intra: Option<usize>,
    spin: Option<bool>,
    reuse: &'static str,
}

fn setups() -> Vec<Setup> {
    let s = |label, pool, intra, spin, reuse| Setup {
        label,
        pool,
        intra,
        spin,
        reuse,
    };
    use ThreadPoolMode::{Global, PerSession};
    vec![
        s("global pool (default)", Global, None, None, "off"),
        s("pool per session", PerSession, None, None, "off"),
        s(
            "global, 2 threads, spinning",
            Global,
            Some(2),
            Some(true),
            "off",
        ),
        s(
            "global, 2 threads, no spin",
            Global,
            Some(2),
            Some(false),
            "off",
        ),
        s(
            "per session, 2 threads",
            PerSession,
            Some(2),
            Some(true),
            "off",
        ),
        s("encoder reuse every:2", Global, None, None, "every:2"),
    ]
}

/// Process CPU time (all threads, user + system).
fn process_cpu() -> Duration {
    // SAFETY: getrusage fills the zeroed struct it is given; RUSAGE_SELF needs nothing else.
    let u = unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        libc::getrusage(libc::RUSAGE_SELF, &mut u);
        u
    };
    let tv = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// The child: one configuration, every bundle and K, one line per (bundle, K).
fn child(spec: &str) {
    let setup = setups()
        .into_iter()
        .find(|s| s.label == spec)
        .expect("known setup");
    let engine = Engine::load(EngineConfig {
        thread_pool: setup.pool,
        intra_threads: setup.intra,
        spin: setup.spin,
        encoder_reuse: setup.reuse.parse::<EncoderReuse>().unwrap(),
        ..EngineConfig::default()
    })
    .expect("ONNX Runtime (scripts/setup.sh)");
    let chunks: usize = env_or("MOWAM_BENCH_CHUNKS", "20").parse().unwrap();
    for dir in bundles() {
        let bundle = Bundle::open(&dir).unwrap();
        let mut policy = Policy::load(bundle.clone(), &engine).unwrap();
        let d = bundle.dims;
        let obs = Observation {
            images: ndarray::Array4::from_shape_fn(
                (d.views, d.height, d.width, 3),
                |(v, y, x, c)| ((v * 31 + y * 7 + x * 3 + c * 50) % 256) as u8,
            ),
            state: ndarray::Array1::from(bundle.manifest.observation.state_offset.clone()),
        };
        let lang = &bundle.instructions[0].language;
        for k in ks() {
            if k > 1 && bundle.graph(mowam::bundle::Role::Verifier).is_none() {
                continue;
            }
            for i in 0..3 {
                policy.infer(&obs, lang, k, &Noise::Seeded(i)).unwrap();
            }
            let mut wall = Vec::with_capacity(chunks);
            let cpu0 = process_cpu();
            let t_all = Instant::now();
            for i in 0..chunks {
                let t = Instant::now();
                policy
                    .infer(&obs, lang, k, &Noise::Seeded(i as u64))
                    .unwrap();
                wall.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let total = t_all.elapsed().as_secs_f64() * 1e3;
            let cpu = (process_cpu() - cpu0).as_secs_f64() * 1e3;
            wall.sort_by(|a, b| a.total_cmp(b));
            println!(
                "RESULT\t{}\t{k}\t{:.4}\t{:.4}\t{:.4}\t{:.4}",
                bundle.manifest.name,
                total / chunks as f64,
                wall[wall.len() / 2],
                wall[0],
                cpu / chunks as f64
            );
        }
    }
}

fn bundles() -> Vec<PathBuf> {
    env_or(
        "MOWAM_BENCH_BUNDLES",
        "models/mowam-mini-v3,models/mowam-tiny",
    )
    .split(',')
    .map(|p| repo().join(p.trim()))
    .collect()
}

fn ks() -> Vec<usize> {
    env_or("MOWAM_BENCH_K", "1,8")
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn main() {
    if let Ok(spec) = std::env::var("MOWAM_BENCH_CHILD") {
        // As in a run: inference on a worker thread, on the cores the control core leaves.
        let plan = mowam::rt::CorePlan::of_process();
        return mowam::rt::threads::spawn(
            "mowam-infer",
            mowam::rt::ThreadRole::Worker,
            plan,
            move || child(&spec),
        )
        .expect("inference thread")
        .join()
        .expect("child bench");
    }
    // `cargo bench` passes --bench; `cargo test --benches` runs this once as a smoke test.
    let quick = !std::env::args().any(|a| a == "--bench");
    let rounds: usize = env_or("MOWAM_BENCH_ROUNDS", if quick { "1" } else { "3" })
        .parse()
        .unwrap();
    let me = std::env::current_exe().unwrap();
    // (setup, bundle, K) -> per round: mean, p50, min, cpu per chunk.
    let mut rows: std::collections::BTreeMap<(usize, String, usize), Vec<[f64; 4]>> =
        Default::default();
    for round in 0..rounds {
        for (i, s) in setups().iter().enumerate() {
            let mut c = Command::new(&me);
            c.env("MOWAM_BENCH_CHILD", s.label);
            if quick {
                c.env("MOWAM_BENCH_CHUNKS", "2");
            }
            let out = c.output().expect("child bench");
            assert!(
                out.status.success(),
                "{}: {}",
                s.label,
                String::from_utf8_lossy(&out.stderr)
            );
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                let f: Vec<&str> = line.split('\t').collect();
                if f.first() != Some(&"RESULT") {
                    continue;
                }
                let n = |j: usize| f[j].parse::<f64>().unwrap();
                rows.entry((i, f[1].to_string(), f[2].parse().unwrap()))
                    .or_default()
                    .push([n(3), n(4), n(5), n(6)]);
            }
        }
        eprintln!("round {}/{rounds} done", round + 1);
    }
    let setups = setups();
    println!(
        "\nchunk latency by runtime configuration ({} rounds, interleaved; the median round of each; ratios to \"{}\")",
        rounds, setups[0].label
    );
    println!(
        "{:<28} {:<22} {:>3} {:>9} {:>9} {:>9} {:>10} {:>8} {:>8} {:>8}",
        "configuration",
        "bundle",
        "K",
        "mean ms",
        "p50 ms",
        "min ms",
        "CPU ms/ch",
        "mean ×",
        "p50 ×",
        "CPU ×"
    );
    let median = |v: &[[f64; 4]], j: usize| {
        let mut x: Vec<f64> = v.iter().map(|r| r[j]).collect();
        x.sort_by(|a, b| a.total_cmp(b));
        x[x.len() / 2]
    };
    let keys: Vec<(String, usize)> = rows
        .keys()
        .filter(|(i, _, _)| *i == 0)
        .map(|(_, b, k)| (b.clone(), *k))
        .collect();
    for (b, k) in &keys {
        let base = &rows[&(0, b.clone(), *k)];
        for (i, s) in setups.iter().enumerate() {
            let Some(v) = rows.get(&(i, b.clone(), *k)) else {
                continue;
            };
            let m: Vec<f64> = (0..4).map(|j| median(v, j)).collect();
            let r = |j: usize| m[j] / median(base, j).max(1e-9);
            println!(
                "{:<28} {:<22} {:>3} {:>9.2} {:>9.2} {:>9.2} {:>10.2} {:>8.3} {:>8.3} {:>8.3}",
                s.label,
                b,
                k,
                m[0],
                m[1],
                m[2],
                m[3],
                r(0),
                r(1),
                r(3)
            );
        }
    }
    println!(
        "machine: {}",
        mowam::profiling::sweep::machine_description()
    );
}
