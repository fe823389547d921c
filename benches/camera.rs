//! Capture-to-tensor cost per frame: the committed 640x480 test pattern
//! (tests/data/camera/) as MJPEG and as YUYV, converted with `camera::convert` to the mini
//! bundle's 64x64 RGB, step by step: decode/convert to full-size RGB, resize (from RGB), and
//! the whole `FrameConverter::convert`, in each resize mode. For comparison, the same resize
//! with fast_image_resize (bilinear convolution), which `convert` does not use because it
//! recomputes its weights, allocating, on every call: its time and allocations per frame.
//!
//!     cargo bench --bench camera
//!
//! Besides criterion's report, the run prints a table from its own stopwatch (p50 over 300
//! frames, ms per frame). Without `--bench` (as `cargo test --all-targets` runs it) every step
//! runs once.

use std::{
    hint::black_box,
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use criterion::Criterion;
use fast_image_resize::{
    images::{Image, ImageRef},
    FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer,
};
use mowam::camera::convert::{FrameConverter, PixelFormat, ResizeMode, SourceFormat};
use ndarray::{ArrayD, OwnedRepr};
use ndarray_npy::NpzReader;

#[path = "../tests/support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

const W: usize = 640;
const H: usize = 480;
/// The mini bundle's image size.
const OUT: usize = 64;
const FRAMES: usize = 300;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/camera")
}

fn npz(file: &str, key: &str) -> Vec<u8> {
    let mut z = NpzReader::new(std::fs::File::open(data().join(file)).unwrap()).unwrap();
    let a: ArrayD<u8> = z.by_name::<OwnedRepr<u8>, _>(key).unwrap();
    a.as_standard_layout().iter().copied().collect()
}

/// A converter from 640x480 `format` frames to `h × w` with `mode`, and its output buffer.
fn converter(
    format: PixelFormat,
    h: usize,
    w: usize,
    mode: ResizeMode,
) -> (FrameConverter, Vec<u8>) {
    let c = FrameConverter::new(SourceFormat::new(format, W, H), h, w, mode).unwrap();
    let out = vec![0u8; c.output_len()];
    (c, out)
}

/// fast_image_resize's bilinear convolution of a 640x480 RGB frame into `out` (64x64).
fn fir(resizer: &mut Resizer, rgb: &[u8], out: &mut [u8]) {
    let src = ImageRef::new(W as u32, H as u32, rgb, PixelType::U8x3).unwrap();
    let mut dst = Image::from_slice_u8(OUT as u32, OUT as u32, out, PixelType::U8x3).unwrap();
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    resizer.resize(&src, &mut dst, &options).unwrap();
}

/// p50 of `frames` runs of `f`, ms.
fn p50_ms(frames: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..frames)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let mut criterion = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();

    let jpeg = std::fs::read(data().join("pattern_640x480.jpg")).unwrap();
    let yuyv = npz("pattern_640x480_yuyv.npz", "yuyv");
    let rgb = npz("pattern_640x480_rgb.npz", "rgb");
    let sources = [(PixelFormat::Mjpeg, &jpeg), (PixelFormat::Yuyv, &yuyv)];

    for (format, frame) in sources {
        let (mut c, mut out) = converter(format, H, W, ResizeMode::Stretch);
        criterion.bench_function(&format!("camera/{format}/decode"), |b| {
            b.iter(|| c.convert(black_box(frame), &mut out).unwrap())
        });
    }
    for mode in ResizeMode::ALL {
        let (mut c, mut out) = converter(PixelFormat::Rgb24, OUT, OUT, mode);
        criterion.bench_function(&format!("camera/resize/{mode}"), |b| {
            b.iter(|| c.convert(black_box(&rgb), &mut out).unwrap())
        });
        for (format, frame) in sources {
            let (mut c, mut out) = converter(format, OUT, OUT, mode);
            criterion.bench_function(&format!("camera/{format}/total/{mode}"), |b| {
                b.iter(|| c.convert(black_box(frame), &mut out).unwrap())
            });
        }
    }
    let mut resizer = Resizer::new();
    let mut fir_out = vec![0u8; OUT * OUT * 3];
    criterion.bench_function("camera/fast_image_resize/stretch", |b| {
        b.iter(|| fir(&mut resizer, black_box(&rgb), &mut fir_out))
    });
    criterion.final_summary();

    let frames = if full { FRAMES } else { 1 };
    println!();
    println!("640x480 frame to 64x64 RGB, ms per frame (p50 of {frames}), this machine's CPU, one thread:");
    println!(
        "{:<8} {:<8} {:>15} {:>12} {:>10}",
        "source", "resize", "decode/convert", "resize", "total"
    );
    for (format, frame) in sources {
        let (mut d, mut full_out) = converter(format, H, W, ResizeMode::Stretch);
        let decode = p50_ms(frames, || d.convert(frame, &mut full_out).unwrap());
        for mode in ResizeMode::ALL {
            let (mut r, mut small) = converter(PixelFormat::Rgb24, OUT, OUT, mode);
            let resize = p50_ms(frames, || r.convert(&full_out, &mut small).unwrap());
            let (mut t, mut out) = converter(format, OUT, OUT, mode);
            let total = p50_ms(frames, || t.convert(frame, &mut out).unwrap());
            println!(
                "{:<8} {:<8} {decode:>15.3} {resize:>12.3} {total:>10.3}",
                format.as_str(),
                mode.as_str()
            );
        }
    }
    // The resize crate first chosen, for comparison.
    let (mut ours, mut ours_out) = converter(PixelFormat::Rgb24, OUT, OUT, ResizeMode::Stretch);
    ours.convert(&rgb, &mut ours_out).unwrap();
    let mut resizer = Resizer::new();
    fir(&mut resizer, &rgb, &mut fir_out);
    let before = allocations();
    fir(&mut resizer, &rgb, &mut fir_out);
    let fir_allocs = allocations() - before;
    let max_diff = ours_out
        .iter()
        .zip(&fir_out)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap_or(0);
    let fir_ms = p50_ms(frames, || fir(&mut resizer, &rgb, &mut fir_out));
    let before = allocations();
    ours.convert(&rgb, &mut ours_out).unwrap();
    let ours_allocs = allocations() - before;
    let ours_ms = p50_ms(frames, || ours.convert(&rgb, &mut ours_out).unwrap());
    println!();
    println!("resize 640x480 -> 64x64 stretch (RGB in): ms per frame, allocations per frame, largest difference from camera::convert (= PIL):");
    println!("  camera::convert    {ours_ms:>8.3} ms  {ours_allocs:>4} allocations");
    println!(
        "  fast_image_resize  {fir_ms:>8.3} ms  {fir_allocs:>4} allocations  max |diff| {max_diff}"
    );
}
