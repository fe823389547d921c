"""Reading `mowam-run collect` datasets (docs/dataset.md) into training chunks (numpy only).

Every successful episode is kept in memory, concatenated; a frame index picks an episode
and a step, and `chunks` cuts the H-step action and motion targets from there. Motion is
kept for the chosen motion views only, in the order given (the bundle's `[motion] views`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .config import OBSERVATION_VIEWS

# Floors of the fitted scales: a component that never varies in the data (e.g. rotation
# deltas) must not be divided by ~0, or the model's noise would become huge raw values.
STATE_SCALE_FLOOR = 0.01
ACTION_SCALE_FLOOR = 0.001
# Pixels of the 64x64 views, per view. Below it is sub-pixel detail: the sim's agentview
# span/palm deltas (std 0.004-0.03 px; their sums are m_str's s, r anyway) and the wrist
# view's components that never change (all but ds_x, s_x: std 0). A model-space error of 1
# then decodes to 0.05 px, well under a pixel, so a floored component stays put in pixels.
MOTION_SCALE_FLOOR = 0.05


def motion_normaliser(values, views: int) -> np.ndarray:
    """A motion offset or scale as [Vm, 10] (broadcast over [B, H, Vm, 10]), from 10 numbers
    shared by every view (checkpoints older than per-view normalisers, action-only models) or
    Vm x 10, view by view, flat (as checkpoints and the bundle's [motion] store them) or nested."""
    v = np.asarray(values, np.float64)
    if v.shape == (10,):
        return np.broadcast_to(v, (views, 10))
    if v.size == 10 * views and v.shape in ((10 * views,), (views, 10)):
        return v.reshape(views, 10)
    raise ValueError(f"motion normaliser of shape {list(v.shape)}; want 10 numbers (shared) or {views} x 10 (one row per motion view)")


class Demonstrations:
    """Every successful episode of a dataset, concatenated, with chunk sampling."""

    def __init__(self, root: Path, horizon: int, motion_views: list[str], future_offset: int, tasks: list[str] | None = None):
        """motion_views: names of the views whose motion is kept (any subset of the dataset's
        views, in the order wanted; [] for an action-only model)."""
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("format") != 1:
            raise SystemExit(f"{root}/meta.json: dataset format {meta.get('format')!r}, this trainer reads format 1")
        self.meta = meta
        # `collect` always writes `views`; the fallback is its order (docs/dataset.md).
        dataset_views = list(meta.get("views", OBSERVATION_VIEWS))
        for name in motion_views:
            if name not in dataset_views:
                raise SystemExit(f"{root}: motion view {name!r} is not one of the dataset's views {dataset_views}")
        if len(set(motion_views)) != len(motion_views):
            raise SystemExit(f"{root}: motion views {list(motion_views)} name a view twice")
        self.motion_views = list(motion_views)
        view_index = [dataset_views.index(n) for n in motion_views]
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
                m = d["motion"]
                if m.ndim != 3 or m.shape[1] != len(dataset_views):
                    raise SystemExit(f"{root}/{e['file']}: motion is {list(m.shape)}, expected [T, {len(dataset_views)}, 10] (one row per view)")
                motion.append(m[:, view_index])  # [T, Vm, 10]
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
        """(action [B, H, A], motion [B, H, Vm, 10], future frame index [B]) for frames; past
        the episode end the arm holds: zero deltas, the last gripper command, the last geometry."""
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
        motion[~inside, :, :6] = 0.0  # m_dyn of every view
        future = start + np.minimum(t + self.future_offset, length - 1)
        return action, motion, future

    def fit_normalisers(self) -> dict[str, list[float]]:
        """Mean / std per component (std floored), over frames and over chunks.

        Motion gets one offset/scale per component PER VIEW, stored flat view by view (numbers
        10v..10v+9 are view v's, in motion_views order; `motion_normaliser` gives [Vm, 10]):
        the views' statistics differ too much for one shared fit (the sim's wrist camera moves
        with the gripper, so only its span changes, by ~18 px, while agentview's r_y varies by
        0.1 px; a shared scale would shrink agentview's variation up to 100x in model space).
        One view gives the 10 numbers of before. Without motion views (action-only) the motion
        normaliser is unused: 0 / 1."""
        everything = np.arange(len(self))
        action, motion, _ = self.chunks(everything)
        def fit(x, floor):
            x = x.reshape(-1, x.shape[-1]).astype(np.float64)
            return x.mean(0).tolist(), np.maximum(x.std(0), floor).tolist()
        so, ss = fit(self.state, STATE_SCALE_FLOOR)
        ao, as_ = fit(action, ACTION_SCALE_FLOOR)
        mo, ms = [], []
        for v in range(motion.shape[2]):
            o, s = fit(motion[:, :, v], MOTION_SCALE_FLOOR)
            mo, ms = mo + o, ms + s
        if not mo:
            mo, ms = [0.0] * motion.shape[-1], [1.0] * motion.shape[-1]
        return {"state_offset": so, "state_scale": ss, "action_offset": ao, "action_scale": as_, "motion_offset": mo, "motion_scale": ms}
