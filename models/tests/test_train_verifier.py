"""python -m mowam_ref.train_verifier (needs torch; skips without it, like test_torch.py).

The data is one or two `mowam-run collect` episodes when the Rust binary is built and runs
here, else synthetic episodes in the same format (test_verifier_eval's helpers); the bundle
is the committed random-weights mowam-tiny, so nothing here measures skill: it checks that
the losses are finite and go down, that the verifier learns a target that is a simple
function of the motion, and that the written bundle is the old one with only the verifier
(and the manifest's name, header and checksums) changed, loading and running at K = 4.
"""

import contextlib
import io
import json
import math
import shutil
import tempfile
import tomllib
import unittest
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, TINY

if HAS_TORCH:
    import torch

    from mowam_ref import reference_sampler as rs
    from mowam_ref import train_verifier as tv
    from mowam_ref import verifier_eval as ve
    from test_verifier_eval import collect, write_synthetic

_tmp: tempfile.TemporaryDirectory | None = None
DATA: Path | None = None


def setUpModule():
    global _tmp, DATA
    if not HAS_TORCH:
        return
    _tmp = tempfile.TemporaryDirectory()
    DATA = Path(_tmp.name) / "data"
    if not collect(DATA):
        shutil.rmtree(DATA, ignore_errors=True)
        write_synthetic(DATA)


def tearDownModule():
    if _tmp is not None:
        _tmp.cleanup()


def synthetic_cache(n: int, k: int, seed: int) -> dict:
    """Random candidates whose 'ADE' is |mean dc_x| (model units), a function of the motion
    alone, with the rest of a cache's fields."""
    rng = np.random.default_rng(seed)
    cand = rng.standard_normal((n, k, 32, 1, 10)).astype(np.float32)
    cand[..., 0] += rng.normal(0, 0.5, (n, k, 1, 1)).astype(np.float32)  # a per-candidate drift to rank by
    ade = np.abs(cand[..., 0].mean(axis=(2, 3))).astype(np.float32)
    return {
        "candidates": cand,
        "ade": ade,
        "path_px": np.abs(cand[..., 0]).sum(axis=(2, 3)).astype(np.float32),
        "task": rng.integers(0, 3, n),
        "feat_obs_pooled": rng.standard_normal((n, 128)).astype(np.float32),
        "demo_px": rng.standard_normal((n, 32, 1, 10)).astype(np.float32),
    }


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class TrainerTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        torch.set_num_threads(1)
        cls.bundle = rs.load_bundle(TINY, 1)
        cls.small = {"hidden": 32, "heads": 2, "layers": 1}

    def trainer(self, **settings):
        cfg = tv.verifier_config(self.bundle, {"obs_pooled": np.zeros((1, 128), np.float32)}, **self.small)
        return tv.Trainer(cfg, self.bundle, tv.TrainSettings(**settings), log=None)

    def test_config_reads_the_bundle(self):
        cfg = tv.verifier_config(self.bundle, {"obs_pooled": np.zeros((1, 128), np.float32)}, None, 4, None)
        self.assertEqual((cfg.verifier_hidden, cfg.verifier_layers, cfg.hidden_video), (128, 2, 128))
        self.assertEqual((cfg.horizon, cfg.motion_views, cfg.lang_tokens, cfg.lang_dim), (32, 1, 16, 64))

    def test_losses_finite_and_decrease_on_a_fixed_batch(self):
        cache = synthetic_cache(8, 4, 0)
        idx = np.arange(8)
        for loss in ("listnet", "ranknet"):
            with self.subTest(loss=loss):
                t = self.trainer(loss=loss, perturb_weight=0.5, lr=3e-3, tau=0.2)
                opt = torch.optim.Adam(t.model.parameters(), lr=3e-3)
                values = []
                for _ in range(25):
                    out = t.losses(cache, idx, torch.Generator().manual_seed(0))  # the same negatives every step
                    self.assertEqual(set(out), {"rank", "perturb", "total"})
                    self.assertTrue(all(torch.isfinite(v) for v in out.values()))
                    opt.zero_grad()
                    out["total"].backward()
                    opt.step()
                    values.append(float(out["total"].detach()))
                self.assertLess(values[-1], 0.7 * values[0], values)

    def test_learns_a_simple_function_of_the_motion(self):
        train, val = synthetic_cache(96, 8, 1), synthetic_cache(32, 8, 2)
        before = tv.candidate_stats(np.zeros_like(val["ade"]) + np.arange(8), val["ade"])["auc_mean"]
        t = self.trainer(loss="listnet", perturb_weight=0.0, steps=120, batch=16, lr=2e-3, tau=0.1, eval_every=60)
        fit = t.fit(train, val)
        self.assertEqual([r["step"] for r in fit["history"]], [60, 120])
        stats = tv.candidate_stats(t.score_all(val), val["ade"], val["path_px"])
        self.assertGreater(stats["auc_mean"], 0.8, (before, stats["auc_mean"]))
        self.assertLess(stats["ade_chosen_px"], stats["ade_mean_px"])

    def test_consensus_features_are_per_group(self):
        t = self.trainer(features="consensus")
        m = torch.from_numpy(synthetic_cache(3, 4, 3)["candidates"].reshape(12, 32, 1, 10))
        together = t.model.features_of(m, k=4)
        self.assertEqual(together.shape, (12, 32, 1, 10 + 15))
        for g in range(3):  # grouped in training = one graph call per frame at run time
            torch.testing.assert_close(together[4 * g : 4 * g + 4], t.model.features_of(m[4 * g : 4 * g + 4]))
        # A candidate's consensus features (and so its score) depend on its companions.
        self.assertFalse(torch.allclose(t.model.features_of(m[:4])[0], t.model.features_of(m[[0, 5, 6, 7]])[0]))
        raw = self.trainer(features="raw")
        torch.testing.assert_close(raw.model.features_of(m), m)

    def test_statistics(self):
        scores = np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])
        ade = np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]])
        s = tv.candidate_stats(scores, ade)
        self.assertEqual((s["auc_mean"], s["auc_pooled"], s["pairs"]), (0.5, 0.5, 6))
        self.assertAlmostEqual(s["spearman_mean"], 0.0)
        self.assertAlmostEqual(s["ade_chosen_px"], 0.2)
        lo, hi = tv.bootstrap_ci(np.array([0.0, 1.0] * 20))
        self.assertTrue(0.3 < lo < 0.5 < hi < 0.7)


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class EndToEndTest(unittest.TestCase):
    def test_writes_a_bundle_with_only_the_verifier_replaced(self):
        for features in ("raw", "consensus"):
            with self.subTest(features=features):
                self.check_bundle(features)

    def check_bundle(self, features):
        with tempfile.TemporaryDirectory() as tmp:
            out, cache = Path(tmp) / "bundle", Path(tmp) / "cache"
            args = [
                "--model", TINY, "--data", DATA, "--val", DATA, "--out", out, "--cache-dir", cache,
                "--frames-per-episode", 2, "--val-frames-per-episode", 2, "--candidates", 4,
                "--steps", 4, "--eval-every", 2, "--batch", 2, "--hidden", 32, "--layers", 1,
                "--name", "mowam-tiny-v2-test", "--report", Path(tmp) / "report.json", "--features", features,
                "--loss", "ranknet" if features == "consensus" else "listnet",
            ]
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                self.assertEqual(tv.main([str(a) for a in args]), 0, err.getvalue())
            self.assertEqual(len(list(cache.glob("candidates-*.npz"))), 2)  # train and val (seed + 1)

            manifest = tomllib.loads((out / "mowam.toml").read_text())
            self.assertEqual(manifest["name"], "mowam-tiny-v2-test")
            self.assertIn("VERIFIER REPLACED", (out / "mowam.toml").read_text())
            report = json.loads((Path(tmp) / "report.json").read_text())
            self.assertEqual([r["step"] for r in report["history"]], [2, 4])
            self.assertTrue(all(math.isfinite(r["train_total"]) for r in report["history"]))
            for rel in ("encoder.onnx", "denoiser.onnx", *[i["file"] for i in manifest["language"]["instructions"]]):
                self.assertEqual((out / rel).read_bytes(), (TINY / rel).read_bytes(), rel)
            self.assertNotEqual((out / "verifier.onnx").read_bytes(), (TINY / "verifier.onnx").read_bytes())
            self.assertEqual(tv.io_signature(out / "verifier.onnx"), tv.io_signature(TINY / "verifier.onnx"))

            new, old = rs.load_bundle(out, 1), rs.load_bundle(TINY, 1)  # checksums and signatures checked
            demo, _ = ve.load_data(new, DATA)
            text = demo.texts[0]
            lang, mask = rs.load_instruction(new, text)
            noise = rs.default_noise(new, 4, 0)
            a = rs.infer(new, demo.images[0], demo.state[0], lang, mask, *noise)
            b = rs.infer(old, demo.images[0], demo.state[0], lang, mask, *noise)
            self.assertEqual(a.scores.shape, (4,))
            self.assertTrue(np.all(np.isfinite(a.scores)))
            np.testing.assert_array_equal(a.x_motion, b.x_motion)  # same denoiser, same candidates
            self.assertFalse(np.allclose(a.scores, b.scores))


if __name__ == "__main__":
    unittest.main()
