"""Train the reference MoWAM on demonstrations from `mowam-run collect` (docs/dataset.md).

    python -m mowam_ref.train --config configs/mini.toml --data DIR --out RUN_DIR

The losses are the paper's (Sec. III, models/mowam_ref/losses.py): future-frame flow
matching in the video branch, flow matching of action + motion in the action-motion branch
with separate m_dyn and m_str terms, and the verifier's pairwise ranking loss against the
three perturbed negatives. An action-only config (`[model] motion_views = 0`, e.g.
configs/mini-nomotion.toml, the Fast-WAM-like baseline) trains on the same data with the
same schedule, keeping only the action and future-frame terms: no motion loss, no verifier.
`[model] motion_views` names the views with motion (e.g. ["agentview", "wrist"]); an integer
N means the first N observation views (1 = agentview, as mowam-mini was trained).
Normalisers (state, action, motion) are fitted to the data and saved with the checkpoint;
the exporter writes them into the bundle manifest. Motion has one normaliser per motion view
(Vm x 10 numbers, view by view); a checkpoint from before that has 10 shared by every view,
which still loads and resumes (broadcast over the views).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .config import ModelConfig, model_config_from_table
from .dataset import Demonstrations, motion_normaliser
from .language import HashingEmbedder
from .losses import LossWeights, MotionNormalizer, flow_matching_losses, verifier_loss
from .model import MoWAM, param_count

def load_config(path: Path) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


def model_config(cfg: dict) -> ModelConfig:
    try:
        return model_config_from_table(cfg["model"])
    except ValueError as e:
        raise SystemExit(f"[model]: {e}") from None


def same_model_config(saved: dict, mcfg: ModelConfig) -> bool:
    """A checkpoint's model config against this config's, with the motion views resolved to
    names (a checkpoint older than motion_view_names means the first motion_views views)."""
    def named(c: ModelConfig) -> ModelConfig:
        return replace(c, motion_view_names=tuple(c.resolved_motion_views))
    return named(ModelConfig(**saved)) == named(mcfg)


def make_batch(data: Demonstrations, frames: np.ndarray, norm: dict, lang: dict, cfg) -> dict[str, torch.Tensor]:
    action, motion, future = data.chunks(frames)
    so, ss = np.array(norm["state_offset"]), np.array(norm["state_scale"])
    ao, as_ = np.array(norm["action_offset"]), np.array(norm["action_scale"])
    vm = motion.shape[2]
    # [Vm, 10]: each view its own normaliser (10 shared numbers of an older checkpoint broadcast).
    mo, ms = motion_normaliser(norm["motion_offset"], vm), motion_normaliser(norm["motion_scale"], vm)
    texts = [data.texts[e] for e in data.frame_episode[frames]]
    return {
        "images": torch.from_numpy(data.images[frames]),
        "future_images": torch.from_numpy(data.images[future][:, None]),
        "state": torch.from_numpy(((data.state[frames] - so) / ss).astype(np.float32)),
        "lang": torch.from_numpy(np.stack([lang[t][0] for t in texts])),
        "lang_mask": torch.from_numpy(np.stack([lang[t][1] for t in texts])),
        "action": torch.from_numpy(((action - ao) / as_).astype(np.float32)),
        "motion": torch.from_numpy(((motion - mo) / ms).astype(np.float32)),  # [B, H, Vm, 10]
    }


class GoalHead(torch.nn.Module):
    """Training aid, not in the paper and not exported: regresses the instructed object's
    table position from the observation pass's pooled features. On a 2-core CPU budget it
    makes the video branch find the (few-pixel) objects far sooner than the action loss
    alone does; the exported graphs are unchanged."""

    def __init__(self, hidden: int):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(hidden, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, 2))

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(pooled)


GOAL_SCALE = 0.1  # m


GOAL_CENTRE = np.array([0.51, 0.0], np.float32)  # middle of the placement area (m)


def goal_offsets(data: Demonstrations, frames: np.ndarray) -> np.ndarray:
    """The instructed object's (x, y) relative to the TCP (`goal_target = "relative"`).
    Relative, so the arm's own position (in the state) cannot stand in for looking: late
    in a demonstration the TCP sits over the object, and an absolute target is largely
    predictable from the state alone."""
    return data.goal[frames] - data.state[frames, :2]


def goal_targets(data: Demonstrations, frames: np.ndarray, kind: str) -> np.ndarray:
    """Goal-head targets in metres: "relative" (goal_offsets) or "absolute" (the object's
    table position about the middle of the placement area; the committed mini run)."""
    if kind == "relative":
        return goal_offsets(data, frames)
    if kind == "absolute":
        return data.goal[frames] - GOAL_CENTRE
    raise SystemExit(f"[train] goal_target = {kind!r}: expected \"relative\" or \"absolute\"")


def losses_with_goal(model, head, batch, goal, normalizer, weights, goal_weight, shift, margin, gen):
    """The paper's losses (losses.training_losses) plus the goal-localisation term."""
    losses, pooled = flow_matching_losses(model, batch, shift, 1000.0, gen)
    if model.verifier is not None:
        motion_pixels = normalizer.denormalize(batch["motion"])
        losses["rank"] = verifier_loss(model, pooled, batch["lang"], batch["lang_mask"], motion_pixels, normalizer, margin, gen)
    total = sum(getattr(weights, name) * value for name, value in losses.items())
    if goal_weight > 0:
        valid = torch.isfinite(goal).all(dim=1)
        target = goal / GOAL_SCALE
        err = (head(pooled) - torch.nan_to_num(target)).pow(2).sum(dim=1)
        losses["goal"] = (err * valid).sum() / valid.sum().clamp(min=1)
        total = total + goal_weight * losses["goal"]
    losses["total"] = total
    return losses


def learning_rate(step: int, total: int, peak: float, warmup: int) -> float:
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return peak * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))


def train(cfg: dict, data_dir: Path, out: Path, max_minutes: float | None, log=print, stop_after: int | None = None) -> Path:
    t_cfg = cfg["train"]
    torch.set_num_threads(int(t_cfg.get("threads", 2)))
    torch.manual_seed(int(t_cfg["seed"]))
    rng = np.random.default_rng(int(t_cfg["seed"]))
    mcfg = model_config(cfg)
    data = Demonstrations(data_dir, mcfg.horizon, mcfg.resolved_motion_views, future_offset=int(t_cfg["future_offset"]))
    log(f"data: {len(data.starts)} episodes, {len(data)} frames ({data.skipped} skipped), tasks {data.instructions}")
    resumed = None
    if t_cfg.get("resume"):
        resumed = torch.load(t_cfg["resume"], map_location="cpu", weights_only=False)
        if not same_model_config(resumed["model_config"], mcfg):
            raise SystemExit(f"{t_cfg['resume']}: its model config differs from this config's")
        # Keep the normalisers the weights were trained with.
        norm = resumed["normalisers"]
        log(f"resuming from {t_cfg['resume']} (step {resumed['steps']})")
    else:
        norm = data.fit_normalisers()
    embedder = HashingEmbedder(mcfg.lang_tokens, mcfg.lang_dim)
    lang = {t: embedder.embed(t, fill=False) for t in data.instructions}
    model = MoWAM(mcfg)
    if resumed is not None:
        model.load_state_dict(resumed["model"])
    if model.has_motion:
        log(
            f"model: {param_count(model.video)} + {param_count(model.action_motion)} + {param_count(model.verifier)} parameters;"
            f" motion views {mcfg.resolved_motion_views}"
        )
    else:
        # Same data and schedule; the motion and ranking weights have nothing to weigh.
        unused = sorted(set(cfg.get("loss_weights", {})) & {"motion_dyn", "motion_str", "rank"})
        log(
            f"model: action-only (motion_views = 0, no verifier): {param_count(model.video)} + {param_count(model.action_motion)} parameters"
            + (f"; loss weights {', '.join(unused)} unused" if unused else "")
        )
    head = GoalHead(mcfg.hidden_video)
    goal_weight = float(t_cfg.get("goal_weight", 0.0))
    goal_target = str(t_cfg.get("goal_target", "absolute"))
    goal_targets(data, np.arange(1), goal_target)  # refuse a bad value before training
    params = list(model.parameters()) + (list(head.parameters()) if goal_weight > 0 else [])
    opt = torch.optim.AdamW(params, lr=float(t_cfg["lr"]), weight_decay=float(t_cfg["weight_decay"]))
    weights = LossWeights(**cfg.get("loss_weights", {}))
    try:  # a normaliser for another number of views (a mismatched --resume) is refused here
        normalizer = MotionNormalizer(norm["motion_offset"], norm["motion_scale"], views=mcfg.motion_views)
    except ValueError as e:
        raise SystemExit(f"motion normaliser: {e}") from None
    steps, batch, warmup = int(t_cfg["steps"]), int(t_cfg["batch"]), int(t_cfg["warmup"])
    gen = torch.Generator().manual_seed(int(t_cfg["seed"]))
    out.mkdir(parents=True, exist_ok=True)
    history = list(resumed["history"]) if resumed is not None else []
    offset = int(resumed["steps"]) if resumed is not None else 0
    started = time.perf_counter()
    running: dict[str, float] = {}
    step = 0
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = learning_rate(step, steps, float(t_cfg["lr"]), warmup)
        frames = rng.integers(0, len(data), batch)
        b = make_batch(data, frames, norm, lang, mcfg)
        model.train()
        goal = torch.from_numpy(goal_targets(data, frames, goal_target))
        losses = losses_with_goal(model, head, b, goal, normalizer, weights, goal_weight, float(cfg["sampler"]["shift"]), float(t_cfg["margin"]), gen)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, float(t_cfg["clip"]))
        opt.step()
        for k, v in losses.items():
            running[k] = running.get(k, 0.0) + float(v.detach())
        every = int(t_cfg["log_every"])
        if (step + 1) % every == 0:
            elapsed = time.perf_counter() - started
            row = {"step": offset + step + 1, "elapsed_s": round(elapsed, 1), **{k: round(v / every, 5) for k, v in running.items()}}
            history.append(row)
            running = {}
            log(json.dumps(row))
            if (step + 1) % (every * 10) == 0:
                save(out / "checkpoint.pt", model, head, mcfg, norm, cfg, history, offset + step + 1, data)
            if stop_after is not None and step + 1 >= stop_after:
                log(f"stopping at step {offset + step + 1}: --stop-after {stop_after} reached")
                break
            if max_minutes is not None and elapsed > 60 * max_minutes:
                log(f"stopping at step {step + 1}: --max-minutes {max_minutes} reached")
                break
    path = save(out / "checkpoint.pt", model, head, mcfg, norm, cfg, history, offset + step + 1, data)
    log(f"trained {step + 1} steps in {time.perf_counter() - started:.0f} s; checkpoint {path}")
    return path


def save(path: Path, model: MoWAM, head: GoalHead, mcfg, norm, cfg, history, steps, data: Demonstrations) -> Path:
    torch.save(
        {
            "model": model.state_dict(),
            "goal_head": head.state_dict(),  # training aid, never exported
            "model_config": mcfg.__dict__,
            "normalisers": norm,
            "config": cfg,
            "history": history,
            "steps": steps,
            "instructions": data.instructions,
            "data": {"episodes": int(len(data.starts)), "frames": int(len(data)), "skipped": int(data.skipped)},
        },
        path,
    )
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="directory written by mowam-run collect")
    parser.add_argument("--out", type=Path, required=True, help="run directory (checkpoint.pt, log)")
    parser.add_argument("--steps", type=int, help="override [train] steps")
    parser.add_argument("--max-minutes", type=float, help="stop early after this much wall time")
    parser.add_argument("--resume", type=Path, help="start from this checkpoint's weights and normalisers")
    parser.add_argument("--stop-after", type=int, help="stop after this many steps (a multiple of log_every), keeping the schedule of --steps")
    parser.add_argument("--goal-weight", type=float, help="override [train] goal_weight")
    parser.add_argument("--threads", type=int, help="override [train] threads (torch intra-op threads)")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    if args.steps:
        cfg["train"]["steps"] = args.steps
    if args.resume:
        cfg["train"]["resume"] = str(args.resume)
    if args.goal_weight is not None:
        cfg["train"]["goal_weight"] = args.goal_weight
    if args.threads:
        cfg["train"]["threads"] = args.threads
    train(cfg, args.data, args.out, args.max_minutes, log=lambda s: print(s, flush=True), stop_after=args.stop_after)
    return 0


if __name__ == "__main__":
    sys.exit(main())
