//! File size and recording CPU of one minute of a typical run, printed (run with
//! `--release -- --nocapture` to see them).
//!
//! 20 Hz control with an observation every step (8 state values), images every 10th observation
//! at 2 views × 64 × 64, a chunk every 10 steps (K = 8, H = 32, A = 7, motion [32, 2, 10]), one
//! executed action per step. Rendered-looking images (smooth shading, a moving box, mild noise)
//! and pure-noise images (the worst case for compression) bound the estimate.

use std::time::Duration;

use mowam::record::{read_back, ActionSource, ChunkInput, Images, Record, RecordOptions, Recorder};

const HZ: u64 = 20;
const STEP_NS: u64 = 1_000_000_000 / HZ;
const SIDE: u32 = 64;

/// Deterministic noise (xorshift), so runs are comparable.
struct Noise(u64);

impl Noise {
    fn next(&mut self) -> u8 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 as u8
    }
}

fn frame(step: u64, noise: &mut Noise, pure_noise: bool) -> Images {
    let side = SIDE as usize;
    let mut data = Vec::with_capacity(2 * side * side * 3);
    let box_x = (step as usize / 2) % side;
    for view in 0..2 {
        for y in 0..side {
            for x in 0..side {
                for c in 0..3 {
                    let v = if pure_noise {
                        noise.next()
                    } else {
                        let inside = (box_x..box_x + 12).contains(&x) && (20..32).contains(&y);
                        let base = if inside {
                            200
                        } else {
                            (x * 2 + y + view * 40 + c * 10) as u8
                        };
                        base.wrapping_add(noise.next() % 4)
                    };
                    data.push(v);
                }
            }
        }
    }
    Images {
        views: vec!["front".into(), "wrist".into()],
        height: SIDE,
        width: SIDE,
        data,
    }
}

/// Process CPU time so far (user + system), ns.
fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec to the valid pointer given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// What a minute records: the same content the JSON recorder (format 1) was measured with, or
/// everything a run records now (every candidate, each chunk's input images).
#[derive(Clone, Copy, PartialEq)]
enum Content {
    AsFormat1,
    Full,
}

/// One minute of records, built before the clock starts.
fn minute_records(image_every: u32, pure_noise: bool, content: Content) -> Vec<Record> {
    let mut noise = Noise(0x2545_F491_4F6C_DD1D);
    let steps = 60 * HZ;
    let mut out = Vec::new();
    for step in 0..steps {
        let t = step * STEP_NS;
        let phase = step as f32 * 0.05;
        let state: Vec<f32> = (0..8).map(|j| (phase + j as f32).sin()).collect();
        let every = u64::from(image_every);
        let images = (every != 0 && step % every == 0).then(|| frame(step, &mut noise, pure_noise));
        out.push(Record::Observation {
            step,
            time_ns: t,
            state: state.clone(),
            frames: vec![(t, step)],
            images,
            keypoints: match content {
                Content::AsFormat1 => vec![],
                Content::Full => vec![
                    ("front".into(), [20.0 + phase, 30.0, 40.0, 30.0, 30.0, 40.0]),
                    ("wrist".into(), [10.0, 50.0, 54.0, 50.0, 32.0, 60.0]),
                ],
            },
        });
        if step % 10 == 0 {
            let chunk_id = step / 10;
            let motion: Vec<f32> = (0..32 * 2 * 10)
                .map(|i| 32.0 + (phase + i as f32 * 0.1).sin())
                .collect();
            let full = content == Content::Full;
            out.push(Record::Chunk {
                chunk_id,
                obs_step: step,
                time_ns: t + 30_000_000,
                candidates: 8,
                chosen: (chunk_id % 8) as u32,
                scores: (0..8).map(|k| (phase + k as f32).cos()).collect(),
                action: (0..32 * 7)
                    .map(|i| (phase + i as f32 * 0.01).sin())
                    .collect(),
                motion: motion.clone(),
                horizon: 32,
                action_dim: 7,
                motion_views: vec!["front".into(), "wrist".into()],
                latency_ms: 29.5,
                candidates_action: if full {
                    (0..8 * 32 * 7)
                        .map(|i| (phase + i as f32 * 0.01).sin())
                        .collect()
                } else {
                    vec![]
                },
                candidates_motion: if full {
                    (0..8).flat_map(|_| motion.iter().copied()).collect()
                } else {
                    vec![]
                },
                noise_seed: chunk_id,
                delay_steps: 3,
                input: full.then(|| ChunkInput {
                    state,
                    frames: vec![(t, step), (t, step)],
                    images: frame(step, &mut noise, pure_noise),
                }),
            });
        }
        let action: Vec<f32> = (0..7).map(|j| (phase + j as f32 * 0.3).sin()).collect();
        let source = ActionSource::Chunk {
            chunk_id: step / 10,
            index: (step % 10) as u32,
        };
        out.push(Record::action(step, t + 40_000_000, &action, source).unwrap());
    }
    out
}

/// Records one minute; returns the file's size in bytes and the CPU the recording cost (the
/// process's, from the first record sent until the file is closed: the writer thread's work,
/// the records being built beforehand).
fn one_minute(image_every: u32, pure_noise: bool, content: Content) -> (u64, u64) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("minute.mcap");
    let options = RecordOptions {
        image_every,
        flush_interval: Duration::from_secs(1),
        channel_capacity: 1 << 16,
        ..RecordOptions::default()
    };
    let records = minute_records(image_every, pure_noise, content);
    let n_images = records
        .iter()
        .filter(|r| {
            matches!(
                r,
                Record::Observation {
                    images: Some(_),
                    ..
                }
            )
        })
        .count();
    let recorder = Recorder::create(&path, options).unwrap();
    let sender = recorder.sender();
    let cpu0 = process_cpu_ns();
    for r in records {
        sender.try_record(r).unwrap();
    }
    let stats = recorder.finish().unwrap();
    let cpu = process_cpu_ns() - cpu0;
    assert_eq!(stats.dropped, 0);
    assert!(stats.writer_cpu_ns > 0 && stats.writer_cpu_ns <= cpu + 20_000_000);
    let msgs = read_back(&path).unwrap();
    let images = msgs
        .iter()
        .filter(|m| m.0.starts_with("/mowam/camera/") && !m.0.ends_with("/annotations"))
        .count();
    assert_eq!(images, n_images * 2);
    (stats.bytes, cpu)
}

#[test]
fn one_minute_at_20_hz_with_images_every_10th_observation() {
    let (rendered, cpu_rendered) = one_minute(10, false, Content::AsFormat1);
    let (noise, cpu_noise) = one_minute(10, true, Content::AsFormat1);
    let (no_images, cpu_none) = one_minute(0, false, Content::AsFormat1);
    let (full, cpu_full) = one_minute(10, false, Content::Full);
    let raw_images = 2 * 120 * u64::from(SIDE * SIDE * 3);
    eprintln!(
        "one minute at 20 Hz, 2×64×64 images every 10th observation: {:.2} MB / {:.0} ms CPU \
         (rendered-like images), {:.2} MB / {:.0} ms (pure-noise images), {:.2} MB / {:.0} ms \
         without images; raw image bytes alone {:.2} MB; with every candidate, keypoints and \
         each chunk's input images (what a run records): {:.2} MB / {:.0} ms",
        rendered as f64 / 1e6,
        cpu_rendered as f64 / 1e6,
        noise as f64 / 1e6,
        cpu_noise as f64 / 1e6,
        no_images as f64 / 1e6,
        cpu_none as f64 / 1e6,
        raw_images as f64 / 1e6,
        full as f64 / 1e6,
        cpu_full as f64 / 1e6,
    );
    assert!(no_images < rendered && rendered < noise && rendered < full);
    // Raw bytes, not base64: zstd cannot make noise smaller, but nothing may inflate it much.
    assert!(noise < raw_images + raw_images / 4, "{noise} bytes");
}
