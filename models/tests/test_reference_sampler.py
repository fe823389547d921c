import json
import re
import shutil
import tempfile
import unittest
from pathlib import Path

import numpy as np

from mowam_ref import reference_sampler as rs
from mowam_ref.manifest import MANIFEST

from _common import NOISE_K1, NOISE_K4, OBS, TINY, run_module

INSTRUCTION = "pick up the red cube"


def f32(x):
    return np.asarray(x, dtype=np.float64).astype(np.float32)


class ReferenceSamplerTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.bundle = rs.load_bundle(TINY, threads=1)
        cls.images, cls.state = rs.load_observation(cls.bundle, OBS)
        cls.lang, cls.mask = rs.load_instruction(cls.bundle, INSTRUCTION)

    def infer(self, noise_path=None, k=None, seed=0):
        noise = rs.load_noise(self.bundle, noise_path) if noise_path else rs.default_noise(self.bundle, k, seed)
        return rs.infer(self.bundle, self.images, self.state, self.lang, self.mask, *noise)

    def test_schedule(self):
        s = rs.sigmas(10, 5.0)
        self.assertEqual((s[0], s[-1], len(s)), (1.0, 0.0, 11))
        self.assertTrue(np.all(np.diff(s) < 0))
        np.testing.assert_allclose(rs.sigmas(4, 1.0), [1.0, 0.75, 0.5, 0.25, 0.0])
        self.assertAlmostEqual(s[5], 5 * 0.5 / (1 + 4 * 0.5))

    def test_k1_shapes_and_no_scores(self):
        out = self.infer(NOISE_K1).outputs()
        self.assertEqual(sorted(out), ["action", "candidates_action", "chosen", "motion"])
        self.assertEqual((out["action"].dtype, out["action"].shape), (np.float32, (32, 7)))
        self.assertEqual((out["motion"].dtype, out["motion"].shape), (np.float32, (32, 1, 10)))
        self.assertEqual((out["candidates_action"].dtype, out["candidates_action"].shape), (np.float32, (1, 32, 7)))
        self.assertEqual((out["chosen"].dtype, out["chosen"].shape, int(out["chosen"])), (np.int64, (), 0))

    def test_k4_scores_and_argmax(self):
        chunk = self.infer(NOISE_K4)
        out = chunk.outputs()
        self.assertEqual((out["scores"].dtype, out["scores"].shape), (np.float32, (4,)))
        self.assertEqual(int(out["chosen"]), int(np.argmax(out["scores"])))
        self.assertGreater(np.ptp(out["scores"]), 0.0, "candidates must not all score the same")
        np.testing.assert_array_equal(out["action"], out["candidates_action"][chunk.chosen])
        self.assertEqual(out["candidates_action"].shape, (4, 32, 7))

    def test_decode_applied(self):
        chunk = self.infer(NOISE_K4)
        m = self.bundle.manifest
        want_action = chunk.x_action * f32(m["action"]["scale"]) + f32(m["action"]["offset"])
        want_motion = chunk.x_motion[chunk.chosen] * f32(m["motion"]["scale"]) + f32(m["motion"]["offset"])
        np.testing.assert_array_equal(chunk.candidates_action, want_action)
        np.testing.assert_array_equal(chunk.motion, want_motion)
        # The decode is not the identity for these normalisers.
        self.assertGreater(np.abs(chunk.action - chunk.x_action[chunk.chosen]).max(), 1e-3)
        state = rs.normalise_state(self.bundle, self.state)
        obs = m["observation"]
        np.testing.assert_array_equal(state[0], (self.state - f32(obs["state_offset"])) / f32(obs["state_scale"]))

    def test_deterministic(self):
        a, b = self.infer(NOISE_K4), self.infer(NOISE_K4)
        for name, value in a.outputs().items():
            np.testing.assert_array_equal(value, b.outputs()[name], name)
        c, d, e = self.infer(k=3, seed=5), self.infer(k=3, seed=5), self.infer(k=3, seed=6)
        np.testing.assert_array_equal(c.candidates_action, d.candidates_action)
        self.assertFalse(np.array_equal(c.candidates_action, e.candidates_action))

    def test_seeded_noise_is_paired_across_k(self):
        # Candidate k has its own generator: K = 1 is candidate 0 of K = 4, so a K sweep
        # compares the same first candidate.
        a1, m1 = rs.default_noise(self.bundle, 1, 3)
        a4, m4 = rs.default_noise(self.bundle, 4, 3)
        np.testing.assert_array_equal(a4[:1], a1)
        np.testing.assert_array_equal(m4[:1], m1)
        self.assertFalse(np.array_equal(a4[0], a4[1]))
        k1, k4 = self.infer(k=1, seed=3), self.infer(k=4, seed=3)
        # Same noise, same graphs; only the batch size differs (GEMM blocking may round differently).
        np.testing.assert_allclose(k4.outputs()["candidates_action"][0], k1.outputs()["action"], rtol=1e-5, atol=1e-5)

    def test_denoising_moves_the_sample(self):
        noise = rs.load_noise(self.bundle, NOISE_K1)
        chunk = self.infer(NOISE_K1)
        self.assertGreater(np.abs(chunk.x_action - noise[0]).max(), 1e-2)

    def test_npy_language_matches_instruction(self):
        m = self.bundle.manifest
        entry = next(e for e in m["language"]["instructions"] if e["text"] == INSTRUCTION)
        lang, mask = rs.load_lang_file(self.bundle, TINY / entry["file"])
        self.assertTrue(mask.all())
        np.testing.assert_array_equal(lang, self.lang)

    def test_unknown_instruction(self):
        with self.assertRaisesRegex(rs.SamplerError, "not in the manifest"):
            rs.load_instruction(self.bundle, "dance")

    def test_many_candidates_need_a_verifier(self):
        with tempfile.TemporaryDirectory() as d:
            dst = Path(d) / "noverifier"
            shutil.copytree(TINY, dst)
            (dst / "verifier.onnx").unlink()
            text = (dst / MANIFEST).read_text()
            text = re.sub(r'^(verifier|"verifier\.onnx") = .*\n', "", text, flags=re.MULTILINE)
            (dst / MANIFEST).write_text(text)
            bundle = rs.load_bundle(dst, threads=1)
            self.assertFalse(bundle.has_verifier)
            noise4 = rs.load_noise(bundle, NOISE_K4)
            with self.assertRaisesRegex(rs.SamplerError, "verifier"):
                rs.infer(bundle, self.images, self.state, self.lang, self.mask, *noise4)
            out = rs.infer(bundle, self.images, self.state, self.lang, self.mask, *rs.load_noise(bundle, NOISE_K1))
            np.testing.assert_array_equal(out.action, self.infer(NOISE_K1).action)

    def test_cli(self):
        with tempfile.TemporaryDirectory() as d:
            out, timing = Path(d) / "out.npz", Path(d) / "t.json"
            r = run_module(
                "mowam_ref.reference_sampler", "--model", TINY, "--obs", OBS, "--instruction", INSTRUCTION,
                "--noise", NOISE_K4, "--out", out, "--threads", "1",
            )
            self.assertEqual(r.returncode, 0, r.stderr)
            chunk = self.infer(NOISE_K4)
            self.assertIn(f"chosen = {chunk.chosen}", r.stdout)
            with np.load(out) as f:
                for name, value in chunk.outputs().items():
                    np.testing.assert_array_equal(f[name], value, name)
            r = run_module(
                "mowam_ref.reference_sampler", "--model", TINY, "--obs", OBS, "--lang",
                TINY / "instructions/pick_up_the_red_cube.npy", "--candidates", "2", "--threads", "1",
                "--time", "2", "--warmup", "1", "--json", timing,
            )
            self.assertEqual(r.returncode, 0, r.stderr)
            summary = json.loads(timing.read_text())
            self.assertEqual(sorted(summary), ["iters", "k", "mean_ms", "min_ms", "p50_ms", "p95_ms"])
            self.assertEqual((summary["k"], summary["iters"]), (2, 2))
            self.assertEqual(json.loads(r.stdout.strip().splitlines()[0]), summary)
            r = run_module(
                "mowam_ref.reference_sampler", "--model", TINY, "--obs", OBS, "--instruction", INSTRUCTION,
                "--noise", NOISE_K4, "--candidates", "2", "--out", out,
            )
            self.assertEqual(r.returncode, 2)
            self.assertIn("disagrees", r.stderr)


if __name__ == "__main__":
    unittest.main()
