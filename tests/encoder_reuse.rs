//! Encoder reuse (`[runtime] encoder_reuse`) and per-session thread pools on the committed
//! tiny bundle through the real ONNX Runtime: a reused chunk is exactly the chunk its
//! encoder pass would have given, whichever backend runs the graphs, and only when the policy
//! allows it.

mod common;

use common::*;
use mowam::{
    bundle::Bundle,
    engine::{Engine, EngineConfig, IoBindingMode, ThreadPoolMode},
    policy::{Chunk, EncoderReuse, Noise, Observation, Policy},
};
use ndarray::{Array1, Array4};

fn policy(reuse: EncoderReuse, io_binding: IoBindingMode) -> (Policy, Bundle) {
    let engine = Engine::load(EngineConfig {
        encoder_reuse: reuse,
        io_binding,
        ..EngineConfig::default()
    })
    .expect("ONNX Runtime (scripts/setup.sh)");
    let bundle = Bundle::open(tiny()).unwrap();
    (Policy::load(bundle.clone(), &engine).unwrap(), bundle)
}

/// An observation whose images are `fill` everywhere, at the bundle's state offset.
fn obs(bundle: &Bundle, fill: u8) -> Observation {
    let d = bundle.dims;
    Observation {
        images: Array4::from_elem((d.views, d.height, d.width, 3), fill),
        state: Array1::from(bundle.manifest.observation.state_offset.clone()),
    }
}

fn chunk(p: &mut Policy, b: &Bundle, o: &Observation, instruction: usize) -> Chunk {
    p.infer(
        o,
        &b.instructions[instruction].language,
        2,
        &Noise::Seeded(7),
    )
    .unwrap()
}

fn same(a: &Chunk, b: &Chunk) -> bool {
    a.candidates_action == b.candidates_action && a.candidates_motion == b.candidates_motion
}

#[test]
fn every_other_chunk_reuses_the_previous_encoding_exactly() {
    for io in [IoBindingMode::Off, IoBindingMode::On] {
        let (mut fresh, b) = policy(EncoderReuse::Off, io);
        let (mut reusing, _) = policy(EncoderReuse::Every(2), io);
        let (dark, bright) = (obs(&b, 10), obs(&b, 240));
        let from_dark = chunk(&mut fresh, &b, &dark, 0);
        let from_bright = chunk(&mut fresh, &b, &bright, 0);
        assert!(!same(&from_dark, &from_bright), "the image must matter");

        let first = chunk(&mut reusing, &b, &dark, 0);
        assert!(!first.timing.encoder_reused && same(&first, &from_dark));
        // Chunk 2 sees the bright image but denoises against the dark image's keys/values.
        let second = chunk(&mut reusing, &b, &bright, 0);
        assert!(second.timing.encoder_reused, "{io:?}");
        assert_eq!(second.timing.encoder, std::time::Duration::ZERO);
        assert!(same(&second, &from_dark), "{io:?}: reused chunk differs");
        // Chunk 3 runs the encoder again, on what it sees now.
        let third = chunk(&mut reusing, &b, &bright, 0);
        assert!(!third.timing.encoder_reused && same(&third, &from_bright));
        // Another instruction never reuses an encoding of the old one.
        let other = chunk(&mut reusing, &b, &bright, 1);
        assert!(!other.timing.encoder_reused, "{io:?}");
        assert!(same(&other, &chunk(&mut fresh, &b, &bright, 1)));
    }
}

#[test]
fn change_policy_reuses_only_a_close_enough_image() {
    let (mut p, b) = policy(
        EncoderReuse::Change {
            threshold: 0.05,
            max_age: 3,
        },
        IoBindingMode::Off,
    );
    assert!(!chunk(&mut p, &b, &obs(&b, 100), 0).timing.encoder_reused);
    // 5/255 = 0.02 ≤ 0.05: reused; 100/255 = 0.39: runs the encoder.
    assert!(chunk(&mut p, &b, &obs(&b, 105), 0).timing.encoder_reused);
    assert!(!chunk(&mut p, &b, &obs(&b, 200), 0).timing.encoder_reused);
    // A still scene is reused up to max-age chunks in a row.
    let still: Vec<bool> = (0..5)
        .map(|_| chunk(&mut p, &b, &obs(&b, 200), 0).timing.encoder_reused)
        .collect();
    assert_eq!(still, [true, true, true, false, true]);
}

#[test]
fn per_session_pools_give_the_global_pools_chunk() {
    let b = Bundle::open(tiny()).unwrap();
    let mut chunks = Vec::new();
    for mode in [ThreadPoolMode::Global, ThreadPoolMode::PerSession] {
        let engine = Engine::load(EngineConfig {
            thread_pool: mode,
            ..EngineConfig::default()
        })
        .unwrap();
        let mut p = Policy::load(b.clone(), &engine).unwrap();
        chunks.push(chunk(&mut p, &b, &obs(&b, 50), 0));
    }
    assert!(same(&chunks[0], &chunks[1]));
}

#[test]
fn the_command_line_refuses_a_bad_policy_and_serving_with_reuse() {
    let (code, _, err) = run(mowam_run().args(["inspect", "--encoder-reuse", "every:1"]));
    assert_ne!(code, 0);
    assert!(err.contains("every:1") && err.contains("every:N"), "{err}");
    // One served policy answers every client: reuse would mix their observations.
    let (code, _, err) = run(mowam_run().args(["serve", "--model"]).arg(tiny()).args([
        "--listen",
        "127.0.0.1:0",
        "--encoder-reuse",
        "every:2",
    ]));
    assert_ne!(code, 0);
    assert!(
        err.contains("--encoder-reuse every:2 cannot be served"),
        "{err}"
    );
    // A remote policy's encoder is the server's: refused, not ignored, before connecting.
    for cmd in ["run", "eval", "profile"] {
        let mut c = mowam_run();
        c.args([cmd, "--model"]).arg(tiny()).args([
            "--policy",
            "remote:ws://127.0.0.1:9",
            "--encoder-reuse",
            "change:0.02",
        ]);
        if cmd == "eval" {
            c.args(["--task", "all", "--episodes", "1"]);
        }
        let (code, _, err) = run(&mut c);
        assert_ne!(code, 0, "{cmd}");
        assert!(err.contains("needs the local policy"), "{cmd}: {err}");
    }
}
