"""Writes a faster variant of a bundle: the same contract, graphs rewritten for ONNX Runtime.

    python -m mowam_ref.optimize_bundle --bundle mowam-mini-v3 --out /tmp/mini-int8 --variant int8

Variants (docs/bundle-format.md, "Optimised variants"):

- `ort-cpu`: ONNX Runtime's own offline optimisation for the CPU provider (constant folding,
  LayerNorm/GELU/MatMul+Add fusions, layout choices; `ORT_ENABLE_EXTENDED`), saved as the
  graph. It contains `com.microsoft` operators only the CPU provider of this ONNX Runtime
  version runs, so the variant is for that provider; the manifest header says which version.
- `int8`: dynamic int8 quantisation of every MatMul/Gemm weight (activations quantised per
  call, float32 in and out): for CPUs. Numbers change: measure the accuracy cost
  (`--report`) before deploying one.

The output is a complete bundle (instructions and numbers copied, checksums rewritten, the
name suffixed with the variant) that `mowam-run` loads like any other. `--report` runs both
bundles through the reference sampler on the same observation and noise and prints the
largest action difference and whether the verifier's choice agrees.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx

from .manifest import MANIFEST, read_manifest, rewrite_checksums

VARIANTS = ("ort-cpu", "int8")
ROLES = ("encoder", "denoiser", "verifier")


def strip_value_info(src: Path, dst: Path) -> None:
    """The graph without the exporter's intermediate shape annotations: ONNX Runtime and the
    quantiser re-infer them, and the exporter's symbolic dims can clash with their inference."""
    m = onnx.load(str(src))
    del m.graph.value_info[:]
    onnx.save(m, str(dst))


def ort_optimise(src: Path, dst: Path) -> None:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    so.optimized_model_filepath = str(dst)
    ort.InferenceSession(str(src), so, providers=["CPUExecutionProvider"])


def int8(src: Path, dst: Path) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "plain.onnx"
        strip_value_info(src, plain)
        quantize_dynamic(str(plain), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])


def write_variant(bundle: Path, out: Path, variant: str, roles: list[str], force: bool) -> Path:
    import onnxruntime as ort

    bundle, out = Path(bundle), Path(out)
    if variant not in VARIANTS:
        raise SystemExit(f"--variant {variant!r}: give one of {', '.join(VARIANTS)}")
    manifest = read_manifest(bundle)
    if out.resolve() == bundle.resolve() or out.resolve() in bundle.resolve().parents:
        raise SystemExit(f"--out {out} is the source bundle or holds it; write the variant elsewhere")
    if out.exists():
        if not force:
            raise SystemExit(f"{out} exists; give --force to replace it")
        # --force replaces a bundle (or an empty folder), never some other folder.
        if not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file()):
            raise SystemExit(f"{out} is not a bundle directory; --force only replaces a bundle")
        shutil.rmtree(out)
    shutil.copytree(bundle, out)
    graphs = manifest.get("graphs", {})
    done = []
    for role in roles:
        file = graphs.get(role)
        if not file:
            continue
        src, dst = bundle / file, out / file
        if variant == "ort-cpu":
            ort_optimise(src, dst)
        else:
            int8(src, dst)
        onnx.checker.check_model(str(dst))
        done.append(file)
    text = (out / MANIFEST).read_text()
    name = manifest["name"]
    text = re.sub(r'^name = ".*"$', f'name = "{name}-{variant}"', text, count=1, flags=re.M)
    what = {
        "ort-cpu": f"ONNX Runtime {ort.__version__} offline-optimised for its CPU provider (ORT_ENABLE_EXTENDED; com.microsoft operators: CPU provider only)",
        "int8": "dynamic int8 quantisation of the MatMul/Gemm weights (onnxruntime.quantization.quantize_dynamic, QInt8; for CPUs)",
    }[variant]
    header = (
        f"# VARIANT {variant} of {name} written by `python -m mowam_ref.optimize_bundle`: {', '.join(done)}\n"
        f"# rewritten as {what}. Everything else is {name}'s, unchanged.\n"
    )
    (out / MANIFEST).write_text(header + text)
    rewrite_checksums(out)
    return out


def reference_chunk(bundle: Path, k: int, seed: int):
    """One chunk of `bundle` by the reference sampler on a seeded synthetic observation."""
    from . import reference_sampler as rs

    b = rs.load_bundle(bundle)
    obs = b.manifest["observation"]
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (len(obs["views"]), obs["height"], obs["width"], 3), dtype=np.uint8)
    state = np.asarray(obs["state_offset"], np.float32)
    lang, mask = rs.load_instruction(b, b.manifest["language"]["instructions"][0]["text"])
    return rs.infer(b, images, state, lang, mask, *rs.default_noise(b, k, seed))


def report(plain: Path, variant: Path, k: int, seeds: int) -> dict:
    worst, agree = 0.0, 0
    for seed in range(seeds):
        a, b = reference_chunk(plain, k, seed), reference_chunk(variant, k, seed)
        worst = max(worst, float(np.abs(a.candidates_action - b.candidates_action).max()))
        agree += int(a.chosen == b.chosen)
    return {"k": k, "observations": seeds, "max_action_diff_raw": worst, "choice_agreement": agree / seeds}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mowam_ref.optimize_bundle", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--variant", required=True, choices=VARIANTS)
    p.add_argument("--graphs", default=",".join(ROLES), help="roles to rewrite (default: every graph)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--report", action="store_true", help="compare chunks with the source bundle (reference sampler)")
    p.add_argument("--report-k", type=int, default=8)
    p.add_argument("--report-seeds", type=int, default=8)
    a = p.parse_args(argv)
    roles = [r.strip() for r in a.graphs.split(",") if r.strip()]
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise SystemExit(f"--graphs: unknown role(s) {unknown}; roles are {', '.join(ROLES)}")
    out = write_variant(a.bundle, a.out, a.variant, roles, a.force)
    print(f"wrote {out}")
    if a.report:
        print(json.dumps(report(a.bundle, out, a.report_k, a.report_seeds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
