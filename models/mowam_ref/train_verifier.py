"""Train a new verifier for an existing bundle on the policy's own candidates.

    python -m mowam_ref.train_verifier --model BUNDLE --data TRAIN [--data TRAIN2 ...] --val VAL --out DIR
        [--name NAME] [--cache-dir DIR] [--frames-per-episode 8] [--candidates 16] [--seed 0]
        [--features consensus|track|raw] [--loss ranknet|listnet] [--pair-margin 0.02] [--tau 0.1]
        [--perturb-weight 0.2] [--steps 1200] [--batch 16] [--lr 1e-3] [--threads 1]
        [--held DIR] [--report FILE]
    python -m mowam_ref.train_verifier --model BUNDLE --oracle DUMP [--oracle DUMP2 ...] --oracle-val DUMP
        --out DIR [--oracle-held DUMP] [--outcome-margin 0] [the options above but --data/--val/--candidates]

With --oracle the targets are closed-loop outcomes instead of ADE to a demonstration: the
records of `mowam-run eval --dump-candidates` (docs/dataset.md, "Candidate dumps"), one per
chunk the simulator oracle scored, each with the observation the policy encoded, its K
candidates' motion and every candidate's outcome (task progress after its rows on a copy of
the simulator; a success above all). Features come from the bundle's encoder on the dumped
observation (`encode`), the motion is mapped to model units with the bundle's [motion]
affine (what the runtime's verifier scores), and RankNet ranks every pair of a chunk's
candidates whose outcomes differ by more than --outcome-margin (`load_oracle`). The same
Trainer, checkpoint selection (per-chunk AUC on --oracle-val) and export write the bundle;
the report has, on --oracle-val and --oracle-held, the per-chunk pairwise AUC and Spearman
against the outcomes of the old verifier (its dumped scores), the new one and the untrained
nearest-the-mean rule, with bootstrap intervals over chunks (`oracle_report`).

The committed verifier of mowam-mini was trained to rank a demonstration above reduced,
shifted and truncated copies of it; on the policy's own candidates it is at chance
(models/README.md, "Verifier evaluation"). This trains a fresh `model.Verifier` on what it
has to rank at run time, and writes a copy of BUNDLE with only verifier.onnx replaced
(models/README.md, "Retraining the verifier"):

1. Features and candidates come from the bundle itself, with onnxruntime: per sampled frame
   of a `mowam-run collect` set, the encoder's outputs (the verifier graph's pass-through
   inputs, `obs_pooled` for the reference model), the instruction the bundle ships, and K
   candidates from the bundle's denoiser (`reference_sampler.infer`, seeded noise
   `verifier_eval.candidate_noise`); their final x_motion (model units) is what the verifier
   sees at run time. The target of each candidate is its ADE in pixels to the demonstrated
   chunk (the trainer's target, `dataset.Demonstrations.chunks`), computed as
   `verifier_eval.ade_px` does. All of it is cached to one .npz per (bundle, data, frames,
   K, seed), so the graphs run once.
2. The verifier (`model.Verifier`, sizes of the bundle's own verifier by default) gets the
   motion plus features computed from it inside the graph (`ScoredVerifier`: with
   `consensus`, the default, each candidate's deviation from the mean of the K candidates of
   the call), and is trained with a ranking loss over each frame's K candidates ordered by
   ADE: RankNet (logistic loss on every pair whose ADE differs by more than --pair-margin px)
   or ListNet (cross-entropy of softmax(score) against softmax(-ADE / tau)), plus, at
   --perturb-weight, a logistic ranking of the demonstration above its
   `losses.motion_negatives` (the old verifier's training task), so clearly bad motion is
   still rejected.
3. The checkpoint with the best per-frame pairwise AUC on --val (never the training frames)
   is exported with `export.VerifierGraph` / `export.export_graph` (same input and output
   names, dtypes and symbolic K as the bundle's verifier; checked against torch at K = 1, 2,
   5), into a copy of the bundle: every file copied, verifier.onnx replaced, the manifest's
   `name` changed, a header comment added, checksums rewritten (`manifest.rewrite_checksums`),
   then loaded with `reference_sampler.load_bundle` and run at K = 4.

--held DIR scores a held-out set with the old and the new verifier on the same candidates
(the frames and noise `verifier_eval` uses for --samples 4 --seed 0 --candidates 8) and
reports both, with bootstrap intervals over frames; nothing is selected on it.

Needs torch, onnx, onnxscript, onnxruntime and numpy (the export env); the cache and the
statistics need onnxruntime and numpy only.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import reference_sampler as rs
from . import verifier_eval as ve
from .manifest import MANIFEST, read_manifest, rewrite_checksums

CACHE_VERSION = 1


# ---- candidate cache (onnxruntime + numpy) ---------------------------------------------


def encode(bundle: rs.Bundle, images, raw_state, lang, mask) -> dict[str, np.ndarray]:
    """The encoder's outputs for one observation, fed as reference_sampler.infer feeds it."""
    runtime = {"images": images[None], "lang": lang, "lang_mask": mask, "state": rs.normalise_state(bundle, raw_state)}
    enc = bundle.sessions["encoder"]
    names = [o.name for o in enc.get_outputs()]
    return dict(zip(names, enc.run(names, {n: runtime[n] for n in bundle.inputs["encoder"]})))


def bundle_key(bundle: rs.Bundle) -> str:
    """What the cached candidates depend on: the encoder, denoiser and instruction files and
    the manifest's numbers (normalisers, sampler), not the verifier."""
    m = bundle.manifest
    sums = {k: v for k, v in m.get("checksums", {}).items() if k != m["graphs"].get("verifier")}
    parts = {s: m[s] for s in ("observation", "action", "motion", "sampler") if s in m}
    return hashlib.sha256(json.dumps([sums, parts], sort_keys=True).encode()).hexdigest()[:16]


def verifier_feature_names(bundle: rs.Bundle) -> list[str]:
    """The encoder outputs the bundle's verifier takes (obs_pooled for the reference model)."""
    return list(bundle.passthrough["verifier"])


def build_cache(bundle: rs.Bundle, data: Path, per_episode: int, k: int, seed: int, log=print) -> dict[str, np.ndarray]:
    """Frames `verifier_eval.sample_frames(demo, per_episode, seed)` of `data`, each with the
    verifier's encoder features, the demonstrated chunk and K policy candidates."""
    demo, _ = ve.load_data(bundle, Path(data))
    frames = ve.sample_frames(demo, per_episode, seed)
    positive = ve.positive_motion(demo, frames)  # px [B, H, Vm, 10]
    scorer = ve.Scorer(bundle)
    texts = [e["text"] for e in bundle.section("language")["instructions"]]
    langs = {t: rs.load_instruction(bundle, t) for t in demo.instructions}
    feats = {n: [] for n in verifier_feature_names(bundle)}
    cand, old, task, start = [], [], [], time.perf_counter()
    for i, f in enumerate(frames):
        text = demo.texts[demo.frame_episode[f]]
        lang, mask = langs[text]
        images, raw_state = demo.images[f], demo.state[f]
        encoded = encode(bundle, images, raw_state, lang, mask)
        for n in feats:
            feats[n].append(encoded[n][0])
        chunk = rs.infer(bundle, images, raw_state, lang, mask, *ve.candidate_noise(bundle, k, seed, i))
        cand.append(chunk.x_motion)
        old.append(chunk.scores)
        task.append(texts.index(text))
        if log and (i + 1) % 50 == 0:
            rate = (time.perf_counter() - start) / (i + 1)
            log(f"  {data}: {i + 1}/{len(frames)} frames, {rate:.2f} s/frame, ~{rate * (len(frames) - i - 1) / 60:.1f} min left")
    cand = np.stack(cand).astype(np.float32)  # [B, K, H, Vm, 10] model units
    cand_px = scorer.denormalise(cand)
    out = {
        "frames": frames.astype(np.int64),
        "episode": demo.frame_episode[frames].astype(np.int64),
        "step": demo.frame_step[frames].astype(np.int64),
        "task": np.array(task, np.int64),
        "demo_px": positive.astype(np.float32),
        "candidates": cand,
        "ade": ve.ade_px(cand_px, positive[:, None]).astype(np.float32),
        "path_px": ve.path_length_px(cand_px).astype(np.float32),
        "old_scores": np.stack(old).astype(np.float32),
    }
    out.update({f"feat_{n}": np.stack(v).astype(np.float32) for n, v in feats.items()})
    return out


def cached(bundle: rs.Bundle, data: Path, per_episode: int, k: int, seed: int, cache_dir: Path | None, log=print) -> dict[str, np.ndarray]:
    """build_cache, read from / written to cache_dir when given."""
    meta = {"version": CACHE_VERSION, "bundle": bundle_key(bundle), "data": str(Path(data).resolve()), "per_episode": per_episode, "k": k, "seed": seed}
    path = None
    if cache_dir is not None:
        tag = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:12]
        path = Path(cache_dir) / f"candidates-{Path(data).name}-{tag}.npz"
        if path.is_file():
            with np.load(path) as f:
                if json.loads(str(f["meta"])) == meta:
                    log(f"candidates of {data}: cached in {path}")
                    return {n: f[n] for n in f.files if n != "meta"}
    log(f"candidates of {data}: {per_episode} frames per episode, K = {k}, seed {seed}")
    out = build_cache(bundle, data, per_episode, k, seed, log)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, meta=np.array(json.dumps(meta, sort_keys=True)), **out)
        tmp.replace(path)
        log(f"  wrote {path}")
    return out


# ---- oracle dumps: closed-loop outcomes (onnxruntime + numpy) --------------------------

DUMP_FORMAT = 1  # `format` of a `mowam-run eval --dump-candidates` index.json
SUCCESS_ABOVE = 500.0  # a dumped outcome is 1e3 + progress on success; progress is metres


class DumpError(Exception):
    """A `mowam-run eval --dump-candidates` directory that cannot be used with this bundle."""


def read_dump_index(root: Path) -> dict:
    """index.json of a dump, checked for the layout this reader knows."""
    path = Path(root) / "index.json"
    if not path.is_file():
        raise DumpError(f"{root}: no index.json; not a `mowam-run eval --dump-candidates` directory (or one cut short by an error)")
    index = json.loads(path.read_text())
    if index.get("format") != DUMP_FORMAT:
        raise DumpError(f"{path}: format {index.get('format')!r}; this reader knows {DUMP_FORMAT}")
    return index


def verifier_scores(bundle: rs.Bundle, encoded: dict, lang, mask, motion_model: np.ndarray) -> np.ndarray:
    """The bundle's verifier on motion [K, H, Vm, 10] (model units), fed as the runtime feeds it."""
    runtime = {"lang": lang, "lang_mask": mask, "motion": motion_model.astype(np.float32)}
    feeds = {n: runtime[n] for n in bundle.inputs["verifier"] if n in runtime}
    feeds.update({n: encoded[n] for n in bundle.passthrough["verifier"]})
    (scores,) = bundle.sessions["verifier"].run(["score"], feeds)
    return scores.astype(np.float32)


def load_oracle(bundle: rs.Bundle, roots: list[Path], log=print) -> dict[str, np.ndarray]:
    """The records of one or more dumps (docs/dataset.md, "Candidate dumps") as a cache the
    Trainer reads: per record, the encoder's features of the dumped observation (`encode`),
    the candidates' motion in model units (pixels -> (px - offset) / scale per view with the
    bundle's [motion] affine: the final x_motion the runtime's verifier scored), and as the
    cost to rank by (`ade`, lower is better, the key the trainer reads) minus the oracle's
    outcome, so a success (1e3 + progress) is above every failure. Records whose K outcomes
    are all equal (a push chunk that never reaches the block) hold no pair and are left out.
    `old_scores` are the runtime verifier's dumped scores; `old_rescored` the same verifier
    through onnxruntime here (a check that the features and units are the runtime's)."""
    log = log or (lambda s: None)
    d, mot = bundle.dims, bundle.section("motion")
    scorer = ve.Scorer(bundle)
    texts = [e["text"] for e in bundle.section("language")["instructions"]]
    feats = {n: [] for n in verifier_feature_names(bundle)}
    cols = {k: [] for k in ("candidates", "outcomes", "old_scores", "old_rescored", "task", "seed", "episode", "tick", "chunk", "path_px", "chosen")}
    episode = -1
    langs, kept, dropped, start = {}, 0, 0, time.perf_counter()
    want_k = None
    for root in roots:
        index = read_dump_index(root)
        if not index.get("complete", False):
            log(f"warning: {root}: index.json says the dump is not complete; using the episodes it lists")
        for key, want in (("height", d["height"]), ("width", d["width"]), ("horizon", d["H"]), ("action_dim", d["A"]), ("state_dim", d["state_dim"])):
            if index.get(key) != want:
                raise DumpError(f"{root}: {key} {index.get(key)} but the bundle has {want}")
        if list(index.get("motion_views", [])) != list(mot["views"]) or list(index.get("views", [])) != list(bundle.section("observation")["views"]):
            raise DumpError(f"{root}: views {index.get('views')} / motion views {index.get('motion_views')} are not the bundle's")
        affine = index.get("motion_affine", [])
        for v, a in enumerate(affine):
            if not (np.allclose(a["offset"], scorer.offset[v], rtol=0, atol=1e-7) and np.allclose(a["scale"], scorer.scale[v], rtol=0, atol=1e-7)):
                raise DumpError(f"{root}: the dump's [motion] normaliser of view {v} is not the bundle's: its pixels would map to other model units")
        if index.get("model") != bundle.manifest.get("name"):
            log(f"note: {root} was dumped with {index.get('model')!r}, not {bundle.manifest.get('name')!r}: its candidates are that bundle's")
        for e in index["episodes"]:
            episode += 1
            with np.load(Path(root) / e["file"]) as f:
                rec = {n: f[n] for n in f.files}
            text = bytes(rec["instruction"]).decode()
            if text not in texts:
                raise DumpError(f"{root}/{e['file']}: instruction {text!r} is not one of the bundle's: {texts}")
            if text not in langs:
                langs[text] = rs.load_instruction(bundle, text)
            lang, mask = langs[text]
            n, k = rec["outcomes"].shape
            if want_k is None:
                want_k = k
            elif k != want_k:
                raise DumpError(f"{root}/{e['file']}: K = {k}, but earlier records have K = {want_k}; dump one K per set")
            for i in range(n):
                o = rec["outcomes"][i]
                if np.all(o == o[0]):
                    dropped += 1
                    continue
                encoded = encode(bundle, rec["images"][i], rec["state"][i], lang, mask)
                for name in feats:
                    feats[name].append(encoded[name][0])
                px = rec["candidates_motion"][i]
                model = scorer.normalise(px)
                cols["candidates"].append(model)
                cols["outcomes"].append(o)
                cols["old_scores"].append(rec["scores"][i] if "scores" in rec else np.full(k, np.nan, np.float32))
                cols["old_rescored"].append(verifier_scores(bundle, encoded, lang, mask, model))
                cols["task"].append(texts.index(text))
                cols["seed"].append(int(rec["episode_seed"]))
                cols["episode"].append(episode)
                cols["tick"].append(int(rec["tick"][i]))
                cols["chunk"].append(int(rec["chunk"][i]))
                cols["path_px"].append(ve.path_length_px(px))
                cols["chosen"].append(int(rec["chosen"][i]))
                kept += 1
    if kept == 0:
        raise DumpError(f"{', '.join(map(str, roots))}: no record has candidates with different outcomes")
    log(f"oracle records of {', '.join(map(str, roots))}: {kept} with different outcomes ({dropped} with all-equal outcomes left out), "
        f"K = {want_k}, {time.perf_counter() - start:.0f} s")
    out = {n: np.stack(v) for n, v in cols.items()}
    out["candidates"] = out["candidates"].astype(np.float32)
    out["ade"] = (-out["outcomes"]).astype(np.float64)  # the trainer's cost: lower is better
    out.update({f"feat_{n}": np.stack(v).astype(np.float32) for n, v in feats.items()})
    return out


def nearest_mean_scores(candidates_px: np.ndarray) -> np.ndarray:
    """The untrained consensus rule: minus each candidate's ADE (px) to the mean of the K
    candidates of its frame or chunk."""
    return -ve.ade_px(candidates_px, candidates_px.mean(axis=1, keepdims=True))


def oracle_stats(scores: np.ndarray, outcomes: np.ndarray) -> dict:
    """Per chunk, against the oracle's outcomes [B, K] (higher is better): Spearman(score,
    outcome), the pairwise AUC over pairs with different outcomes (as `eval`'s verifier
    diagnostics count them), and whether the top-scored candidate is among the best (chance:
    the share of best candidates)."""
    st = candidate_stats(scores, -outcomes)
    top = outcomes[np.arange(len(outcomes)), np.argmax(scores, axis=1)]
    best = outcomes.max(axis=1)
    hit = (top == best).astype(np.float64)
    chance = (outcomes == best[:, None]).mean(axis=1)
    return {
        "chunks": st["frames"],
        "candidates": st["candidates"],
        "spearman_mean": st["spearman_mean"],
        "auc_mean": st["auc_mean"],
        "auc_pooled": st["auc_pooled"],
        "pairs": st["pairs"],
        "pick_is_best": float(hit.mean()),
        "pick_is_best_chance": float(chance.mean()),
        "pick_success": float((top > SUCCESS_ABOVE).mean()),
        "any_success": float((best > SUCCESS_ABOVE).mean()),
        "_rho": st["_rho"],
        "_auc": st["_auc"],
        "_hit": hit,
    }


def oracle_report(cache: dict, rules: dict[str, np.ndarray], texts: list[str]) -> dict:
    """oracle_stats of each rule's scores on one set, with 95 % bootstrap intervals over
    chunks, per task too, and each rule minus the first ("old") as paired differences."""
    out = {
        "chunks": int(len(cache["outcomes"])),
        "episodes": int(len(np.unique(cache["episode"]))),  # files (a row's episode)
        "scenes": len(set(zip(cache["task"].tolist(), cache["seed"].tolist()))),  # (task, seed): rows share them
    }
    per = {}
    for label, s in rules.items():
        st = oracle_stats(s, cache["outcomes"])
        per[label] = st
        out[label] = public(st) | {
            "auc_mean_ci95": bootstrap_ci(st["_auc"]),
            "spearman_ci95": bootstrap_ci(st["_rho"]),
            "pick_is_best_ci95": bootstrap_ci(st["_hit"]),
            "per_task": {
                texts[t]: public(oracle_stats(s[cache["task"] == t], cache["outcomes"][cache["task"] == t]))
                for t in np.unique(cache["task"])
            },
        }
    first = next(iter(rules))
    for label in list(rules)[1:]:
        out[f"{label}_minus_{first}"] = {
            "auc_mean": per[label]["auc_mean"] - per[first]["auc_mean"],
            "auc_mean_ci95": bootstrap_ci(per[label]["_auc"] - per[first]["_auc"]),
            "spearman_mean": per[label]["spearman_mean"] - per[first]["spearman_mean"],
            "spearman_ci95": bootstrap_ci(per[label]["_rho"] - per[first]["_rho"]),
        }
    return out


def oracle_rules(cache: dict, scorer: "ve.Scorer", trainer=None) -> dict[str, np.ndarray]:
    """The scores compared on an oracle set: the bundle's own verifier (as dumped), the new
    one (when trained), and the nearest-the-mean rule."""
    rules = {"old": cache["old_scores"]}
    if trainer is not None:
        rules["new"] = trainer.score_all(cache)
    rules["nearest_mean"] = nearest_mean_scores(scorer.denormalise(cache["candidates"]))
    return rules


def log_oracle_report(label: str, r: dict, log) -> None:
    for rule in ("old", "new", "nearest_mean"):
        if rule not in r:
            continue
        s = r[rule]
        log(
            f"{label} {rule}: AUC {s['auc_mean']:.3f} [{s['auc_mean_ci95'][0]:.3f}, {s['auc_mean_ci95'][1]:.3f}], "
            f"Spearman {s['spearman_mean']:.3f} [{s['spearman_ci95'][0]:.3f}, {s['spearman_ci95'][1]:.3f}], "
            f"pick is best {s['pick_is_best']:.3f} (chance {s['pick_is_best_chance']:.3f}); {r['chunks']} chunks"
        )


# ---- candidate-level statistics (numpy) ------------------------------------------------


def candidate_stats(scores: np.ndarray, ade: np.ndarray, path_px: np.ndarray | None = None) -> dict:
    """verifier_eval's policy-sample figures for scores/ADE [B, K], plus per-frame values
    (for bootstrap intervals)."""
    rho = np.array([ve.spearman(s, -a) for s, a in zip(scores, ade)])
    auc, agree, pairs = [], 0.0, 0
    for s, a in zip(scores, ade):
        g, n = ve.pairwise_auc(s, a)
        agree, pairs = agree + g, pairs + n
        auc.append(g / n if n else math.nan)
    auc = np.array(auc)
    chosen = ade[np.arange(len(ade)), np.argmax(scores, axis=1)]
    out = {
        "frames": int(len(ade)),
        "candidates": int(ade.shape[1]),
        "spearman_mean": ve.nanmean(rho),
        "auc_mean": ve.nanmean(auc),
        "auc_pooled": agree / pairs if pairs else math.nan,
        "pairs": pairs,
        "ade_chosen_px": float(chosen.mean()),
        "ade_mean_px": float(ade.mean()),
        "ade_best_px": float(ade.min(axis=1).mean()),
        "_rho": rho,
        "_auc": auc,
        "_chosen": chosen,
    }
    if path_px is not None:
        out["spearman_score_vs_path_length"] = ve.nanmean([ve.spearman(s, p) for s, p in zip(scores, path_px)])
    return out


def bootstrap_ci(values: np.ndarray, seed: int = 0, n: int = 4000) -> list[float]:
    """95 % percentile interval of the mean over frames (frames are independent scenes)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 2:
        return [math.nan, math.nan]
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (n, len(v)))].mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def medoid_pick(candidates_px: np.ndarray) -> np.ndarray:
    """Index of the candidate with the least mean ADE to the others (a consensus pick that
    needs every candidate at once; a reference, not something a per-candidate verifier does)."""
    b, k = candidates_px.shape[:2]
    d = np.stack([ve.ade_px(candidates_px, candidates_px[:, j : j + 1]) for j in range(k)], axis=-1)  # [B, K, K]
    return d.sum(axis=-1).argmin(axis=-1)


def public(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if not k.startswith("_")}


# ---- training (torch) ------------------------------------------------------------------


def verifier_config(bundle: rs.Bundle, feats: dict[str, np.ndarray], hidden: int | None, heads: int, layers: int | None):
    """A ModelConfig with the bundle's interface sizes and the verifier's sizes: hidden and
    layers as the bundle's verifier.onnx has them (read from its initializers) unless given."""
    from .config import ModelConfig

    import onnx

    proto = onnx.load(str(bundle.path / bundle.manifest["graphs"]["verifier"]), load_external_data=False)
    init = {i.name: list(i.dims) for i in proto.graph.initializer}
    if hidden is None:
        hidden = init.get("model.verifier.cls", [0, 0, 64])[-1]
    if layers is None:
        found = {int(m.group(1)) for n in init for m in [re.match(r"model\.verifier\.layers\.(\d+)\.", n)] if m}
        layers = max(found) + 1 if found else 2
    d = bundle.dims
    views = list(bundle.section("motion")["views"])
    if set(feats) != {"obs_pooled"}:
        raise SystemExit(f"the verifier takes {sorted(feats)}; model.Verifier takes obs_pooled only")
    return ModelConfig(
        views=d["V"],
        height=d["height"],
        width=d["width"],
        state_dim=d["state_dim"],
        lang_tokens=d["L"],
        lang_dim=d["D"],
        action_dim=d["A"],
        horizon=d["H"],
        motion_views=len(views),
        motion_view_names=tuple(views),
        hidden_video=int(feats["obs_pooled"].shape[-1]),
        verifier_hidden=int(hidden),
        verifier_heads=int(heads),
        verifier_layers=int(layers),
    )


@dataclass
class TrainSettings:
    """The optimisation settings (the CLI's defaults)."""

    seed: int = 0
    loss: str = "ranknet"  # or "listnet"
    tau: float = 0.1  # ListNet target temperature (px of ADE, or of the frame's ADE std with tau_per_frame)
    tau_per_frame: bool = False
    pair_margin: float = 0.02  # RankNet: pairs closer than this (px) are skipped
    perturb_weight: float = 0.2  # demo-vs-perturbation ranking (0: off)
    steps: int = 1200
    batch: int = 16  # frames per step, each with its K candidates
    lr: float = 1e-3
    weight_decay: float = 0.01
    eval_every: int = 100
    features: str = "consensus"  # raw | track | consensus (ScoredVerifier)
    step_embed_std: float = 0.0  # > 0: re-initialise the verifier's step embedding at this std
    input_scale: str = "global"  # standardise inputs over all training candidates ("global"), by their within-frame spread ("within"), or not ("none")


TRACK_PX = 2.0  # scale of the cumulative centre track feature (pixels per unit)


def scored_verifier_class():
    """The exported module (built on first use so the module imports without torch)."""
    import torch
    from torch import nn

    from .model import Verifier

    class ScoredVerifier(nn.Module):
        """model.Verifier on the motion plus derived per-step features, computed inside the
        graph from the model-unit motion with the bundle's [motion] normaliser, then
        standardised (set_input_scale). `score` is what export.VerifierGraph calls.

        - raw: the motion alone (what model.Verifier takes in a trained bundle);
        - track: plus the cumulative centre offset cumsum(dc) in px / TRACK_PX (what an ADE
          is mostly made of);
        - consensus: plus each candidate's deviation from the mean of the K candidates it is
          scored with (motion and track) and its per-step keypoint distance to their mean
          keypoints. The score of a candidate then depends on the others in the same call:
          the runtime scores all K final candidates in one call (docs/bundle-format.md,
          "Sampling"), and with K = 1 the verifier does not run.
        """

        FEATURES = {"raw": 0, "track": 2, "consensus": 2 + 12 + 1}

        def __init__(self, cfg, features: str, offset, scale):
            super().__init__()
            if features not in self.FEATURES:
                raise ValueError(f"features {features!r}: expected one of {sorted(self.FEATURES)}")
            self.features = features
            self.dim = cfg.motion_dim + self.FEATURES[features]
            self.verifier = Verifier(replace(cfg, motion_dim=self.dim))
            self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32).clone())
            self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())
            # Input standardisation (set_input_scale): identity until fitted.
            self.register_buffer("in_offset", torch.zeros(self.dim))
            self.register_buffer("in_scale", torch.ones(self.dim))

        def features_of(self, motion, k: int | None = None):
            """motion [N, H, Vm, 10] model units -> [N, H, Vm, dim]; consensus groups are
            consecutive runs of k candidates (None: all N, as in one graph call)."""
            if self.features == "raw":
                return motion
            px = motion * self.scale + self.offset
            track = px[..., 0:2].cumsum(dim=1)  # [N, H, Vm, 2] centre offset from now
            feats = [motion, track / TRACK_PX]
            if self.features == "consensus":
                n = motion.shape[0]
                g = n if k is None else k
                grouped = lambda x: x.reshape(n // g, g, *x.shape[1:])  # noqa: E731
                dev = lambda x: (grouped(x) - grouped(x).mean(dim=1, keepdim=True)).reshape(x.shape)  # noqa: E731
                span, off = px[..., 6:8], px[..., 8:10]
                kp = torch.stack([track - span / 2, track + span / 2, track + off], dim=-2)  # [N, H, Vm, 3, 2]
                dist = dev(kp).norm(dim=-1).mean(dim=-1, keepdim=True)  # [N, H, Vm, 1] px
                feats += [dev(motion), dev(track) / TRACK_PX, dist]
            return torch.cat(feats, dim=-1)

        def set_input_scale(self, candidates, mode: str = "global", floor: float = 1e-3):
            """Standardise each input component over the training candidates [B, K, H, Vm, 10]
            (model units): `global` by its spread over all of them, `within` by its spread
            among one frame's candidates (which differ by ~0.01-0.1 model units, far less than
            frames do)."""
            with torch.no_grad():
                b, k = candidates.shape[:2]
                f = self.features_of(candidates.reshape(-1, *candidates.shape[2:]), k).reshape(b, k, *candidates.shape[2:4], -1)
                self.in_offset.copy_(f.mean(dim=(0, 1, 2, 3)))
                spread = f.std(dim=1).mean(dim=(0, 1, 2)) if mode == "within" else f.std(dim=(0, 1, 2, 3))
                self.in_scale.copy_(spread.clamp(min=floor))

        def forward(self, motion, lang, lang_mask, obs_pooled, k: int | None = None):
            x = (self.features_of(motion, k) - self.in_offset) / self.in_scale
            return self.verifier(x, lang, lang_mask, obs_pooled)

        def score(self, motion, lang, lang_mask, obs_pooled):
            return self(motion, lang, lang_mask, obs_pooled)

    return ScoredVerifier


class Trainer:
    """Batches of frames from a cache, the ranking losses, and validation scoring."""

    def __init__(self, cfg, bundle: rs.Bundle, args: TrainSettings, log=print):
        import torch

        from .losses import MotionNormalizer

        self.torch = torch
        self.args = args
        self.log = log or (lambda s: None)
        # What `ade` holds: ADE to the demonstration (px), or minus the oracle's outcome
        # ("oracle"); only the log's words differ.
        self.cost = "ade"
        torch.manual_seed(args.seed)
        mot = bundle.section("motion")
        # 10 numbers shared by every view, or (where the manifest has them) one row per view,
        # [Vm, 10], which broadcasts over [N, H, Vm, 10] the same way.
        offset, scale = (rs._f32(mot[k]).reshape(-1, 10) for k in ("offset", "scale"))
        if offset.shape[0] == 1:
            offset, scale = offset[0], scale[0]
        self.model = scored_verifier_class()(cfg, args.features, offset, scale)
        if args.step_embed_std > 0:
            with torch.no_grad():
                self.model.verifier.step_embed.normal_(0.0, args.step_embed_std)
        self.normalizer = MotionNormalizer(offset, scale)
        texts = [e["text"] for e in bundle.section("language")["instructions"]]
        pairs = [rs.load_instruction(bundle, t) for t in texts]
        self.lang = torch.from_numpy(np.concatenate([p[0] for p in pairs]))  # [T, L, D]
        self.mask = torch.from_numpy(np.concatenate([p[1] for p in pairs]))  # [T, L]

    def scores(self, cache: dict, idx: np.ndarray, motion=None):
        """Scores [B, K'] of motion [B, K', H, Vm, 10] (model units; default the candidates)."""
        torch = self.torch
        m = torch.from_numpy(cache["candidates"][idx]) if motion is None else motion
        b, k = m.shape[:2]
        task = torch.from_numpy(cache["task"][idx]).repeat_interleave(k)
        pooled = torch.from_numpy(cache["feat_obs_pooled"][idx]).repeat_interleave(k, dim=0)
        s = self.model(m.reshape(b * k, *m.shape[2:]), self.lang[task], self.mask[task], pooled, k)
        return s.reshape(b, k)

    def losses(self, cache: dict, idx: np.ndarray, gen) -> dict:
        torch = self.torch
        F = torch.nn.functional
        a = self.args
        ade = torch.from_numpy(cache["ade"][idx])
        s = self.scores(cache, idx)
        out = {}
        if a.loss == "listnet":
            # tau in px, or (tau_per_frame) in units of the frame's own ADE spread, so a frame
            # whose candidates all lie close together still has a ranking to teach.
            tau = a.tau * ade.std(dim=1, keepdim=True).clamp(min=1e-3) if a.tau_per_frame else a.tau
            target = torch.softmax(-ade / tau, dim=1)
            out["rank"] = -(target * torch.log_softmax(s, dim=1)).sum(dim=1).mean()
        else:  # ranknet: closer candidate above, on every pair more than pair_margin px apart
            diff_ade = ade[:, None, :] - ade[:, :, None]  # [B, i, j] = ade_j - ade_i
            keep = (diff_ade > a.pair_margin).float()  # i closer than j
            ds = s[:, :, None] - s[:, None, :]  # s_i - s_j
            out["rank"] = (F.softplus(-ds) * keep).sum() / keep.sum().clamp(min=1.0)
        if a.perturb_weight > 0:
            from .losses import motion_negatives

            demo = torch.from_numpy(cache["demo_px"][idx])
            negs = torch.stack(list(motion_negatives(demo, gen).values()), dim=1)  # [B, 3, H, Vm, 10]
            real = ((negs - demo[:, None]).abs().amax(dim=(2, 3, 4)) >= ve.SAME_PX).float()
            both = self.normalizer.normalize(torch.cat([demo[:, None], negs], dim=1))
            sp = self.scores(cache, idx, both)
            term = F.softplus(-(sp[:, :1] - sp[:, 1:]))
            out["perturb"] = (term * real).sum() / real.sum().clamp(min=1.0)
        out["total"] = out["rank"] + a.perturb_weight * out.get("perturb", 0.0)
        return out

    def score_all(self, cache: dict, batch: int = 64) -> np.ndarray:
        torch = self.torch
        self.model.eval()
        with torch.no_grad():
            out = [self.scores(cache, np.arange(i, min(i + batch, len(cache["ade"])))).numpy() for i in range(0, len(cache["ade"]), batch)]
        self.model.train()
        return np.concatenate(out)

    def perturb_accuracy(self, cache: dict, seed: int) -> dict:
        """P(score(demo) > score(neg)) per kind of losses.motion_negatives on a cache's frames."""
        torch = self.torch
        from .losses import motion_negatives

        demo = torch.from_numpy(cache["demo_px"])
        negs = motion_negatives(demo, torch.Generator().manual_seed(seed))
        kinds = list(negs)
        both = self.normalizer.normalize(torch.stack([demo] + [negs[k] for k in kinds], dim=1))
        self.model.eval()
        with torch.no_grad():
            s = torch.cat([self.scores(cache, np.arange(i, min(i + 64, len(demo))), both[i : i + 64]) for i in range(0, len(demo), 64)])
        self.model.train()
        out = {}
        for j, k in enumerate(kinds):
            real = (negs[k] - demo).abs().amax(dim=(1, 2, 3)) >= ve.SAME_PX
            m = (s[:, 0] - s[:, 1 + j])[real].numpy()
            out[k] = float(((m > 0).sum() + 0.5 * (m == 0).sum()) / len(m)) if len(m) else math.nan
        return out

    def fit(self, train: dict, val: dict) -> dict:
        torch = self.torch
        a = self.args
        if a.input_scale != "none":
            self.model.set_input_scale(torch.from_numpy(train["candidates"]), a.input_scale)
        opt = torch.optim.AdamW(self.model.parameters(), lr=a.lr, weight_decay=a.weight_decay)
        warm = max(1, a.steps // 20)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda i: min(1.0, (i + 1) / warm) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(i, a.steps) / a.steps)))
        )
        rng = np.random.default_rng(a.seed)
        gen = torch.Generator().manual_seed(a.seed)
        n = len(train["ade"])
        history, best, best_state = [], None, None
        running, start = {}, time.perf_counter()
        for step in range(1, a.steps + 1):
            idx = rng.choice(n, size=min(a.batch, n), replace=False)
            losses = self.losses(train, idx, gen)
            opt.zero_grad()
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
            opt.step()
            sched.step()
            for k, v in losses.items():
                running[k] = running.get(k, 0.0) + float(v.detach())
            if step % a.eval_every == 0 or step == a.steps:
                stats = candidate_stats(self.score_all(val), val["ade"], val["path_px"])
                row = {
                    "step": step,
                    "minutes": (time.perf_counter() - start) / 60,
                    **{f"train_{k}": v / a.eval_every for k, v in running.items()},
                    "val_auc_mean": stats["auc_mean"],
                    "val_spearman": stats["spearman_mean"],
                    "val_ade_chosen_px": stats["ade_chosen_px"],
                    "val_length_rho": stats["spearman_score_vs_path_length"],
                }
                running = {}
                history.append(row)
                against = (
                    f"chosen ADE {stats['ade_chosen_px']:.3f} px (random {stats['ade_mean_px']:.3f}, best {stats['ade_best_px']:.3f}), "
                    if self.cost == "ade"
                    else "(against the oracle's outcomes), "
                )
                self.log(
                    f"step {step}: loss {row['train_total']:.4f} (rank {row['train_rank']:.4f}"
                    + (f", perturb {row['train_perturb']:.4f}" if "train_perturb" in row else "")
                    + f"); val AUC {stats['auc_mean']:.3f}, Spearman {stats['spearman_mean']:.3f}, "
                    + against
                    + f"length rho {stats['spearman_score_vs_path_length']:.2f}; {row['minutes']:.1f} min"
                )
                if best is None or stats["auc_mean"] > best["val_auc_mean"]:
                    best = row
                    best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.model.load_state_dict(best_state)
        self.model.eval()
        return {"history": history, "best": best}


# ---- export ----------------------------------------------------------------------------


def export_verifier(verifier, cfg, path: Path, doc: str, cache: dict, lang, mask) -> float:
    """verifier.onnx of a ScoredVerifier (it has the `score` that export.VerifierGraph calls)
    through export.export_graph; returns the max |torch - onnxruntime| at K = 1, 2, 5 on real
    candidates."""
    import onnx
    import onnxruntime as ort
    import torch

    from .export import VerifierGraph, export_graph

    verifier.eval()
    t = int(cache["task"][0])
    example = (
        torch.from_numpy(cache["candidates"][0, :2]),
        lang[t : t + 1],
        mask[t : t + 1],
        torch.from_numpy(cache["feat_obs_pooled"][:1]),
    )
    proto = export_graph("verifier", VerifierGraph(verifier).eval(), example, cfg)
    proto.producer_name = "mowam_ref.train_verifier"
    proto.doc_string = doc
    onnx.save_model(proto, path)
    onnx.checker.check_model(str(path), full_check=True)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    worst = 0.0
    pool = cache["candidates"].reshape(-1, *cache["candidates"].shape[2:])  # candidates of every frame
    for i, k in enumerate((1, 2, 5)):
        f = i % len(cache["ade"])
        t = int(cache["task"][f])
        motion = np.resize(pool, (k, *pool.shape[1:]))  # K = 5 may exceed one frame's K
        args = (torch.from_numpy(motion), lang[t : t + 1], mask[t : t + 1], torch.from_numpy(cache["feat_obs_pooled"][f : f + 1]))
        with torch.no_grad():
            expected = verifier(*args).numpy()
        (got,) = sess.run(["score"], {n: x.numpy() for n, x in zip(["motion", "lang", "lang_mask", "obs_pooled"], args)})
        if got.shape != (k,):
            raise RuntimeError(f"verifier.onnx at K = {k}: score shape {got.shape}")
        worst = max(worst, float(np.abs(got - expected).max()))
    if not worst <= 1e-4:
        raise RuntimeError(f"verifier.onnx differs from torch by {worst:.3e}")
    return worst


def io_signature(path: Path) -> list:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    sig = lambda args: [(a.name, a.type, ["K" if isinstance(d, str) else d for d in a.shape]) for a in args]  # noqa: E731
    return [sig(sess.get_inputs()), sig(sess.get_outputs())]


def copy_bundle(src: Path, out: Path) -> None:
    """Copies every file of the bundle into `out`, except top-level *.md (the source's model
    card describes the source); `out`'s own *.md are kept. Refuses an `out` holding anything
    but bundle files and *.md."""
    from .export_trained import clear_bundle

    clear_bundle(out)
    for e in src.iterdir():
        if e.suffix == ".md":
            continue
        if e.is_dir():
            shutil.copytree(e, out / e.name)
        else:
            shutil.copy2(e, out / e.name)


def edit_manifest(out: Path, name: str, comment: list[str]) -> None:
    """New `name`, `comment` lines appended to the header comment block, checksums rewritten."""
    path = out / MANIFEST
    lines = path.read_text().split("\n")
    header = 0
    while header < len(lines) and lines[header].startswith("#"):
        header += 1
    lines[header:header] = ["#", *comment]
    text = "\n".join(lines)
    text, n = re.subn(r'^name = ".*"$', f"name = {json.dumps(name)}", text, count=1, flags=re.MULTILINE)
    if n != 1:
        raise RuntimeError(f"{path}: no top-level `name = \"...\"` line to replace")
    path.write_text(text)
    rewrite_checksums(out)


def seeds_of(data: Path) -> str:
    """'first-last' scene seeds of a collect set (its meta.json) or of a dump (index.json)."""
    index = Path(data) / "index.json"
    if index.is_file():
        seeds = [e["seed"] for e in json.loads(index.read_text())["episodes"]]
    else:
        seeds = [e["seed"] for e in json.loads((Path(data) / "meta.json").read_text())["episodes"]]
    return f"{min(seeds)}-{max(seeds)}" if seeds else "none"


def oracle_manifest_comment(old_name: str, a, n_params: int, step: int, chunks: int, k: int) -> list[str]:
    lines = [
        f"# VERIFIER REPLACED by `python -m mowam_ref.train_verifier --oracle` (models/README.md, \"Retraining the",
        f"# verifier\"): encoder, denoiser, instructions and numbers are {old_name}'s, unchanged (the parameter",
        f"# count above is the old verifier's). The new verifier.onnx ({n_params} parameters, inputs {a.features!r},",
        f"# step {step} of {a.steps}) ranks {old_name}'s own K = {k} candidates by their closed-loop outcome on a copy",
        f"# of the simulator (`mowam-run eval --dump-candidates`): RankNet on pairs whose outcomes differ by more",
        f"# than {a.outcome_margin} (a success above every failure); {chunks} chunks of scene seeds",
        f"# {', '.join(seeds_of(d) for d in a.oracle)}, selected on seeds {seeds_of(a.oracle_val)}.",
    ]
    if a.features == "consensus":
        lines += [
            "# Its score of a candidate depends on the other candidates of the call (their mean): score all",
            "# K candidates of a chunk in one call, as the runtime does.",
        ]
    return lines


def first_dump_record(root: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """(images, raw state, instruction) of a dump's first record."""
    e = read_dump_index(root)["episodes"][0]
    with np.load(Path(root) / e["file"]) as f:
        return f["images"][0], f["state"][0], bytes(f["instruction"]).decode()


def manifest_comment(old_name: str, a, n_params: int, step: int, frames: int) -> list[str]:
    loss = f"ListNet (tau {a.tau}{' x frame ADE std' if a.tau_per_frame else ' px'})" if a.loss == "listnet" else f"RankNet (pairs > {a.pair_margin} px apart)"
    lines = [
        f"# VERIFIER REPLACED by `python -m mowam_ref.train_verifier` (models/README.md, \"Retraining the",
        f"# verifier\"): encoder, denoiser, instructions and numbers are {old_name}'s, unchanged (the parameter",
        f"# count above is the old verifier's). The new verifier.onnx ({n_params} parameters, inputs {a.features!r},",
        f"# step {step} of {a.steps}) ranks {old_name}'s own K = {a.candidates} candidates by ADE to the demonstration:",
        f"# {loss}, plus demo-vs-perturbation ranking at weight {a.perturb_weight}; {frames} frames of scene seeds",
        f"# {', '.join(seeds_of(d) for d in a.data)}, selected on seeds {seeds_of(a.val)}.",
    ]
    if a.features == "consensus":
        lines += [
            "# Its score of a candidate depends on the other candidates of the call (their mean): score all",
            "# K candidates of a chunk in one call, as the runtime does.",
        ]
    return lines


# ---- main ------------------------------------------------------------------------------


def held_report(old: rs.Bundle, new: rs.Bundle, data: Path, cache_dir: Path | None, trainer, log) -> dict:
    """Old and new verifier on the same held-out candidates (verifier_eval's frames and noise
    for --samples 4 --seed 0 --candidates 8), with bootstrap intervals over frames."""
    cache = cached(old, data, 4, 8, 0, cache_dir, log)
    new_scores = trainer.score_all(cache)
    cand_px = ve.Scorer(old).denormalise(cache["candidates"])
    medoid = medoid_pick(cand_px)
    out = {"data": str(data), "frames": int(len(cache["ade"])), "candidates": 8}
    per = {}
    for label, s in (("old", cache["old_scores"]), ("new", new_scores)):
        st = candidate_stats(s, cache["ade"], cache["path_px"])
        per[label] = st
        out[label] = public(st) | {
            "auc_mean_ci95": bootstrap_ci(st["_auc"]),
            "spearman_ci95": bootstrap_ci(st["_rho"]),
            "ade_chosen_ci95": bootstrap_ci(st["_chosen"]),
        }
    out["new_minus_old"] = {
        "auc_mean": per["new"]["auc_mean"] - per["old"]["auc_mean"],
        "auc_mean_ci95": bootstrap_ci(per["new"]["_auc"] - per["old"]["_auc"]),
        "ade_chosen_px": per["new"]["ade_chosen_px"] - per["old"]["ade_chosen_px"],
        "ade_chosen_ci95": bootstrap_ci(per["new"]["_chosen"] - per["old"]["_chosen"]),
    }
    out["medoid_ade_px"] = float(cache["ade"][np.arange(len(medoid)), medoid].mean())
    out["perturbation_accuracy_new"] = trainer.perturb_accuracy(cache, 0)
    return out


def main(argv: list[str] | None = None) -> int:
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    p = argparse.ArgumentParser(prog="python -m mowam_ref.train_verifier", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="bundle whose verifier is replaced (encoder and denoiser are kept)")
    p.add_argument("--data", type=Path, action="append", help="training `mowam-run collect` set (repeat for several): rank by ADE to the demonstration")
    p.add_argument("--val", type=Path, help="validation `collect` set (checkpoint selection)")
    p.add_argument("--oracle", type=Path, action="append", help="training `mowam-run eval --dump-candidates` directory (repeat for several): rank by the oracle's closed-loop outcomes instead of ADE")
    p.add_argument("--oracle-val", type=Path, help="validation dump (other scene seeds; checkpoint selection)")
    p.add_argument("--oracle-held", type=Path, help="held-out dump: old, new and nearest-the-mean on it (reported, never selected on)")
    p.add_argument("--outcome-margin", type=float, default=0.0, help="--oracle: pairs whose outcomes differ by no more than this (m of task progress) are skipped (default 0)")
    p.add_argument("--out", type=Path, required=True, help="the new bundle directory")
    p.add_argument("--name", help="manifest name (default: the bundle's name + '-v2')")
    p.add_argument("--cache-dir", type=Path, help="cache the candidates here (.npz per set)")
    p.add_argument("--frames-per-episode", type=int, default=8, help="training frames sampled per episode (default 8)")
    p.add_argument("--val-frames-per-episode", type=int, default=4, help="validation frames per episode (default 4)")
    p.add_argument("--candidates", type=int, default=16, help="policy candidates per frame, K (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of frames, noise, init and batches")
    p.add_argument("--loss", choices=("ranknet", "listnet"), default="ranknet")
    p.add_argument("--tau", type=float, default=0.1, help="ListNet target temperature, px of ADE (default 0.1)")
    p.add_argument("--tau-per-frame", action="store_true", help="ListNet: tau in units of each frame's ADE standard deviation")
    p.add_argument("--pair-margin", type=float, default=0.02, help="RankNet: pairs closer than this in ADE (px) are skipped (default 0.02)")
    p.add_argument("--perturb-weight", type=float, help="weight of demo-vs-perturbation ranking (0: off; default 0.2, and 0 with --oracle, which has no demonstrations)")
    p.add_argument("--features", choices=("raw", "track", "consensus"), default="consensus", help="the verifier's inputs, computed in the graph from the motion: raw, + cumulative centre track, + deviation from the K candidates' mean (see ScoredVerifier)")
    p.add_argument("--input-scale", choices=("global", "within", "none"), default="global", help="standardise the verifier's inputs over all training candidates (default), by their within-frame spread, or not")
    p.add_argument("--step-embed-std", type=float, default=0.0, help="re-initialise the step embedding at this std (default: model.py's 0.02)")
    p.add_argument("--hidden", type=int, help="verifier width (default: the bundle verifier's)")
    p.add_argument("--heads", type=int, default=2, help="verifier heads (default 2, as mowam-mini's)")
    p.add_argument("--layers", type=int, help="verifier layers (default: the bundle verifier's)")
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--batch", type=int, default=16, help="frames per step (each with K candidates)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--threads", type=int, default=1, help="torch and onnxruntime threads (default 1)")
    p.add_argument("--held", type=Path, help="held-out `collect` set: old vs new verifier on it (reported, never selected on)")
    p.add_argument("--report", type=Path, help="write the training and evaluation report (JSON) here")
    a = p.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731

    import torch

    torch.set_num_threads(a.threads)
    try:
        bundle = rs.load_bundle(a.model, a.threads)
    except rs.SamplerError as e:
        print(f"error: {a.model}: {e}", file=sys.stderr)
        return 2
    if not bundle.has_verifier:
        print(f"error: {a.model} has no verifier (an action-only bundle cannot score motion)", file=sys.stderr)
        return 2
    oracle = bool(a.oracle)
    if oracle and (a.data or a.val):
        p.error("give --data/--val (rank by ADE to demonstrations) or --oracle/--oracle-val (rank by closed-loop outcomes), not both")
    if oracle and a.oracle_val is None:
        p.error("--oracle needs --oracle-val (a dump of other scene seeds, for checkpoint selection)")
    if not oracle and (not a.data or a.val is None):
        p.error("give --data and --val (collect sets), or --oracle and --oracle-val (eval dumps)")
    if not oracle and (a.oracle_val or a.oracle_held):
        p.error("--oracle-val and --oracle-held go with --oracle")
    if oracle and a.loss == "listnet":
        p.error("--loss listnet needs ADE targets; with --oracle use ranknet (outcomes rank, they have no temperature)")
    if oracle and (a.perturb_weight or 0) > 0:
        p.error("--perturb-weight needs demonstrations, which a dump has none of; leave it out with --oracle")
    if a.perturb_weight is None:
        a.perturb_weight = 0.0 if oracle else 0.2
    if a.candidates < 2:
        p.error("--candidates must be at least 2 (a ranking needs two)")
    if a.out.resolve() == a.model.resolve():
        p.error("--out must differ from --model")
    try:
        if oracle:
            train = load_oracle(bundle, a.oracle, log)
            val = load_oracle(bundle, [a.oracle_val], log)
            if train["candidates"].shape[1] != val["candidates"].shape[1]:
                raise DumpError(f"the training dumps have K = {train['candidates'].shape[1]}, --oracle-val K = {val['candidates'].shape[1]}")
        else:
            # Each set gets its own frame/noise seed (seed + 10 i), so two sets never share noise.
            parts = [cached(bundle, d, a.frames_per_episode, a.candidates, a.seed + 10 * i, a.cache_dir, log) for i, d in enumerate(a.data)]
            train = {n: np.concatenate([p[n] for p in parts]) for n in parts[0]}
            val = cached(bundle, a.val, a.val_frames_per_episode, a.candidates, a.seed + 1, a.cache_dir, log)
    except (ve.EvalError, DumpError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    k = int(train["candidates"].shape[1])
    feats = {n[5:]: train[n] for n in train if n.startswith("feat_")}
    cfg = verifier_config(bundle, feats, a.hidden, a.heads, a.layers)
    settings = TrainSettings(**{f: getattr(a, f) for f in TrainSettings.__dataclass_fields__})
    if oracle:
        # Outcome differences are metres of task progress, not pixels of ADE.
        settings = replace(settings, pair_margin=a.outcome_margin)
    trainer = Trainer(cfg, bundle, settings, log)
    trainer.cost = "oracle" if oracle else "ade"
    from .model import param_count

    n_params = param_count(trainer.model)
    what = "chunks" if oracle else "frames"
    log(f"verifier: hidden {cfg.verifier_hidden}, {cfg.verifier_layers} layers, {cfg.verifier_heads} heads, {n_params} parameters; "
        f"{len(train['ade'])} training {what} x K = {k}, {len(val['ade'])} validation {what}")
    old_val = candidate_stats(val["old_scores"], val["ade"], val["path_px"])
    log(f"old verifier on val: AUC {old_val['auc_mean']:.3f}, Spearman {old_val['spearman_mean']:.3f}"
        + ("" if oracle else f", chosen ADE {old_val['ade_chosen_px']:.3f} px"))
    if oracle:
        rescored = max(float(np.abs(c["old_rescored"] - c["old_scores"]).max()) for c in (train, val))
        log(f"old verifier here vs its scores in the dump: max |diff| {rescored:.2e} (the same inputs as at run time)")
    fit = trainer.fit(train, val)
    best = fit["best"]
    log(f"best on val: step {best['step']}, AUC {best['val_auc_mean']:.3f}")

    old_name = bundle.manifest.get("name", a.model.name)
    name = a.name or f"{old_name}-{'oracle-verifier' if oracle else 'v2'}"
    copy_bundle(a.model, a.out)
    target = "closed-loop outcomes" if oracle else "ADE to demonstrations"
    doc = f"MoWAM verifier ({name}: retrained on {old_name}'s own candidates, ranked by {target}, by mowam_ref.train_verifier)"
    diff = export_verifier(trainer.model, cfg, a.out / bundle.manifest["graphs"]["verifier"], doc, val, trainer.lang, trainer.mask)
    log(f"verifier.onnx: torch vs onnxruntime max |diff| = {diff:.3e}")
    old_sig = io_signature(a.model / bundle.manifest["graphs"]["verifier"])
    new_sig = io_signature(a.out / bundle.manifest["graphs"]["verifier"])
    if old_sig != new_sig:
        raise RuntimeError(f"verifier I/O changed: {old_sig} -> {new_sig}")
    if oracle:
        comment = oracle_manifest_comment(old_name, a, n_params, best["step"], len(train["ade"]), k)
    else:
        comment = manifest_comment(old_name, a, n_params, best["step"], len(train["ade"]))
    edit_manifest(a.out, name, comment)
    # The written bundle loads (checksums, signatures) and runs K = 4 on a validation frame.
    new_bundle = rs.load_bundle(a.out, a.threads)
    if oracle:
        images, raw_state, text = first_dump_record(a.oracle_val)
    else:
        demo, _ = ve.load_data(new_bundle, a.val)
        f0 = int(val["frames"][0])
        images, raw_state, text = demo.images[f0], demo.state[f0], demo.texts[demo.frame_episode[f0]]
    lang, mask = rs.load_instruction(new_bundle, text)
    chunk = rs.infer(new_bundle, images, raw_state, lang, mask, *rs.default_noise(new_bundle, 4, 0))
    log(f"wrote {a.out}: loads; K = 4 scores {np.array2string(chunk.scores, precision=3)}")

    report = {
        "bundle": str(a.model),
        "out": str(a.out),
        "name": name,
        "args": {k: ([str(x) for x in v] if isinstance(v, list) else str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
        "parameters": n_params,
        "target": "oracle outcomes" if oracle else "ADE to the demonstration",
        "candidates": k,
        "train_frames": int(len(train["ade"])),
        "val_frames": int(len(val["ade"])),
        "onnx_max_abs_diff": diff,
        "val_old": public(old_val),
        "val_new": public(candidate_stats(trainer.score_all(val), val["ade"], val["path_px"])),
        "best": best,
        "history": fit["history"],
    }
    if not oracle:
        report["val_perturbation_accuracy_new"] = trainer.perturb_accuracy(val, 0)
    else:
        texts = [e["text"] for e in bundle.section("language")["instructions"]]
        scorer = ve.Scorer(bundle)
        report["old_rescored_max_abs_diff"] = rescored
        sets = {"val": val}
        if a.oracle_held is not None:
            try:
                sets["held"] = load_oracle(bundle, [a.oracle_held], log)
            except DumpError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
        report["oracle"] = {}
        for label, c in sets.items():
            r = oracle_report(c, oracle_rules(c, scorer, trainer), texts)
            r["data"] = str(a.oracle_val if label == "val" else a.oracle_held)
            r["seeds"] = seeds_of(Path(r["data"]))
            report["oracle"][label] = r
            log_oracle_report(f"{label} ({r['seeds']})", r, log)
    if a.held is not None:
        report["held"] = held_report(bundle, new_bundle, a.held, a.cache_dir, trainer, log)
        h = report["held"]
        for label in ("old", "new"):
            s = h[label]
            log(
                f"held-out {label}: AUC {s['auc_mean']:.3f} [{s['auc_mean_ci95'][0]:.3f}, {s['auc_mean_ci95'][1]:.3f}], "
                f"Spearman {s['spearman_mean']:.3f}, chosen ADE {s['ade_chosen_px']:.3f} px (random {s['ade_mean_px']:.3f}, "
                f"best {s['ade_best_px']:.3f}), length rho {s['spearman_score_vs_path_length']:.2f}"
            )
        log(f"held-out medoid pick (reference): {h['medoid_ade_px']:.3f} px; new verifier's perturbation accuracy {h['perturbation_accuracy_new']}")
    if a.report is not None:
        a.report.write_text(json.dumps(ve.finite(report), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
