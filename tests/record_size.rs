//! File size of one minute of a typical run, printed (run with `--nocapture` to see it).
//!
//! 20 Hz control with an observation every step (8 state values), images every 10th observation
//! at 2 views × 64 × 64, a chunk every 10 steps (K = 8, H = 32, A = 7, motion [32, 2, 10]), one
//! executed action per step. Rendered-looking images (smooth shading, a moving box, mild noise)
//! and pure-noise images (the worst case for compression) bound the estimate.

use std::time::Duration;

use mowam::record::{read_back, ActionSource, Images, Record, RecordOptions, Recorder};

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

/// Records one minute and returns the file's size in bytes.
fn one_minute(image_every: u32, pure_noise: bool) -> u64 {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("minute.mcap");
    let options = RecordOptions {
        image_every,
        flush_interval: Duration::from_secs(1),
        ..RecordOptions::default()
    };
    let recorder = Recorder::create(&path, options).unwrap();
    let sender = recorder.sender();
    let mut noise = Noise(0x2545_F491_4F6C_DD1D);
    let steps = 60 * HZ;
    for step in 0..steps {
        let t = step * STEP_NS;
        let phase = step as f32 * 0.05;
        let state: Vec<f32> = (0..8).map(|j| (phase + j as f32).sin()).collect();
        sender
            .record_observation(step, t, &state, vec![(t, step)], || {
                Some(frame(step, &mut noise, pure_noise))
            })
            .unwrap();
        if step % 10 == 0 {
            let chunk_id = step / 10;
            sender
                .try_record(Record::Chunk {
                    chunk_id,
                    obs_step: step,
                    time_ns: t + 30_000_000,
                    candidates: 8,
                    chosen: (chunk_id % 8) as u32,
                    scores: (0..8).map(|k| (phase + k as f32).cos()).collect(),
                    action: (0..32 * 7)
                        .map(|i| (phase + i as f32 * 0.01).sin())
                        .collect(),
                    motion: (0..32 * 2 * 10)
                        .map(|i| 32.0 + (phase + i as f32 * 0.1).sin())
                        .collect(),
                    horizon: 32,
                    action_dim: 7,
                    motion_views: vec!["front".into(), "wrist".into()],
                    latency_ms: 29.5,
                })
                .unwrap();
        }
        let action: Vec<f32> = (0..7).map(|j| (phase + j as f32 * 0.3).sin()).collect();
        let source = ActionSource::Chunk {
            chunk_id: step / 10,
            index: (step % 10) as u32,
        };
        sender
            .try_record(Record::action(step, t + 40_000_000, &action, source).unwrap())
            .unwrap();
        // Give the writer a chance: a real run spreads these over a minute.
        if sender.queued() > 1_000 {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    let msgs = read_back(&path).unwrap();
    let images = msgs
        .iter()
        .filter(|m| m.0.starts_with("/mowam/camera/"))
        .count();
    let expected = steps.div_ceil(u64::from(image_every.max(1))) * 2;
    assert_eq!(images as u64, if image_every == 0 { 0 } else { expected });
    stats.bytes
}

#[test]
fn one_minute_at_20_hz_with_images_every_10th_observation() {
    let rendered = one_minute(10, false);
    let noise = one_minute(10, true);
    let no_images = one_minute(0, false);
    let raw_images = 2 * 120 * u64::from(SIDE * SIDE * 3);
    eprintln!(
        "one minute at 20 Hz, 2×64×64 images every 10th observation: {:.2} MB (rendered-like \
         images), {:.2} MB (pure-noise images), {:.2} MB without images; raw image bytes alone {:.2} MB",
        rendered as f64 / 1e6,
        noise as f64 / 1e6,
        no_images as f64 / 1e6,
        raw_images as f64 / 1e6
    );
    // Base64 costs 4/3 before compression; zstd must at least win that back on noise-free data.
    assert!(no_images < rendered && rendered < noise);
    assert!(noise < 2 * raw_images, "{noise} bytes");
}
