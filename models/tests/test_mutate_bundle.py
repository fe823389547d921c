import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto

from mowam_ref import reference_sampler as rs
from mowam_ref.manifest import read_manifest, sha256_file
from mowam_ref.mutate_bundle import CASES, mutate

from _common import NOISE_K4, OBS, TINY, run_module

# What the reference sampler (onnxruntime + numpy, no protobuf parsing) reports for each
# invalid case. encoder-batch is absent: onnxruntime shows the inferred batch 1, not the
# declared 2, so only a runtime that reads the graph's declared types catches it.
REJECTED_BY_SAMPLER = {
    "ir-version": "cannot load encoder.onnx",
    "opset": "cannot load denoiser.onnx",
    "wrong-dim": "x_action",
    "wrong-dtype": "`t`",
    "unknown-input": "mystery",
    "missing-output": "v_motion",
    "external-outside": "cannot load verifier.onnx",
    "bad-checksum": "denoiser.onnx",
}


def declared(model, name):
    for v in [*model.graph.input, *model.graph.output]:
        if v.name == name:
            t = v.type.tensor_type
            return t.elem_type, [d.dim_param or d.dim_value for d in t.shape.dim]
    return None


class MutateBundleTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        root = Path(cls.tmp.name)
        cls.bundles = {}
        for case in CASES:
            (root / case).mkdir()
            cls.bundles[case] = root / case / "bundle"
            mutate(TINY, cls.bundles[case], case)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def graph(self, case, role):
        return onnx.load(self.bundles[case] / f"{role}.onnx", load_external_data=False)

    def test_every_case_writes_a_bundle_with_only_its_defect(self):
        for case, dst in self.bundles.items():
            with self.subTest(case=case):
                m = read_manifest(dst)
                for rel, digest in m["checksums"].items():
                    ok = sha256_file(dst / rel) == digest
                    self.assertEqual(ok, not (case == "bad-checksum" and rel == "denoiser.onnx"), rel)

    def test_defects(self):
        A = read_manifest(TINY)["action"]["dim"]
        self.assertEqual(self.graph("ir-version", "encoder").ir_version, 14)
        self.assertEqual({o.domain: o.version for o in self.graph("opset", "denoiser").opset_import}[""], 27)
        self.assertEqual(declared(self.graph("wrong-dim", "denoiser"), "x_action"), (TensorProto.FLOAT, ["K", 32, A + 1]))
        self.assertEqual(declared(self.graph("wrong-dtype", "denoiser"), "t"), (TensorProto.FLOAT16, ["K"]))
        self.assertEqual(declared(self.graph("unknown-input", "denoiser"), "mystery"), (TensorProto.FLOAT, [1, 4]))
        missing = self.graph("missing-output", "denoiser")
        self.assertIsNone(declared(missing, "v_motion"))
        self.assertIsNotNone(declared(missing, "v_motion2"))
        self.assertEqual(declared(self.graph("encoder-batch", "encoder"), "obs_pooled")[1][0], 2)
        # nan-denoiser keeps a valid signature; only the values turn NaN.
        self.assertEqual(declared(self.graph("nan-denoiser", "denoiser"), "v_action")[0], TensorProto.FLOAT)

    def test_external_data(self):
        outside = self.graph("external-outside", "verifier")
        locations = [e.value for t in outside.graph.initializer for e in t.external_data if e.key == "location"]
        self.assertEqual(locations, ["../outside.bin"])
        self.assertTrue((self.bundles["external-outside"].parent / "outside.bin").is_file())
        inside = self.bundles["external-inside"]
        locations = {e.value for t in self.graph("external-inside", "verifier").graph.initializer for e in t.external_data if e.key == "location"}
        self.assertEqual(locations, {"verifier.data"})
        self.assertIn("verifier.data", read_manifest(inside)["checksums"])

    def test_graphs_stay_loadable_where_the_case_allows(self):
        for case in ("wrong-dim", "wrong-dtype", "unknown-input", "missing-output", "encoder-batch"):
            for role in ("encoder", "denoiser", "verifier"):
                with self.subTest(case=case, role=role):
                    opts = ort.SessionOptions()
                    opts.log_severity_level = 3  # encoder-batch warns about the declared batch, as intended
                    ort.InferenceSession(str(self.bundles[case] / f"{role}.onnx"), opts, providers=["CPUExecutionProvider"])

    def test_reference_sampler_rejects_invalid_cases(self):
        for case, message in REJECTED_BY_SAMPLER.items():
            with self.subTest(case=case):
                with self.assertRaises(rs.SamplerError) as caught:
                    rs.load_bundle(self.bundles[case], threads=1)
                self.assertIn(message, str(caught.exception))

    def test_external_inside_runs_like_the_original(self):
        def run(path):
            b = rs.load_bundle(path, threads=1)
            images, state = rs.load_observation(b, OBS)
            lang, mask = rs.load_instruction(b, "pick up the red cube")
            return rs.infer(b, images, state, lang, mask, *rs.load_noise(b, NOISE_K4))

        a, b = run(TINY), run(self.bundles["external-inside"])
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.candidates_action, b.candidates_action)

    def test_action_only_runs_one_candidate_without_motion(self):
        path = self.bundles["action-only"]
        m = read_manifest(path)
        self.assertNotIn("motion", m)
        self.assertNotIn("verifier", m["graphs"])
        self.assertFalse((path / "verifier.onnx").exists())
        den = self.graph("action-only", "denoiser")
        self.assertIsNone(declared(den, "x_motion"))
        self.assertEqual([o.name for o in den.graph.output], ["v_action"])
        b = rs.load_bundle(path, threads=1)
        images, state = rs.load_observation(b, OBS)
        lang, mask = rs.load_instruction(b, "pick up the red cube")
        action, motion = rs.default_noise(b, 1, 0)
        self.assertEqual(motion.shape, (1, 32, 0, 10))
        chunk = rs.infer(b, images, state, lang, mask, action, motion)
        self.assertEqual(chunk.outputs()["motion"].shape, (32, 0, 10))
        self.assertTrue(np.all(np.isfinite(chunk.action)))
        with self.assertRaises(rs.SamplerError) as caught:
            rs.infer(b, images, state, lang, mask, *rs.default_noise(b, 4, 0))
        self.assertIn("action-only", str(caught.exception))

    def test_cli(self):
        with tempfile.TemporaryDirectory() as d:
            r = run_module("mowam_ref.mutate_bundle", "--bundle", TINY, "--out", Path(d) / "b", "--case", "opset")
            self.assertEqual(r.returncode, 0, r.stderr)
            r = run_module("mowam_ref.mutate_bundle", "--bundle", TINY, "--out", Path(d) / "b", "--case", "opset")
            self.assertNotEqual(r.returncode, 0, "a non-empty destination is refused")
            r = run_module("mowam_ref.mutate_bundle", "--bundle", TINY, "--out", Path(d) / "c", "--case", "nope")
            self.assertNotEqual(r.returncode, 0)


if __name__ == "__main__":
    unittest.main()
