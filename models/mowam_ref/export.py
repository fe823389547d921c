"""Export the reference MoWAM to a format-1 bundle (see models/README.md).

    python -m mowam_ref.export --preset tiny|medium --out DIR [--seed N] [--name NAME]
                               [--resize stretch|crop|pad] [--no-motion | --motion-views V,...]

Writes encoder.onnx, denoiser.onnx, verifier.onnx (dynamo exporter, opset 18, IR <= 10,
batch dim of the candidate tensors symbolic `K`), the stand-in instruction embeddings, and
mowam.toml with checksums; then checks every graph against torch with onnxruntime.
`--no-motion` exports the preset's action-only variant (motion_views = 0, the Fast-WAM-like
baseline): a denoiser without x_motion/v_motion, no verifier.onnx and no [motion] table.
`--motion-views agentview,wrist` gives the model motion for those views (the presets have
agentview alone); `[motion] views` and the graphs' Vm axis follow, and the hand-set motion
offset/scale (10 numbers) is written once, shared by every view.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import re
import shutil
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from . import config as C
from .config import PRESETS, ModelConfig
from .language import HashingEmbedder, slug
from .manifest import DEFAULT_RESIZE, MANIFEST, RESIZE_MODES, bundle_sections, toml_value, write_manifest
from .model import MoWAM, param_count
from .npz import write_npz

OPSET = 18
MAX_IR_VERSION = 10
TOLERANCE = 1e-4
TWO_GB = 2**31


class EncoderGraph(nn.Module):
    """Observation pass: per-layer video K/V and pooled features."""

    def __init__(self, model: MoWAM):
        super().__init__()
        self.model = model

    def forward(self, images, lang, lang_mask, state):
        kv, pooled = self.model.observe(images, lang, lang_mask, state)
        return (*[x for pair in kv for x in pair], pooled)


def _pairs(obs: list) -> list[tuple]:
    return [(obs[2 * i], obs[2 * i + 1]) for i in range(len(obs) // 2)]


class DenoiserGraph(nn.Module):
    """One flow step of the action-motion branch. `obs` is [k_0, v_0, k_1, v_1, ...] (a list,
    not *args, so torch.export can match it against `dynamic_shapes`)."""

    def __init__(self, model: MoWAM):
        super().__init__()
        self.model = model

    def forward(self, x_action, x_motion, t, state, lang, lang_mask, obs):
        return self.model.denoise(x_action, x_motion, t, state, lang, lang_mask, _pairs(obs))


class ActionDenoiserGraph(nn.Module):
    """One flow step of an action-only model: no x_motion in, v_motion out (its own class:
    the graph's input names come from forward()'s parameters)."""

    def __init__(self, model: MoWAM):
        super().__init__()
        self.model = model

    def forward(self, x_action, t, state, lang, lang_mask, obs):
        return self.model.denoise(x_action, t, state, lang, lang_mask, _pairs(obs))


class VerifierGraph(nn.Module):
    def __init__(self, model: MoWAM):
        super().__init__()
        self.model = model

    def forward(self, motion, lang, lang_mask, obs_pooled):
        return self.model.score(motion, lang, lang_mask, obs_pooled)


def kv_names(cfg: ModelConfig) -> list[str]:
    return [f"obs_{kind}_{i}" for i in range(cfg.layers) for kind in ("k", "v")]


def graph_wrappers(cfg: ModelConfig) -> dict[str, type[nn.Module]]:
    """The graphs a bundle of `cfg` has, in export order: an action-only model has no verifier."""
    if cfg.motion_views == 0:
        return {"encoder": EncoderGraph, "denoiser": ActionDenoiserGraph}
    return {"encoder": EncoderGraph, "denoiser": DenoiserGraph, "verifier": VerifierGraph}


def graph_io(cfg: ModelConfig) -> dict[str, tuple[list[str], list[str]]]:
    """(input names, output names) per graph, in positional order."""
    obs = kv_names(cfg)
    if cfg.motion_views == 0:
        return {
            "encoder": (["images", "lang", "lang_mask", "state"], obs + ["obs_pooled"]),
            "denoiser": (["x_action", "t", "state", "lang", "lang_mask"] + obs, ["v_action"]),
        }
    return {
        "encoder": (["images", "lang", "lang_mask", "state"], obs + ["obs_pooled"]),
        "denoiser": (["x_action", "x_motion", "t", "state", "lang", "lang_mask"] + obs, ["v_action", "v_motion"]),
        "verifier": (["motion", "lang", "lang_mask", "obs_pooled"], ["score"]),
    }


def random_inputs(cfg: ModelConfig, k: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Observation-level tensors (batch 1) and candidate tensors (batch k); the language
    mask has padding so masking is exercised."""
    valid = int(torch.randint(1, cfg.lang_tokens, (1,), generator=gen))
    mask = torch.zeros(1, cfg.lang_tokens, dtype=torch.bool)
    mask[:, :valid] = True
    return {
        "images": torch.randint(0, 256, (1, cfg.views, cfg.height, cfg.width, 3), generator=gen, dtype=torch.uint8),
        "lang": torch.randn(1, cfg.lang_tokens, cfg.lang_dim, generator=gen),
        "lang_mask": mask,
        "state": torch.randn(1, cfg.state_dim, generator=gen),
        "x_action": torch.randn(k, cfg.horizon, cfg.action_dim, generator=gen),
        "x_motion": torch.randn(k, cfg.horizon, cfg.motion_views, cfg.motion_dim, generator=gen),
        "t": torch.rand(k, generator=gen) * 1000.0,
        "motion": torch.randn(k, cfg.horizon, cfg.motion_views, cfg.motion_dim, generator=gen),
    }


def graph_args(graph: str, model: MoWAM, x: dict[str, torch.Tensor]) -> tuple:
    """Positional arguments of a graph wrapper; pass-through inputs come from the encoder."""
    if graph == "encoder":
        return (x["images"], x["lang"], x["lang_mask"], x["state"])
    with torch.no_grad():
        kv, pooled = model.observe(x["images"], x["lang"], x["lang_mask"], x["state"])
    if graph == "denoiser":
        obs = [t for pair in kv for t in pair]
        if not model.has_motion:
            return (x["x_action"], x["t"], x["state"], x["lang"], x["lang_mask"], obs)
        return (x["x_action"], x["x_motion"], x["t"], x["state"], x["lang"], x["lang_mask"], obs)
    return (x["motion"], x["lang"], x["lang_mask"], pooled)


def flatten(args: tuple) -> list[torch.Tensor]:
    out = []
    for a in args:
        out.extend(a if isinstance(a, list) else [a])
    return out


def name_dynamic_dim(proto: onnx.ModelProto, first_input: str, name: str) -> None:
    """Rename the exporter's symbol for dim 0 of `first_input` (e.g. `s13`) to `name`
    everywhere, so the graph I/O reads [K, ...]."""
    dims = {i.name: i.type.tensor_type.shape.dim for i in proto.graph.input}
    symbol = dims[first_input][0].dim_param
    if not symbol:
        raise RuntimeError(f"{first_input} dim 0 was specialised to {dims[first_input][0].dim_value}; K must stay dynamic")
    pattern = re.compile(rf"\b{re.escape(symbol)}\b")
    g = proto.graph
    for value in [*g.input, *g.output, *g.value_info]:
        for d in value.type.tensor_type.shape.dim:
            if d.dim_param:
                d.dim_param = pattern.sub(name, d.dim_param)


def strip_debug_metadata(proto: onnx.ModelProto) -> None:
    """Drop the exporter's per-node stack traces and FX dumps: they hold absolute source
    paths and line numbers, which would make the bytes (and checksums) depend on the
    checkout rather than on the model."""
    g = proto.graph
    for item in [*g.node, *g.input, *g.output, *g.value_info, *g.initializer]:
        del item.metadata_props[:]


def export_graph(graph: str, module: nn.Module, args: tuple, cfg: ModelConfig) -> onnx.ModelProto:
    inputs, outputs = graph_io(cfg)[graph]
    dynamic = None
    if graph != "encoder":
        k = torch.export.Dim("K", min=1, max=4096)
        # Everything but the candidate tensors has batch 1 and stays static.
        dynamic = {n: None for n in ("state", "lang", "lang_mask", "obs_pooled")}
        dynamic.update({n: {0: k} for n in ("x_action", "x_motion", "t", "motion")})
        if graph == "denoiser":
            dynamic["obs"] = [None] * (2 * cfg.layers)
        # torch.export matches the keys against forward()'s parameter names.
        dynamic = {p: dynamic[p] for p in inspect.signature(module.forward).parameters}
    with warnings.catch_warnings():
        # The exporter cannot rename axes for list inputs; name_dynamic_dim does it below.
        warnings.filterwarnings("ignore", message=".*dynamic axes will not be renamed.*")
        program = torch.onnx.export(
            module,
            args,
            dynamo=True,
            opset_version=OPSET,
            input_names=inputs,
            output_names=outputs,
            dynamic_shapes=dynamic,
            optimize=True,
            verbose=False,
        )
    proto = program.model_proto
    strip_debug_metadata(proto)
    if dynamic is not None:
        name_dynamic_dim(proto, inputs[0], "K")
    if proto.ir_version > MAX_IR_VERSION:
        raise RuntimeError(f"{graph}: exporter wrote IR {proto.ir_version}, want <= {MAX_IR_VERSION}")
    opsets = {o.domain: o.version for o in proto.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != OPSET:
        raise RuntimeError(f"{graph}: default-domain opset is {opsets}, want {OPSET}")
    got = [i.name for i in proto.graph.input], [o.name for o in proto.graph.output]
    if got != (inputs, outputs):
        raise RuntimeError(f"{graph}: exported I/O {got} differs from {inputs, outputs}")
    proto.producer_name = "mowam_ref.export"
    proto.doc_string = f"MoWAM {graph} (reference model, untrained)"
    return proto


def check_graph(path: Path, graph: str, model: MoWAM, cfg: ModelConfig, seed: int) -> float:
    """Max |torch - onnxruntime| over fresh inputs at several K (1 included: K must not be
    specialised to the export example)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    inputs, outputs = graph_io(cfg)[graph]
    module = graph_wrappers(cfg)[graph](model)
    gen = torch.Generator().manual_seed(seed + 1000)
    worst = 0.0
    for k in (1, 2, 5):
        args = graph_args(graph, model, random_inputs(cfg, k, gen))
        with torch.no_grad():
            expected = module(*args)
        expected = expected if isinstance(expected, tuple) else (expected,)
        feeds = {n: t.numpy() for n, t in zip(inputs, flatten(args))}
        got = sess.run(outputs, feeds)
        for name, e, g in zip(outputs, expected, got):
            if tuple(e.shape) != g.shape:
                raise RuntimeError(f"{graph}.{name} at K={k}: onnxruntime shape {g.shape}, torch {tuple(e.shape)}")
            worst = max(worst, float(np.max(np.abs(e.numpy() - g))))
    if not worst <= TOLERANCE:
        raise RuntimeError(f"{graph}: onnxruntime differs from torch by {worst:.3e} (> {TOLERANCE})")
    return worst


def write_instructions(out: Path, cfg: ModelConfig) -> list[dict]:
    embedder = HashingEmbedder(cfg.lang_tokens, cfg.lang_dim)
    (out / "instructions").mkdir()
    entries = []
    for text in C.INSTRUCTIONS:
        full = text in C.FULL_LENGTH_INSTRUCTIONS
        lang, mask = embedder.embed(text, fill=full)
        rel = f"instructions/{slug(text)}.{'npy' if full else 'npz'}"
        if full:
            np.save(out / rel, lang)
        else:
            write_npz(out / rel, lang=lang, mask=mask)
        entries.append({"text": text, "file": rel})
    return entries


def parameter_comment(model: MoWAM) -> str:
    """The header line counting parameters per part (shared by both exporters)."""
    if model.verifier is None:
        return f"# {param_count(model.video)} + {param_count(model.action_motion)} parameters (video, action); no verifier."
    return f"# {param_count(model.video)} + {param_count(model.action_motion)} + {param_count(model.verifier)} parameters (video, action-motion, verifier)."


ACTION_ONLY_COMMENT = [
    "# ACTION-ONLY (motion_views = 0; the paper's Fast-WAM-like baseline): no motion tokens, no",
    "# [motion] table, no verifier; the denoiser takes no x_motion and gives no v_motion, and the",
    "# runtime runs it with K = 1 only.",
]


def manifest_text(name: str, preset: str, seed: int, cfg: ModelConfig, instructions: list[dict], model: MoWAM, resize: str = DEFAULT_RESIZE) -> str:
    v = toml_value
    flags = "" if model.has_motion else " --no-motion"
    if model.has_motion and cfg.resolved_motion_views != PRESETS[preset].resolved_motion_views:
        flags = f" --motion-views {','.join(cfg.resolved_motion_views)}"
    branch = "action-motion" if model.has_motion else "action"
    lines = [
        f"# MoWAM model bundle, format 1. Written by `python -m mowam_ref.export --preset {preset} --seed {seed}{flags}`",
        "# (models/ in the mowam repository).",
        "#",
        f"# Weights: the small reference MoWAM (models/mowam_ref/model.py), preset {preset!r}: hidden",
        f"# {cfg.hidden_video}/{cfg.hidden_am} (video/{branch}), {cfg.layers} layers per branch, {cfg.heads} heads x {cfg.head_dim};",
        parameter_comment(model),
        f"# RANDOMLY INITIALISED (seed {seed}), not trained: outputs are well-formed but carry no skill.",
        *([] if model.has_motion else ["#", *ACTION_ONLY_COMMENT]),
        "#",
        "# Language: there is no text encoder here. instructions/ holds stand-in embeddings from a",
        "# word-level hashing tokenizer (FNV-1a) and a fixed seeded random table plus a position code",
        "# (models/mowam_ref/language.py). .npy files cycle the words so every token is valid; .npz",
        "# files pad with zeros and mask false.",
        "#",
        "# Normalisers are plausible hand-set values, not fitted to any dataset.",
        "",
        "format = 1",
        f"name = {v(name)}",
        "",
    ]
    normalisers = {
        "state_offset": C.STATE_OFFSET,
        "state_scale": C.STATE_SCALE,
        "action_offset": C.ACTION_OFFSET,
        "action_scale": C.ACTION_SCALE,
        "motion_offset": C.MOTION_OFFSET,
        "motion_scale": C.MOTION_SCALE,
    }
    lines += bundle_sections(cfg, C.OBSERVATION_VIEWS, cfg.resolved_motion_views, normalisers, C.SAMPLER, C.CONTROL, instructions, resize)
    return "\n".join(lines)


def prepare_out(out: Path) -> None:
    """Start from an empty directory. An existing bundle is replaced, but only when it holds
    nothing but bundle files, so a mistyped --out cannot delete unrelated work."""
    if out.exists():
        entries = list(out.iterdir())
        bundle_like = (out / MANIFEST).is_file() and all(
            e.name in (MANIFEST, "instructions") or e.suffix in (".onnx", ".data") for e in entries
        )
        if entries and not bundle_like:
            raise SystemExit(f"{out} is not empty and is not a bundle written by this exporter; choose another --out")
        for e in entries:
            shutil.rmtree(e) if e.is_dir() else e.unlink()
    out.mkdir(parents=True, exist_ok=True)


def export_graphs(model: MoWAM, cfg: ModelConfig, out: Path, seed: int, doc: str, log=print) -> dict:
    """Exports, checks and writes the graphs of `model` (three, or two when action-only)
    into `out`; `doc` is each graph's doc string, with {graph} filled in. Returns per-graph
    timings, diffs and sizes."""
    report = {}
    gen = torch.Generator().manual_seed(seed)
    example = random_inputs(cfg, 2, gen)  # K = 2 so the exporter cannot specialise K to 1
    for graph, wrapper in graph_wrappers(cfg).items():
        start = time.perf_counter()
        proto = export_graph(graph, wrapper(model).eval(), graph_args(graph, model, example), cfg)
        if proto.ByteSize() >= TWO_GB:
            raise RuntimeError(f"{graph} is over 2 GB; single-file protobuf cannot hold it")
        proto.doc_string = doc.format(graph=graph)
        path = out / f"{graph}.onnx"
        onnx.save_model(proto, path)
        onnx.checker.check_model(str(path), full_check=True)
        exported = time.perf_counter() - start
        diff = check_graph(path, graph, model, cfg, seed)
        report[graph] = {"export_s": exported, "max_abs_diff": diff, "bytes": path.stat().st_size}
        log(f"{graph}: exported in {exported:.1f} s, {path.stat().st_size / 1e6:.2f} MB, torch vs onnxruntime max |diff| = {diff:.3e}")
    return report


def export_bundle(
    preset: str,
    out: Path,
    seed: int = 0,
    name: str | None = None,
    log=print,
    resize: str = DEFAULT_RESIZE,
    motion: bool = True,
    motion_views: list[str] | None = None,
) -> dict:
    """Build, export, check and write a bundle (`motion=False`: the preset's action-only
    variant; `motion_views`: these views have motion instead of the preset's). Returns
    per-graph timings, diffs and sizes."""
    cfg = PRESETS[preset] if motion else replace(PRESETS[preset], motion_views=0)
    if motion_views is not None:
        if not motion or not motion_views:
            raise ValueError("motion_views needs a motion model and at least one view (action-only: motion=False)")
        cfg = replace(cfg, motion_views=len(motion_views), motion_view_names=tuple(motion_views))
    name = name or f"mowam-{preset}" + ("" if motion else "-nomotion")
    torch.manual_seed(seed)
    model = MoWAM(cfg).eval()
    prepare_out(out)
    report = export_graphs(model, cfg, out, seed, "MoWAM {graph} (reference model, untrained)", log)
    instructions = write_instructions(out, cfg)
    text = manifest_text(name, preset, seed, cfg, instructions, model, resize)
    write_manifest(out, text)
    return report


def main(argv: list[str] | None = None) -> int:
    # The exporter warns once per torchvision op it cannot register; none are used here.
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.export", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), required=True)
    parser.add_argument("--out", type=Path, required=True, help="bundle directory to (re)create")
    parser.add_argument("--seed", type=int, default=0, help="weight init and example-input seed")
    parser.add_argument("--name", help="manifest name (default mowam-PRESET, or mowam-PRESET-nomotion)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--resize", choices=RESIZE_MODES, default=DEFAULT_RESIZE, help="observation.resize: how camera frames are fitted to the image size (default stretch)")
    parser.add_argument(
        "--no-motion",
        action="store_true",
        help="action-only bundle (motion_views = 0, Fast-WAM-like baseline): no motion tokens, no verifier, no [motion]",
    )
    parser.add_argument(
        "--motion-views",
        help=f"comma-separated views with motion, e.g. agentview,wrist (of {','.join(C.OBSERVATION_VIEWS)}; default: the preset's, agentview)",
    )
    args = parser.parse_args(argv)
    views = None
    if args.motion_views is not None:
        if args.no_motion:
            parser.error("--motion-views and --no-motion exclude each other")
        views = [v.strip() for v in args.motion_views.split(",") if v.strip()]
        if not views:
            parser.error("--motion-views: name at least one view (or use --no-motion)")
        try:  # a bad or repeated view name is refused before anything is built
            replace(PRESETS[args.preset], motion_views=len(views), motion_view_names=tuple(views))
        except ValueError as e:
            parser.error(f"--motion-views: {e}")
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    export_bundle(args.preset, args.out, args.seed, args.name, resize=args.resize, motion=not args.no_motion, motion_views=views)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
