"""Localisation probe: can a video-branch design find the instructed object, and how fast?

    python -m mowam_ref.probe --data TRAIN_DIR --held HELD_DIR [--set stem=conv --set summary_token=true]
        [--readout video|cnn] [--lr 3e-4] [--steps 1000] [--every 200]

Closed-loop training runs take half an hour on 2 cores; this trains only the observation
pass (or, with `--readout cnn`, a plain CNN baseline) plus a small head that regresses the
instructed object's (x, y) relative to the TCP (`train.goal_offsets`), and prints the
held-out error every `--every` steps, in a minute or two. A design whose probe error does not
fall well below the variance line cannot give the action–motion branch the object's position
either: in the runs behind MoWAM-mini, the designs that stayed near the state-only level here
also failed closed loop, and the one that fell well below it is the one that succeeded.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .config import PRESETS, ModelConfig
from .dataset import Demonstrations
from .language import HashingEmbedder
from .model import ConvStem, MoWAM, instruction_vector
from .train import GOAL_SCALE, GoalHead, goal_offsets


def parse_override(text: str, cfg: ModelConfig) -> tuple[str, object]:
    """`key=value` for a ModelConfig field, typed like the field's default."""
    key, sep, value = text.partition("=")
    kinds = {f.name: type(getattr(cfg, f.name)) for f in fields(cfg)}
    if not sep or key not in kinds:
        raise SystemExit(f"--set {text!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(kinds))}")
    kind = kinds[key]
    if kind is bool:
        if value.lower() not in ("true", "false"):
            raise SystemExit(f"--set {text!r}: {key} takes true or false")
        return key, value.lower() == "true"
    if kind is tuple:  # motion_view_names=agentview,wrist
        return key, tuple(v for v in value.split(",") if v)
    try:
        return key, kind(value)
    except ValueError:
        raise SystemExit(f"--set {text!r}: {key} takes a {kind.__name__}") from None


class CnnBaseline(nn.Module):
    """The video branch's FiLM conv stem (model.ConvStem), then a flatten head with weights
    per position (no attention)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.stem = ConvStem(cfg)
        features = cfg.views * cfg.patches_per_view * cfg.hidden_video
        self.head = nn.Sequential(nn.Linear(features + cfg.state_dim, 256), nn.GELU(), nn.Linear(256, 2))

    def forward(self, images, lang, lang_mask, state):
        b, v, hh, ww, c = images.shape
        x = images.to(torch.float32).permute(0, 1, 4, 2, 3).reshape(b * v, c, hh, ww) / 255.0
        lang_vec = instruction_vector(lang, lang_mask).repeat_interleave(v, dim=0)
        h = F.gelu(self.stem(x, lang_vec))
        return self.head(torch.cat([h.reshape(b, -1), state], dim=1))


class VideoProbe(nn.Module):
    """The observation pass of the video branch plus train.GoalHead on its `obs_pooled`
    (the summary token's output with summary_token = true, else the mean of all tokens)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.video = MoWAM(cfg).video
        self.head = GoalHead(cfg.hidden_video)

    def forward(self, images, lang, lang_mask, state):
        _, pooled = self.video.observe(images, lang, lang_mask, state)
        return self.head(pooled)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.probe", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="training set (mowam-run collect)")
    parser.add_argument("--held", type=Path, required=True, help="held-out set from other scene seeds")
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="ModelConfig override; repeat")
    parser.add_argument("--readout", default="video", choices=["video", "cnn"], help="the video branch, or the CNN baseline")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--every", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cfg = PRESETS[args.preset]
    cfg = replace(cfg, **dict(parse_override(s, cfg) for s in args.set))
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    # The probe trains no motion: no motion views are loaded.
    data = Demonstrations(args.data, cfg.horizon, [], 1)
    held = Demonstrations(args.held, cfg.horizon, [], 1)
    norm = data.fit_normalisers()
    so, ss = np.array(norm["state_offset"], np.float32), np.array(norm["state_scale"], np.float32)
    embedder = HashingEmbedder(cfg.lang_tokens, cfg.lang_dim)
    lang = {t: embedder.embed(t, fill=False) for t in set(data.instructions) | set(held.instructions)}
    net = CnnBaseline(cfg) if args.readout == "cnn" else VideoProbe(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=0.01)
    rng = np.random.default_rng(args.seed)

    def loss(d: Demonstrations, frames: np.ndarray) -> torch.Tensor:
        texts = [d.texts[e] for e in d.frame_episode[frames]]
        out = net(
            torch.from_numpy(d.images[frames]),
            torch.from_numpy(np.stack([lang[t][0] for t in texts])),
            torch.from_numpy(np.stack([lang[t][1] for t in texts])),
            torch.from_numpy((d.state[frames] - so) / ss),
        )
        return (out - torch.from_numpy(goal_offsets(d, frames) / GOAL_SCALE)).pow(2).sum(dim=1).mean()

    held_frames = np.random.default_rng(args.seed + 1).integers(0, len(held), 512)
    target = goal_offsets(held, held_frames) / GOAL_SCALE
    variance = float(((target - target.mean(0)) ** 2).sum(1).mean())
    print(f"probe {args.readout}, {' '.join(args.set) or 'preset ' + args.preset}, lr {args.lr}: "
          f"held-out variance {variance:.3f} ((10 cm)^2; predicting the mean scores this)", flush=True)
    started = time.perf_counter()
    for step in range(args.steps):
        value = loss(data, rng.integers(0, len(data), args.batch))
        opt.zero_grad(set_to_none=True)
        value.backward()
        opt.step()
        if (step + 1) % args.every == 0:
            with torch.no_grad():
                err = float(loss(held, held_frames))
            print(f"step {step + 1}: held-out {err:.3f} (rms {10 * err**0.5:.1f} cm), "
                  f"{time.perf_counter() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
