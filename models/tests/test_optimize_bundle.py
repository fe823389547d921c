import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnx

from mowam_ref import reference_sampler as rs
from mowam_ref.manifest import read_manifest, sha256_file
from mowam_ref.optimize_bundle import report

from _common import NOISE_K4, OBS, TINY, run_module


def chunk(bundle: Path):
    b = rs.load_bundle(bundle)
    images, state = rs.load_observation(b, OBS)
    lang, mask = rs.load_instruction(b, "pick up the red cube")
    return rs.infer(b, images, state, lang, mask, *rs.load_noise(b, NOISE_K4))


def domains(path: Path) -> set[str]:
    return {n.domain or "ai.onnx" for n in onnx.load(str(path)).graph.node}


def ops(path: Path) -> set[str]:
    return {n.op_type for n in onnx.load(str(path)).graph.node}


def float_weight_matmuls(path: Path) -> list[str]:
    """MatMul/Gemm nodes whose second operand is a stored weight (what int8 must quantise)."""
    g = onnx.load(str(path)).graph
    weights = {i.name for i in g.initializer}
    return [n.name for n in g.node if n.op_type in ("MatMul", "Gemm") and len(n.input) > 1 and n.input[1] in weights]


class OptimizeBundleTest(unittest.TestCase):
    def variant(self, tmp: str, variant: str) -> Path:
        out = Path(tmp) / variant
        r = run_module("mowam_ref.optimize_bundle", "--bundle", TINY, "--out", out, "--variant", variant)
        self.assertEqual(r.returncode, 0, r.stderr)
        return out

    def test_ort_cpu_variant_is_the_same_chunk_with_fused_operators(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = self.variant(tmp, "ort-cpu")
            m = read_manifest(out)
            self.assertEqual(m["name"], "mowam-tiny-ort-cpu")
            for f, digest in m["checksums"].items():
                self.assertEqual(sha256_file(out / f), digest, f)
            self.assertIn("com.microsoft", domains(out / "denoiser.onnx"))
            a, b = chunk(TINY), chunk(out)
            np.testing.assert_array_equal(a.candidates_action, b.candidates_action)
            self.assertEqual(a.chosen, b.chosen)

    def test_int8_variant_quantises_every_matmul_and_stays_close(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = self.variant(tmp, "int8")
            for g in ("encoder", "denoiser", "verifier"):
                o = ops(out / f"{g}.onnx")
                self.assertIn("MatMulInteger", o, g)
                # Attention's activation x activation products stay float; every weight is int8.
                self.assertEqual(float_weight_matmuls(out / f"{g}.onnx"), [], g)
                self.assertGreater(len(float_weight_matmuls(TINY / f"{g}.onnx")), 0, g)
            a, b = chunk(TINY), chunk(out)
            self.assertTrue(np.isfinite(b.candidates_action).all())
            diff = np.abs(a.candidates_action - b.candidates_action)
            # Quantisation changes the numbers (about 10 % of the mean action on the random-weight
            # tiny bundle): not bit-identical, but not another chunk either.
            self.assertGreater(diff.max(), 0.0)
            self.assertLess(diff.mean(), 0.25 * np.abs(a.candidates_action).mean())
            r = report(TINY, out, k=2, seeds=2)
            self.assertEqual(r["observations"], 2)
            self.assertGreater(r["max_action_diff_raw"], 0.0)

    def test_refuses_an_existing_output_without_force_and_the_source_itself(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = self.variant(tmp, "ort-cpu")
            before = sha256_file(out / "mowam.toml")
            r = run_module("mowam_ref.optimize_bundle", "--bundle", TINY, "--out", out, "--variant", "int8")
            self.assertNotEqual(r.returncode, 0)
            self.assertIn("--force", r.stderr)
            self.assertEqual(sha256_file(out / "mowam.toml"), before)
            r = run_module("mowam_ref.optimize_bundle", "--bundle", TINY, "--out", TINY, "--variant", "int8", "--force")
            self.assertNotEqual(r.returncode, 0)
            self.assertIn("source bundle", r.stderr)
            r = run_module("mowam_ref.optimize_bundle", "--bundle", TINY, "--out", tmp, "--variant", "int8", "--force")
            self.assertNotEqual(r.returncode, 0)
            self.assertIn("not a bundle", r.stderr)
            self.assertTrue(out.is_dir())
            self.assertTrue((TINY / "mowam.toml").is_file())
            r = run_module("mowam_ref.optimize_bundle", "--bundle", TINY, "--out", Path(tmp) / "x", "--variant", "int8", "--graphs", "decoder")
            self.assertNotEqual(r.returncode, 0)
            self.assertIn("unknown role", r.stderr)


if __name__ == "__main__":
    unittest.main()
