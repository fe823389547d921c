//! The renderer and keypoints: objects appear where the camera model puts them, in their
//! colour; fingertips part in the image as the gripper opens; PNG snapshots and timing.

use mowam::sim::{SimArm, SimConfig};
use nalgebra::Point3;
use std::time::Instant;

const OPEN: [f32; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
const CLOSE: [f32; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];

fn pixel(img: &[u8], view: usize, h: usize, w: usize, uv: [f32; 2]) -> [u8; 3] {
    assert!(
        uv[0] >= 0.0 && uv[1] >= 0.0 && (uv[0] as usize) < w && (uv[1] as usize) < h,
        "{uv:?} off screen"
    );
    let (x, y) = (uv[0].floor() as usize, uv[1].floor() as usize);
    let i = ((view * h + y) * w + x) * 3;
    [img[i], img[i + 1], img[i + 2]]
}

/// Whether `px` is `base` (0..=1 RGB) under some single shading factor, to rounding.
fn is_shade_of(px: [u8; 3], base: [f32; 3]) -> bool {
    let k = (0..3).max_by(|&a, &b| base[a].total_cmp(&base[b])).unwrap();
    let s = px[k] as f32 / (255.0 * base[k]);
    (0..3).all(|c| (px[c] as f32 - 255.0 * base[c] * s).abs() <= 2.5)
}

#[test]
fn object_centres_show_the_object_colour() {
    for seed in 0..20 {
        let config = SimConfig {
            views: vec!["agentview".into()],
            height: 96,
            width: 96,
            seed,
            ..SimConfig::default()
        };
        let mut sim = SimArm::new(config).unwrap();
        let mut img = vec![0u8; sim.image_len()];
        sim.render(&mut img).unwrap();
        let camera = sim.camera(0).unwrap();
        for o in sim.objects() {
            let uv = camera
                .project(&Point3::from(o.pose.translation.vector))
                .unwrap();
            assert!(
                uv[0] >= 0.0 && uv[0] < 96.0 && uv[1] >= 0.0 && uv[1] < 96.0,
                "{} off screen",
                o.name
            );
            let px = pixel(&img, 0, 96, 96, uv);
            assert!(
                is_shade_of(px, o.colour),
                "seed {seed}: {} at {uv:?} is {px:?}",
                o.name
            );
        }
    }
}

#[test]
fn background_and_table_and_arm_are_where_expected() {
    let config = SimConfig {
        views: vec!["agentview".into()],
        ..SimConfig::default()
    };
    let mut sim = SimArm::new(config.clone()).unwrap();
    let mut img = vec![0u8; sim.image_len()];
    sim.render(&mut img).unwrap();
    // Top-left corner sees past the table: background.
    assert_eq!(
        pixel(&img, 0, 64, 64, [0.5, 0.5]),
        config.appearance.background
    );
    // The table just in front of the base, seen from the front camera: wood colour.
    let camera = sim.camera(0).unwrap();
    let on_table = camera.project(&Point3::new(0.7, -0.3, 0.0)).unwrap();
    assert!(is_shade_of(
        pixel(&img, 0, 64, 64, on_table),
        [0.55, 0.4, 0.26]
    ));
    // The TCP's palm is drawn in front of the table (something grey, not wood).
    let palm = sim.keypoints()[0].palm;
    let px = pixel(&img, 0, 64, 64, palm);
    assert!(
        !is_shade_of(px, [0.55, 0.4, 0.26]) && px != config.appearance.background,
        "{px:?}"
    );
}

#[test]
fn fingertips_part_in_every_view_when_the_gripper_opens() {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    for _ in 0..20 {
        sim.apply_action(&CLOSE).unwrap();
    }
    let closed = sim.keypoints();
    for _ in 0..20 {
        sim.apply_action(&OPEN).unwrap();
    }
    let open = sim.keypoints();
    for (c, o) in closed.iter().zip(&open) {
        let span = |k: &mowam::sim::ViewKeypoints| k.span()[0].hypot(k.span()[1]);
        assert!(span(c) < 0.5, "closed fingertips coincide: {c:?}");
        assert!(span(o) > span(c) + 2.0, "{c:?} -> {o:?}");
        // Left finger on the image's left, palm above the fingertips, as the bundle's
        // motion normalisers (s_x > 0, r_y < 0) expect.
        assert!(o.span()[0] > 0.0, "{o:?}");
    }
    assert!(open[0].palm_offset()[1] < 0.0);
}

#[test]
fn keypoints_move_with_the_arm_in_the_agentview() {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    let before = sim.keypoints()[0];
    // +y in the base frame is image right for a camera in front looking back.
    for _ in 0..5 {
        sim.apply_action(&[0.0, 0.02, 0.0, 0.0, 0.0, 0.0, -1.0])
            .unwrap();
    }
    let after = sim.keypoints()[0];
    let m = mowam::sim::motion(&before, &after);
    assert!(m[0] > 1.0, "{m:?}");
}

#[test]
fn perturbations_change_the_image_but_not_the_episode() {
    let mut plain = SimArm::new(SimConfig {
        seed: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let mut config = SimConfig {
        seed: 3,
        ..SimConfig::default()
    };
    config.perturbation.camera_position_m = 0.03;
    config.perturbation.light_angle_rad = 0.3;
    config.perturbation.brightness = 0.2;
    config.perturbation.object_colour = 0.2;
    let mut perturbed = SimArm::new(config).unwrap();
    let (mut a, mut b) = (vec![0u8; plain.image_len()], vec![0u8; plain.image_len()]);
    plain.render(&mut a).unwrap();
    perturbed.render(&mut b).unwrap();
    assert_ne!(a, b);
    let poses = |s: &SimArm| s.objects().iter().map(|o| o.pose).collect::<Vec<_>>();
    assert_eq!(poses(&plain), poses(&perturbed));
    assert_eq!(plain.state(), perturbed.state());
}

/// A minimal PNG encoder (8-bit RGB, stored deflate blocks), enough for snapshots.
fn png(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    // Scanlines, each behind filter type 0.
    let mut raw = Vec::with_capacity(height * (1 + 3 * width));
    for row in rgb.chunks_exact(3 * width) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    // zlib: header, stored blocks of at most 65535 bytes, Adler-32.
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65535).collect();
    for (i, block) in blocks.iter().enumerate() {
        z.push((i + 1 == blocks.len()) as u8);
        let len = block.len() as u16;
        z.extend_from_slice(&len.to_le_bytes());
        z.extend_from_slice(&(!len).to_le_bytes());
        z.extend_from_slice(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &byte in &raw {
        a = (a + byte as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());

    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(width as u32).to_be_bytes());
    ihdr.extend_from_slice(&(height as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

#[test]
fn png_encoder_frames_its_chunks() {
    let img = png(2, 1, &[255, 0, 0, 0, 255, 0]);
    assert_eq!(&img[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&img[12..16], b"IHDR");
    // CRC of an empty IEND chunk is a well-known constant.
    assert_eq!(&img[img.len() - 4..], &[0xAE, 0x42, 0x60, 0x82]);
}

/// Writes /tmp/sim-agentview.png and /tmp/sim-wrist.png at 256×256 (plus the 64×64 views
/// the bundle sees, upscaled); run with `cargo test --test sim_render -- --ignored snapshot`.
#[test]
#[ignore = "writes image files to /tmp"]
fn snapshot_views_to_png() {
    for (size, suffix) in [(256, ""), (64, "-64")] {
        let config = SimConfig {
            height: size,
            width: size,
            seed: 0,
            ..SimConfig::default()
        };
        let mut sim = SimArm::new(config).unwrap();
        // A little way into an episode: moved toward the objects, gripper half closed.
        for _ in 0..10 {
            sim.apply_action(&[0.01, 0.0, -0.012, 0.0, 0.0, 0.0, 0.0])
                .unwrap();
        }
        let mut img = vec![0u8; sim.image_len()];
        sim.render(&mut img).unwrap();
        let frame = size * size * 3;
        for (v, name) in ["agentview", "wrist"].iter().enumerate() {
            let view = &img[v * frame..(v + 1) * frame];
            let (data, side) = if size == 64 {
                (upscale(view, 64, 4), 256)
            } else {
                (view.to_vec(), size)
            };
            std::fs::write(
                format!("/tmp/sim-{name}{suffix}.png"),
                png(side, side, &data),
            )
            .unwrap();
        }
    }
}

fn upscale(img: &[u8], side: usize, k: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(img.len() * k * k);
    for y in 0..side * k {
        for x in 0..side * k {
            let i = ((y / k) * side + x / k) * 3;
            out.extend_from_slice(&img[i..i + 3]);
        }
    }
    out
}

/// Time per view at 64×64; run in release:
/// `cargo test --release --test sim_render -- --ignored --nocapture render_time`.
#[test]
#[ignore = "timing; run in release"]
fn render_time_per_view_64() {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    let mut img = vec![0u8; sim.image_len()];
    let frames = 2000;
    let start = Instant::now();
    for t in 0..frames {
        let a = [
            0.002 * ((t % 40) as f32 - 20.0).signum(),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        sim.apply_action(&a).unwrap();
        sim.render(&mut img).unwrap();
    }
    let with_step = start.elapsed();
    let start = Instant::now();
    for _ in 0..frames {
        sim.render(&mut img).unwrap();
    }
    let render = start.elapsed();
    let per_view = render.as_secs_f64() / (frames * 2) as f64;
    let step = (with_step.as_secs_f64() - render.as_secs_f64()) / frames as f64;
    println!(
        "64x64: {:.1} us per view rendered, {:.1} us per apply_action",
        per_view * 1e6,
        step * 1e6
    );
}
