//! `camera::convert` against the Python reference (models/tests/test_resize.py, PIL): the
//! committed 640x480 test pattern as RGB, YUYV and MJPEG frames, converted to the mini bundle's
//! 64x64 in each resize mode; corrupt MJPEG frames; and, with a counting allocator, that a
//! frame after warm-up allocates nothing (YUYV and the RGB formats) or a measured, bounded
//! number of times (MJPEG, inside zune-jpeg).
//!
//! Tolerances, measured on this data: the resize of identical RGB input equals PIL's exactly
//! (asserted within the issue's ±1); the YUYV conversion (yuvutils, 6-bit fixed point) is within
//! 2 grey levels of the exact BT.601 formula (mean 0.46) at full size and still 2 after
//! resizing; zune-jpeg's decode is within 2 grey levels of libjpeg's (PIL; mean 0.004) at full
//! size and within 1 after resizing.

use std::path::{Path, PathBuf};

use mowam::camera::convert::{
    Corrupt, FrameConverter, FrameError, PixelFormat, ResizeMode, SourceFormat, YuvRange,
};
use ndarray::{ArrayD, OwnedRepr};
use ndarray_npy::NpzReader;

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

const W: usize = 640;
const H: usize = 480;
/// The mini bundle's image size.
const OUT: usize = 64;

/// Allocations zune-jpeg 0.5.15 makes decoding one 640x480 4:2:2 baseline frame, measured on
/// x86-64: 17 (its per-image decoder state: component list, Huffman and coefficient buffers,
/// upsampler scratch). They happen on the capture thread, not the control thread; removing
/// them needs another decoder. The bound is the measurement, so a crate update that makes
/// more is noticed.
const MJPEG_ALLOCATIONS_PER_FRAME: u64 = 17;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/camera")
}

fn npz(file: &str, key: &str) -> Vec<u8> {
    let path = data().join(file);
    let mut z = NpzReader::new(std::fs::File::open(&path).unwrap()).unwrap();
    let a: ArrayD<u8> = z.by_name::<OwnedRepr<u8>, _>(key).unwrap();
    a.as_standard_layout().iter().copied().collect()
}

fn jpeg() -> Vec<u8> {
    std::fs::read(data().join("pattern_640x480.jpg")).unwrap()
}

fn reference(key: &str) -> Vec<u8> {
    npz("reference_64x64.npz", key)
}

/// Largest and mean absolute difference.
fn diff(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len());
    let mut max = 0;
    let mut sum = 0u64;
    for (x, y) in a.iter().zip(b) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        sum += u64::from(d);
    }
    (max, sum as f64 / a.len() as f64)
}

fn converter(format: PixelFormat, out: usize, mode: ResizeMode) -> FrameConverter {
    FrameConverter::new(SourceFormat::new(format, W, H), out, out, mode).unwrap()
}

fn convert(format: PixelFormat, frame: &[u8], out: usize, mode: ResizeMode) -> Vec<u8> {
    let mut c = if out == W {
        FrameConverter::new(SourceFormat::new(format, W, H), H, W, mode).unwrap()
    } else {
        converter(format, out, mode)
    };
    let mut image = vec![0u8; c.output_len()];
    c.convert(frame, &mut image).unwrap();
    image
}

#[test]
fn resize_matches_pil_on_identical_input() {
    let rgb = npz("pattern_640x480_rgb.npz", "rgb");
    for mode in ResizeMode::ALL {
        let got = convert(PixelFormat::Rgb24, &rgb, OUT, mode);
        let (max, mean) = diff(&got, &reference(&format!("rgb_{mode}")));
        println!("rgb {mode}: max {max}, mean {mean:.4}");
        assert!(max <= 1, "{mode}: {max}");
    }
    // An odd size: a fractional crop box (top 9.6, as a C float like PIL's) and a pad with a
    // leftover column.
    for mode in ResizeMode::ALL {
        let mut c =
            FrameConverter::new(SourceFormat::new(PixelFormat::Rgb24, W, H), 36, 50, mode).unwrap();
        let mut got = vec![0u8; c.output_len()];
        c.convert(&rgb, &mut got).unwrap();
        let (max, mean) = diff(&got, &reference(&format!("rgb_{mode}_36x50")));
        println!(
            "rgb {mode} 36x50: max {max}, mean {mean:.4} (fit {:?})",
            c.fit()
        );
        assert!(max <= 1, "{mode}: {max}");
    }
    // The same pattern as BGR comes out as the same RGB.
    let bgr: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    for mode in ResizeMode::ALL {
        let got = convert(PixelFormat::Bgr24, &bgr, OUT, mode);
        assert!(diff(&got, &reference(&format!("rgb_{mode}"))).0 <= 1);
    }
}

#[test]
fn the_same_size_is_copied_straight() {
    let rgb = npz("pattern_640x480_rgb.npz", "rgb");
    for mode in ResizeMode::ALL {
        let c = FrameConverter::new(SourceFormat::new(PixelFormat::Rgb24, W, H), H, W, mode);
        assert!(c.unwrap().is_copy());
        assert_eq!(convert(PixelFormat::Rgb24, &rgb, W, mode), rgb);
    }
}

#[test]
fn yuyv_matches_the_bt601_reference() {
    let yuyv = npz("pattern_640x480_yuyv.npz", "yuyv");
    let full = convert(PixelFormat::Yuyv, &yuyv, W, ResizeMode::Stretch);
    let (max, mean) = diff(&full, &reference("yuyv_decoded"));
    println!("yuyv decode at 640x480: max {max}, mean {mean:.4}");
    assert!(max <= 2 && mean < 0.6, "max {max}, mean {mean}");
    for mode in ResizeMode::ALL {
        let got = convert(PixelFormat::Yuyv, &yuyv, OUT, mode);
        let (max, mean) = diff(&got, &reference(&format!("yuyv_{mode}")));
        println!("yuyv {mode}: max {max}, mean {mean:.4}");
        // yuvutils' rounding, not the resize (equal to PIL's on identical input).
        assert!(max <= 2 && mean < 0.6, "{mode}: max {max}, mean {mean}");
    }
    // A padded stride (V4L2 bytesperline) reads the same pixels.
    let stride = 2 * W + 64;
    let mut padded = vec![0xAAu8; stride * H];
    for (dst, src) in padded
        .chunks_exact_mut(stride)
        .zip(yuyv.chunks_exact(2 * W))
    {
        dst[..2 * W].copy_from_slice(src);
    }
    let s = SourceFormat::new(PixelFormat::Yuyv, W, H).with_stride(stride);
    let mut c = FrameConverter::new(s, OUT, OUT, ResizeMode::Pad).unwrap();
    let mut out = vec![0u8; c.output_len()];
    c.convert(&padded[..stride * (H - 1) + 2 * W], &mut out)
        .unwrap();
    assert_eq!(out, convert(PixelFormat::Yuyv, &yuyv, OUT, ResizeMode::Pad));
}

#[test]
fn yuv_range_is_honoured() {
    // Y = 235 with neutral chroma is white in limited range, 235 grey in full range.
    let frame = [235u8, 128].repeat(4 * 2);
    for (range, want) in [(YuvRange::Limited, 255), (YuvRange::Full, 235)] {
        let s = SourceFormat::new(PixelFormat::Yuyv, 4, 2).with_yuv_range(range);
        let mut c = FrameConverter::new(s, 2, 4, ResizeMode::Stretch).unwrap();
        let mut out = vec![0u8; c.output_len()];
        c.convert(&frame, &mut out).unwrap();
        assert!(
            out.iter().all(|&v| v.abs_diff(want) <= 1),
            "{range:?}: {out:?}"
        );
    }
}

#[test]
fn mjpeg_matches_libjpeg_within_the_measured_tolerance() {
    let jpeg = jpeg();
    let full = convert(PixelFormat::Mjpeg, &jpeg, W, ResizeMode::Stretch);
    let (max, mean) = diff(&full, &reference("jpeg_decoded"));
    println!("zune-jpeg vs libjpeg decode at 640x480: max {max}, mean {mean:.4}");
    assert!(max <= 2 && mean < 0.05, "max {max}, mean {mean}");
    for mode in ResizeMode::ALL {
        let got = convert(PixelFormat::Mjpeg, &jpeg, OUT, mode);
        let (max, mean) = diff(&got, &reference(&format!("jpeg_{mode}")));
        println!("mjpeg {mode}: max {max}, mean {mean:.4}");
        assert!(max <= 1, "{mode}: {max}");
    }
    // Zero padding after the end-of-image marker (some UVC cameras) is accepted.
    let mut padded = jpeg.clone();
    padded.extend_from_slice(&[0; 100]);
    assert_eq!(
        convert(PixelFormat::Mjpeg, &padded, OUT, ResizeMode::Crop),
        convert(PixelFormat::Mjpeg, &jpeg, OUT, ResizeMode::Crop)
    );
}

fn corrupt(c: &mut FrameConverter, frame: &[u8]) -> Option<Corrupt> {
    let mut out = vec![7u8; c.output_len()];
    match c.convert(frame, &mut out) {
        Ok(()) => None,
        Err(FrameError::Corrupt { format, why }) => {
            assert_eq!(format, PixelFormat::Mjpeg);
            assert!(
                out.iter().all(|&v| v == 7),
                "a corrupt frame reached the output"
            );
            Some(why)
        }
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn corrupt_mjpeg_frames_are_errors_and_never_reach_the_output() {
    let jpeg = jpeg();
    let mut c = converter(PixelFormat::Mjpeg, OUT, ResizeMode::Stretch);
    // Truncated anywhere: refused, by the missing end marker or by the decoder.
    for cut in (0..jpeg.len() - 1).step_by(97).chain([jpeg.len() - 1]) {
        let why = corrupt(&mut c, &jpeg[..cut]).expect("a truncated frame was accepted");
        let text = why.to_string();
        assert!(!text.is_empty());
        if cut > 2 {
            assert!(matches!(why, Corrupt::Truncated { .. }), "{cut}: {text}");
        }
    }
    // Cut short but closed with an end marker: a limit, not a goal. zune-jpeg, like libjpeg
    // (which only warns), takes an early end-of-image marker as the end of the scan and
    // decodes the missing blocks as flat; nothing outside the decoder can tell. A camera that
    // loses a frame's tail loses the marker too, which the first loop shows is refused.
    let mut glued = jpeg[..jpeg.len() / 2].to_vec();
    glued.extend_from_slice(&[0xFF, 0xD9]);
    println!("truncated + FF D9: {:?}", corrupt(&mut c, &glued));
    // Damaged bytes: never a panic; either refused or (where the damage still decodes, which
    // no decoder can tell) a whole image.
    let mut refused = 0;
    for i in (200..jpeg.len() - 2).step_by(131) {
        let mut bad = jpeg.clone();
        bad[i] ^= 0x5A;
        refused += usize::from(corrupt(&mut c, &bad).is_some());
    }
    println!("damaged frames refused: {refused}");
    // Another size than configured.
    let mut small = FrameConverter::new(
        SourceFormat::new(PixelFormat::Mjpeg, 320, 240),
        OUT,
        OUT,
        ResizeMode::Stretch,
    )
    .unwrap();
    let why = corrupt(&mut small, &jpeg).unwrap();
    assert_eq!(
        why,
        Corrupt::Size {
            width: 640,
            height: 480,
            expected_width: 320,
            expected_height: 240
        }
    );
    assert!(why.to_string().contains("640x480") && why.to_string().contains("320x240"));
    // Not a JPEG at all.
    let yuyv = npz("pattern_640x480_yuyv.npz", "yuyv");
    assert_eq!(corrupt(&mut c, &yuyv), Some(Corrupt::NotJpeg));
    assert_eq!(corrupt(&mut c, &[]), Some(Corrupt::Empty));
    // The converter still works after all that.
    assert_eq!(corrupt(&mut c, &jpeg), None);
}

#[test]
fn short_raw_frames_are_corrupt() {
    let yuyv = npz("pattern_640x480_yuyv.npz", "yuyv");
    let mut c = converter(PixelFormat::Yuyv, OUT, ResizeMode::Stretch);
    let mut out = vec![3u8; c.output_len()];
    let e = c.convert(&yuyv[..yuyv.len() - 1], &mut out).unwrap_err();
    assert!(e.is_corrupt(), "{e}");
    assert!(e.to_string().contains("614399 bytes"), "{e}");
    assert!(out.iter().all(|&v| v == 3));
}

/// Allocations of `frames` conversions after one warm-up frame.
fn allocations_per_frame(c: &mut FrameConverter, frame: &[u8], frames: u64) -> u64 {
    let mut out = vec![0u8; c.output_len()];
    c.convert(frame, &mut out).unwrap();
    let before = allocations();
    for _ in 0..frames {
        c.convert(frame, &mut out).unwrap();
    }
    let n = allocations() - before;
    assert_eq!(n % frames, 0, "{n} allocations in {frames} frames");
    n / frames
}

#[test]
fn frames_after_warm_up_do_not_allocate() {
    let rgb = npz("pattern_640x480_rgb.npz", "rgb");
    let yuyv = npz("pattern_640x480_yuyv.npz", "yuyv");
    let rgba: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    let sizes = [(OUT, OUT), (H, W), (96, 128)];
    for mode in ResizeMode::ALL {
        for (h, w) in sizes {
            for (format, frame) in [
                (PixelFormat::Yuyv, &yuyv),
                (PixelFormat::Rgb24, &rgb),
                (PixelFormat::Bgr24, &rgb),
                (PixelFormat::Rgba, &rgba),
            ] {
                let s = SourceFormat::new(format, W, H);
                let mut c = FrameConverter::new(s, h, w, mode).unwrap();
                assert_eq!(
                    allocations_per_frame(&mut c, frame, 3),
                    0,
                    "{format} {mode} to {h}x{w}"
                );
            }
        }
    }
    // The refused-frame path of a raw format allocates nothing either.
    let mut c = converter(PixelFormat::Yuyv, OUT, ResizeMode::Pad);
    let mut out = vec![0u8; c.output_len()];
    let before = allocations();
    assert!(c.convert(&yuyv[..100], &mut out).is_err());
    assert_eq!(allocations() - before, 0);
}

#[test]
fn mjpeg_frames_allocate_only_inside_the_decoder_and_a_bounded_number_of_times() {
    let jpeg = jpeg();
    for mode in ResizeMode::ALL {
        let mut c = converter(PixelFormat::Mjpeg, OUT, mode);
        let n = allocations_per_frame(&mut c, &jpeg, 3);
        println!("mjpeg {mode}: {n} allocations per frame (zune-jpeg's per-image state)");
        assert!(n <= MJPEG_ALLOCATIONS_PER_FRAME, "{n}");
    }
}
