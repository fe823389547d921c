"""The camera frame reference for `tests/camera_convert.rs`: a test pattern, its YUYV and MJPEG
frames, and what the mini bundle's 64x64 input should be for each `observation.resize` mode,
computed with PIL. This test rebuilds every expected array from the committed frames and checks
that it equals the committed one, so the reference is reproducible; it also pins the manifest
key on the Python side.

Rewrite the files (from models/; the JPEG only with --jpeg, as another libjpeg may encode it
differently):

    ../.venv/bin/python -m tests.test_resize --write [--jpeg]

The frames (tests/data/camera/):
- pattern_640x480_rgb.npz `rgb` uint8 [480, 640, 3]: `pattern()` below: colour bars, a
  1-pixel checkerboard and 2-pixel stripes, a 2-D gradient.
- pattern_640x480_yuyv.npz `yuyv` uint8 [480, 1280]: the pattern as packed YUYV 4:2:2
  (`Y0 U Y1 V`), BT.601 limited range (`rgb_to_yuyv`; np.savez_compressed, as the raw frame
  is 600 KiB).
- pattern_640x480.jpg: the pattern as a baseline JPEG from PIL (libjpeg), quality 85, 4:2:2
  chroma subsampling as UVC cameras send MJPEG.
- reference_64x64.npz: `{rgb,yuyv,jpeg}_{stretch,crop,pad}` uint8 [64, 64, 3], the resize
  of the pattern, of `yuyv_to_rgb` of the YUYV frame and of PIL's decode of the JPEG;
  `rgb_{mode}_36x50` [36, 50, 3], the pattern at an odd size (fractional crop box, uneven
  pad); and `yuyv_decoded`, `jpeg_decoded` [480, 640, 3], the two full-size decodes.

Resizing (`resize`): PIL's `BILINEAR` in every mode; `crop` is `ImageOps.fit` (centre);
`pad` follows openpi's `image_tools.resize_with_pad` step for step
(https://github.com/Physical-Intelligence/openpi/blob/main/packages/openpi-client/src/openpi_client/image_tools.py).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tomllib
import unittest
from pathlib import Path

import numpy as np

from mowam_ref.manifest import DEFAULT_RESIZE, RESIZE_MODES, bundle_sections, check_resize, observation_resize, read_manifest

try:
    from _common import MODELS
except ImportError:  # run as `python -m tests.test_resize`
    from tests._common import MODELS

HAS_PIL = importlib.util.find_spec("PIL") is not None
if HAS_PIL:
    from PIL import Image, ImageOps

DATA = MODELS.parent / "tests" / "data" / "camera"
RGB_FILE = DATA / "pattern_640x480_rgb.npz"
YUYV_FILE = DATA / "pattern_640x480_yuyv.npz"
JPEG_FILE = DATA / "pattern_640x480.jpg"
REFERENCE_FILE = DATA / "reference_64x64.npz"
WIDTH, HEIGHT = 640, 480
JPEG_QUALITY = 85
ODD_SIZE = (36, 50)  # height, width

# BT.601 luma weights.
KR, KB = 0.299, 0.114
KG = 1.0 - KR - KB


def bundle_size() -> tuple[int, int]:
    """(height, width) of the mini bundle's images."""
    obs = read_manifest(MODELS / "mowam-mini")["observation"]
    return obs["height"], obs["width"]


def pattern() -> np.ndarray:
    """uint8 [480, 640, 3]: colour bars (rows 0-279), a 1-px checkerboard (left) and 2-px
    stripes (right) in rows 280-319, and a gradient below: red rising left to right, blue
    falling, green rising top to bottom in steps of 8 rows."""
    img = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    bars = np.array(
        [[255, 255, 255], [255, 255, 0], [0, 255, 255], [0, 255, 0], [255, 0, 255], [255, 0, 0], [0, 0, 255], [0, 0, 0]],
        np.uint8,
    )
    x = np.arange(WIDTH)
    img[:280] = bars[x * 8 // WIDTH][None]
    yy, xx = np.mgrid[280:320, 0:WIDTH]
    fine = np.where(xx < WIDTH // 2, (xx + yy) % 2, (yy // 2) % 2) * 255
    img[280:320] = fine[..., None].astype(np.uint8)
    rows = HEIGHT - 320
    red = x * 255 // (WIDTH - 1)
    green = (np.arange(rows) // 8) * 255 // (rows // 8 - 1)
    img[320:, :, 0] = red[None, :]
    img[320:, :, 1] = green[:, None]
    img[320:, :, 2] = 255 - red[None, :]
    return img


def _round(v: np.ndarray) -> np.ndarray:
    """Round half up and clip to uint8."""
    return np.clip(np.floor(v + 0.5), 0, 255).astype(np.uint8)


def rgb_to_yuyv(rgb: np.ndarray) -> np.ndarray:
    """Packed YUYV [H, 2W] of an RGB image, BT.601 limited range:
    E_y = Kr R + Kg G + Kb B (R, G, B in 0..1; Kr = 0.299, Kb = 0.114),
    Y = 16 + 219 E_y, Cb = 128 + 224 (B - E_y) / (2 (1 - Kb)), Cr = 128 + 224 (R - E_y) / (2 (1 - Kr)),
    chroma the mean over each horizontal pixel pair, every value rounded half up."""
    f = rgb.astype(np.float64) / 255.0
    ey = KR * f[..., 0] + KG * f[..., 1] + KB * f[..., 2]
    cb = (f[..., 2] - ey) / (2 * (1 - KB))
    cr = (f[..., 0] - ey) / (2 * (1 - KR))
    h, w = ey.shape
    out = np.empty((h, w // 2, 4), np.uint8)
    y = _round(16 + 219 * ey)
    out[..., 0] = y[:, 0::2]
    out[..., 2] = y[:, 1::2]
    out[..., 1] = _round(128 + 224 * (cb[:, 0::2] + cb[:, 1::2]) / 2)
    out[..., 3] = _round(128 + 224 * (cr[:, 0::2] + cr[:, 1::2]) / 2)
    return out.reshape(h, 2 * w)


def yuyv_to_rgb(yuyv: np.ndarray) -> np.ndarray:
    """RGB [H, W, 3] of packed YUYV, the exact inverse of `rgb_to_yuyv`'s matrix (both pixels of
    a pair take its chroma), rounded half up and clipped."""
    h = yuyv.shape[0]
    q = yuyv.reshape(h, -1, 4).astype(np.float64)
    ey = np.empty((h, q.shape[1] * 2))
    ey[:, 0::2] = (q[..., 0] - 16) / 219
    ey[:, 1::2] = (q[..., 2] - 16) / 219
    cb = np.repeat((q[..., 1] - 128) / 224, 2, axis=1)
    cr = np.repeat((q[..., 3] - 128) / 224, 2, axis=1)
    r = ey + 2 * (1 - KR) * cr
    b = ey + 2 * (1 - KB) * cb
    g = (ey - KR * r - KB * b) / KG
    return _round(np.stack([r, g, b], axis=-1) * 255)


def resize_with_pad(image: "Image.Image", height: int, width: int) -> "Image.Image":
    """openpi's `_resize_with_pad_pil` with BILINEAR: scale to fit, truncating, paste on black at
    the truncated half of the leftover."""
    cur_width, cur_height = image.size
    if cur_width == width and cur_height == height:
        return image
    ratio = max(cur_width / width, cur_height / height)
    resized_height = int(cur_height / ratio)
    resized_width = int(cur_width / ratio)
    resized = image.resize((resized_width, resized_height), resample=Image.Resampling.BILINEAR)
    out = Image.new(resized.mode, (width, height), 0)
    pad_height = max(0, int((height - resized_height) / 2))
    pad_width = max(0, int((width - resized_width) / 2))
    out.paste(resized, (pad_width, pad_height))
    return out


def resize(rgb: np.ndarray, height: int, width: int, mode: str) -> np.ndarray:
    """The bundle input for `observation.resize = mode`."""
    image = Image.fromarray(rgb)
    if mode == "stretch":
        out = image.resize((width, height), resample=Image.Resampling.BILINEAR)
    elif mode == "crop":
        out = ImageOps.fit(image, (width, height), method=Image.Resampling.BILINEAR, bleed=0.0, centering=(0.5, 0.5))
    elif mode == "pad":
        out = resize_with_pad(image, height, width)
    else:
        raise ValueError(check_resize(mode))
    return np.asarray(out.convert("RGB"))


def load(path: Path, key: str) -> np.ndarray:
    with np.load(path) as z:
        return z[key]


def decode_jpeg(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def reference() -> dict[str, np.ndarray]:
    """Every expected array, from the committed frames."""
    h, w = bundle_size()
    sources = {
        "rgb": load(RGB_FILE, "rgb"),
        "yuyv": yuyv_to_rgb(load(YUYV_FILE, "yuyv")),
        "jpeg": decode_jpeg(JPEG_FILE),
    }
    out = {f"{name}_{mode}": resize(src, h, w, mode) for name, src in sources.items() for mode in RESIZE_MODES}
    # An odd size: a fractional crop box (top 9.6) and a 1-column pad on the left, 1 on the right.
    oh, ow = ODD_SIZE
    out |= {f"rgb_{mode}_{oh}x{ow}": resize(sources["rgb"], oh, ow, mode) for mode in RESIZE_MODES}
    out["yuyv_decoded"] = sources["yuyv"]
    out["jpeg_decoded"] = sources["jpeg"]
    return out


def write(jpeg: bool) -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    rgb = pattern()
    np.savez_compressed(RGB_FILE, rgb=rgb)
    np.savez_compressed(YUYV_FILE, yuyv=rgb_to_yuyv(rgb))
    if jpeg or not JPEG_FILE.exists():
        Image.fromarray(rgb).save(JPEG_FILE, "JPEG", quality=JPEG_QUALITY, subsampling=1)
    np.savez_compressed(REFERENCE_FILE, **reference())


@unittest.skipUnless(HAS_PIL, "Pillow is not installed in this env (models/requirements-test.txt has it)")
class ReferenceTest(unittest.TestCase):
    def test_committed_frames_are_the_pattern(self):
        rgb = pattern()
        np.testing.assert_array_equal(load(RGB_FILE, "rgb"), rgb)
        np.testing.assert_array_equal(load(YUYV_FILE, "yuyv"), rgb_to_yuyv(rgb))
        with Image.open(JPEG_FILE) as im:
            self.assertEqual((im.format, im.size, im.mode), ("JPEG", (WIDTH, HEIGHT), "RGB"))
        err = np.abs(decode_jpeg(JPEG_FILE).astype(int) - rgb)
        self.assertLess(err.mean(), 2.0)

    def test_committed_reference_is_reproduced(self):
        want = reference()
        with np.load(REFERENCE_FILE) as got:
            self.assertEqual(sorted(got.files), sorted(want))
            for key, value in want.items():
                np.testing.assert_array_equal(got[key], value, err_msg=key)

    def test_files_are_small(self):
        for f in (RGB_FILE, YUYV_FILE, JPEG_FILE, REFERENCE_FILE):
            self.assertLess(f.stat().st_size, 100_000, f.name)

    def test_yuyv_round_trip(self):
        """The numpy BT.601 pair: black, white and grey are exact; the pattern comes back within
        the chroma subsampling's and the 8-bit rounding's error."""
        flat = np.array([[[0, 0, 0], [0, 0, 0], [255, 255, 255], [255, 255, 255], [128, 128, 128], [128, 128, 128]]], np.uint8)
        yuyv = rgb_to_yuyv(flat)
        np.testing.assert_array_equal(yuyv[0, :4], [16, 128, 16, 128])
        np.testing.assert_array_equal(yuyv[0, 4:8], [235, 128, 235, 128])
        np.testing.assert_array_equal(yuyv_to_rgb(yuyv), flat)
        rgb = pattern()
        back = yuyv_to_rgb(rgb_to_yuyv(rgb)).astype(int)
        self.assertLessEqual(np.abs(back[:280] - rgb[:280]).max(), 1)  # bars: whole pairs

    def test_pad_places_like_openpi(self):
        """640x480 into 64x64: 64x48 with 8 black rows above and below; an odd leftover goes
        below (100x30: ratio 1.5625, 19 rows at row int(22.5) = 22)."""
        img = np.full((480, 640, 3), 200, np.uint8)
        out = resize(img, 64, 64, "pad")
        rows = np.nonzero(out[:, :, 0].any(axis=1))[0]
        self.assertEqual((rows[0], rows[-1]), (8, 55))
        out = resize(np.full((30, 100, 3), 200, np.uint8), 64, 64, "pad")
        rows = np.nonzero(out[:, :, 0].any(axis=1))[0]
        self.assertEqual((rows[0], rows[-1]), (22, 40))
        same = np.arange(64 * 64 * 3, dtype=np.uint8).reshape(64, 64, 3)
        np.testing.assert_array_equal(resize(same, 64, 64, "pad"), same)

    def test_crop_is_the_centre(self):
        """Cropping 640x480 to a square resizes the centre box (80, 0, 560, 480) of the whole
        frame: as scaling the whole frame and cutting its centre would, the filter reads the
        pixels just outside the box at its edges, so only the first and last columns differ from
        cutting the box out first."""
        rgb = pattern()
        got = resize(rgb, 64, 64, "crop")
        box = Image.fromarray(rgb).resize((64, 64), Image.Resampling.BILINEAR, box=(80, 0, 560, 480))
        np.testing.assert_array_equal(got, np.asarray(box))
        cut_first = resize(rgb[:, 80:560], 64, 64, "stretch")
        np.testing.assert_array_equal(got[:, 1:-1], cut_first[:, 1:-1])
        self.assertTrue((got[:, [0, -1]] != cut_first[:, [0, -1]]).any())


class ManifestKeyTest(unittest.TestCase):
    def test_default_and_choices(self):
        self.assertEqual(observation_resize({"observation": {}}), "stretch")
        self.assertEqual(DEFAULT_RESIZE, "stretch")
        for mode in RESIZE_MODES:
            self.assertEqual(observation_resize({"observation": {"resize": mode}}), mode)
        for bad in ("fit", "Stretch", "", 3):
            with self.assertRaises(ValueError) as e:
                observation_resize({"observation": {"resize": bad}})
            for word in ("observation.resize", '"stretch"', '"crop"', '"pad"'):
                self.assertIn(word, str(e.exception))

    def test_committed_bundles_read(self):
        """Bundles written before the key mean stretch."""
        for name in ("mowam-tiny", "mowam-mini"):
            self.assertIn(observation_resize(read_manifest(MODELS / name)), RESIZE_MODES)

    def test_exporters_write_the_key(self):
        from types import SimpleNamespace

        cfg = SimpleNamespace(height=64, width=64, state_dim=1, lang_tokens=2, lang_dim=3, action_dim=1, horizon=2, motion_views=1)
        norm = {k: [0.0] for k in ("state_offset", "action_offset")}
        norm |= {k: [1.0] for k in ("state_scale", "action_scale")}
        norm |= {"motion_offset": [0.0] * 10, "motion_scale": [1.0] * 10}  # lengths are checked
        sampler, control = {"steps": 1, "shift": 1.0, "time_scale": 1.0}, {"rate_hz": 10.0, "execute": 1}
        for mode in (None, *RESIZE_MODES):
            extra = () if mode is None else (mode,)
            text = "\n".join(bundle_sections(cfg, ["a"], ["a"], norm, sampler, control, [], *extra))
            self.assertEqual(tomllib.loads(text)["observation"]["resize"], mode or "stretch")
        with self.assertRaises(ValueError):
            bundle_sections(cfg, ["a"], ["a"], norm, sampler, control, [], "fit")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.test_resize", description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite tests/data/camera/ from the pattern")
    parser.add_argument("--jpeg", action="store_true", help="re-encode the JPEG too")
    args = parser.parse_args(argv)
    if not args.write:
        parser.error("nothing to do: pass --write (run the checks with `python -m unittest tests.test_resize`)")
    write(args.jpeg)
    for f in sorted(DATA.iterdir()):
        print(f"{f.relative_to(MODELS.parent)}: {f.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
