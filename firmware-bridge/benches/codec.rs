//! Frame codec throughput: encode, decode, and encode+decode of the two messages that
//! dominate the link (a 7-joint setpoint host → controller, a 7-joint state feedback
//! controller → host), against a baseline measured in the same run: a plain copy of the
//! same frame bytes.
//!
//! Run: `cargo bench -p firmware-bridge --bench codec`. Besides criterion's report, the
//! bench prints a summary with the ratio of each path to the memcpy baseline, and names
//! the machine it ran on.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion, Throughput};
use firmware_bridge::controller_to_host::{FaultCode, Mode, StateFeedback, StatusFlags};
use firmware_bridge::host_to_controller::Setpoint;
use firmware_bridge::{
    encode_frame_into, ControllerMessage, Decoder, HostMessage, JointState, JointVector, Message,
    Target, MAX_FRAME,
};

fn setpoint() -> HostMessage {
    let q: JointVector = [0.1, -0.4, 0.25, -1.9, 0.05, 1.6, 0.78]
        .into_iter()
        .collect();
    HostMessage::Setpoint(Setpoint {
        seq: 123_456,
        target_time_us: 9_876_543_210,
        target: Target::Joint(q),
        gripper: 0.04,
    })
}

fn feedback() -> ControllerMessage {
    ControllerMessage::State(StateFeedback {
        seq: 777,
        controller_time_us: 9_876_543_000,
        mode: Mode::Tracking,
        flags: StatusFlags::RATE_LIMITED,
        fault: FaultCode::NONE,
        last_setpoint_seq: 123_455,
        last_heartbeat: 99,
        gripper: 0.039,
        joints: (0..7)
            .map(|i| JointState {
                position: 0.1 * i as f32,
                velocity: -0.01 * i as f32,
            })
            .collect(),
    })
}

fn encode<M: Message>(msg: &M, out: &mut [u8; MAX_FRAME]) -> usize {
    encode_frame_into(msg, out).unwrap()
}

/// Feed one frame through a streaming decoder; returns whether a message came out.
fn decode<M: Message>(rx: &mut Decoder<M>, frame: &[u8]) -> bool {
    let mut ok = false;
    for result in rx.feed(frame) {
        ok |= result.is_ok();
    }
    ok
}

fn memcpy(src: &[u8], dst: &mut [u8; MAX_FRAME]) -> usize {
    dst[..src.len()].copy_from_slice(src);
    src.len()
}

fn bench_message<M: Message>(c: &mut Criterion, name: &str, msg: &M) {
    let mut buf = [0u8; MAX_FRAME];
    let len = encode(msg, &mut buf);
    let frame = buf[..len].to_vec();
    let mut group = c.benchmark_group(format!("codec/{name}"));
    group.throughput(Throughput::Bytes(len as u64));
    group.bench_function("memcpy (baseline)", |b| {
        let mut dst = [0u8; MAX_FRAME];
        b.iter(|| memcpy(black_box(&frame), &mut dst))
    });
    group.bench_function("encode", |b| {
        let mut out = [0u8; MAX_FRAME];
        b.iter(|| encode(black_box(msg), &mut out))
    });
    group.bench_function("decode", |b| {
        let mut rx = Decoder::<M>::new();
        b.iter(|| decode(&mut rx, black_box(&frame)))
    });
    group.bench_function("encode+decode", |b| {
        let mut out = [0u8; MAX_FRAME];
        let mut rx = Decoder::<M>::new();
        b.iter(|| {
            let n = encode(black_box(msg), &mut out);
            decode(&mut rx, &out[..n])
        })
    });
    group.finish();
}

fn criterion_benches(c: &mut Criterion) {
    bench_message(c, "setpoint-7j", &setpoint());
    bench_message(c, "state-7j", &feedback());
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .sample_size(30);
    targets = criterion_benches
}

/// Fastest ns per call of `f` over 11 batches of ~20 ms each (the minimum is the
/// estimate least disturbed by other load on a shared machine).
fn ns_per_call(mut f: impl FnMut() -> usize) -> f64 {
    let mut iters = 1u64;
    loop {
        let start = Instant::now();
        for _ in 0..iters {
            black_box(f());
        }
        if start.elapsed() > Duration::from_millis(20) {
            break;
        }
        iters *= 2;
    }
    let mut samples: Vec<f64> = (0..11)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..iters {
                black_box(f());
            }
            start.elapsed().as_nanos() as f64 / iters as f64
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[0]
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores, {}", std::env::consts::ARCH)
}

fn summary_for<M: Message>(name: &str, msg: &M) {
    let mut buf = [0u8; MAX_FRAME];
    let len = encode(msg, &mut buf);
    let frame = buf[..len].to_vec();
    let mut dst = [0u8; MAX_FRAME];
    let base = ns_per_call(|| memcpy(black_box(&frame), &mut dst));
    let mut out = [0u8; MAX_FRAME];
    let enc = ns_per_call(|| encode(black_box(msg), &mut out));
    let mut rx = Decoder::<M>::new();
    let dec = ns_per_call(|| usize::from(decode(&mut rx, black_box(&frame))));
    let both = ns_per_call(|| {
        let n = encode(black_box(msg), &mut out);
        usize::from(decode(&mut rx, &out[..n]))
    });
    let mbps = |ns: f64| len as f64 / ns * 1e3; // bytes per ns -> MB/s
    println!("{name} ({len}-byte frame):");
    for (label, ns) in [
        ("memcpy (baseline)", base),
        ("encode", enc),
        ("decode", dec),
        ("encode+decode", both),
    ] {
        println!(
            "  {label:<18} {ns:9.1} ns/frame  {:9.1} MB/s  {:7.2} Mframes/s  {:7.1}x memcpy",
            mbps(ns),
            1e3 / ns,
            ns / base
        );
    }
    println!("  encode+decode / encode-only: {:.2}x", both / enc);
}

fn main() {
    benches();
    criterion::Criterion::default()
        .configure_from_args()
        .final_summary();
    println!("\n== firmware-bridge codec summary ({}) ==", machine());
    summary_for("setpoint-7j", &setpoint());
    summary_for("state-7j", &feedback());
}
