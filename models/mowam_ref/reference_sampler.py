"""Reference sampler for format-1 bundles, written from the spec (onnxruntime + numpy only).

    python -m mowam_ref.reference_sampler --model DIR --obs OBS.npz
        (--instruction TEXT | --lang LANG.npy) [--candidates K] [--noise NOISE.npz]
        [--seed N] --out OUT.npz [--threads N] [--time ITERS --warmup W --json FILE]

It is the yardstick for the Rust runtime: given the same bundle, observation, language and
noise file, both must write the same OUT.npz up to float rounding of the graphs. Arithmetic
outside the graphs is pinned down so that parity is exact there:
- manifest numbers are read as f64 and cast to f32 once; state normalisation and decoding
  are f32 elementwise ops ((raw - offset) / scale, x * scale + offset, no fused multiply-add);
- sigma_i is f64: u = 1 - i/N, sigma = shift * u / (1 + (shift - 1) * u);
- t fed to the denoiser is f32(sigma_i * time_scale); the update is
  x = x + f32(sigma_{i+1} - sigma_i) * v in f32.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .manifest import named_files, read_manifest, sha256_file

# Inputs each graph may take from the runtime itself (spec "Graph I/O").
ROLE_INPUTS = {
    "encoder": ("images", "lang", "lang_mask", "state"),
    "denoiser": ("x_action", "x_motion", "t", "state", "lang", "lang_mask"),
    "verifier": ("motion", "images", "lang", "lang_mask", "state"),
}
REQUIRED_INPUTS = {"encoder": ("images", "lang"), "denoiser": ("x_action", "x_motion", "t"), "verifier": ("motion",)}
REQUIRED_OUTPUTS = {"denoiser": ("v_action", "v_motion"), "verifier": ("score",)}


class SamplerError(Exception):
    """A bundle, input file or argument that does not meet the contract."""


def _f32(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).astype(np.float32)


@dataclass
class Bundle:
    """A loaded bundle: manifest numbers, sessions, and which encoder outputs go where."""

    path: Path
    manifest: dict
    sessions: dict[str, ort.InferenceSession]
    inputs: dict[str, list[str]]
    passthrough: dict[str, list[str]]  # graph -> encoder outputs it consumes
    dims: dict[str, int] = field(default_factory=dict)

    @property
    def has_verifier(self) -> bool:
        return "verifier" in self.sessions

    def section(self, name: str) -> dict:
        return self.manifest[name]


def _motion_affine(values, vm: int) -> np.ndarray:
    """[motion] offset or scale as [Vm, 10]: 10 numbers shared by every view, or 10 per view."""
    v = _f32(values)
    if v.shape == (10,):
        return np.broadcast_to(v, (vm, 10))
    if v.shape == (vm * 10,):
        return v.reshape(vm, 10)
    raise SamplerError(f"mowam.toml [motion] has {v.size} offsets/scales; want 10 (shared) or {vm * 10} (10 per view)")


def _dims(m: dict) -> dict[str, int]:
    obs, lang, act = m["observation"], m["language"], m["action"]
    # An action-only bundle has no [motion]: Vm = 0, no x_motion/v_motion, no verifier.
    mot = m.get("motion", {"views": []})
    return {
        "V": len(obs["views"]),
        "height": obs["height"],
        "width": obs["width"],
        "state_dim": obs["state_dim"],
        "L": lang["tokens"],
        "D": lang["dim"],
        "A": act["dim"],
        "H": act["horizon"],
        "Vm": len(mot["views"]),
    }


def _expected_io(d: dict[str, int]) -> dict[str, tuple[str, list]]:
    """Declared type and shape of every runtime-role tensor; "K" marks the candidate dim."""
    motion = ["K", d["H"], d["Vm"], 10]
    return {
        "images": ("tensor(uint8)", [1, d["V"], d["height"], d["width"], 3]),
        "lang": ("tensor(float)", [1, d["L"], d["D"]]),
        "lang_mask": ("tensor(bool)", [1, d["L"]]),
        "state": ("tensor(float)", [1, d["state_dim"]]),
        "x_action": ("tensor(float)", ["K", d["H"], d["A"]]),
        "x_motion": ("tensor(float)", motion),
        "t": ("tensor(float)", ["K"]),
        "motion": ("tensor(float)", motion),
        "v_action": ("tensor(float)", ["K", d["H"], d["A"]]),
        "v_motion": ("tensor(float)", motion),
        "score": ("tensor(float)", ["K"]),
    }


def _check_arg(where: str, arg, want_type: str, want_shape: list) -> None:
    if arg.type != want_type:
        raise SamplerError(f"{where} `{arg.name}` is {arg.type}, the manifest implies {want_type}")
    shape = arg.shape
    if len(shape) != len(want_shape):
        raise SamplerError(f"{where} `{arg.name}` has rank {len(shape)}, want {len(want_shape)} ({want_shape})")
    for axis, (got, want) in enumerate(zip(shape, want_shape)):
        # Symbolic or unknown dims are fine; a fixed dim must match (K is never fixed here).
        if isinstance(got, int) and (want == "K" or got != want):
            raise SamplerError(f"{where} `{arg.name}` dim {axis} is {got}, want {want} (shape {shape} vs {want_shape})")


def verify_checksums(path: Path, manifest: dict) -> None:
    sums = manifest.get("checksums", {})
    for rel in named_files(manifest):
        file = path / rel
        if not file.is_file():
            raise SamplerError(f"mowam.toml names {rel!r}, which is not in the bundle")
        if rel not in sums:
            raise SamplerError(f"mowam.toml has no checksum for {rel!r}")
        actual = sha256_file(file)
        if actual != sums[rel].strip().lower():
            raise SamplerError(f"checksum of {rel!r} does not match: manifest {sums[rel]}, file {actual}")


def load_bundle(path: Path, threads: int | None = None) -> Bundle:
    path = Path(path)
    try:
        manifest = read_manifest(path)
    except (OSError, ValueError) as e:
        raise SamplerError(f"cannot read {path / 'mowam.toml'}: {e}") from e
    if manifest.get("format") != 1:
        raise SamplerError(f"bundle format {manifest.get('format')!r} is not 1")
    verify_checksums(path, manifest)
    dims = _dims(manifest)
    expected = _expected_io(dims)
    has_motion = dims["Vm"] > 0
    if "motion" in manifest and not has_motion:
        raise SamplerError("mowam.toml [motion] views is empty; leave [motion] out for an action-only bundle")
    if not has_motion and "verifier" in manifest.get("graphs", {}):
        raise SamplerError("mowam.toml names a verifier but has no [motion]; a verifier scores motion")
    if has_motion:
        mot = manifest["motion"]
        shapes = {len(mot.get("offset", [])), len(mot.get("scale", []))}
        if shapes not in ({10}, {10 * dims["Vm"]}):
            raise SamplerError(
                f"mowam.toml [motion] offset/scale have {sorted(shapes)} numbers; want 10 each (shared) or {10 * dims['Vm']} each (10 per view)"
            )
    required_inputs = dict(REQUIRED_INPUTS)
    required_outputs = dict(REQUIRED_OUTPUTS)
    if not has_motion:
        required_inputs["denoiser"] = ("x_action", "t")
        required_outputs["denoiser"] = ("v_action",)

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = threads
    graphs = manifest["graphs"]
    sessions, inputs = {}, {}
    for role in ("encoder", "denoiser", "verifier"):
        if role not in graphs:
            if role != "verifier":
                raise SamplerError(f"mowam.toml [graphs] has no {role}")
            continue
        try:
            sessions[role] = ort.InferenceSession(str(path / graphs[role]), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise SamplerError(f"onnxruntime cannot load {graphs[role]}: {e}") from e
        inputs[role] = [i.name for i in sessions[role].get_inputs()]

    enc_outputs = {o.name: o for o in sessions["encoder"].get_outputs()}
    for o in enc_outputs.values():
        if o.shape and isinstance(o.shape[0], int) and o.shape[0] != 1:
            raise SamplerError(f"encoder output `{o.name}` has batch {o.shape[0]}; observation tensors have batch 1")

    passthrough = {}
    for role, sess in sessions.items():
        where = f"{graphs[role]} input"
        names = inputs[role]
        for name in required_inputs[role]:
            if name not in names:
                raise SamplerError(f"{graphs[role]} lacks required input `{name}`")
        passthrough[role] = []
        for arg in sess.get_inputs():
            if not has_motion and role == "denoiser" and arg.name == "x_motion":
                raise SamplerError(f"{where} `x_motion`: the manifest has no [motion], so the denoiser must not take motion")
            if arg.name in ROLE_INPUTS[role]:
                _check_arg(where, arg, *expected[arg.name])
            elif role != "encoder" and arg.name in enc_outputs:
                src = enc_outputs[arg.name]
                if src.type != arg.type:
                    raise SamplerError(f"{where} `{arg.name}` is {arg.type} but the encoder output is {src.type}")
                fixed = [(a, b) for a, b in zip(src.shape, arg.shape) if isinstance(a, int) and isinstance(b, int)]
                if len(src.shape) != len(arg.shape) or any(a != b for a, b in fixed):
                    raise SamplerError(f"{where} `{arg.name}` is {arg.shape} but the encoder output is {src.shape}")
                passthrough[role].append(arg.name)
            else:
                raise SamplerError(
                    f"{where} `{arg.name}` is neither a runtime input of the {role} nor an encoder output"
                )
        outs = {o.name: o for o in sess.get_outputs()}
        if not has_motion and role == "denoiser" and "v_motion" in outs:
            raise SamplerError(f"{graphs[role]} output `v_motion`: the manifest has no [motion]")
        for name in required_outputs.get(role, ()):
            if name not in outs:
                raise SamplerError(f"{graphs[role]} lacks required output `{name}` (has {sorted(outs)})")
            _check_arg(f"{graphs[role]} output", outs[name], *expected[name])
    return Bundle(path, manifest, sessions, inputs, passthrough, dims)


# ---- inputs ---------------------------------------------------------------------------


def load_observation(bundle: Bundle, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """OBS.npz -> (images uint8 [V, h, w, 3], raw state float32 [state_dim])."""
    d = bundle.dims
    with np.load(path) as f:
        if "images" not in f or "state" not in f:
            raise SamplerError(f"{path}: needs `images` and `state` (has {sorted(f.files)})")
        images, state = f["images"], f["state"]
    want = (d["V"], d["height"], d["width"], 3)
    if images.dtype != np.uint8 or images.shape != want:
        raise SamplerError(f"{path}: images is {images.dtype}{list(images.shape)}, want uint8{list(want)}")
    if state.dtype != np.float32 or state.shape != (d["state_dim"],):
        raise SamplerError(f"{path}: state is {state.dtype}{list(state.shape)}, want float32[{d['state_dim']}]")
    return images, state


def normalise_state(bundle: Bundle, raw: np.ndarray) -> np.ndarray:
    obs = bundle.section("observation")
    return ((raw.astype(np.float32) - _f32(obs["state_offset"])) / _f32(obs["state_scale"]))[None]


def _check_lang(bundle: Bundle, where: str, lang: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    want = (bundle.dims["L"], bundle.dims["D"])
    if lang.dtype != np.float32 or lang.shape != want:
        raise SamplerError(f"{where}: lang is {lang.dtype}{list(lang.shape)}, want float32{list(want)}")
    if mask.dtype != np.bool_ or mask.shape != want[:1]:
        raise SamplerError(f"{where}: mask is {mask.dtype}{list(mask.shape)}, want bool[{want[0]}]")
    return lang[None], mask[None]


def load_lang_file(bundle: Bundle, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """.npy [L, D] (every token valid) or .npz with `lang` and `mask` -> ([1, L, D], [1, L])."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path) as f:
            return _check_lang(bundle, str(path), f["lang"], f["mask"])
    lang = np.load(path)
    return _check_lang(bundle, str(path), lang, np.ones(lang.shape[:1], dtype=bool))


def load_instruction(bundle: Bundle, text: str) -> tuple[np.ndarray, np.ndarray]:
    known = bundle.section("language").get("instructions", [])
    for entry in known:
        if entry["text"] == text:
            return load_lang_file(bundle, bundle.path / entry["file"])
    raise SamplerError(f"instruction {text!r} is not in the manifest (known: {[e['text'] for e in known]})")


def default_noise(bundle: Bundle, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded N(0, I), one generator per candidate (action rows, then motion rows), so
    candidate k is the same at every K, as in mowam. Only a --noise file gives parity with
    other implementations; this generator is numpy's own."""
    d = bundle.dims
    action = np.empty((k, d["H"], d["A"]), dtype=np.float32)
    motion = np.empty((k, d["H"], d["Vm"], 10), dtype=np.float32)
    for c in range(k):
        rng = np.random.default_rng([seed, c])
        action[c] = rng.standard_normal(action.shape[1:], dtype=np.float32)
        motion[c] = rng.standard_normal(motion.shape[1:], dtype=np.float32)
    return action, motion


def load_noise(bundle: Bundle, path: Path) -> tuple[np.ndarray, np.ndarray]:
    d = bundle.dims
    with np.load(path) as f:
        action, motion = f["action"], f["motion"]
    k = action.shape[0] if action.ndim else 0
    for name, arr, want in (("action", action, (k, d["H"], d["A"])), ("motion", motion, (k, d["H"], d["Vm"], 10))):
        if arr.dtype != np.float32 or arr.shape != want or k < 1:
            raise SamplerError(f"{path}: {name} is {arr.dtype}{list(arr.shape)}, want float32{list(want)} with K >= 1")
    return action, motion


# ---- sampling -------------------------------------------------------------------------


def sigmas(steps: int, shift: float) -> np.ndarray:
    """Shifted flow-matching schedule in f64, sigma_0 = 1 (noise) ... sigma_N = 0 (data)."""
    u = 1.0 - np.arange(steps + 1, dtype=np.float64) / steps
    return shift * u / (1.0 + (shift - 1.0) * u)


@dataclass
class Chunk:
    """One inference result. `x_action`/`x_motion` are the final model-space samples."""

    action: np.ndarray
    motion: np.ndarray
    scores: np.ndarray | None
    chosen: int
    candidates_action: np.ndarray
    x_action: np.ndarray
    x_motion: np.ndarray

    def outputs(self) -> dict[str, np.ndarray]:
        out = {
            "action": self.action,
            "motion": self.motion,
            "chosen": np.array(self.chosen, dtype=np.int64),
            "candidates_action": self.candidates_action,
        }
        if self.scores is not None:
            out["scores"] = self.scores
        return out


def infer(
    bundle: Bundle,
    images: np.ndarray,
    raw_state: np.ndarray,
    lang: np.ndarray,
    lang_mask: np.ndarray,
    noise_action: np.ndarray,
    noise_motion: np.ndarray,
) -> Chunk:
    """Encoder once, N denoiser steps, verifier when K > 1, decode (spec "Sampling")."""
    k = noise_action.shape[0]
    if k > 1 and not bundle.has_verifier:
        if bundle.dims["Vm"] == 0:
            raise SamplerError(f"{k} candidates need a verifier, and an action-only bundle (no [motion]) has none; use K = 1")
        raise SamplerError(f"{k} candidates need a verifier graph, and this bundle has none")
    runtime = {"images": images[None], "lang": lang, "lang_mask": lang_mask, "state": normalise_state(bundle, raw_state)}

    enc = bundle.sessions["encoder"]
    enc_feeds = {n: runtime[n] for n in bundle.inputs["encoder"]}
    enc_names = [o.name for o in enc.get_outputs()]
    encoded = dict(zip(enc_names, enc.run(enc_names, enc_feeds)))

    def fixed_feeds(role: str) -> dict[str, np.ndarray]:
        feeds = {n: runtime[n] for n in bundle.inputs[role] if n in runtime}
        feeds.update({n: encoded[n] for n in bundle.passthrough[role]})
        return feeds

    den_feeds = fixed_feeds("denoiser")
    sampler = bundle.section("sampler")
    sig = sigmas(int(sampler["steps"]), float(sampler["shift"]))
    time_scale = float(sampler["time_scale"])
    x_action = noise_action.astype(np.float32, copy=True)
    x_motion = noise_motion.astype(np.float32, copy=True)
    has_motion = bundle.dims["Vm"] > 0
    for i in range(len(sig) - 1):
        den_feeds["x_action"] = x_action
        if has_motion:
            den_feeds["x_motion"] = x_motion
        den_feeds["t"] = np.full(k, np.float32(sig[i] * time_scale), dtype=np.float32)
        dt = np.float32(sig[i + 1] - sig[i])
        # np.float32 scalar * f32 array stays f32 under NEP 50; asserted below.
        if has_motion:
            v_action, v_motion = bundle.sessions["denoiser"].run(["v_action", "v_motion"], den_feeds)
            x_motion = x_motion + dt * v_motion
        else:
            (v_action,) = bundle.sessions["denoiser"].run(["v_action"], den_feeds)
        x_action = x_action + dt * v_action
    assert x_action.dtype == np.float32 and x_motion.dtype == np.float32

    scores, chosen = None, 0
    if k > 1:
        ver_feeds = fixed_feeds("verifier")
        ver_feeds["motion"] = x_motion
        (scores,) = bundle.sessions["verifier"].run(["score"], ver_feeds)
        scores = scores.astype(np.float32)
        chosen = int(np.argmax(scores))  # first index of the maximum

    act = bundle.section("action")
    candidates = x_action * _f32(act["scale"]) + _f32(act["offset"])
    motion_px = x_motion[chosen]  # [H, 0, 10] for an action-only bundle
    if has_motion:
        mot = bundle.section("motion")
        motion_px = motion_px * _motion_affine(mot["scale"], bundle.dims["Vm"]) + _motion_affine(mot["offset"], bundle.dims["Vm"])
    return Chunk(candidates[chosen], motion_px, scores, chosen, candidates, x_action, x_motion)


# ---- command line ---------------------------------------------------------------------


def _timing(bundle: Bundle, args: tuple, iters: int, warmup: int) -> dict:
    for _ in range(warmup):
        infer(bundle, *args)
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        infer(bundle, *args)
        times.append((time.perf_counter() - start) * 1e3)
    t = np.array(times)
    return {
        "k": int(args[4].shape[0]),
        "iters": iters,
        "mean_ms": float(t.mean()),
        "p50_ms": float(np.percentile(t, 50)),
        "p95_ms": float(np.percentile(t, 95)),
        "min_ms": float(t.min()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mowam_ref.reference_sampler", description="Reference MoWAM sampler.")
    p.add_argument("--model", type=Path, required=True, help="bundle directory")
    p.add_argument("--obs", type=Path, required=True, help="OBS.npz: images uint8 [V,h,w,3], state float32 [state_dim]")
    lang = p.add_mutually_exclusive_group(required=True)
    lang.add_argument("--instruction", help="text of an instruction listed in the manifest")
    lang.add_argument("--lang", type=Path, help="LANG.npy float32 [L, D], every token valid")
    p.add_argument("--candidates", type=int, help="K (default 1, or taken from --noise)")
    p.add_argument("--noise", type=Path, help="NOISE.npz: action [K,H,A], motion [K,H,Vm,10]")
    p.add_argument("--seed", type=int, default=0, help="seed of the default noise generator")
    p.add_argument("--out", type=Path, help="OUT.npz (required unless --time)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads (default: onnxruntime's)")
    p.add_argument("--time", type=int, metavar="ITERS", help="time ITERS full chunks instead of one")
    p.add_argument("--warmup", type=int, default=3, help="untimed chunks before --time (default 3)")
    p.add_argument("--json", type=Path, help="also write the --time summary here")
    a = p.parse_args(argv)
    if a.out is None and a.time is None:
        p.error("--out is required unless --time is given")
    try:
        bundle = load_bundle(a.model, a.threads)
        images, raw_state = load_observation(bundle, a.obs)
        lang, mask = load_instruction(bundle, a.instruction) if a.instruction is not None else load_lang_file(bundle, a.lang)
        if a.noise is not None:
            noise = load_noise(bundle, a.noise)
            if a.candidates is not None and a.candidates != noise[0].shape[0]:
                raise SamplerError(f"--candidates {a.candidates} disagrees with {a.noise} (K = {noise[0].shape[0]})")
        else:
            k = 1 if a.candidates is None else a.candidates
            if k < 1:
                raise SamplerError("--candidates must be at least 1")
            noise = default_noise(bundle, k, a.seed)
        args = (images, raw_state, lang, mask, *noise)
        if a.time is not None:
            summary = _timing(bundle, args, a.time, a.warmup)
            print(json.dumps(summary))
            if a.json is not None:
                a.json.write_text(json.dumps(summary, indent=2) + "\n")
        if a.out is not None:
            chunk = infer(bundle, *args)
            np.savez(a.out, **chunk.outputs())
            print(f"chosen = {chunk.chosen}")
            if chunk.scores is not None:
                print("scores = " + np.array2string(chunk.scores, precision=6, separator=", "))
            print("action[0] = " + np.array2string(chunk.action[0], precision=5, separator=", "))
            print(f"wrote {a.out}")
    except SamplerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
