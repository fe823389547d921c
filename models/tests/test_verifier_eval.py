"""python -m mowam_ref.verifier_eval on the committed random-weights tiny bundle.

The dataset is one `mowam-run collect` episode when the Rust binary is built and runs here,
else a synthetic episode in the same format (docs/dataset.md). The full report needs torch
(the negatives come from losses.py) and skips without it; the statistics, the scoring
path and the action-only refusal need onnxruntime only.
"""

import json
import math
import shutil
import subprocess
import tempfile
import unittest
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, MODELS, TINY, run_module
from mowam_ref import reference_sampler as rs
from mowam_ref import verifier_eval as ve

MOWAM_RUN = MODELS.parent / "target" / "debug" / "mowam-run"
TASK = "reach the green ball"  # one of mowam-tiny's instructions
SAMPLES = 3

_tmp: tempfile.TemporaryDirectory | None = None
DATA: Path | None = None
DATA_SOURCE = ""


def collect(out: Path) -> bool:
    """One real episode from the Rust binary (not rebuilt here); False if it cannot run."""
    if not MOWAM_RUN.is_file():
        return False
    try:
        done = subprocess.run(
            [str(MOWAM_RUN), "collect", "--task", TASK, "--episodes", "1", "--seed", "5", "--out", str(out)],
            capture_output=True, text=True, timeout=300, check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    # e.g. "ONNX Runtime library not found": fall back to the synthetic episode.
    return done.returncode == 0 and (out / "meta.json").is_file()


def write_synthetic(root: Path, steps: int = 40) -> None:
    """One successful episode in the collect format: keypoints that move for 30 steps and
    then hold (as the expert does after reaching), motion computed from them as the spec says."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(5)
    t = np.minimum(np.arange(steps + 1), 30)[:, None, None]
    centre = np.array([20.0, 30.0]) + t * np.array([0.6, -0.3])  # [T+1, 1, 2]
    centre = np.repeat(centre, 2, axis=1)  # both views alike
    half = np.array([2.5, 0.2])
    left, right, palm = centre - half, centre + half, centre + np.array([0.0, -2.0])
    span, offset = right - left, palm - (left + right) / 2
    c = (left + right) / 2
    motion = np.concatenate([np.diff(c, axis=0), np.diff(span, axis=0), np.diff(offset, axis=0), span[1:], offset[1:]], axis=-1)
    np.savez(
        root / "episode_00000.npz",
        images=rng.integers(0, 256, (steps, 2, 64, 64, 3), dtype=np.uint8),
        state=np.tile(np.array([0.5, 0.0, 0.2, 3.14159, 0.0, 0.0, 0.02, -0.02], np.float32), (steps, 1)),
        action=np.zeros((steps, 7), np.float32),
        keypoints=np.stack([left, right, palm], axis=2).astype(np.float32),
        motion=motion.astype(np.float32),
        objects=np.zeros((steps + 1, 3, 3), np.float32),
    )
    meta = {
        "format": 1, "writer": "synthetic (tests/test_verifier_eval.py)", "complete": True, "episodes_requested": 1,
        "views": ["agentview", "wrist"], "height": 64, "width": 64, "rate_hz": 20.0,
        "objects": ["red cube", "blue block", "green ball"],
        "episodes": [{"file": "episode_00000.npz", "task": TASK, "seed": 5, "steps": steps, "success": True, "success_tick": 30}],
    }
    (root / "meta.json").write_text(json.dumps(meta))


def setUpModule():
    global _tmp, DATA, DATA_SOURCE
    _tmp = tempfile.TemporaryDirectory()
    DATA = Path(_tmp.name) / "held"
    if collect(DATA):
        DATA_SOURCE = "mowam-run collect"
    else:
        shutil.rmtree(DATA, ignore_errors=True)
        write_synthetic(DATA)
        DATA_SOURCE = "synthetic"


def tearDownModule():
    _tmp.cleanup()


class StatisticsTest(unittest.TestCase):
    def test_wilson_interval(self):
        lo, hi = ve.wilson(8, 10)
        self.assertAlmostEqual(lo, 0.4902, places=3)
        self.assertAlmostEqual(hi, 0.9433, places=3)
        self.assertEqual(ve.wilson(0, 4)[0], 0.0)
        self.assertEqual(ve.wilson(4, 4)[1], 1.0)
        self.assertTrue(all(math.isnan(x) for x in ve.wilson(0, 0)))

    def test_spearman_and_auc(self):
        self.assertAlmostEqual(ve.spearman([1, 2, 3, 4], [10, 20, 30, 40]), 1.0)
        self.assertAlmostEqual(ve.spearman([1, 2, 3, 4], [4, 3, 2, 1]), -1.0)
        self.assertTrue(math.isnan(ve.spearman([1, 2, 3], [5, 5, 5])))
        # Ties share their mean rank.
        np.testing.assert_array_equal(ve.ranks(np.array([3.0, 1.0, 3.0])), [2.5, 1.0, 2.5])
        scores, ade = np.array([3.0, 2.0, 1.0]), np.array([0.1, 0.2, 0.3])
        self.assertEqual(ve.pairwise_auc(scores, ade), (3.0, 3))
        self.assertEqual(ve.pairwise_auc(-scores, ade), (0.0, 3))
        self.assertEqual(ve.pairwise_auc(np.array([1.0, 1.0]), np.array([0.1, 0.2])), (0.5, 1))

    def test_ade_is_keypoint_distance_in_pixels(self):
        rng = np.random.default_rng(0)
        m = rng.normal(size=(5, 32, 1, 10)).astype(np.float32)
        np.testing.assert_allclose(ve.ade_px(m, m), 0.0)
        moved = m.copy()
        moved[:, 0, :, 0] += 1.0  # one px right at step 1: the centre (and every keypoint) stays 1 px off
        np.testing.assert_allclose(ve.ade_px(moved, m), 1.0, rtol=1e-5)


class ScoringPathTest(unittest.TestCase):
    def test_scores_match_the_samplers_verifier_call(self):
        # The evaluation's encoder -> verifier feeds must be the runtime's: scoring the
        # sampler's own candidates gives the sampler's scores.
        bundle = rs.load_bundle(TINY, 1)
        demo, _ = ve.load_data(bundle, DATA)
        lang, mask = rs.load_instruction(bundle, TASK)
        chunk = rs.infer(bundle, demo.images[0], demo.state[0], lang, mask, *ve.candidate_noise(bundle, 3, 0, 0))
        scorer = ve.Scorer(bundle)
        scores = scorer.score(demo.images[0], demo.state[0], lang, mask, scorer.denormalise(chunk.x_motion))
        np.testing.assert_allclose(scores, chunk.scores, rtol=1e-4, atol=1e-4)

    def test_per_view_motion_normalisers(self):
        # A bundle with 10 offsets/scales per view (mutate_bundle's two-motion-views): each
        # view is (de)normalised with its own, as the sampler decodes it.
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "two"
            made = run_module("mowam_ref.mutate_bundle", "--bundle", TINY, "--out", path, "--case", "two-motion-views")
            self.assertEqual(made.returncode, 0, made.stderr)
            bundle = rs.load_bundle(path, 1)
            mot = bundle.section("motion")
            self.assertEqual(len(mot["scale"]), 20)
            scorer = ve.Scorer(bundle)
            np.testing.assert_array_equal(scorer.scale, np.reshape(mot["scale"], (2, 10)).astype(np.float32))
            np.testing.assert_array_equal(scorer.offset, np.reshape(mot["offset"], (2, 10)).astype(np.float32))
            lang, mask = rs.load_instruction(bundle, TASK)
            images, state = np.zeros((2, 64, 64, 3), np.uint8), np.zeros(8, np.float32)
            chunk = rs.infer(bundle, images, state, lang, mask, *ve.candidate_noise(bundle, 3, 0, 0))
            px = scorer.denormalise(chunk.x_motion)
            np.testing.assert_array_equal(px[chunk.chosen], chunk.motion)
            np.testing.assert_allclose(scorer.normalise(px), chunk.x_motion, rtol=1e-4, atol=1e-4)  # f32 round trip
            np.testing.assert_allclose(scorer.score(images, state, lang, mask, px), chunk.scores, rtol=1e-4, atol=1e-4)

    def test_positive_is_the_trainers_chunk(self):
        bundle = rs.load_bundle(TINY, 1)
        demo, summary = ve.load_data(bundle, DATA)
        self.assertEqual(summary["episodes_in_data"], 1)
        frames = ve.sample_frames(demo, SAMPLES, 0)
        self.assertEqual(len(frames), SAMPLES)
        pos = ve.positive_motion(demo, frames)
        self.assertEqual(pos.shape, (SAMPLES, 32, 1, 10))
        with np.load(DATA / "episode_00000.npz") as f:
            raw = f["motion"][:, 0]
        t = int(frames[0])
        inside = min(32, len(raw) - t)
        np.testing.assert_array_equal(pos[0, :inside, 0], raw[t : t + inside])


class RefusalTest(unittest.TestCase):
    def test_action_only_bundle_is_refused(self):
        with tempfile.TemporaryDirectory() as tmp:
            bundle = Path(tmp) / "action-only"
            made = run_module("mowam_ref.mutate_bundle", "--bundle", TINY, "--out", bundle, "--case", "action-only")
            self.assertEqual(made.returncode, 0, made.stderr)
            done = run_module("mowam_ref.verifier_eval", "--model", bundle, "--data", DATA, "--json", Path(tmp) / "out.json")
            self.assertEqual(done.returncode, 2, done.stdout + done.stderr)
            self.assertIn("action-only", done.stderr)
            self.assertIn("no verifier to evaluate", done.stderr)
            self.assertFalse((Path(tmp) / "out.json").exists())

    def test_unknown_tasks_are_refused(self):
        bundle = rs.load_bundle(TINY, 1)
        with tempfile.TemporaryDirectory() as tmp:
            data = Path(tmp) / "data"
            shutil.copytree(DATA, data)
            meta = json.loads((data / "meta.json").read_text())
            meta["episodes"][0]["task"] = "stack the cups"
            (data / "meta.json").write_text(json.dumps(meta))
            with self.assertRaises(ve.EvalError) as e:
                ve.load_data(bundle, data)
            self.assertIn("stack the cups", str(e.exception))


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env (the negatives come from losses.py)")
class TinyReportTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.json = Path(cls.tmp.name) / "report.json"
        cls.done = run_module(
            "mowam_ref.verifier_eval", "--model", TINY, "--data", DATA, "--samples", SAMPLES,
            "--candidates", 4, "--seed", 3, "--threads", 1, "--json", cls.json,
        )

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def report(self) -> dict:
        self.assertEqual(self.done.returncode, 0, f"{DATA_SOURCE} data: {self.done.stdout}{self.done.stderr}")
        return json.loads(self.json.read_text())

    def test_report_keys_counts_and_ranges(self):
        r = self.report()
        for key in ("bundle", "data", "seed", "samples_per_episode", "episodes", "frames", "tasks", "verifier_k", "chance", "kinds", "overall", "policy_samples"):
            self.assertIn(key, r)
        self.assertEqual((r["episodes"], r["frames"], r["seed"]), (1, SAMPLES, 3))
        self.assertEqual(r["tasks"], {TASK: SAMPLES})
        self.assertEqual(sorted(r["kinds"]), ["reduced", "shifted", "truncated"])
        self.assertEqual(r["verifier_k"], 4)
        self.assertIn("0.5", r["chance"])
        total = 0
        for name, k in list(r["kinds"].items()) + [("overall", r["overall"])]:
            if name != "overall":
                self.assertEqual(k["n"] + k["identical"], SAMPLES, name)
                total += k["n"]
            if k["n"]:
                self.assertTrue(0.0 <= k["accuracy"] <= 1.0, name)
                lo, hi = k["ci95"]
                self.assertTrue(0.0 <= lo <= k["accuracy"] <= hi <= 1.0, (name, k))
                self.assertTrue(math.isfinite(k["mean_margin"]), name)
        self.assertEqual(r["overall"]["n"], total)
        # A smooth shift of 4..10 px is never within rounding of the demonstration.
        self.assertEqual(r["kinds"]["shifted"]["n"], SAMPLES)
        p = r["policy_samples"]
        self.assertEqual((p["candidates"], p["frames"], p["pairs"] <= SAMPLES * 6), (4, SAMPLES, True))
        self.assertTrue(0.0 <= p["auc_pooled"] <= 1.0)
        self.assertTrue(-1.0 <= p["spearman_mean"] <= 1.0)
        self.assertTrue(p["ade_best_px"] <= p["ade_mean_px"] and p["ade_best_px"] <= p["ade_chosen_px"])

    def test_table_explains_chance(self):
        self.report()
        self.assertIn("chance:", self.done.stdout)
        self.assertIn("accuracy 0.5", self.done.stdout)
        for name in ("reduced", "shifted", "truncated", "overall", "policy samples"):
            self.assertIn(name, self.done.stdout)

    def test_seeded_runs_repeat(self):
        # finite(): NaN (nothing to measure) would compare unequal to itself.
        first = ve.finite(ve.evaluate(TINY, DATA, SAMPLES, 3, 0, 1, log=None))
        again = ve.finite(ve.evaluate(TINY, DATA, SAMPLES, 3, 0, 1, log=None))
        self.assertEqual(first, again)
        self.assertNotIn("policy_samples", first)  # --candidates 0 skips them
        # Same seed and frames as the command above: the same perturbation figures.
        self.assertEqual(first["kinds"], self.report()["kinds"])


if __name__ == "__main__":
    unittest.main()
