"""Paths and helpers shared by the tests (run from models/: python -m unittest discover -s tests)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parent.parent
TINY = MODELS / "mowam-tiny"
SAMPLES = MODELS / "samples"
OBS = SAMPLES / "mowam-tiny-obs.npz"
NOISE_K1 = SAMPLES / "mowam-tiny-noise-k1.npz"
NOISE_K4 = SAMPLES / "mowam-tiny-noise-k4.npz"

HAS_TORCH = importlib.util.find_spec("torch") is not None


def run_module(module: str, *args: str) -> subprocess.CompletedProcess:
    """Run `python -m module args` from models/, as the Rust tests and README do."""
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)], cwd=MODELS, capture_output=True, text=True, check=False
    )
