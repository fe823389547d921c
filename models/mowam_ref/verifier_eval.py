"""Held-out ranking accuracy of a bundle's verifier, per kind of negative.

    python -m mowam_ref.verifier_eval --model BUNDLE --data DIR [--samples 4] [--seed 0]
        [--candidates 8] [--threads N] [--json OUT]

DIR is a `mowam-run collect` dataset (docs/dataset.md) that the bundle was not trained on.
For each sampled frame t of each successful episode:

- positive: the demonstrated chunk motion[t : t+H] of the bundle's motion views, cut by
  `dataset.Demonstrations.chunks` (the trainer's own target, holding past the episode end);
- negatives: `losses.motion_negatives` of that chunk (reduced, shifted, truncated: the
  verifier's training negatives, built with torch, seeded), one of each kind per frame;
- the positive and its negatives are normalised with the manifest's [motion] offset/scale
  and scored in one verifier call (K = 1 + kinds), after the encoder, with onnxruntime and
  the encoder outputs fed by name as the runtime does (reference_sampler).

Reported per kind: P(score(pos) > score(neg)) with a 95 % Wilson interval (score ties count
one half; a negative within SAME_PX = 0.01 px of its positive, where the demonstration
holds still, is left out and counted as `identical`) and the mean margin
score(pos) - score(neg). Chance is 0.5.

"policy samples" (unless --candidates 0): K candidates from the bundle's own denoiser
(reference_sampler.infer, seeded noise per frame), each at an ADE in pixels from the
demonstration (mean distance of the two fingertips and the palm over the H steps and motion
views, keypoints rebuilt from [cumsum(dc), s, r] relative to the current centre). Reported:
the per-frame Spearman correlation of score with -ADE (mean over frames), the pairwise AUC
(P(higher score | lower ADE), within a frame), the ADE of the verifier's choice against a
random pick (mean) and the best candidate, and the Spearman correlation of score with the
candidate's path length (a verifier that just prefers moving further shows there). That is the candidate-level signal best-of-K
selection needs; the perturbation accuracy alone does not show it.

Needs onnxruntime and numpy, plus torch for the negatives (only imported to build them).
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import sys
from pathlib import Path

import numpy as np

from . import reference_sampler as rs
from .dataset import Demonstrations

CHANCE = (
    "chance: a verifier that cannot tell a demonstration from a perturbed copy ranks it first "
    "half the time (accuracy 0.5, margin 0); for policy samples Spearman 0, AUC 0.5, chosen ADE = mean ADE"
)
Z95 = 1.959964
# A negative within this of its positive (max |difference|, pixels) is not a negative: the
# demonstration holds still there (after the reach, or past the episode end), so scaling or
# truncating its zero deltas changes only float rounding (~1e-6 px), and its "ranking" would
# be a coin flip on that rounding. Such pairs are left out and counted.
SAME_PX = 0.01


class EvalError(Exception):
    """A bundle or dataset this evaluation cannot run on."""


# ---- statistics -----------------------------------------------------------------------


def wilson(successes: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion (successes may hold half-counted ties)."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # At p = 0 or 1 one bound is exactly 0 or 1; rounding would leave it 1e-17 off.
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return (lo, hi)


def ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties averaged (what Spearman's rho needs; no scipy in the light env)."""
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x), np.float64)
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        same = x == v
        if same.sum() > 1:
            r[same] = r[same].mean()
    return r


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho; nan when either side is constant (no ordering to agree with)."""
    ra, rb = ranks(np.asarray(a, np.float64)), ranks(np.asarray(b, np.float64))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return float((ra * rb).sum() / denom) if denom > 0 else math.nan


def pairwise_auc(scores: np.ndarray, ade: np.ndarray) -> tuple[float, int]:
    """(agreements, pairs): over pairs with different ADE, 1 when the closer candidate scores
    higher, 1/2 on a score tie."""
    i, j = np.triu_indices(len(scores), k=1)
    keep = ade[i] != ade[j]
    i, j = i[keep], j[keep]
    closer_first = ade[i] < ade[j]
    ds = np.where(closer_first, scores[i] - scores[j], scores[j] - scores[i])
    return float((ds > 0).sum() + 0.5 * (ds == 0).sum()), int(len(i))


def keypoints(motion: np.ndarray) -> np.ndarray:
    """Pixel motion [..., H, Vm, 10] -> left, right, palm [..., H, Vm, 3, 2] relative to the
    current centre (the inverse of losses.motion_from_keypoints up to that offset)."""
    centre = np.cumsum(motion[..., 0:2], axis=-3)
    span, offset = motion[..., 6:8], motion[..., 8:10]
    return np.stack([centre - span / 2, centre + span / 2, centre + offset], axis=-2)


def ade_px(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean keypoint distance (pixels) over steps, views and the three keypoints."""
    return np.linalg.norm(keypoints(a) - keypoints(b), axis=-1).mean(axis=(-3, -2, -1))


def path_length_px(motion: np.ndarray) -> np.ndarray:
    """Distance the gripper centre travels, summed over steps and views (pixels)."""
    return np.linalg.norm(motion[..., 0:2], axis=-1).sum(axis=(-2, -1))


# ---- data -----------------------------------------------------------------------------


def load_data(bundle: rs.Bundle, root: Path) -> tuple[Demonstrations, dict]:
    """The dataset's successful episodes of the tasks the bundle has instructions for, with
    the bundle's motion views; plus a summary of what was left out."""
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise EvalError(f"{root}: no meta.json; --data must be a `mowam-run collect` directory")
    meta = json.loads(meta_path.read_text())
    if not meta.get("complete", True):
        print(f"warning: {root}/meta.json says complete = false (collection was cut short)", file=sys.stderr)
    d = bundle.dims
    if (meta.get("height", d["height"]), meta.get("width", d["width"])) != (d["height"], d["width"]):
        raise EvalError(f"{root}: images are {meta['height']}x{meta['width']}, the bundle takes {d['height']}x{d['width']}")
    obs_views = bundle.section("observation")["views"]
    views = meta.get("views", obs_views)
    if views != obs_views:
        raise EvalError(f"{root}: views {views}, the bundle's are {obs_views}")
    known = [e["text"] for e in bundle.section("language").get("instructions", [])]
    episodes = meta.get("episodes", [])
    if not any(e["success"] and e["task"] in known for e in episodes):
        tasks = sorted({e["task"] for e in episodes})
        raise EvalError(f"{root}: no successful episode of a task the bundle has an instruction for (bundle: {known}; data: {tasks})")
    summary = {
        "episodes_in_data": len(episodes),
        "episodes_failed": sum(not e["success"] for e in episodes),
        "episodes_unknown_task": sum(e["success"] and e["task"] not in known for e in episodes),
    }
    motion_views = list(bundle.section("motion")["views"])
    try:
        demo = _demonstrations(root, d["H"], motion_views, views, known)
    except SystemExit as e:  # the trainer's reader refuses with SystemExit
        raise EvalError(str(e)) from e
    return demo, summary


def _demonstrations(root: Path, horizon: int, motion_views: list[str], views: list[str], tasks: list[str]):
    """Demonstrations whose chunks give motion [B, H, Vm, 10] for the named views. dataset.py
    takes view names (`motion_views`); its older form took one index (`motion_view`) and cut
    [B, H, 10] (see `positive_motion`), which covers a one-view bundle such as mowam-mini."""
    if "motion_views" in inspect.signature(Demonstrations).parameters:
        return Demonstrations(root, horizon, motion_views=motion_views, future_offset=0, tasks=tasks)
    if len(motion_views) != 1:
        raise EvalError(f"this dataset.py reads one motion view; the bundle has {motion_views}")
    return Demonstrations(root, horizon, motion_view=views.index(motion_views[0]), future_offset=0, tasks=tasks)


def positive_motion(demo: Demonstrations, frames: np.ndarray) -> np.ndarray:
    """The trainer's motion target of each frame, [B, H, Vm, 10] pixels."""
    motion = demo.chunks(frames)[1].astype(np.float32)
    return motion[:, :, None] if motion.ndim == 3 else motion  # older dataset.py: one view, [B, H, 10]


def sample_frames(demo: Demonstrations, per_episode: int, seed: int) -> np.ndarray:
    """Up to `per_episode` distinct steps of every episode (seeded), as global frame indices."""
    rng = np.random.default_rng(seed)
    frames = []
    for start, length in zip(demo.starts, demo.lengths):
        steps = np.sort(rng.choice(int(length), size=min(per_episode, int(length)), replace=False))
        frames.append(start + steps)
    return np.concatenate(frames)


def build_negatives(positive_px: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """losses.motion_negatives of the positives [B, H, Vm, 10] (pixels), as numpy. torch is
    imported here only, so a refused bundle or the statistics need no torch."""
    try:
        import torch

        from .losses import motion_negatives
    except ImportError as e:
        raise EvalError(f"building the negatives needs torch (losses.py); run with ../.venv-export/bin/python ({e})") from e
    torch.set_num_threads(1)  # a few small tensors; don't spin up a thread pool
    gen = torch.Generator().manual_seed(seed)
    negs = motion_negatives(torch.from_numpy(positive_px.astype(np.float32)), gen)
    return {k: v.numpy().astype(np.float32) for k, v in negs.items()}


# ---- scoring --------------------------------------------------------------------------


class Scorer:
    """Encoder + verifier of one bundle, fed exactly as reference_sampler.infer feeds them."""

    def __init__(self, bundle: rs.Bundle):
        self.bundle = bundle
        mot = bundle.section("motion")
        # [Vm, 10]: 10 numbers shared by every view, or 10 per view (as reference_sampler decodes).
        self.offset = rs._motion_affine(mot["offset"], bundle.dims["Vm"])
        self.scale = rs._motion_affine(mot["scale"], bundle.dims["Vm"])

    def normalise(self, px: np.ndarray) -> np.ndarray:
        return ((px.astype(np.float32) - self.offset) / self.scale).astype(np.float32)

    def denormalise(self, x: np.ndarray) -> np.ndarray:
        return x * self.scale + self.offset

    def score(self, images, raw_state, lang, mask, motion_px: np.ndarray) -> np.ndarray:
        """Scores [K] of pixel motion [K, H, Vm, 10] for one observation."""
        b = self.bundle
        runtime = {"images": images[None], "lang": lang, "lang_mask": mask, "state": rs.normalise_state(b, raw_state)}
        enc = b.sessions["encoder"]
        names = [o.name for o in enc.get_outputs()]
        encoded = dict(zip(names, enc.run(names, {n: runtime[n] for n in b.inputs["encoder"]})))
        feeds = {n: runtime[n] for n in b.inputs["verifier"] if n in runtime}
        feeds.update({n: encoded[n] for n in b.passthrough["verifier"]})
        feeds["motion"] = self.normalise(motion_px)
        (scores,) = b.sessions["verifier"].run(["score"], feeds)
        return scores.astype(np.float32)


def candidate_noise(bundle: rs.Bundle, k: int, seed: int, frame: int):
    """Seeded noise of frame `frame`: different per frame, the same on every run."""
    derived = int(np.random.SeedSequence([seed, frame]).generate_state(1)[0])
    return rs.default_noise(bundle, k, derived)


# ---- evaluation -----------------------------------------------------------------------


def evaluate(model: Path, data: Path, samples: int, seed: int, candidates: int, threads: int | None, log=print) -> dict:
    try:
        bundle = rs.load_bundle(model, threads)
    except rs.SamplerError as e:
        raise EvalError(f"{model}: {e}") from e
    if not bundle.has_verifier:
        what = "an action-only bundle (no [motion], no verifier graph)" if bundle.dims["Vm"] == 0 else "a bundle without a verifier graph"
        raise EvalError(f"{model} is {what}: there is no verifier to evaluate")
    if samples < 1:
        raise EvalError("--samples must be at least 1")
    if candidates == 1 or candidates < 0:
        raise EvalError("--candidates must be 0 (skip policy samples) or at least 2 (a ranking needs two)")

    demo, summary = load_data(bundle, Path(data))
    frames = sample_frames(demo, samples, seed)
    positive = positive_motion(demo, frames)
    negatives = build_negatives(positive, seed)
    kinds = list(negatives)
    scorer = Scorer(bundle)
    langs = {t: rs.load_instruction(bundle, t) for t in demo.instructions}

    margins = {k: [] for k in kinds}
    identical = {k: 0 for k in kinds}
    neg_ade = {k: [] for k in kinds}
    policy = {"rho_length": [], "rho": [], "agree": 0.0, "pairs": 0, "auc": [], "chosen": [], "mean": [], "best": []}
    for i, f in enumerate(frames):
        text = demo.texts[demo.frame_episode[f]]
        lang, mask = langs[text]
        images, raw_state = demo.images[f], demo.state[f]
        batch = np.stack([positive[i]] + [negatives[k][i] for k in kinds])
        scores = scorer.score(images, raw_state, lang, mask, batch)
        for j, k in enumerate(kinds):
            if np.abs(batch[1 + j] - batch[0]).max() < SAME_PX:
                identical[k] += 1
                continue
            margins[k].append(float(scores[0] - scores[1 + j]))
            neg_ade[k].append(float(ade_px(batch[1 + j], batch[0])))
        if candidates:
            chunk = rs.infer(bundle, images, raw_state, lang, mask, *candidate_noise(bundle, candidates, seed, i))
            cand = scorer.denormalise(chunk.x_motion)
            ade = ade_px(cand, positive[i][None])
            policy["rho"].append(spearman(chunk.scores, -ade))
            policy["rho_length"].append(spearman(chunk.scores, path_length_px(cand)))
            agree, pairs = pairwise_auc(chunk.scores, ade)
            policy["agree"] += agree
            policy["pairs"] += pairs
            if pairs:
                policy["auc"].append(agree / pairs)
            policy["chosen"].append(float(ade[chunk.chosen]))
            policy["mean"].append(float(ade.mean()))
            policy["best"].append(float(ade.min()))
        if log and (i + 1) % 10 == 0:
            log(f"  {i + 1}/{len(frames)} frames")

    report = {
        "bundle": str(model),
        "data": str(data),
        "seed": seed,
        "samples_per_episode": samples,
        "episodes": int(len(demo.starts)),
        **summary,
        "frames": int(len(frames)),
        "tasks": {t: int(sum(demo.texts[demo.frame_episode[f]] == t for f in frames)) for t in demo.instructions},
        "verifier_k": 1 + len(kinds),
        "chance": CHANCE,
        "kinds": {},
    }
    all_m = []
    for k in kinds:
        m = np.array(margins[k])
        all_m.append(m)
        report["kinds"][k] = rank_stats(m) | {
            "identical": identical[k],
            "mean_negative_ade_px": float(np.mean(neg_ade[k])) if neg_ade[k] else math.nan,
        }
    # Pairs from one frame share its positive, so this interval is a little optimistic.
    report["overall"] = rank_stats(np.concatenate(all_m))
    if candidates:
        valid = np.array(policy["rho"])
        valid = valid[np.isfinite(valid)]
        report["policy_samples"] = {
            "candidates": candidates,
            "frames": len(policy["rho"]),
            "spearman_mean": nanmean(policy["rho"]),
            "spearman_frames": int(len(valid)),
            # Frames are independent scenes, so the spread over them sizes the mean's error.
            "spearman_sem": float(valid.std(ddof=1) / math.sqrt(len(valid))) if len(valid) > 1 else math.nan,
            # Every training negative moves less than, or off, the demonstration: a verifier
            # can score well on them by preferring long paths, which this shows.
            "spearman_score_vs_path_length": nanmean(policy["rho_length"]),
            "auc_mean": float(np.mean(policy["auc"])) if policy["auc"] else math.nan,
            "auc_pooled": policy["agree"] / policy["pairs"] if policy["pairs"] else math.nan,
            "pairs": policy["pairs"],
            "ade_chosen_px": float(np.mean(policy["chosen"])),
            "ade_mean_px": float(np.mean(policy["mean"])),
            "ade_best_px": float(np.mean(policy["best"])),
        }
    return report


def nanmean(values) -> float:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else math.nan


def rank_stats(margins: np.ndarray) -> dict:
    n = int(len(margins))
    wins, ties = int((margins > 0).sum()), int((margins == 0).sum())
    successes = wins + 0.5 * ties
    lo, hi = wilson(successes, n)
    return {
        "n": n,
        "wins": wins,
        "ties": ties,
        "accuracy": successes / n if n else math.nan,
        "ci95": [lo, hi],
        "mean_margin": float(margins.mean()) if n else math.nan,
    }


def table(r: dict) -> str:
    lines = [
        f"verifier of {r['bundle']} on {r['data']}: {r['frames']} frames ({r['episodes']} episodes x <= "
        f"{r['samples_per_episode']}, seed {r['seed']}), K = {r['verifier_k']} per verifier call",
        r["chance"],
        f"{'kind':<11} {'n':>5} {'accuracy':>9} {'95% CI':>15} {'margin':>9} {'neg ADE px':>11} {'identical':>10}",
    ]
    for k, s in list(r["kinds"].items()) + [("overall", r["overall"])]:
        ci = f"[{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]"
        extra = f"{s['mean_negative_ade_px']:>11.2f} {s['identical']:>10}" if "identical" in s else ""
        lines.append(f"{k:<11} {s['n']:>5} {s['accuracy']:>9.3f} {ci:>15} {s['mean_margin']:>9.3f} {extra}".rstrip())
    p = r.get("policy_samples")
    if p:
        lines += [
            f"policy samples: K = {p['candidates']} denoiser candidates per frame, ranked by ADE to the demonstration",
            f"  Spearman(score, -ADE) {p['spearman_mean']:.3f} +- {p['spearman_sem']:.3f} (mean, s.e. over {p['spearman_frames']} frames); "
            f"pairwise AUC {p['auc_mean']:.3f} per frame, {p['auc_pooled']:.3f} pooled over {p['pairs']} pairs",
            f"  Spearman(score, path length) {p['spearman_score_vs_path_length']:.3f}: how much the score just rewards moving further",
            f"  ADE px: verifier's choice {p['ade_chosen_px']:.3f}, random pick {p['ade_mean_px']:.3f}, best {p['ade_best_px']:.3f}",
        ]
    return "\n".join(lines)


def finite(x):
    """NaN (nothing to measure, e.g. no pairs) -> null, so the JSON is strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mowam_ref.verifier_eval", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="bundle directory (with a verifier)")
    p.add_argument("--data", type=Path, required=True, help="held-out `mowam-run collect` directory")
    p.add_argument("--samples", type=int, default=4, help="frames sampled per episode (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the frames, negatives and candidate noise")
    p.add_argument("--candidates", type=int, default=8, help="policy samples per frame (0: skip them; default 8)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads (default: onnxruntime's)")
    p.add_argument("--json", type=Path, help="write the report here")
    a = p.parse_args(argv)
    try:
        report = evaluate(a.model, a.data, a.samples, a.seed, a.candidates, a.threads, log=lambda s: print(s, file=sys.stderr, flush=True))
    except EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(report))
    if a.json is not None:
        a.json.write_text(json.dumps(finite(report), indent=2, allow_nan=False) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
