//! What serving a bundle over the network costs, on the committed tiny bundle on this
//! machine's CPU: a chunk from `Policy::infer` in-process against the same chunk through
//! `mowam::remote::server::serve` (in a thread, on 127.0.0.1) and a `RemotePolicy` client —
//! the websocket, msgpack encode/decode both ways, the server's checks and its inference
//! thread hand-off — for K = 1 and K = 4; and 4 clients at once against 1 (the server has one
//! inference thread, so 4 clients share it: throughput, not latency, is the question).
//!
//!     cargo bench --bench serve
//!
//! Besides criterion's report, the run prints a table from its own stopwatch (p50 over the
//! same requests): added latency per request = remote − local, the ratio remote / local, and
//! chunks/s for 4 clients against 1.

use std::{
    path::PathBuf,
    sync::{atomic::AtomicBool, mpsc, Arc},
    time::{Duration, Instant},
};

use criterion::{BenchmarkId, Criterion};
use mowam::{
    bundle::{Bundle, Language},
    engine::{Engine, EngineConfig},
    npz,
    policy::{ChunkPolicy, ChunkRequest, Noise, Observation, Policy},
    remote::{
        server::{self, ServeOptions},
        RemoteMonitor, RemotePolicy, RemoteSpec,
    },
};

const INSTRUCTION: &str = "pick up the red cube";
/// Requests per figure of the summary table (per client for the concurrent ones).
const REQUESTS: usize = 30;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn p50(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// One chunk from any policy, local or remote; `step` is echoed by a mowam server.
fn chunk(p: &mut dyn ChunkPolicy, obs: &Observation, lang: &Language, k: usize, step: u64) {
    p.chunk(&ChunkRequest {
        obs,
        lang,
        candidates: k,
        noise: &Noise::Seeded(1),
        guidance: None,
        step,
    })
    .expect("chunk");
}

/// `clients` connected clients, each doing `per_client` chunks of K = `k` at once: (wall
/// time, every request's latency in ms).
fn concurrent(
    clients: &mut [RemotePolicy],
    obs: &Observation,
    lang: &Language,
    k: usize,
    per_client: usize,
) -> (Duration, Vec<f64>) {
    let started = Instant::now();
    let latencies = std::thread::scope(|s| {
        let handles: Vec<_> = clients
            .iter_mut()
            .map(|c| {
                s.spawn(move || {
                    (0..per_client)
                        .map(|i| {
                            let t = Instant::now();
                            chunk(c, obs, lang, k, i as u64);
                            ms(t.elapsed())
                        })
                        .collect::<Vec<f64>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("client thread"))
            .collect()
    });
    (started.elapsed(), latencies)
}

fn machine() -> String {
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    format!(
        "{}, load average {load}",
        mowam::profiling::sweep::machine_description()
    )
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let mut criterion = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();

    let engine = Engine::load(EngineConfig::default()).expect("ONNX Runtime: run scripts/setup.sh");
    let bundle = Bundle::open(repo().join("models/mowam-tiny")).unwrap();
    let obs = npz::read_observation(&repo().join("models/samples/mowam-tiny-obs.npz")).unwrap();
    let lang = bundle.instruction(INSTRUCTION).unwrap().language.clone();
    let mut local = Policy::load(bundle.clone(), &engine).unwrap();

    // The server, in this process: its own inference thread and sessions.
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel();
    let serving = {
        let (b, e, stop) = (bundle.clone(), engine.clone(), stop.clone());
        let options = ServeOptions {
            listen: "127.0.0.1:0".into(),
            api_key: None,
            max_clients: 8,
            max_message_bytes: 64 << 20,
            candidates: 1,
            seed: 0,
            provider: "cpu".into(),
        };
        std::thread::spawn(move || {
            let bb = b.clone();
            server::serve(
                b,
                move || Policy::load(bb, &e),
                options,
                stop,
                |addr| {
                    let _ = tx.send(addr);
                },
            )
            .expect("serve")
        })
    };
    let addr = rx.recv().expect("the server listens");
    let spec: RemoteSpec = format!("ws://{addr}?timeout_ms=60000").parse().unwrap();
    // Each client's monitor holds the server's `queue_ms` of its replies.
    let monitors: Vec<Arc<RemoteMonitor>> = (0..5).map(|_| RemoteMonitor::new()).collect();
    let connect = |m: &Arc<RemoteMonitor>| {
        RemotePolicy::connect(&spec, &bundle, INSTRUCTION, m.clone()).expect("connect")
    };
    let mut remote = connect(&monitors[4]);
    let mut four: Vec<RemotePolicy> = monitors[..4].iter().map(connect).collect();
    let server_queue_p50 = || {
        let mut q: Vec<f64> = monitors[..4]
            .iter()
            .flat_map(|m| m.take().server_queue_ms)
            .collect();
        p50(&mut q)
    };

    let ks = [1usize, 4];
    let mut group = criterion.benchmark_group("serve/local");
    for &k in &ks {
        group.bench_with_input(BenchmarkId::from_parameter(k), &k, |b, &k| {
            b.iter(|| local.infer(&obs, &lang, k, &Noise::Seeded(1)).unwrap())
        });
    }
    group.finish();
    let mut group = criterion.benchmark_group("serve/remote-1-client");
    let mut step = 0u64;
    for &k in &ks {
        group.bench_with_input(BenchmarkId::from_parameter(k), &k, |b, &k| {
            b.iter(|| {
                step += 1;
                chunk(&mut remote, &obs, &lang, k, step)
            })
        });
    }
    group.finish();
    // Time per chunk with 4 clients busy at once: the inverse of the server's throughput.
    let mut group = criterion.benchmark_group("serve/remote-4-clients-per-chunk");
    for &k in &ks {
        group.bench_with_input(BenchmarkId::from_parameter(k), &k, |b, &k| {
            b.iter_custom(|iters| {
                let per_client = (iters as usize).div_ceil(4);
                let (wall, _) = concurrent(&mut four, &obs, &lang, k, per_client);
                wall.mul_f64(iters as f64 / (4 * per_client) as f64)
            })
        });
    }
    group.finish();
    criterion.final_summary();

    if full {
        // Own stopwatch, same requests on every side, for the ratios.
        let mut rows = vec![];
        let mut throughput = vec![];
        for &k in &ks {
            for _ in 0..3 {
                local.infer(&obs, &lang, k, &Noise::Seeded(1)).unwrap();
                chunk(&mut remote, &obs, &lang, k, 0);
            }
            let mut l: Vec<f64> = (0..REQUESTS)
                .map(|_| {
                    let t = Instant::now();
                    local.infer(&obs, &lang, k, &Noise::Seeded(1)).unwrap();
                    ms(t.elapsed())
                })
                .collect();
            let one = std::slice::from_mut(&mut remote);
            let (wall1, mut r) = concurrent(one, &obs, &lang, k, REQUESTS);
            server_queue_p50(); // forget the criterion runs
            let (wall4, mut r4) = concurrent(&mut four, &obs, &lang, k, REQUESTS);
            let queue = server_queue_p50();
            let (lp, rp) = (p50(&mut l), p50(&mut r));
            rows.push((k, lp, rp));
            let rate1 = REQUESTS as f64 / wall1.as_secs_f64();
            let rate4 = (4 * REQUESTS) as f64 / wall4.as_secs_f64();
            throughput.push((k, rate1, rate4, p50(&mut r4), queue));
        }
        println!(
            "\nserve bench: tiny bundle on the CPU, one server in-process on 127.0.0.1 ({})",
            machine()
        );
        println!(
            "per request, p50 of {REQUESTS}: {:>3} {:>10} {:>11} {:>11} {:>7}",
            "K", "local ms", "remote ms", "added ms", "ratio"
        );
        for (k, lp, rp) in &rows {
            println!(
                "                             {k:>3} {lp:>10.2} {rp:>11.2} {:>+11.2} {:>6.3}x",
                rp - lp,
                rp / lp
            );
        }
        println!(
            "throughput, {REQUESTS} requests per client: {:>3} {:>14} {:>14} {:>8} {:>18} {:>17}",
            "K", "1 client /s", "4 clients /s", "4 vs 1", "4-client p50 ms", "server queue p50"
        );
        for (k, r1, r4, lat4, queue) in &throughput {
            println!(
                "                                     {k:>3} {r1:>14.1} {r4:>14.1} {:>7.2}x {lat4:>18.2} {queue:>14.2} ms",
                r4 / r1
            );
        }
        println!("added = remote − local: websocket + msgpack both ways + the server's checks and hand-off to its inference thread; ratio = remote / local. 4 clients share the server's one inference thread (FIFO), so their requests queue");
    }
    drop(remote);
    drop(four);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let report = serving.join().expect("server thread");
    if full {
        print!("server: {}", report.render());
    }
}
