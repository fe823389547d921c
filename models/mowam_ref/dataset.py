"""Reading `mowam-run collect` datasets (docs/dataset.md) into training chunks (numpy only).

Every successful episode is kept in memory, concatenated; a frame index picks an episode
and a step, and `chunks` cuts the H-step action and motion targets from there.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# Floors of the fitted scales: a component that never varies in the data (e.g. rotation
# deltas) must not be divided by ~0, or the model's noise would become huge raw values.
STATE_SCALE_FLOOR = 0.01
ACTION_SCALE_FLOOR = 0.001
MOTION_SCALE_FLOOR = 0.05


class Demonstrations:
    """Every successful episode of a dataset, concatenated, with chunk sampling."""

    def __init__(self, root: Path, horizon: int, motion_view: int, future_offset: int, tasks: list[str] | None = None):
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("format") != 1:
            raise SystemExit(f"{root}/meta.json: dataset format {meta.get('format')!r}, this trainer reads format 1")
        self.meta = meta
        self.horizon = horizon
        self.future_offset = future_offset
        images, state, action, motion, starts, lengths, texts = [], [], [], [], [], [], []
        goals = []
        names = meta.get("objects", [])
        skipped = 0
        offset = 0
        for e in meta["episodes"]:
            if not e["success"] or (tasks and e["task"] not in tasks):
                skipped += 1
                continue
            with np.load(root / e["file"]) as d:
                images.append(d["images"])
                state.append(d["state"])
                action.append(d["action"])
                motion.append(d["motion"][:, motion_view])
                # The instructed object's centre (x, y) at each step, for the goal loss.
                named = [i for i, n in enumerate(names) if n in e["task"]]
                objects = d["objects"][:-1] if "objects" in d.files else None
                if named and objects is not None:
                    goals.append(objects[:, named[0], :2])
                else:
                    goals.append(np.full((len(d["state"]), 2), np.nan, np.float32))
            t = len(state[-1])
            starts.append(offset)
            lengths.append(t)
            texts.append(e["task"])
            offset += t
        if not starts:
            raise SystemExit(f"{root}: no successful episodes to train on")
        self.images = np.concatenate(images)
        self.state = np.concatenate(state).astype(np.float32)
        self.action = np.concatenate(action).astype(np.float32)
        self.motion = np.concatenate(motion).astype(np.float32)
        self.goal = np.concatenate(goals).astype(np.float32)
        self.starts = np.array(starts)
        self.lengths = np.array(lengths)
        self.texts = texts
        self.skipped = skipped
        self.instructions = sorted(set(texts), key=texts.index)
        # Frame -> (episode, step) for uniform sampling over frames.
        self.frame_episode = np.repeat(np.arange(len(starts)), lengths)
        self.frame_step = np.concatenate([np.arange(n) for n in lengths])

    def __len__(self) -> int:
        return len(self.state)

    def chunks(self, frames: np.ndarray):
        """(action [B, H, A], motion [B, H, 10], future frame index [B]) for frames; past the
        episode end the arm holds: zero deltas, the last gripper command, the last geometry."""
        h = self.horizon
        ep = self.frame_episode[frames]
        t = self.frame_step[frames]
        start, length = self.starts[ep], self.lengths[ep]
        steps = t[:, None] + np.arange(h)[None]
        inside = steps < length[:, None]
        idx = start[:, None] + np.minimum(steps, length[:, None] - 1)
        action = self.action[idx].copy()
        action[~inside, :6] = 0.0
        motion = self.motion[idx].copy()
        motion[~inside, :6] = 0.0
        future = start + np.minimum(t + self.future_offset, length - 1)
        return action, motion, future

    def fit_normalisers(self) -> dict[str, list[float]]:
        """Mean / std per component (std floored), over frames and over chunks."""
        everything = np.arange(len(self))
        action, motion, _ = self.chunks(everything)
        def fit(x, floor):
            x = x.reshape(-1, x.shape[-1]).astype(np.float64)
            return x.mean(0).tolist(), np.maximum(x.std(0), floor).tolist()
        so, ss = fit(self.state, STATE_SCALE_FLOOR)
        ao, as_ = fit(action, ACTION_SCALE_FLOOR)
        mo, ms = fit(motion, MOTION_SCALE_FLOOR)
        return {"state_offset": so, "state_scale": ss, "action_offset": ao, "action_scale": as_, "motion_offset": mo, "motion_scale": ms}
