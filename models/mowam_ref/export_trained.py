"""Export a trained checkpoint (mowam_ref.train) to a format-1 bundle.

    python -m mowam_ref.export_trained --checkpoint RUN/checkpoint.pt --out DIR [--name NAME]

Same graphs and checks as mowam_ref.export (dynamo exporter, opset 18, torch vs onnxruntime),
but with the trained weights, the normalisers fitted to the training data and one
instruction file per task the model was trained on. Top-level *.md files in DIR (the model
card) are kept; every other bundle file is rewritten.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np
import onnx
import torch

from . import config as C
from .config import ModelConfig
from .export import EncoderGraph, DenoiserGraph, VerifierGraph, check_graph, export_graph, graph_args, random_inputs
from .language import HashingEmbedder, slug
from .manifest import MANIFEST, checksums_table, named_files, toml_value
from .model import MoWAM, param_count
from .npz import write_npz


def load(checkpoint: Path) -> tuple[MoWAM, ModelConfig, dict]:
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = ModelConfig(**ckpt["model_config"])
    model = MoWAM(cfg)
    model.load_state_dict(ckpt["model"])
    return model.eval(), cfg, ckpt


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


def manifest_text(name: str, checkpoint: Path, cfg: ModelConfig, model: MoWAM, ckpt: dict, instructions: list[dict]) -> str:
    v = toml_value
    n = ckpt["normalisers"]
    d = ckpt["data"]
    sampler = ckpt["config"]["sampler"]
    r = lambda xs: [float(f"{x:.6g}") for x in xs]  # noqa: E731
    lines = [
        f"# MoWAM model bundle, format 1. Written by `python -m mowam_ref.export_trained` from {checkpoint.name}",
        "# (models/ in the mowam repository); training: `python -m mowam_ref.train --config configs/mini.toml`.",
        "#",
        f"# Weights: the reference MoWAM (models/mowam_ref/model.py), hidden {cfg.hidden_video}/{cfg.hidden_am},",
        f"# {cfg.layers} layers per branch, {cfg.heads} heads x {cfg.head_dim}, patch {cfg.patch}, verifier hidden {cfg.verifier_hidden};",
        f"# {param_count(model.video)} + {param_count(model.action_motion)} + {param_count(model.verifier)} parameters (video, action-motion, verifier).",
        f"# TRAINED for {ckpt['steps']} steps on {d['episodes']} scripted-expert demonstrations ({d['frames']} frames) of the",
        "# built-in simulated arm (mowam-run collect); see README.md in this directory.",
        "#",
        "# Language: stand-in embeddings (models/mowam_ref/language.py, hashing tokenizer), .npz with a mask.",
        "# Normalisers: mean and standard deviation (floored) of the training data.",
        "",
        "format = 1",
        f"name = {v(name)}",
        "",
        "[observation]",
        f"views = {v(C.OBSERVATION_VIEWS)}",
        f"height = {cfg.height}",
        f"width = {cfg.width}",
        f"state_dim = {cfg.state_dim}",
        "# tcp xyz (m, base frame), tcp axis-angle (rad), finger positions (m); model state = (raw - offset) / scale",
        f"state_offset = {v(r(n['state_offset']))}",
        f"state_scale = {v(r(n['state_scale']))}",
        "",
        "[language]",
        f"tokens = {cfg.lang_tokens}",
        f"dim = {cfg.lang_dim}",
    ]
    for entry in instructions:
        lines += ["", "[[language.instructions]]", f"text = {v(entry['text'])}", f"file = {v(entry['file'])}"]
    lines += [
        "",
        "[action]",
        f"dim = {cfg.action_dim}",
        f"horizon = {cfg.horizon}",
        "# delta tcp xyz (m), delta axis-angle (rad), gripper (-1 open, 1 close); raw = model * scale + offset",
        f"offset = {v(r(n['action_offset']))}",
        f"scale = {v(r(n['action_scale']))}",
        "",
        "[motion]",
        f"views = {v(C.MOTION_VIEWS)}",
        f"# pixels of the {cfg.width}x{cfg.height} view: [dc, ds, dr (per-step deltas), s, r]; pixels = model * scale + offset",
        f"offset = {v(r(n['motion_offset']))}",
        f"scale = {v(r(n['motion_scale']))}",
        "",
        "[sampler]",
        f"steps = {int(sampler['steps'])}",
        f"shift = {v(float(sampler['shift']))}",
        f"time_scale = {v(float(sampler['time_scale']))}",
        "",
        "[control]",
        f"rate_hz = {v(C.CONTROL['rate_hz'])}",
        f"execute = {C.CONTROL['execute']}",
        "",
        "[graphs]",
        'encoder = "encoder.onnx"',
        'denoiser = "denoiser.onnx"',
        'verifier = "verifier.onnx"',
        "",
        "",
    ]
    return "\n".join(lines)


def export_checkpoint(checkpoint: Path, out: Path, name: str, log=print) -> None:
    model, cfg, ckpt = load(checkpoint)
    clear_bundle(out)
    gen = torch.Generator().manual_seed(0)
    example = random_inputs(cfg, 2, gen)  # K = 2 so the exporter cannot specialise K to 1
    for graph, wrapper in {"encoder": EncoderGraph, "denoiser": DenoiserGraph, "verifier": VerifierGraph}.items():
        proto = export_graph(graph, wrapper(model).eval(), graph_args(graph, model, example), cfg)
        proto.doc_string = f"MoWAM {graph} ({name}, trained {ckpt['steps']} steps)"
        path = out / f"{graph}.onnx"
        onnx.save_model(proto, path)
        onnx.checker.check_model(str(path), full_check=True)
        diff = check_graph(path, graph, model, cfg, 0)
        log(f"{graph}: {path.stat().st_size / 1e6:.2f} MB, torch vs onnxruntime max |diff| = {diff:.3e}")
    embedder = HashingEmbedder(cfg.lang_tokens, cfg.lang_dim)
    (out / "instructions").mkdir()
    entries = []
    for text in ckpt["instructions"]:
        lang, mask = embedder.embed(text, fill=False)
        rel = f"instructions/{slug(text)}.npz"
        write_npz(out / rel, lang=lang, mask=mask)
        entries.append({"text": text, "file": rel})
    text = manifest_text(name, checkpoint, cfg, model, ckpt, entries)
    manifest = tomllib.loads(text)
    (out / MANIFEST).write_text(text + checksums_table(out, named_files(manifest)))
    log(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.export_trained", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--name", default="mowam-mini")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    export_checkpoint(args.checkpoint, args.out, args.name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
