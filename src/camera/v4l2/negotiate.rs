//! The device-free part of opening a camera: which format to ask the driver for, whether what
//! it set is what was asked, and frame rates as V4L2 fractions.

use std::fmt;

use super::sys::{self, Fract, PixFormat};
use crate::camera::{config::CaptureRequest, convert::PixelFormat};

/// A V4L2 pixel format code (`v4l2_fourcc`), shown as its four letters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FourCc(pub u32);

impl FourCc {
    /// The code of a format mowam converts (`rgba` is V4L2's `AB24`, bytes R G B A).
    pub fn of(format: PixelFormat) -> FourCc {
        FourCc(match format {
            PixelFormat::Mjpeg => sys::PIX_FMT_MJPEG,
            PixelFormat::Yuyv => sys::PIX_FMT_YUYV,
            PixelFormat::Rgb24 => sys::PIX_FMT_RGB24,
            PixelFormat::Bgr24 => sys::PIX_FMT_BGR24,
            PixelFormat::Rgba => sys::PIX_FMT_RGBA32,
        })
    }

    /// The format mowam converts this code as, if any (`MJPG` and `JPEG` are both MJPEG).
    pub fn pixel_format(self) -> Option<PixelFormat> {
        match self.0 {
            sys::PIX_FMT_MJPEG | sys::PIX_FMT_JPEG => Some(PixelFormat::Mjpeg),
            sys::PIX_FMT_YUYV => Some(PixelFormat::Yuyv),
            sys::PIX_FMT_RGB24 => Some(PixelFormat::Rgb24),
            sys::PIX_FMT_BGR24 => Some(PixelFormat::Bgr24),
            sys::PIX_FMT_RGBA32 => Some(PixelFormat::Rgba),
            _ => None,
        }
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bytes = self.0.to_le_bytes();
        if bytes.iter().all(|b| b.is_ascii_graphic() || *b == b' ') {
            let text: String = bytes.iter().map(|&b| char::from(b)).collect();
            f.write_str(text.trim_end())
        } else {
            write!(f, "{:#010x}", self.0)
        }
    }
}

/// A format as mowam's name when it has one, else the FourCC.
pub(crate) fn format_name(code: u32) -> String {
    let code = FourCc(code);
    match code.pixel_format() {
        Some(p) => p.as_str().to_string(),
        None => code.to_string(),
    }
}

/// `format width×height` of a driver format, for messages.
pub(crate) fn show(pix: &PixFormat) -> String {
    format!(
        "{} {}x{}",
        format_name(pix.pixelformat),
        pix.width,
        pix.height
    )
}

/// What to pass to `VIDIOC_S_FMT`: the device's current format (`VIDIOC_G_FMT`) with what
/// `request` names replaced, and the driver left to compute the stride and image size. An
/// error says why no request can be made (the device is set to a format mowam cannot convert
/// and none was asked for).
pub(crate) fn wanted(request: &CaptureRequest, current: &PixFormat) -> Result<PixFormat, String> {
    let pixelformat = match request.format {
        Some(f) => FourCc::of(f).0,
        None if FourCc(current.pixelformat).pixel_format().is_some() => current.pixelformat,
        None => {
            return Err(format!(
                "the device is set to {}, which mowam cannot convert; set format = \"mjpeg\" or \"yuyv\" (or another it offers)",
                FourCc(current.pixelformat)
            ))
        }
    };
    let side = |v: Option<usize>, now: u32| v.map_or(Ok(now), u32::try_from);
    let width = side(request.width, current.width).map_err(|_| "width too large".to_string())?;
    let height =
        side(request.height, current.height).map_err(|_| "height too large".to_string())?;
    Ok(PixFormat {
        pixelformat,
        width,
        height,
        bytesperline: 0,
        sizeimage: 0,
        ..*current
    })
}

/// Checks what the driver set (`got`, after `VIDIOC_S_FMT`) against `asked`: the format and
/// every side the request named must be as asked (a driver picks the nearest it has rather
/// than fail); the sides not named follow the driver. Returns the format to convert.
pub(crate) fn check(
    request: &CaptureRequest,
    asked: &PixFormat,
    got: &PixFormat,
) -> Result<PixelFormat, String> {
    let refused = || {
        format!(
            "asked for {}, the device set {}",
            show(&PixFormat {
                width: if request.width.is_some() {
                    asked.width
                } else {
                    got.width
                },
                height: if request.height.is_some() {
                    asked.height
                } else {
                    got.height
                },
                ..*asked
            }),
            show(got)
        )
    };
    let Some(format) = FourCc(got.pixelformat).pixel_format() else {
        return Err(refused());
    };
    let format_ok = FourCc(asked.pixelformat).pixel_format() == Some(format);
    let width_ok = request.width.is_none() || got.width == asked.width;
    let height_ok = request.height.is_none() || got.height == asked.height;
    if format_ok && width_ok && height_ok {
        Ok(format)
    } else {
        Err(refused())
    }
}

/// `1 / fps` as a V4L2 time per frame, in lowest terms (29.97 fps is 100/2997 s).
pub(crate) fn time_per_frame(fps: f64) -> Fract {
    let denominator = (fps * 1000.0).round().clamp(1.0, f64::from(u32::MAX)) as u32;
    let g = gcd(1000, denominator);
    Fract {
        numerator: 1000 / g,
        denominator: denominator / g,
    }
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// The rate of a time per frame; `None` when the driver left it zero.
pub(crate) fn fps_of(t: Fract) -> Option<f64> {
    (t.numerator != 0 && t.denominator != 0)
        .then(|| f64::from(t.denominator) / f64::from(t.numerator))
}

/// Whether the device's rate is the one asked for, within 1 % (drivers round: a UVC camera's
/// 30 fps is an interval of 333333 × 100 ns).
pub(crate) fn rate_matches(asked: f64, got: f64) -> bool {
    (got - asked).abs() <= asked * 0.01
}

/// A rate for messages: `30`, `7.5`, `29.97`.
pub(crate) fn show_fps(fps: f64) -> String {
    let s = format!("{fps:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::convert::PixelFormat::*;

    fn pix(code: &[u8; 4], width: u32, height: u32) -> PixFormat {
        PixFormat {
            width,
            height,
            pixelformat: sys::fourcc(code),
            field: 1,
            bytesperline: 1234,
            sizeimage: 99,
            colorspace: 8,
            priv_: 0,
            flags: 0,
            ycbcr_enc: 0,
            quantization: 0,
            xfer_func: 0,
        }
    }

    fn req(format: Option<PixelFormat>, w: Option<usize>, h: Option<usize>) -> CaptureRequest {
        CaptureRequest {
            format,
            width: w,
            height: h,
            ..CaptureRequest::default()
        }
    }

    #[test]
    fn what_is_not_requested_keeps_the_current_setting() {
        let current = pix(b"YUYV", 640, 480);
        let w = wanted(&req(None, None, None), &current).unwrap();
        assert_eq!(
            (w.pixelformat, w.width, w.height),
            (sys::PIX_FMT_YUYV, 640, 480)
        );
        // The driver recomputes stride and size; the rest (field, colorspace) is kept.
        assert_eq!(
            (w.bytesperline, w.sizeimage, w.field, w.colorspace),
            (0, 0, 1, 8)
        );
        let w = wanted(&req(Some(Mjpeg), Some(1280), None), &current).unwrap();
        assert_eq!(
            (w.pixelformat, w.width, w.height),
            (sys::PIX_FMT_MJPEG, 1280, 480)
        );
        // A current format mowam cannot convert must be replaced by a request.
        let e = wanted(&req(None, None, None), &pix(b"H264", 640, 480)).unwrap_err();
        assert!(e.contains("H264") && e.contains("format = "), "{e}");
        assert!(wanted(&req(Some(Yuyv), None, None), &pix(b"H264", 640, 480)).is_ok());
    }

    #[test]
    fn a_driver_that_changes_a_requested_setting_is_refused() {
        let r = req(Some(Mjpeg), Some(1280), Some(720));
        let asked = pix(b"MJPG", 1280, 720);
        assert_eq!(check(&r, &asked, &pix(b"MJPG", 1280, 720)), Ok(Mjpeg));
        // JPEG is MJPEG under another name.
        assert_eq!(check(&r, &asked, &pix(b"JPEG", 1280, 720)), Ok(Mjpeg));
        let e = check(&r, &asked, &pix(b"MJPG", 640, 480)).unwrap_err();
        assert_eq!(e, "asked for mjpeg 1280x720, the device set mjpeg 640x480");
        let e = check(&r, &asked, &pix(b"YUYV", 1280, 720)).unwrap_err();
        assert!(e.contains("set yuyv 1280x720"), "{e}");
        let e = check(&r, &asked, &pix(b"NV12", 1280, 720)).unwrap_err();
        assert!(e.contains("set NV12"), "{e}");
        // Sides not requested follow the driver.
        let r = req(Some(Mjpeg), Some(1280), None);
        let asked = pix(b"MJPG", 1280, 480);
        assert_eq!(check(&r, &asked, &pix(b"MJPG", 1280, 720)), Ok(Mjpeg));
        let e = check(&r, &asked, &pix(b"MJPG", 1024, 720)).unwrap_err();
        assert_eq!(e, "asked for mjpeg 1280x720, the device set mjpeg 1024x720");
    }

    #[test]
    fn rates_are_fractions_and_match_within_a_percent() {
        let t = time_per_frame(30.0);
        assert_eq!((t.numerator, t.denominator), (1, 30));
        let t = time_per_frame(29.97);
        assert_eq!((t.numerator, t.denominator), (100, 2997));
        let t = time_per_frame(7.5);
        assert_eq!((t.numerator, t.denominator), (2, 15));
        // A UVC interval of 333333 × 100 ns.
        let uvc = fps_of(Fract {
            numerator: 333_333,
            denominator: 10_000_000,
        })
        .unwrap();
        assert!(rate_matches(30.0, uvc));
        assert!(!rate_matches(30.0, 25.0));
        assert_eq!(
            fps_of(Fract {
                numerator: 0,
                denominator: 0
            }),
            None
        );
        assert_eq!(show_fps(30.0), "30");
        assert_eq!(show_fps(7.5), "7.5");
        assert_eq!(show_fps(29.97), "29.97");
    }

    #[test]
    fn fourccs_name_themselves() {
        assert_eq!(FourCc(sys::PIX_FMT_MJPEG).to_string(), "MJPG");
        assert_eq!(FourCc(sys::fourcc(b"Y16 ")).to_string(), "Y16");
        assert_eq!(FourCc(7).to_string(), "0x00000007");
        for f in PixelFormat::ALL {
            assert_eq!(FourCc::of(f).pixel_format(), Some(f));
        }
        assert_eq!(format_name(sys::PIX_FMT_YUYV), "yuyv");
        assert_eq!(format_name(sys::fourcc(b"GREY")), "GREY");
    }
}
