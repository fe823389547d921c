"""Export a trained checkpoint (mowam_ref.train) to a format-1 bundle.

    python -m mowam_ref.export_trained --checkpoint RUN/checkpoint.pt --out DIR [--name NAME]
                                       [--resize stretch|crop|pad]

Same graphs and checks as mowam_ref.export (dynamo exporter, opset 18, torch vs onnxruntime),
but with the trained weights, the normalisers fitted to the training data and one
instruction file per task the model was trained on. Top-level *.md files in DIR (the model
card) are kept; every other bundle file is rewritten. The bundle follows the checkpoint's
model config: an action-only checkpoint (motion_views = 0, e.g. configs/mini-nomotion.toml)
gives an action-only bundle (no verifier.onnx, no [motion]); `[motion] views` are the
checkpoint's motion views (one older than that key: the first motion_views views, i.e. agentview).
`[motion] offset`/`scale` are the checkpoint's: 10 numbers for one motion view (or when every
view's are equal, e.g. a checkpoint from before per-view normalisers), else 10 per view.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import torch

from . import config as C
from .config import ModelConfig
from .export import ACTION_ONLY_COMMENT, export_graphs, parameter_comment
from .language import HashingEmbedder, slug
from .manifest import DEFAULT_RESIZE, MANIFEST, RESIZE_MODES, bundle_sections, toml_value, write_manifest
from .model import MoWAM
from .npz import write_npz


def load(checkpoint: Path) -> tuple[MoWAM, ModelConfig, dict]:
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    # A checkpoint without motion_view_names gets the default: the first motion_views views.
    cfg = ModelConfig(**ckpt["model_config"])
    model = MoWAM(cfg)
    model.load_state_dict(ckpt["model"])
    return model.eval(), cfg, ckpt


def write_trained_instructions(out: Path, cfg: ModelConfig, texts: list[str]) -> list[dict]:
    """One padded `.npz` embedding per trained instruction under out/instructions; the
    manifest's `[[language.instructions]]` entries."""
    embedder = HashingEmbedder(cfg.lang_tokens, cfg.lang_dim)
    (out / "instructions").mkdir()
    entries = []
    for text in texts:
        lang, mask = embedder.embed(text, fill=False)
        rel = f"instructions/{slug(text)}.npz"
        write_npz(out / rel, lang=lang, mask=mask)
        entries.append({"text": text, "file": rel})
    return entries


def clear_bundle(out: Path) -> None:
    """Removes bundle files, keeps the model card (*.md); refuses a directory with anything else."""
    if out.exists():
        for e in out.iterdir():
            if e.suffix == ".md":
                continue
            if e.name == "instructions" and e.is_dir():
                shutil.rmtree(e)
            elif e.name == MANIFEST or e.suffix in (".onnx", ".data"):
                e.unlink()
            else:
                raise SystemExit(f"{out} holds {e.name}, which is not a bundle file; choose another --out")
    out.mkdir(parents=True, exist_ok=True)


def manifest_text(name: str, checkpoint: Path, cfg: ModelConfig, model: MoWAM, ckpt: dict, instructions: list[dict], resize: str = DEFAULT_RESIZE,
                  config: str | None = None) -> str:
    v = toml_value
    n = ckpt["normalisers"]
    d = ckpt["data"]
    sampler = ckpt["config"]["sampler"]
    r = lambda xs: [float(f"{x:.6g}") for x in xs]  # noqa: E731
    # The motion model's lines are unchanged, so re-exporting mowam-mini gives the same manifest.
    config = config or ("configs/mini.toml" if model.has_motion else "configs/mini-nomotion.toml")
    verifier = f", verifier hidden {cfg.verifier_hidden}" if model.has_motion else ", action-only"
    lines = [
        f"# MoWAM model bundle, format 1. Written by `python -m mowam_ref.export_trained` from {checkpoint.name}",
        f"# (models/ in the mowam repository); training: `python -m mowam_ref.train --config {config}`.",
        "#",
        f"# Weights: the reference MoWAM (models/mowam_ref/model.py), hidden {cfg.hidden_video}/{cfg.hidden_am},",
        f"# {cfg.layers} layers per branch, {cfg.heads} heads x {cfg.head_dim}, patch {cfg.patch} ({cfg.stem} stem"
        + (", summary token" if cfg.summary_token else "") + f"){verifier};",
        parameter_comment(model),
        f"# TRAINED for {ckpt['steps']} steps on {d['episodes']} scripted-expert demonstrations ({d['frames']} frames) of the",
        "# built-in simulated arm (mowam-run collect); see README.md in this directory.",
        *([] if model.has_motion else ["#", *ACTION_ONLY_COMMENT]),
        "#",
        "# Language: stand-in embeddings (models/mowam_ref/language.py, hashing tokenizer), .npz with a mask.",
        "# Normalisers: mean and standard deviation (floored) of the training data.",
        "",
        "format = 1",
        f"name = {v(name)}",
        "",
    ]
    normalisers = {k: r(xs) for k, xs in n.items()}
    lines += bundle_sections(cfg, C.OBSERVATION_VIEWS, cfg.resolved_motion_views, normalisers, sampler, C.CONTROL, instructions, resize)
    return "\n".join(lines)


def export_checkpoint(checkpoint: Path, out: Path, name: str | None = None, log=print, resize: str = DEFAULT_RESIZE,
                      config: str | None = None) -> None:
    model, cfg, ckpt = load(checkpoint)
    name = name or ("mowam-mini" if model.has_motion else "mowam-mini-nomotion")
    clear_bundle(out)
    export_graphs(model, cfg, out, 0, f"MoWAM {{graph}} ({name}, trained {ckpt['steps']} steps)", log)
    entries = write_trained_instructions(out, cfg, ckpt["instructions"])
    write_manifest(out, manifest_text(name, checkpoint, cfg, model, ckpt, entries, resize, config))
    log(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.export_trained", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--name", help="manifest name (default mowam-mini, or mowam-mini-nomotion for an action-only checkpoint)")
    # The built-in simulator renders at the bundle's size, so its training data needs no fitting.
    parser.add_argument("--resize", choices=RESIZE_MODES, default=DEFAULT_RESIZE, help="observation.resize: how the training images were fitted to the image size (default stretch)")
    # The checkpoint holds the config's contents, not its file name: the header names the file.
    parser.add_argument("--config", help="the training config file, for the manifest's header (default configs/mini.toml, or configs/mini-nomotion.toml)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    export_checkpoint(args.checkpoint, args.out, args.name, resize=args.resize, config=args.config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
