"""Build a malformed (or unusually stored) copy of a bundle, for the runtime's tests.

    python -m mowam_ref.mutate_bundle --bundle SRC --out DST --case CASE

Copies SRC to DST, applies exactly one defect, then rewrites the checksums in
DST/mowam.toml so that the defect is the only thing wrong (except `bad-checksum`, whose
defect is the checksum). Graphs stay loadable by onnxruntime where the case allows: the
dimension and dtype cases insert a Slice/Cast, so only the declared signature is wrong and
a runtime must catch it by checking signatures, not by onnxruntime failing.

Cases (graphs are found through the manifest's [graphs]):
  ir-version        encoder ir_version = 14 (onnxruntime 1.31 reads <= 13)
  opset             denoiser default-domain opset = 27 (onnxruntime 1.31 reads <= 26)
  wrong-dim         denoiser input x_action declared [K, H, A+1]
  wrong-dtype       denoiser input t declared float16
  unknown-input     denoiser gains an unused input `mystery` float32 [1, 4]
  missing-output    denoiser output v_motion renamed v_motion2
  external-outside  one verifier initializer moved to external data at ../outside.bin
                    (the file is written at DST/../outside.bin)
  external-inside   VALID: the verifier's weights (initializers >= 1 KiB) stored in
                    verifier.data inside the bundle, which gets a checksum entry too;
                    the runtime must accept and run it
  bad-checksum      one hex digit of denoiser.onnx's checksum changed
  encoder-batch     encoder output obs_pooled declares batch 2
  action-only       VALID: an action-only bundle (no [motion], no verifier): the denoiser's
                    x_motion input becomes zeros [K, H, Vm, 10] made inside the graph and
                    its v_motion output goes; the manifest loses [motion] and
                    graphs.verifier. Runtimes must run it at K = 1 and refuse K > 1
  two-motion-views  VALID: motion for two views (agentview, wrist) with per-view motion
                    offsets and scales (20 numbers each): the graphs take [K, H, 2, 10] and
                    read view 0; the denoiser's second view's velocity is half the first's
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .manifest import MANIFEST, read_manifest, rewrite_checksums


class Mutation:
    def __init__(self, dst: Path):
        self.dst = dst
        self.manifest = read_manifest(dst)
        self.extra_checksums: list[str] = []

    def path(self, role: str) -> Path:
        return self.dst / self.manifest["graphs"][role]

    def load(self, role: str) -> onnx.ModelProto:
        return onnx.load(self.path(role))

    def save(self, role: str, model: onnx.ModelProto, full_check: bool = True) -> None:
        if full_check:
            # Full check runs strict shape inference: the graph must still be well-formed.
            onnx.checker.check_model(model, full_check=True)
        onnx.save_model(model, self.path(role))


def _input(model: onnx.ModelProto, name: str) -> onnx.ValueInfoProto:
    for value in model.graph.input:
        if value.name == name:
            return value
    raise SystemExit(f"graph has no input {name!r}")


def _reroute_input(model: onnx.ModelProto, name: str, node: onnx.NodeProto) -> None:
    """Make every consumer of input `name` read node's output instead, and put node first."""
    new = node.output[0]
    for n in model.graph.node:
        for i, x in enumerate(n.input):
            if x == name:
                n.input[i] = new
    model.graph.node.insert(0, node)


def ir_version(m: Mutation) -> None:
    model = m.load("encoder")
    model.ir_version = 14
    m.save("encoder", model, full_check=False)


def opset(m: Mutation) -> None:
    model = m.load("denoiser")
    for o in model.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = 27
    m.save("denoiser", model, full_check=False)  # onnx 1.23 itself knows opsets <= 25


def wrong_dim(m: Mutation) -> None:
    model = m.load("denoiser")
    value = _input(model, "x_action")
    last = value.type.tensor_type.shape.dim[-1]
    a = last.dim_value
    last.dim_value = a + 1
    # Slice back to A so the graph still runs: only the declared shape is wrong.
    consts = {"x_action__starts": [0], "x_action__ends": [a], "x_action__axes": [-1]}
    for name, vals in consts.items():
        model.graph.initializer.append(numpy_helper.from_array(np.array(vals, dtype=np.int64), name))
    node = helper.make_node("Slice", ["x_action", *consts], ["x_action__first_a"], name="mutate_wrong_dim")
    _reroute_input(model, "x_action", node)
    m.save("denoiser", model)


def wrong_dtype(m: Mutation) -> None:
    model = m.load("denoiser")
    _input(model, "t").type.tensor_type.elem_type = TensorProto.FLOAT16
    node = helper.make_node("Cast", ["t"], ["t__float"], to=TensorProto.FLOAT, name="mutate_wrong_dtype")
    _reroute_input(model, "t", node)
    m.save("denoiser", model)


def unknown_input(m: Mutation) -> None:
    model = m.load("denoiser")
    model.graph.input.append(helper.make_tensor_value_info("mystery", TensorProto.FLOAT, [1, 4]))
    m.save("denoiser", model)


def missing_output(m: Mutation) -> None:
    model = m.load("denoiser")
    old, new = "v_motion", "v_motion2"
    for value in model.graph.output:
        if value.name == old:
            value.name = new
    for node in model.graph.node:
        node.output[:] = [new if x == old else x for x in node.output]
        node.input[:] = [new if x == old else x for x in node.input]
    m.save("denoiser", model)


def external_outside(m: Mutation) -> None:
    model = m.load("verifier")
    tensor = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    data = tensor.raw_data
    outside = m.dst.parent / "outside.bin"
    outside.write_bytes(data)
    tensor.ClearField("raw_data")
    tensor.data_location = TensorProto.EXTERNAL
    for key, val in (("location", "../outside.bin"), ("offset", "0"), ("length", str(len(data)))):
        entry = tensor.external_data.add()
        entry.key, entry.value = key, val
    m.save("verifier", model, full_check=False)  # the checker would refuse the '..' path


def external_inside(m: Mutation) -> None:
    model = m.load("verifier")
    location = Path(m.manifest["graphs"]["verifier"]).with_suffix(".data").name
    # Weights go out; small shape constants stay inline, as onnx does by default.
    onnx.save_model(
        model, m.path("verifier"), save_as_external_data=True, all_tensors_to_one_file=True, location=location, size_threshold=1024
    )
    onnx.checker.check_model(str(m.path("verifier")), full_check=True)
    data = Path(m.manifest["graphs"]["verifier"]).parent / location
    m.extra_checksums.append(data.as_posix())


def encoder_batch(m: Mutation) -> None:
    model = m.load("encoder")
    for value in model.graph.output:
        if value.name == "obs_pooled":
            dim = value.type.tensor_type.shape.dim[0]
            dim.ClearField("dim_param")
            dim.dim_value = 2
    m.save("encoder", model, full_check=False)  # strict inference would flag the batch, as intended


def nan_denoiser(m: Mutation) -> None:
    """A valid graph whose velocity is NaN: the runtime must discard the chunk, not move."""
    model = m.load("denoiser")
    finite = "v_action__finite"
    for node in model.graph.node:
        node.output[:] = [finite if x == "v_action" else x for x in node.output]
        node.input[:] = [finite if x == "v_action" else x for x in node.input]
    model.graph.initializer.append(numpy_helper.from_array(np.array(np.nan, dtype=np.float32), "mutate_nan"))
    model.graph.node.append(helper.make_node("Mul", [finite, "mutate_nan"], ["v_action"], name="mutate_nan_denoiser"))
    m.save("denoiser", model)


# Denoiser calls before the late NaN may fire: more than a run's start-up (three warm-up
# chunks of up to 10 steps) plus its first chunks, well within a 2 s episode at 20 Hz.
LATE_NAN_CALLS = (45, 90)
LATE_NAN_P = 0.03


def _first_hit(seed: float, calls: int) -> int | None:
    """Call index at which RandomUniform(seed) first draws below LATE_NAN_P in ONNX Runtime."""
    import onnxruntime as ort

    g = helper.make_graph(
        [helper.make_node("RandomUniform", [], ["u"], shape=[1], seed=seed)],
        "probe",
        [],
        [helper.make_tensor_value_info("u", TensorProto.FLOAT, [1])],
    )
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)], ir_version=10)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    for i in range(calls):
        if sess.run(None, {})[0][0] < LATE_NAN_P:
            return i
    return None


def nan_denoiser_late(m: Mutation) -> None:
    """Finite velocities for the first chunks, then NaN (a graph that fails mid-run): a seeded
    RandomUniform draw per call, the seed chosen so the first NaN comes after start-up."""
    lo, hi = LATE_NAN_CALLS
    seed = next(
        float(s) for s in range(1, 10_000) if (lambda i: i is not None and lo <= i < hi)(_first_hit(float(s), hi))
    )
    model = m.load("denoiser")
    finite = "v_action__finite"
    for node in model.graph.node:
        node.output[:] = [finite if x == "v_action" else x for x in node.output]
        node.input[:] = [finite if x == "v_action" else x for x in node.input]
    for name, value in [("mutate_p", LATE_NAN_P), ("mutate_nan", np.nan), ("mutate_one", 1.0)]:
        model.graph.initializer.append(numpy_helper.from_array(np.array([value], dtype=np.float32), name))
    model.graph.node.extend(
        [
            helper.make_node("RandomUniform", [], ["mutate_u"], shape=[1], seed=seed, name="mutate_draw"),
            helper.make_node("Less", ["mutate_u", "mutate_p"], ["mutate_hit"], name="mutate_less"),
            helper.make_node("Where", ["mutate_hit", "mutate_nan", "mutate_one"], ["mutate_gain"], name="mutate_where"),
            helper.make_node("Mul", [finite, "mutate_gain"], ["v_action"], name="mutate_nan_late"),
        ]
    )
    m.save("denoiser", model)


def action_only(m: Mutation) -> None:
    model = m.load("denoiser")
    motion = _input(model, "x_motion")
    dims = [d.dim_value for d in motion.type.tensor_type.shape.dim[1:]]  # H, Vm, 10
    model.graph.input.remove(motion)
    model.graph.initializer.extend(
        [
            numpy_helper.from_array(np.array([0], dtype=np.int64), "action_only__k_index"),
            numpy_helper.from_array(np.array(dims, dtype=np.int64), "action_only__rest"),
        ]
    )
    nodes = [
        helper.make_node("Shape", ["x_action"], ["action_only__shape"], name="action_only_shape"),
        helper.make_node("Gather", ["action_only__shape", "action_only__k_index"], ["action_only__k"], axis=0, name="action_only_k"),
        helper.make_node("Concat", ["action_only__k", "action_only__rest"], ["action_only__dims"], axis=0, name="action_only_dims"),
        helper.make_node(
            "ConstantOfShape",
            ["action_only__dims"],
            ["action_only__zeros"],
            value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0]),
            name="action_only_zeros",
        ),
    ]
    for node in model.graph.node:
        node.input[:] = ["action_only__zeros" if x == "x_motion" else x for x in node.input]
    for node in reversed(nodes):
        model.graph.node.insert(0, node)
    for value in list(model.graph.output):
        if value.name == "v_motion":
            model.graph.output.remove(value)
    m.save("denoiser", model)
    verifier = m.path("verifier")
    text = (m.dst / MANIFEST).read_text()
    text = re.sub(r"^\[motion\]\n(?:(?!\[).*\n)*", "", text, flags=re.MULTILINE)
    rel = re.escape(m.manifest["graphs"]["verifier"])
    text = re.sub(rf'^verifier = "{rel}"\n', "", text, flags=re.MULTILINE)
    text = re.sub(rf'^"{rel}" = ".*"\n', "", text, flags=re.MULTILINE)
    (m.dst / MANIFEST).write_text(text)
    verifier.unlink()


def _take_view_zero(model: onnx.ModelProto, name: str) -> None:
    """Declare input `name` with 2 motion views and feed its consumers view 0 only."""
    _input(model, name).type.tensor_type.shape.dim[2].dim_value = 2
    consts = {f"{name}__starts": [0], f"{name}__ends": [1], f"{name}__axes": [2]}
    for const, vals in consts.items():
        model.graph.initializer.append(numpy_helper.from_array(np.array(vals, dtype=np.int64), const))
    node = helper.make_node("Slice", [name, *consts], [f"{name}__view0"], name=f"two_views_{name}")
    _reroute_input(model, name, node)


def two_motion_views(m: Mutation) -> None:
    den = m.load("denoiser")
    _take_view_zero(den, "x_motion")
    for node in den.graph.node:
        node.output[:] = ["v_motion__view0" if x == "v_motion" else x for x in node.output]
    den.graph.initializer.append(numpy_helper.from_array(np.array(0.5, dtype=np.float32), "two_views_half"))
    den.graph.node.extend(
        [
            helper.make_node("Mul", ["v_motion__view0", "two_views_half"], ["v_motion__view1"], name="two_views_second"),
            helper.make_node("Concat", ["v_motion__view0", "v_motion__view1"], ["v_motion"], axis=2, name="two_views_concat"),
        ]
    )
    for value in den.graph.output:
        if value.name == "v_motion":
            value.type.tensor_type.shape.dim[2].dim_value = 2
    m.save("denoiser", den)
    ver = m.load("verifier")
    _take_view_zero(ver, "motion")
    m.save("verifier", ver)
    text = (m.dst / MANIFEST).read_text()
    mot = m.manifest["motion"]
    wrist_offset = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 22.5, 0.0, 0.0, 29.8]
    wrist_scale = [0.05, 0.05, 0.5, 0.05, 0.05, 0.05, 17.7, 0.05, 0.05, 0.05]
    fmt = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"
    text = re.sub(r'^views = \["agentview"\]\n(?=(?:(?!\[).*\n)*?offset)', 'views = ["agentview", "wrist"]\n', text, count=1, flags=re.MULTILINE)
    block = text[text.index("[motion]") :]
    block_new = re.sub(r"^offset = .*$", "offset = " + fmt(list(mot["offset"]) + wrist_offset), block, count=1, flags=re.MULTILINE)
    block_new = re.sub(r"^scale = .*$", "scale = " + fmt(list(mot["scale"]) + wrist_scale), block_new, count=1, flags=re.MULTILINE)
    text = text[: text.index("[motion]")] + block_new
    (m.dst / MANIFEST).write_text(text)


def bad_checksum(m: Mutation) -> None:
    """Applied after the checksums are rewritten: change one hex digit of the denoiser's."""
    manifest_path = m.dst / MANIFEST
    text = manifest_path.read_text()
    key = re.escape(m.manifest["graphs"]["denoiser"])
    match = re.search(rf'^"{key}"\s*=\s*"([0-9a-fA-F])', text, re.MULTILINE)
    if match is None:
        raise SystemExit("no checksum line for the denoiser")
    digit = match.group(1)
    flipped = "0" if digit != "0" else "1"
    manifest_path.write_text(text[: match.start(1)] + flipped + text[match.end(1) :])


CASES = {
    "ir-version": ir_version,
    "opset": opset,
    "wrong-dim": wrong_dim,
    "wrong-dtype": wrong_dtype,
    "unknown-input": unknown_input,
    "missing-output": missing_output,
    "external-outside": external_outside,
    "external-inside": external_inside,
    "bad-checksum": None,
    "encoder-batch": encoder_batch,
    "nan-denoiser": nan_denoiser,
    "nan-denoiser-late": nan_denoiser_late,
    "action-only": action_only,
    "two-motion-views": two_motion_views,
}


def mutate(src: Path, dst: Path, case: str) -> None:
    if case not in CASES:
        raise SystemExit(f"unknown case {case!r}; one of {', '.join(CASES)}")
    src, dst = Path(src), Path(dst)
    if not (src / MANIFEST).is_file():
        raise SystemExit(f"{src} has no {MANIFEST}")
    if dst.exists() and any(dst.iterdir()):
        raise SystemExit(f"{dst} exists and is not empty")
    shutil.copytree(src, dst, dirs_exist_ok=True, ignore=shutil.ignore_patterns("__pycache__"))
    m = Mutation(dst)
    if CASES[case] is not None:
        CASES[case](m)
    rewrite_checksums(dst, m.extra_checksums)
    if case == "bad-checksum":
        bad_checksum(m)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mowam_ref.mutate_bundle",
        description="Copy a bundle and apply one defect.",
        epilog="cases: " + ", ".join(CASES),
    )
    parser.add_argument("--bundle", type=Path, required=True, help="source bundle")
    parser.add_argument("--out", type=Path, required=True, help="destination (absent or empty)")
    parser.add_argument("--case", required=True, choices=list(CASES))
    args = parser.parse_args(argv)
    mutate(args.bundle, args.out, args.case)
    print(f"wrote {args.out} ({args.case})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
