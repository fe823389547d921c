"""python -m mowam_ref.train_verifier (needs torch; skips without it, like test_torch.py).

The data is one or two `mowam-run collect` episodes when the Rust binary is built and runs
here, else synthetic episodes in the same format (test_verifier_eval's helpers); the bundle
is the committed random-weights mowam-tiny, so nothing here measures skill: it checks that
the losses are finite and go down, that the verifier learns a target that is a simple
function of the motion, and that the written bundle is the old one with only the verifier
(and the manifest's name, header and checksums) changed, loading and running at K = 4.

The oracle path (--oracle) reads a `mowam-run eval --dump-candidates` directory: a real one
of mowam-tiny (one short episode) when the binary runs here, which also checks that the
features and units are the runtime's (the bundle's verifier on the loaded records gives the
dumped scores), else a synthetic dump in the documented layout.
"""

import contextlib
import io
import json
import math
import shutil
import subprocess
import tempfile
import tomllib
import unittest
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, MODELS, TINY
from test_verifier_eval import MOWAM_RUN

if HAS_TORCH:
    import torch

    from mowam_ref import reference_sampler as rs
    from mowam_ref import train_verifier as tv
    from mowam_ref import verifier_eval as ve
    from test_verifier_eval import collect, write_synthetic

_tmp: tempfile.TemporaryDirectory | None = None
DATA: Path | None = None
DUMP: Path | None = None
DUMP_IS_REAL = False
DUMP_TASK = "reach the green ball"  # a simulator task mowam-tiny has an instruction for


def setUpModule():
    global _tmp, DATA, DUMP, DUMP_IS_REAL
    if not HAS_TORCH:
        return
    _tmp = tempfile.TemporaryDirectory()
    DATA = Path(_tmp.name) / "data"
    if not collect(DATA):
        shutil.rmtree(DATA, ignore_errors=True)
        write_synthetic(DATA)
    DUMP = Path(_tmp.name) / "dump"
    DUMP_IS_REAL = dump_candidates(DUMP)
    if not DUMP_IS_REAL:
        shutil.rmtree(DUMP, ignore_errors=True)
        write_synthetic_dump(DUMP)


def dump_candidates(out: Path) -> bool:
    """One real episode of mowam-tiny's oracle-scored chunks (K = 4); False if it cannot run."""
    if not MOWAM_RUN.is_file():
        return False
    try:
        done = subprocess.run(
            [str(MOWAM_RUN), "--intra-threads", "1", "eval", "--model", str(TINY), "--task", DUMP_TASK, "--episodes", "1",
             "--seed", "3", "--candidates", "4", "--select", "oracle", "--delay-steps", "0", "--dump-candidates", str(out)],
            capture_output=True, text=True, timeout=300, check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    # An older binary without --dump-candidates, or no ONNX Runtime: the synthetic dump.
    return done.returncode == 0 and (out / "index.json").is_file()


def write_synthetic_dump(root: Path, chunks: int = 6, k: int = 4, seed: int = 3) -> None:
    """A dump in the documented layout (docs/dataset.md, "Candidate dumps") for mowam-tiny:
    random observations and pixel motion, outcomes that grow with the candidate's mean dc_x,
    one chunk whose outcomes are all equal (left out by the loader) and one success."""
    root.mkdir(parents=True, exist_ok=True)
    bundle = rs.load_bundle(TINY, 1)
    d = bundle.dims
    rng = np.random.default_rng(seed)
    motion = rng.normal(0, 1, (chunks, k, d["H"], d["Vm"], 10)).astype(np.float32) * 2 + np.array([0, 0, 0, 0, 0, 0, 6, 0, 0, -4], np.float32)
    outcomes = motion[..., 0].mean(axis=(2, 3)).astype(np.float64) * 0.01
    outcomes[1] = 0.25  # a push chunk that never touches the block
    outcomes[-1, 0] += 1e3
    scorer, (lang, mask) = ve.Scorer(bundle), rs.load_instruction(bundle, DUMP_TASK)
    images = rng.integers(0, 256, (chunks, d["V"], d["height"], d["width"], 3), dtype=np.uint8)
    state = np.tile(np.array([0.5, 0.0, 0.2, 3.14159, 0.0, 0.0, 0.02, -0.02], np.float32), (chunks, 1))
    scores = np.stack([scorer.score(images[i], state[i], lang, mask, motion[i]) for i in range(chunks)])
    name = f"reach-green-ball_id_k{k}_oracle_seed{seed}.npz"
    np.savez(
        root / name, images=images, state=state, candidates_motion=motion,
        candidates_action=np.zeros((chunks, k, d["H"], d["A"]), np.float32), scores=scores,
        verifier_choice=scores.argmax(axis=1), chosen=outcomes.argmax(axis=1), outcomes=outcomes, success=outcomes > 500,
        chunk=np.arange(chunks), tick=10 * np.arange(chunks), noise_seed=seed + 1 + np.arange(chunks, dtype=np.uint64),
        episode_seed=np.uint64(seed), instruction=np.frombuffer(DUMP_TASK.encode(), np.uint8),
    )
    m = bundle.manifest
    index = {
        "format": 1, "writer": "synthetic (tests/test_train_verifier.py)", "complete": True, "model": m["name"],
        "views": m["observation"]["views"], "height": d["height"], "width": d["width"], "state_dim": d["state_dim"],
        "action_dim": d["A"], "horizon": d["H"], "motion_views": m["motion"]["views"],
        "motion_affine": [{"offset": scorer.offset[v].tolist(), "scale": scorer.scale[v].tolist()} for v in range(d["Vm"])],
        "delay_steps": 0, "chunks": chunks,
        "episodes": [{"file": name, "task": DUMP_TASK, "set": "id", "candidates": k, "select": "oracle", "seed": seed,
                      "chunks": chunks, "success": True, "success_tick": 55}],
    }
    (root / "index.json").write_text(json.dumps(index))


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

    def test_a_bundle_with_two_motion_views(self):
        # [motion] offset/scale with one row per view ([2, 10]); the trainer must keep the rows
        # (each view its own affine) and score [N, K, H, 2, 10] motion.
        two = rs.load_bundle(MODELS / "ablation" / "full", 1)
        self.assertEqual(len(two.section("motion")["views"]), 2)
        cfg = tv.verifier_config(two, {"obs_pooled": np.zeros((1, 128), np.float32)}, **self.small)
        self.assertEqual(cfg.motion_views, 2)
        t = tv.Trainer(cfg, two, tv.TrainSettings(features="track"), log=None)
        off = np.asarray(two.section("motion")["offset"], np.float32).reshape(2, 10)
        np.testing.assert_array_equal(t.model.offset.numpy(), off)
        cache = synthetic_cache(3, 4, 5)
        cache["candidates"] = np.concatenate([cache["candidates"], 0.5 * cache["candidates"]], axis=3)
        scores = t.scores(cache, np.arange(3))
        self.assertEqual(tuple(scores.shape), (3, 4))
        self.assertTrue(bool(torch.isfinite(scores).all()))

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
class OracleTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        torch.set_num_threads(1)
        cls.bundle = rs.load_bundle(TINY, 1)

    def test_loads_the_dump_as_the_runtime_fed_the_verifier(self):
        cache = tv.load_oracle(self.bundle, [DUMP], log=None)
        index = json.loads((DUMP / "index.json").read_text())
        with np.load(DUMP / index["episodes"][0]["file"]) as f:
            raw = {n: f[n] for n in f.files}
        keep = ~np.all(raw["outcomes"] == raw["outcomes"][:, :1], axis=1)
        self.assertGreater(keep.sum(), 0)
        n, k = int(keep.sum()), raw["outcomes"].shape[1]
        self.assertEqual(cache["candidates"].shape, (n, k, 32, 1, 10))
        self.assertEqual(cache["feat_obs_pooled"].shape, (n, 128))
        np.testing.assert_array_equal(cache["outcomes"], raw["outcomes"][keep])
        np.testing.assert_array_equal(cache["ade"], -raw["outcomes"][keep])  # the cost: lower is better
        np.testing.assert_array_equal(cache["tick"], raw["tick"][keep])
        # Model units = (px - offset) / scale: decoding gives the dumped pixels back.
        px = ve.Scorer(self.bundle).denormalise(cache["candidates"])
        np.testing.assert_allclose(px, raw["candidates_motion"][keep], rtol=0, atol=1e-4)
        # The bundle's verifier on those inputs scores what the runtime scored (real dump: the
        # runtime's own numbers, from its final x_motion in model units).
        np.testing.assert_allclose(cache["old_rescored"], cache["old_scores"], rtol=0, atol=1e-4)
        np.testing.assert_array_equal(cache["old_scores"], raw["scores"][keep])
        if DUMP_IS_REAL:
            # The oracle ran the best candidate of every chunk (the verifier's among equals).
            best = raw["outcomes"].max(axis=1)
            self.assertTrue(np.all(raw["outcomes"][np.arange(len(best)), raw["chosen"]] == best))

    def test_refuses_a_dump_of_another_layout(self):
        with tempfile.TemporaryDirectory() as tmp:
            with self.assertRaisesRegex(tv.DumpError, "no index.json"):
                tv.load_oracle(self.bundle, [Path(tmp)], log=None)
            bad = Path(tmp) / "bad"
            shutil.copytree(DUMP, bad)
            index = json.loads((bad / "index.json").read_text())
            index["horizon"] = 16
            (bad / "index.json").write_text(json.dumps(index))
            with self.assertRaisesRegex(tv.DumpError, "horizon 16"):
                tv.load_oracle(self.bundle, [bad], log=None)
            index["horizon"] = 32
            index["motion_affine"][0]["scale"][0] *= 2
            (bad / "index.json").write_text(json.dumps(index))
            with self.assertRaisesRegex(tv.DumpError, "normaliser"):
                tv.load_oracle(self.bundle, [bad], log=None)

    def test_oracle_statistics(self):
        scores = np.array([[3.0, 2.0, 1.0, 0.0], [0.0, 1.0, 2.0, 3.0]])
        # Chunk 0: candidate 0 succeeds (1e3 + progress) and is scored first; chunk 1 reversed.
        outcomes = np.array([[1e3 - 0.01, -0.02, -0.03, -0.04], [1e3 - 0.01, -0.02, -0.03, -0.04]])
        s = tv.oracle_stats(scores, outcomes)
        self.assertEqual(s["pairs"], 12)
        np.testing.assert_allclose(s["_auc"], [1.0, 0.0])
        np.testing.assert_allclose(s["_rho"], [1.0, -1.0])
        self.assertEqual((s["pick_is_best"], s["pick_is_best_chance"], s["pick_success"], s["any_success"]), (0.5, 0.25, 0.5, 1.0))
        # Nearest the mean: the middle candidate of three on a line.
        px = np.zeros((1, 3, 32, 1, 10), np.float32)
        px[0, :, :, 0, 0] = np.array([0.0, 1.0, 5.0])[:, None]
        self.assertEqual(int(np.argmax(tv.nearest_mean_scores(px))), 1)

    def test_ranknet_learns_to_rank_by_outcome(self):
        train, val = synthetic_cache(96, 8, 1), synthetic_cache(32, 8, 2)
        for c in (train, val):  # outcome: higher when |mean dc_x| is smaller, plus a success
            c["outcomes"] = -c.pop("ade").astype(np.float64)
            c["outcomes"][np.arange(len(c["outcomes"])), c["outcomes"].argmax(axis=1)] += 1e3
            c["ade"] = -c["outcomes"]
        cfg = tv.verifier_config(self.bundle, {"obs_pooled": np.zeros((1, 128), np.float32)}, 32, 2, 1)
        t = tv.Trainer(cfg, self.bundle, tv.TrainSettings(loss="ranknet", pair_margin=0.0, perturb_weight=0.0, steps=120, batch=16, lr=2e-3, eval_every=60, features="raw"), log=None)
        t.fit(train, val)
        s = tv.oracle_stats(t.score_all(val), val["outcomes"])
        self.assertGreater(s["auc_mean"], 0.8, s["auc_mean"])
        self.assertGreater(s["pick_success"], 0.5)

    def test_writes_a_bundle_and_the_report(self):
        with tempfile.TemporaryDirectory() as tmp:
            out, report = Path(tmp) / "bundle", Path(tmp) / "report.json"
            args = ["--model", TINY, "--oracle", DUMP, "--oracle-val", DUMP, "--oracle-held", DUMP, "--out", out,
                    "--steps", 4, "--eval-every", 2, "--batch", 2, "--hidden", 32, "--layers", 1, "--report", report]
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                self.assertEqual(tv.main([str(a) for a in args]), 0, err.getvalue())
            text = (out / "mowam.toml").read_text()
            self.assertIn("VERIFIER REPLACED", text)
            self.assertIn("closed-loop outcome", text)
            self.assertEqual(tomllib.loads(text)["name"], "mowam-tiny-oracle-verifier")
            for rel in ("encoder.onnx", "denoiser.onnx"):
                self.assertEqual((out / rel).read_bytes(), (TINY / rel).read_bytes(), rel)
            self.assertEqual(tv.io_signature(out / "verifier.onnx"), tv.io_signature(TINY / "verifier.onnx"))
            r = json.loads(report.read_text())
            self.assertEqual(r["target"], "oracle outcomes")
            self.assertLess(r["old_rescored_max_abs_diff"], 1e-4)
            for label in ("val", "held"):
                for rule in ("old", "new", "nearest_mean"):
                    s = r["oracle"][label][rule]
                    lo, hi = s["auc_mean_ci95"]
                    self.assertTrue(lo <= s["auc_mean"] <= hi, s)
                    self.assertIn(DUMP_TASK, s["per_task"])
                self.assertIn("new_minus_old", r["oracle"][label])
            self.assertEqual([h["step"] for h in r["history"]], [2, 4])

    def test_refuses_mixed_or_incomplete_requests(self):
        base = ["--model", str(TINY), "--out", "/nonexistent/x"]
        for extra, words in (
            (["--oracle", str(DUMP), "--oracle-val", str(DUMP), "--data", str(DATA), "--val", str(DATA)], "not both"),
            (["--oracle", str(DUMP)], "--oracle-val"),
            (["--oracle", str(DUMP), "--oracle-val", str(DUMP), "--perturb-weight", "0.5"], "demonstrations"),
            (["--oracle", str(DUMP), "--oracle-val", str(DUMP), "--loss", "listnet"], "ranknet"),
            ([], "--data and --val"),
        ):
            with self.subTest(words=words):
                err = io.StringIO()
                with contextlib.redirect_stderr(err), self.assertRaises(SystemExit) as e:
                    tv.main(base + extra)
                self.assertEqual(e.exception.code, 2)
                self.assertIn(words, err.getvalue())
        with tempfile.TemporaryDirectory() as tmp:
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                self.assertEqual(tv.main(base + ["--oracle", tmp, "--oracle-val", str(DUMP)]), 2)
            self.assertIn("no index.json", err.getvalue())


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
