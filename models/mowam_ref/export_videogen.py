"""Export a video-generating (Joint-WAM-style) variant of the reference MoWAM, for TIMING ONLY.

    python -m mowam_ref.export_videogen --preset tiny|medium --out DIR [--seed N] [--frames F]
                                        [--attention joint|separate] [--name NAME]
    python -m mowam_ref.export_videogen --checkpoint RUN/checkpoint.pt --out DIR [--frames F] ...
    python -m mowam_ref.export_videogen --config configs/mini.toml --out DIR [--seed N] ...   untrained, that config's network
    ... [--time PLAIN_BUNDLE [-k 1,4,8] [--iters N]]   per-step denoiser latency, plain vs this

MoWAM never generates future video at inference; a Joint-WAM denoises future-frame tokens
together with the actions at every flow step (paper Sec. I, Fig. 4). This bundle prices that
in for the cost curve (chunk latency and peak memory vs K): the same weights, the same
encoder.onnx and verifier.onnx as the plain export, and a denoiser that at every step also
runs the video branch's future-frame path (VideoBranch.predict_future: F x V x P future
tokens per candidate through every video layer, attending over [observation K/V ; own K/V])
for all K candidates, and outputs its velocity as `v_future` [K, F, V, P, latent]. The
runtime never asks for `v_future`, but ONNX Runtime runs every node of a graph whatever
outputs are fetched, and a graph output cannot be optimised away, so the cost is real.

The noisy future latents are not a runtime input (the bundle contract refuses unknown
inputs): they are a fixed pseudo-noise tensor inside the graph, expanded to K. A real
Joint-WAM would carry them across steps; the values do not change the compute.

`--attention joint` (default): layer i of the action-motion branch attends over
[observation K/V ; future-frame K/V of video layer i ; own K/V], as in a joint model; the
future tokens do not attend to the action tokens (one-way, as MoWAM's video branch never
sees the action branch). That changes v_action by design. `--attention separate`: the
future path runs beside the unchanged action path, whose v_action equals the plain
export's. Neither needs a change to model.py: the joined K/V goes in through MoTLayer's
`prefix`.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from . import config as C
from .config import PRESETS, ModelConfig, model_config_from_table
from .export import (
    MAX_IR_VERSION,
    OPSET,
    TOLERANCE,
    TWO_GB,
    _pairs,
    check_graph,
    export_graph,
    flatten,
    graph_args,
    graph_io,
    graph_wrappers,
    name_dynamic_dim,
    parameter_comment,
    prepare_out,
    random_inputs,
    strip_debug_metadata,
    write_instructions,
)
from .manifest import DEFAULT_RESIZE, RESIZE_MODES, bundle_sections, toml_value, write_manifest
from .model import MoWAM, modulate

ATTENTION_MODES = ("joint", "separate")
FUTURE_OUTPUT = "v_future"
# Seeds of their own generators, so neither touches the global RNG the weights come from.
PSEUDO_NOISE_SEED = 20260518
EXTRA_FRAME_SEED = 20260519


class VideogenDenoiserGraph(nn.Module):
    """One flow step that also denoises `frames` future frames for every candidate.

    Same inputs as export.DenoiserGraph (so the bundle contract accepts it); outputs
    (v_action, v_motion, v_future).
    """

    def __init__(self, model: MoWAM, frames: int, attention: str = "joint"):
        super().__init__()
        if not model.has_motion:
            raise ValueError("the video-generating variant is of the motion model; an action-only model runs K = 1 only")
        if frames < 1:
            raise ValueError(f"--frames {frames}: need at least one future frame")
        if attention not in ATTENTION_MODES:
            raise ValueError(f"attention {attention!r}: expected one of {ATTENTION_MODES}")
        self.model = model
        self.attention = attention
        cfg = model.cfg
        video = model.video
        # Frame embeddings: the model's own rows, then seeded extra rows for --frames beyond
        # what it was built with (a bigger frame_embed at build time would move the seeded
        # weights of everything created after it, so it is extended here instead).
        rows = video.frame_embed.detach()[:, :frames]
        if frames > rows.shape[1]:
            gen = torch.Generator().manual_seed(EXTRA_FRAME_SEED)
            extra = torch.randn(1, frames - rows.shape[1], 1, 1, cfg.hidden_video, generator=gen) * 0.02
            rows = torch.cat([rows, extra], dim=1)
        self.register_buffer("frame_table", rows.clone())
        gen = torch.Generator().manual_seed(PSEUDO_NOISE_SEED)
        shape = (1, frames, cfg.views, cfg.patches_per_view, cfg.latent_dim)
        self.register_buffer("x_future", torch.randn(*shape, generator=gen))

    def future_path(self, obs_kv, t, lang, lang_mask):
        """VideoBranch.predict_future on the pseudo-noise for every candidate, with the
        extended frame table; also returns each layer's own future K/V for the joint
        attention. -> (v_future [K, F, V, P, latent], [(k_i, v_i)])."""
        video = self.model.video
        noisy = self.x_future.expand(t.shape[0], -1, -1, -1, -1)
        b, f, v, p, _ = noisy.shape
        h = video.future_embed(noisy) + self.frame_table + video.view_embed[:, None] + video.pos_embed[:, None]
        h = h.reshape(b, f * v * p, -1)
        ctx, ctx_mask = video.lang(lang, lang_mask)
        temb, mod = video.time(t)
        future_kv = []
        for layer, kv in zip(video.layers, obs_kv):
            h, k, vv = layer(h, mod, ctx, ctx_mask, prefix=kv)
            future_kv.append((k, vv))
        shift, scale = (video.head_modulation + temb[:, None]).unsqueeze(2).unbind(1)
        out = video.future_out(modulate(video.norm_out(h), shift, scale))
        return out.reshape(b, f, v, p, -1), future_kv

    def forward(self, x_action, x_motion, t, state, lang, lang_mask, obs):
        obs_kv = _pairs(obs)
        v_future, future_kv = self.future_path(obs_kv, t, lang, lang_mask)
        if self.attention == "joint":
            # The action-motion layers' prefix becomes [observation ; future frames]: the
            # observation K/V is batch 1, the future's batch K.
            b = x_action.shape[0]
            prefix = [
                (torch.cat([ok.expand(b, -1, -1), fk], dim=1), torch.cat([ov.expand(b, -1, -1), fv], dim=1))
                for (ok, ov), (fk, fv) in zip(obs_kv, future_kv)
            ]
        else:
            prefix = obs_kv
        v_action, v_motion = self.model.denoise(x_action, x_motion, t, state, lang, lang_mask, prefix)
        return v_action, v_motion, v_future


def denoiser_io(cfg: ModelConfig) -> tuple[list[str], list[str]]:
    inputs, outputs = graph_io(cfg)["denoiser"]
    return inputs, outputs + [FUTURE_OUTPUT]


def export_denoiser(module: VideogenDenoiserGraph, args: tuple, cfg: ModelConfig) -> onnx.ModelProto:
    """export.export_graph for this denoiser (that one pins the outputs to the plain ones)."""
    inputs, outputs = denoiser_io(cfg)
    k = torch.export.Dim("K", min=1, max=4096)
    dynamic = {n: None for n in ("state", "lang", "lang_mask")}
    dynamic.update({n: {0: k} for n in ("x_action", "x_motion", "t")})
    dynamic["obs"] = [None] * (2 * cfg.layers)
    dynamic = {p: dynamic[p] for p in inspect.signature(module.forward).parameters}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*dynamic axes will not be renamed.*")
        program = torch.onnx.export(
            module, args, dynamo=True, opset_version=OPSET, input_names=inputs, output_names=outputs,
            dynamic_shapes=dynamic, optimize=True, verbose=False,
        )
    proto = program.model_proto
    strip_debug_metadata(proto)
    name_dynamic_dim(proto, inputs[0], "K")
    if proto.ir_version > MAX_IR_VERSION:
        raise RuntimeError(f"denoiser: exporter wrote IR {proto.ir_version}, want <= {MAX_IR_VERSION}")
    opsets = {o.domain: o.version for o in proto.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != OPSET:
        raise RuntimeError(f"denoiser: default-domain opset is {opsets}, want {OPSET}")
    got = [i.name for i in proto.graph.input], [o.name for o in proto.graph.output]
    if got != (inputs, outputs):
        raise RuntimeError(f"denoiser: exported I/O {got} differs from {inputs, outputs}")
    proto.producer_name = "mowam_ref.export_videogen"
    return proto


def check_denoiser(path: Path, module: VideogenDenoiserGraph, model: MoWAM, cfg: ModelConfig, seed: int) -> float:
    """Max |torch - onnxruntime| over all three outputs at K = 1, 2, 5 (as export.check_graph)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    inputs, outputs = denoiser_io(cfg)
    gen = torch.Generator().manual_seed(seed + 1000)
    worst = 0.0
    for k in (1, 2, 5):
        args = graph_args("denoiser", model, random_inputs(cfg, k, gen))
        with torch.no_grad():
            expected = module(*args)
        got = sess.run(outputs, {n: x.numpy() for n, x in zip(inputs, flatten(args))})
        for name, e, g in zip(outputs, expected, got):
            if tuple(e.shape) != g.shape:
                raise RuntimeError(f"denoiser.{name} at K={k}: onnxruntime shape {g.shape}, torch {tuple(e.shape)}")
            worst = max(worst, float(np.max(np.abs(e.numpy() - g))))
    if not worst <= TOLERANCE:
        raise RuntimeError(f"denoiser: onnxruntime differs from torch by {worst:.3e} (> {TOLERANCE})")
    return worst


def export_videogen_graphs(model: MoWAM, cfg: ModelConfig, out: Path, seed: int, doc: str, frames: int, attention: str, log=print) -> dict:
    """export.export_graphs with the video-generating denoiser. Encoder and verifier go
    through export.export_graph with the same example inputs and doc string, so they are
    the plain export's files (byte for byte, given the same exporter)."""
    report = {}
    gen = torch.Generator().manual_seed(seed)
    example = random_inputs(cfg, 2, gen)  # K = 2 so the exporter cannot specialise K to 1
    for graph, wrapper in graph_wrappers(cfg).items():
        start = time.perf_counter()
        args = graph_args(graph, model, example)
        if graph == "denoiser":
            module = VideogenDenoiserGraph(model, frames, attention).eval()
            proto = export_denoiser(module, args, cfg)
            proto.doc_string = f"TIMING ONLY: MoWAM denoiser that also denoises {frames} future frame(s) ({attention} attention)"
        else:
            proto = export_graph(graph, wrapper(model).eval(), args, cfg)
            proto.doc_string = doc.format(graph=graph)
        if proto.ByteSize() >= TWO_GB:
            raise RuntimeError(f"{graph} is over 2 GB; single-file protobuf cannot hold it")
        path = out / f"{graph}.onnx"
        onnx.save_model(proto, path)
        onnx.checker.check_model(str(path), full_check=True)
        exported = time.perf_counter() - start
        if graph == "denoiser":
            diff = check_denoiser(path, module, model, cfg, seed)
        else:
            diff = check_graph(path, graph, model, cfg, seed)
        report[graph] = {"export_s": exported, "max_abs_diff": diff, "bytes": path.stat().st_size}
        log(f"{graph}: exported in {exported:.1f} s, {path.stat().st_size / 1e6:.2f} MB, torch vs onnxruntime max |diff| = {diff:.3e}")
    return report


def timing_comment(cfg: ModelConfig, frames: int, attention: str) -> list[str]:
    tokens = frames * cfg.views * cfg.patches_per_view
    if attention == "joint":
        actions = [
            "# Its chunks come from the motion model's action path, which here also attends to the",
            "# future-frame K/V (joint attention, which the motion model was never trained with): they",
            "# are not the motion model's actions; do not deploy.",
        ]
    else:
        actions = ["# Its chunks are the motion model's actions (the action path is unchanged); do not deploy."]
    return [
        f"# TIMING ONLY: the denoiser also denoises {frames} future frame(s) (Joint-WAM-style); the runtime",
        "# discards v_future.",
        *actions,
        f"# Per step and candidate: {tokens} future tokens ({frames} frame(s) x {cfg.views} views x {cfg.patches_per_view} patches) through all",
        f"# {cfg.layers} video layers over [observation K/V ; own K/V]"
        + ("; the action-motion layers attend over [observation ; future ; own]." if attention == "joint" else "."),
        "# The noisy future latents are a fixed in-graph pseudo-noise (no runtime input carries them).",
        *([f"# Frames beyond the model's {cfg.future_frames} have seeded random frame embeddings."] if frames > cfg.future_frames else []),
        "# Written by `python -m mowam_ref.export_videogen` (models/ in the mowam repository).",
    ]


def manifest_text(name: str, cfg: ModelConfig, model: MoWAM, weights: list[str], normalisers: dict, sampler: dict,
                  instructions: list[dict], frames: int, attention: str, resize: str) -> str:
    lines = [
        "# MoWAM model bundle, format 1: a VIDEO-GENERATING variant for cost measurements.",
        *timing_comment(cfg, frames, attention),
        "#",
        f"# Weights: the reference MoWAM (models/mowam_ref/model.py), hidden {cfg.hidden_video}/{cfg.hidden_am}"
        f" (video/action-motion), {cfg.layers} layers per branch, {cfg.heads} heads x {cfg.head_dim};",
        parameter_comment(model),
        *weights,
        "",
        "format = 1",
        f"name = {toml_value(name)}",
        "",
    ]
    lines += bundle_sections(cfg, C.OBSERVATION_VIEWS, motion_view_names(cfg), normalisers, sampler, C.CONTROL, instructions, resize)
    return "\n".join(lines)


def motion_view_names(cfg: ModelConfig) -> list[str]:
    """`[motion] views` of cfg: its named views where config.py has them, else the first
    motion_views observation views (what the presets and older checkpoints mean)."""
    names = getattr(cfg, "resolved_motion_views", None)
    return list(names) if names is not None else C.OBSERVATION_VIEWS[: cfg.motion_views]


def export_videogen(
    out: Path,
    preset: str | None = "tiny",
    seed: int = 0,
    frames: int | None = None,
    attention: str = "joint",
    name: str | None = None,
    checkpoint: Path | None = None,
    resize: str = DEFAULT_RESIZE,
    log=print,
    config: Path | None = None,
) -> dict:
    """Build (seeded preset or training config, or trained checkpoint), export, check and
    write the bundle."""
    if checkpoint is not None:
        from .export_trained import load, write_trained_instructions  # the checkpoint format's one reader

        model, cfg, ckpt = load(checkpoint)
        if not model.has_motion:
            raise SystemExit(f"{checkpoint} is action-only (motion_views = 0); the video-generating variant is of the motion model")
        base = "mowam-mini"
        r = lambda xs: [float(f"{x:.6g}") for x in xs]  # noqa: E731  (as export_trained)
        normalisers = {k: r(xs) for k, xs in ckpt["normalisers"].items()}
        sampler = ckpt["config"]["sampler"]
        weights = [f"# TRAINED for {ckpt['steps']} steps (checkpoint {checkpoint.name}); the future-frame path is the trained one."]
        seed = 0  # export_trained's example-input seed
    else:
        sampler = C.SAMPLER
        if config is not None:  # a training config's network, untrained (timing does not depend on weights)
            import tomllib

            with open(config, "rb") as f:
                table = tomllib.load(f)
            cfg = model_config_from_table(table["model"])
            if cfg.motion_views == 0:
                raise SystemExit(f"{config} is action-only (motion_views = 0); the video-generating variant is of the motion model")
            sampler = table.get("sampler", sampler)
            base, origin = f"mowam-{config.stem}", f"config {config.name}"
        else:
            cfg = PRESETS[preset]
            base, origin = f"mowam-{preset}", f"preset {preset!r}"
        torch.manual_seed(seed)
        model = MoWAM(cfg).eval()
        normalisers = {
            "state_offset": C.STATE_OFFSET, "state_scale": C.STATE_SCALE,
            "action_offset": C.ACTION_OFFSET, "action_scale": C.ACTION_SCALE,
            "motion_offset": C.MOTION_OFFSET, "motion_scale": C.MOTION_SCALE,
        }
        weights = [f"# RANDOMLY INITIALISED (seed {seed}, {origin}), not trained; hand-set normalisers."]
    frames = cfg.future_frames if frames is None else frames
    name = name or f"{base}-videogen" + ("" if frames == cfg.future_frames else f"-f{frames}")
    prepare_out(out)  # refuses a directory with a model card, so mowam-mini cannot be overwritten
    doc = "MoWAM {graph} (reference model, untrained)" if checkpoint is None else f"MoWAM {{graph}} ({name}, trained {ckpt['steps']} steps)"
    report = export_videogen_graphs(model, cfg, out, seed, doc, frames, attention, log)
    if checkpoint is None:
        instructions = write_instructions(out, cfg)
    else:
        instructions = write_trained_instructions(out, cfg, ckpt["instructions"])
    write_manifest(out, manifest_text(name, cfg, model, weights, normalisers, sampler, instructions, frames, attention, resize))
    return report


# ---- measurement (onnxruntime) --------------------------------------------------------


def matmul_flops(path: Path, k: int) -> tuple[int, int]:
    """(MatMul/Gemm node count, their multiply-add FLOPs x2) of a graph at candidate count k,
    from ONNX shape inference with K fixed to k."""
    proto = onnx.load(str(path))
    for value in [*proto.graph.input, *proto.graph.output]:
        for d in value.type.tensor_type.shape.dim:
            if d.dim_param == "K":
                d.ClearField("dim_param")
                d.dim_value = k
    del proto.graph.value_info[:]
    proto = onnx.shape_inference.infer_shapes(proto, data_prop=True)
    shapes = {}
    for value in [*proto.graph.input, *proto.graph.value_info, *proto.graph.output]:
        dims = [d.dim_value if d.HasField("dim_value") else None for d in value.type.tensor_type.shape.dim]
        shapes[value.name] = dims
    for init in proto.graph.initializer:
        shapes[init.name] = list(init.dims)
    nodes, flops = 0, 0
    for node in proto.graph.node:
        if node.op_type not in ("MatMul", "Gemm"):
            continue
        nodes += 1
        a, out = shapes.get(node.input[0]), shapes.get(node.output[0])
        if not a or not out or None in a or None in out:
            raise RuntimeError(f"{path.name}: shape inference left {node.name} ({node.op_type}) unresolved")
        inner = a[-1] if not (node.op_type == "Gemm" and any(x.name == "transA" and x.i for x in node.attribute)) else a[0]
        flops += 2 * int(np.prod(out)) * inner
    return nodes, flops


def denoiser_feeds(bundle: Path, k: int, seed: int = 0) -> tuple[ort.InferenceSession, dict, list[str]]:
    """A 1-thread denoiser session and feeds for K = k (encoder run once on random pixels)."""
    from .reference_sampler import load_bundle, load_instruction, normalise_state

    b = load_bundle(bundle, threads=1)
    d = b.dims
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (1, d["V"], d["height"], d["width"], 3), dtype=np.uint8)
    lang, mask = load_instruction(b, b.manifest["language"]["instructions"][0]["text"])
    state = normalise_state(b, np.zeros(d["state_dim"], np.float32))
    obs = {"images": images, "lang": lang, "lang_mask": mask, "state": state}
    enc = b.sessions["encoder"]
    enc_out = dict(zip([o.name for o in enc.get_outputs()], enc.run(None, {n: obs[n] for n in b.inputs["encoder"]})))
    runtime = {
        "x_action": rng.standard_normal((k, d["H"], d["A"]), dtype=np.float32),
        "x_motion": rng.standard_normal((k, d["H"], d["Vm"], 10), dtype=np.float32),
        "t": np.full(k, 500.0, np.float32),
        **obs,
    }
    sess = b.sessions["denoiser"]
    feeds = {n: (runtime[n] if n in runtime else enc_out[n]) for n in b.inputs["denoiser"]}
    return sess, feeds, [o.name for o in sess.get_outputs()]


def time_step(sess: ort.InferenceSession, feeds: dict, fetch: list[str] | None, iters: int, warmup: int = 3) -> dict:
    for _ in range(warmup):
        sess.run(fetch, feeds)
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        sess.run(fetch, feeds)
        times.append((time.perf_counter() - start) * 1e3)
    return {"mean_ms": float(np.mean(times)), "p50_ms": float(np.median(times)), "min_ms": float(np.min(times))}


def compare(plain: Path, videogen: Path, ks: list[int], iters: int, log=print) -> list[dict]:
    """Per-step denoiser latency and MatMul FLOPs of both bundles at each K. The videogen
    graph is timed twice: fetching only v_action/v_motion (what the runtime does) and all
    outputs, to show that onnxruntime does not skip the future path."""
    rows = []
    for k in ks:
        row = {"k": k}
        for label, bundle in (("plain", plain), ("videogen", videogen)):
            sess, feeds, outs = denoiser_feeds(bundle, k)
            row[f"{label}_flops"] = matmul_flops(Path(bundle) / "denoiser.onnx", k)[1]
            row[label] = time_step(sess, feeds, ["v_action", "v_motion"], iters)
            if FUTURE_OUTPUT in outs:
                row[f"{label}_all_outputs"] = time_step(sess, feeds, None, iters)
        rows.append(row)
        msg = (f"K={k}: plain {row['plain']['p50_ms']:.2f} ms/step ({row['plain_flops'] / 1e6:.1f} MFLOP), "
               f"videogen {row['videogen']['p50_ms']:.2f} ms/step ({row['videogen_flops'] / 1e6:.1f} MFLOP)")
        if "videogen_all_outputs" in row:
            msg += f", videogen fetching v_future too {row['videogen_all_outputs']['p50_ms']:.2f} ms"
        log(msg + " (p50, 1 thread)")
    return rows


def main(argv: list[str] | None = None) -> int:
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    parser = argparse.ArgumentParser(prog="python -m mowam_ref.export_videogen", description=__doc__.splitlines()[0])
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--preset", choices=sorted(PRESETS), help="random seeded weights of this preset")
    src.add_argument("--checkpoint", type=Path, help="trained weights (mowam_ref.train checkpoint.pt)")
    src.add_argument("--config", type=Path, help="random seeded weights of a training config's [model] (e.g. configs/mini.toml)")
    parser.add_argument("--out", type=Path, required=True, help="bundle directory to (re)create")
    parser.add_argument("--seed", type=int, default=0, help="weight init and example-input seed (with --preset or --config)")
    parser.add_argument("--frames", type=int, help="future frames denoised per step (default: the model's future_frames)")
    parser.add_argument("--attention", choices=ATTENTION_MODES, default="joint",
                        help="joint: action-motion layers also attend to the future K/V (default); separate: unchanged action path")
    parser.add_argument("--name", help="manifest name (default mowam-PRESET-videogen[-fF], mowam-mini-videogen for a checkpoint)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--resize", choices=RESIZE_MODES, default=DEFAULT_RESIZE)
    parser.add_argument("--time", type=Path, metavar="PLAIN_BUNDLE", help="then time the denoiser step against this bundle's")
    parser.add_argument("-k", default="1,4,8", help="candidate counts for --time (default 1,4,8)")
    parser.add_argument("--iters", type=int, default=20, help="timed steps per K and graph for --time (default 20)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    export_videogen(args.out, args.preset, args.seed, args.frames, args.attention, args.name, args.checkpoint, args.resize, config=args.config)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    if args.time:
        compare(args.time, args.out, [int(x) for x in args.k.split(",")], args.iters)
    return 0


if __name__ == "__main__":
    sys.exit(main())
