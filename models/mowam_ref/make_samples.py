"""Write the sample inputs for the tiny bundle (numpy only).

    python -m mowam_ref.make_samples [--out-dir samples]

- mowam-tiny-obs.npz: `images` uint8 [2, 64, 64, 3] (agentview, wrist) of a synthetic
  tabletop with a red cube, a blue block, a green ball and the gripper; `state` float32 [8]
  in raw units (eef xyz m, axis-angle rad, finger positions m).
- mowam-tiny-noise-k1.npz, mowam-tiny-noise-k4.npz: `action` [K, 32, 7] and `motion`
  [K, 32, 1, 10], standard normal from fixed seeds, for cross-implementation parity.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .npz import write_npz

SIZE = 64
HORIZON, ACTION_DIM, MOTION_VIEWS = 32, 7, 1
NOISE_SEEDS = {1: 101, 4: 104}


class Canvas:
    """Float RGB image in [0, 1] with a few filled shapes; pixel centres at (x + 0.5, y + 0.5)."""

    def __init__(self, size: int = SIZE):
        self.img = np.zeros((size, size, 3), dtype=np.float64)
        ys, xs = np.mgrid[0:size, 0:size]
        self.x, self.y = xs + 0.5, ys + 0.5

    def fill(self, mask: np.ndarray, color, alpha: float = 1.0) -> None:
        self.img[mask] = (1 - alpha) * self.img[mask] + alpha * np.asarray(color, dtype=np.float64)

    def rect(self, x0, y0, x1, y1, color, alpha=1.0):
        self.fill((self.x >= x0) & (self.x < x1) & (self.y >= y0) & (self.y < y1), color, alpha)

    def ellipse(self, cx, cy, rx, ry, color, alpha=1.0):
        self.fill(((self.x - cx) / rx) ** 2 + ((self.y - cy) / ry) ** 2 <= 1.0, color, alpha)

    def ball(self, cx, cy, r, color):
        """Disc lit from the upper left."""
        d2 = (self.x - cx) ** 2 + (self.y - cy) ** 2
        inside = d2 <= r * r
        light = np.clip(1.0 - 0.5 * np.hypot(self.x - (cx - 0.35 * r), self.y - (cy - 0.35 * r)) / r, 0.35, 1.0)
        self.img[inside] = (np.asarray(color)[None] * light[inside][:, None]).clip(0, 1)

    def box(self, x0, y0, w, h, depth, color):
        """A block seen from above the front: darker front face, lighter top."""
        c = np.asarray(color, dtype=np.float64)
        self.rect(x0, y0, x0 + w, y0 + depth, np.clip(c * 1.25, 0, 1))
        self.rect(x0, y0 + depth, x0 + w, y0 + depth + h, c * 0.8)

    def to_uint8(self, rng: np.random.Generator) -> np.ndarray:
        grain = rng.normal(0.0, 0.012, self.img.shape)  # sensor noise, so it is not flat colour
        return np.clip(np.rint((self.img + grain) * 255.0), 0, 255).astype(np.uint8)


def table_and_wall(c: Canvas, horizon_y: float) -> None:
    wall = c.y < horizon_y
    c.img[wall] = np.array([0.62, 0.66, 0.72]) * (0.85 + 0.15 * c.y[wall, None] / horizon_y)
    table = ~wall
    t = (c.y[table] - horizon_y) / (SIZE - horizon_y)
    wood = np.array([0.55, 0.38, 0.22]) * (0.8 + 0.25 * t)[:, None]
    # Faint planks, so the surface has texture the patch encoder can see.
    wood *= (1.0 + 0.04 * np.sin(c.x[table] * 0.9 + 2.0 * np.sin(c.y[table] * 0.2)))[:, None]
    c.img[table] = wood
    c.rect(0, horizon_y, SIZE, horizon_y + 1, [0.35, 0.24, 0.14])  # table edge


def agentview(rng: np.random.Generator) -> np.ndarray:
    c = Canvas()
    table_and_wall(c, 24)
    for cx, cy, rx in ((20, 47, 6), (45, 50, 7), (33, 39, 4.5)):  # contact shadows
        c.ellipse(cx, cy, rx, 2.0, [0.0, 0.0, 0.0], alpha=0.3)
    c.box(15, 38, 10, 7, 3, [0.78, 0.12, 0.10])  # red cube
    c.box(39, 44, 13, 5, 2, [0.12, 0.25, 0.75])  # blue block
    c.ball(33, 35, 4.0, [0.15, 0.70, 0.20])  # green ball
    # Gripper coming down from above: arm, palm, two open fingers.
    c.rect(29, 0, 35, 14, [0.70, 0.70, 0.72])
    c.rect(25, 14, 39, 17, [0.45, 0.45, 0.48])
    c.rect(25, 17, 27, 24, [0.30, 0.30, 0.33])
    c.rect(37, 17, 39, 24, [0.30, 0.30, 0.33])
    return c.to_uint8(rng)


def wrist(rng: np.random.Generator) -> np.ndarray:
    c = Canvas()
    table_and_wall(c, 6)  # looking down: mostly table
    c.ellipse(30, 40, 15, 5, [0.0, 0.0, 0.0], alpha=0.25)
    c.box(18, 22, 26, 16, 6, [0.78, 0.12, 0.10])  # red cube, close up
    c.ball(58, 14, 7.0, [0.15, 0.70, 0.20])  # green ball at the edge of view
    # Finger tips in the lower corners of the wrist camera.
    c.rect(4, 48, 14, 64, [0.28, 0.28, 0.31])
    c.rect(50, 48, 60, 64, [0.28, 0.28, 0.31])
    c.rect(4, 46, 14, 48, [0.50, 0.50, 0.53])
    c.rect(50, 46, 60, 48, [0.50, 0.50, 0.53])
    return c.to_uint8(rng)


def observation() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    images = np.stack([agentview(rng), wrist(rng)])
    state = np.array([-0.03, 0.05, 1.10, 3.00, -0.10, 0.05, 0.031, -0.031], dtype=np.float32)
    return {"images": images, "state": state}


def noise(k: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(NOISE_SEEDS[k])
    return {
        "action": rng.standard_normal((k, HORIZON, ACTION_DIM), dtype=np.float32),
        "motion": rng.standard_normal((k, HORIZON, MOTION_VIEWS, 10), dtype=np.float32),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.make_samples", description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parent.parent / "samples")
    args = parser.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    files = {"mowam-tiny-obs.npz": observation()}
    files.update({f"mowam-tiny-noise-k{k}.npz": noise(k) for k in NOISE_SEEDS})
    for name, arrays in files.items():
        write_npz(args.out_dir / name, **arrays)
        print(f"wrote {args.out_dir / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
