"""The MoWAM sampler in PyTorch eager mode, on the reference model rebuilt from its seed.

The side-by-side latency comparison (benches/chunk_latency.rs) runs this beside mowam and the
onnxruntime reference sampler on the same bundle, observation, instruction and noise. The
weights are those the exporter initialised (`--preset P --seed S`, the same pair the bundle
was exported with), so before timing the script checks its chunk against the onnxruntime
reference sampler's and refuses to time a different model.

    python -m mowam_ref.eager_sampler --preset tiny --seed 0 --model ../models/mowam-tiny \
        --obs OBS.npz --instruction "pick up the red cube" --candidates 8 \
        --time 20 --warmup 2 --json OUT.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import reference_sampler as ref
from .config import PRESETS
from .model import MoWAM

# The ONNX graphs and eager torch differ by kernel rounding only.
AGREEMENT = 1e-3


def build_model(preset: str, seed: int) -> MoWAM:
    """The exporter's model: same preset, same seed, same initialisation order."""
    torch.manual_seed(seed)
    return MoWAM(PRESETS[preset]).eval()


@torch.inference_mode()
def infer(model: MoWAM, bundle: ref.Bundle, images, raw_state, lang, lang_mask, noise_action, noise_motion):
    """Encoder once, N denoiser steps, verifier when K > 1, decode — the spec's sampler."""
    k = noise_action.shape[0]
    state = torch.from_numpy(ref.normalise_state(bundle, raw_state))
    imgs = torch.from_numpy(images[None])
    lang_t, mask_t = torch.from_numpy(lang), torch.from_numpy(lang_mask)
    kv, pooled = model.observe(imgs, lang_t, mask_t, state)
    sampler = bundle.section("sampler")
    sig = ref.sigmas(int(sampler["steps"]), float(sampler["shift"]))
    time_scale = float(sampler["time_scale"])
    x_action = torch.from_numpy(noise_action.copy())
    x_motion = torch.from_numpy(noise_motion.copy())
    for i in range(len(sig) - 1):
        t = torch.full((k,), float(np.float32(sig[i] * time_scale)), dtype=torch.float32)
        v_action, v_motion = model.denoise(x_action, x_motion, t, state, lang_t, mask_t, kv)
        dt = float(np.float32(sig[i + 1] - sig[i]))
        x_action = x_action + dt * v_action
        x_motion = x_motion + dt * v_motion
    scores, chosen = None, 0
    if k > 1:
        scores = model.score(x_motion, lang_t, mask_t, pooled)
        chosen = int(torch.argmax(scores))
    act = bundle.section("action")
    candidates = x_action.numpy() * ref._f32(act["scale"]) + ref._f32(act["offset"])
    return candidates[chosen], chosen, scores


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mowam_ref.eager_sampler", description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(PRESETS), required=True, help="preset the bundle was exported with")
    p.add_argument("--seed", type=int, default=0, help="weight seed the bundle was exported with")
    p.add_argument("--model", type=Path, required=True, help="the exported bundle (for manifest, language, check)")
    p.add_argument("--obs", type=Path, required=True)
    p.add_argument("--instruction", required=True)
    p.add_argument("--candidates", type=int, default=1)
    p.add_argument("--noise", type=Path, help="NOISE.npz: action [K,H,A], motion [K,H,Vm,10] (else seeded)")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    p.add_argument("--time", type=int, default=0, help="time this many chunks")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json", type=Path, help="write the timing here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        bundle = ref.load_bundle(args.model)
        images, state = ref.load_observation(bundle, args.obs)
        lang, mask = ref.load_instruction(bundle, args.instruction)
        if args.noise:
            noise = ref.load_noise(bundle, args.noise)
        else:
            noise = ref.default_noise(bundle, args.candidates, args.noise_seed)
    except ref.SamplerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    model = build_model(args.preset, args.seed)
    call = (images, state, lang, mask, *noise)
    eager, chosen, _ = infer(model, bundle, *call)
    onnx = ref.infer(bundle, *call)
    diff = float(np.abs(eager - onnx.action).max())
    if chosen != onnx.chosen or diff > AGREEMENT:
        print(
            f"error: the eager model (preset {args.preset}, seed {args.seed}) is not the bundle's: "
            f"chosen {chosen} vs {onnx.chosen}, max |action diff| {diff:.3e}; pass the preset and seed it was exported with",
            file=sys.stderr,
        )
        return 3
    report = {"k": int(noise[0].shape[0]), "max_abs_diff_vs_onnx": diff, "torch": torch.__version__, "threads": torch.get_num_threads()}
    if args.time:
        for _ in range(args.warmup):
            infer(model, bundle, *call)
        times = []
        for _ in range(args.time):
            start = time.perf_counter()
            infer(model, bundle, *call)
            times.append((time.perf_counter() - start) * 1e3)
        t = np.array(times)
        report.update(iters=args.time, p50_ms=float(np.percentile(t, 50)), min_ms=float(t.min()), mean_ms=float(t.mean()))
    text = json.dumps(report)
    if args.json:
        args.json.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
