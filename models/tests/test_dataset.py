"""The trainer's dataset reader and the committed mini bundle's language files (numpy only)."""

import json
import tempfile
import tomllib
import unittest
from pathlib import Path

import numpy as np

from _common import MODELS
from mowam_ref.dataset import ACTION_SCALE_FLOOR, MOTION_SCALE_FLOOR, Demonstrations, motion_normaliser
from mowam_ref.language import HashingEmbedder

MINI = MODELS / "mowam-mini"


def write_dataset(root: Path, lengths: list[int], success: list[bool]) -> None:
    episodes = []
    for i, (t, ok) in enumerate(zip(lengths, success)):
        rng = np.random.default_rng(i)
        action = rng.normal(size=(t, 7)).astype(np.float32)
        action[:, 6] = 1.0 if i % 2 else -1.0
        motion = np.zeros((t, 2, 10), np.float32)
        motion[:, :, 0] = np.arange(t)[:, None] + 100 * i  # dc_x encodes (episode, step)
        motion[:, :, 6] = 5.0 + i
        motion[:, 1, 0] += 1000  # the wrist view's rows differ from agentview's
        motion[:, 1, 6] += 50
        np.savez(
            root / f"episode_{i:05}.npz",
            images=np.full((t, 2, 8, 8, 3), i, np.uint8),
            state=rng.normal(size=(t, 8)).astype(np.float32),
            action=action,
            keypoints=np.zeros((t + 1, 2, 3, 2), np.float32),
            motion=motion,
            objects=np.zeros((t + 1, 3, 3), np.float32),
        )
        episodes.append({"file": f"episode_{i:05}.npz", "task": f"task {i % 2}", "seed": i, "steps": t, "success": ok, "success_tick": 1 if ok else None})
    (root / "meta.json").write_text(json.dumps({"format": 1, "episodes": episodes}))


class DemonstrationsTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.root = Path(self.tmp.name)
        write_dataset(self.root, [10, 6, 8], [True, True, False])

    def tearDown(self):
        self.tmp.cleanup()

    def test_failed_episodes_are_skipped(self):
        d = Demonstrations(self.root, horizon=4, motion_views=["agentview"], future_offset=3)
        self.assertEqual(len(d), 16)
        self.assertEqual(d.skipped, 1)
        self.assertEqual(d.instructions, ["task 0", "task 1"])

    def test_chunks_stay_in_their_episode_and_hold_past_its_end(self):
        d = Demonstrations(self.root, horizon=4, motion_views=["agentview"], future_offset=3)
        # Frame 12 is step 2 of episode 1 (6 steps): steps 2..5 are inside it.
        action, motion, future = d.chunks(np.array([12, 15]))
        self.assertEqual(motion.shape, (2, 4, 1, 10))
        np.testing.assert_array_equal(motion[0, :, 0, 0], [102, 103, 104, 105])
        np.testing.assert_array_equal(action[0], d.action[12:16])
        # Frame 15 is the last step: one real step, then holding still with the last
        # gripper command and geometry.
        np.testing.assert_array_equal(motion[1, :, 0, 0], [105, 0, 0, 0])
        np.testing.assert_array_equal(motion[1, :, 0, 6], [6, 6, 6, 6])
        np.testing.assert_array_equal(action[1, 1:, :6], 0)
        np.testing.assert_array_equal(action[1, :, 6], 1.0)
        self.assertEqual(list(future), [15, 15])

    def test_motion_views_are_taken_in_the_order_named(self):
        both = Demonstrations(self.root, horizon=4, motion_views=["agentview", "wrist"], future_offset=3)
        action, motion, _ = both.chunks(np.array([12, 15]))
        self.assertEqual(motion.shape, (2, 4, 2, 10))
        np.testing.assert_array_equal(motion[0, :, 0, 0], [102, 103, 104, 105])
        np.testing.assert_array_equal(motion[0, :, 1, 0], [1102, 1103, 1104, 1105])
        # Past the end every view holds: m_dyn 0, its own last geometry.
        np.testing.assert_array_equal(motion[1, :, 1, 0], [1105, 0, 0, 0])
        np.testing.assert_array_equal(motion[1, :, :, 6], [[6, 56]] * 4)
        reverse = Demonstrations(self.root, horizon=4, motion_views=["wrist", "agentview"], future_offset=3)
        np.testing.assert_array_equal(reverse.chunks(np.array([12, 15]))[1], motion[:, :, ::-1])

    def test_each_motion_view_gets_its_own_normaliser(self):
        both = Demonstrations(self.root, horizon=4, motion_views=["agentview", "wrist"], future_offset=3)
        n = both.fit_normalisers()
        # Stored flat, view by view (as the bundle's [motion] holds it): [2, 10].
        self.assertEqual((len(n["motion_offset"]), len(n["motion_scale"])), (20, 20))
        offset, scale = motion_normaliser(n["motion_offset"], 2), motion_normaliser(n["motion_scale"], 2)
        self.assertEqual((offset.shape, scale.shape), ((2, 10), (2, 10)))
        chunks = both.chunks(np.arange(len(both)))[1]  # [B, H, 2, 10]
        for v in range(2):
            own = chunks[:, :, v].reshape(-1, 10).astype(np.float64)
            np.testing.assert_allclose(offset[v], own.mean(0), rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(scale[v], np.maximum(own.std(0), MOTION_SCALE_FLOOR), rtol=1e-6)
        # The wrist view's dc_x (offset by 1000) and s_x (by 50) are not the shared fit's.
        self.assertGreater(offset[1, 0] - offset[0, 0], 500)  # less than 1000: held steps have dc = 0
        self.assertAlmostEqual(offset[1, 6] - offset[0, 6], 50.0, places=4)
        # A component with no variance in a view gets the floor, not ~0.
        self.assertEqual(scale[1, 1], MOTION_SCALE_FLOOR)
        self.assertTrue(np.all(scale >= MOTION_SCALE_FLOOR))
        # Each view's normalised targets are centred with unit spread where they vary.
        normed = (chunks - offset) / scale
        np.testing.assert_allclose(normed[..., 0].reshape(-1, 2).mean(0), 0.0, atol=1e-6)
        np.testing.assert_allclose(normed[..., 0].reshape(-1, 2).std(0), 1.0, rtol=1e-5)
        # The agentview-only fit is the first view's row of the two-view fit.
        one = Demonstrations(self.root, horizon=4, motion_views=["agentview"], future_offset=3).fit_normalisers()
        self.assertEqual((one["motion_offset"], one["motion_scale"]), (n["motion_offset"][:10], n["motion_scale"][:10]))

    def test_motion_normaliser_forms(self):
        shared = list(range(10))
        # 10 numbers (older checkpoints) broadcast over every view; Vm x 10 flat or nested.
        np.testing.assert_array_equal(motion_normaliser(shared, 3), [shared] * 3)
        flat = list(range(20))
        np.testing.assert_array_equal(motion_normaliser(flat, 2), np.arange(20).reshape(2, 10))
        np.testing.assert_array_equal(motion_normaliser(np.arange(20).reshape(2, 10), 2), np.arange(20).reshape(2, 10))
        self.assertEqual(motion_normaliser(shared, 0).shape, (0, 10))
        for bad, views in ((list(range(20)), 3), (list(range(9)), 1), (list(range(30)), 2)):
            with self.assertRaisesRegex(ValueError, f"want 10 numbers .shared. or {views} x 10"):
                motion_normaliser(bad, views)

    def test_unknown_or_repeated_motion_view_is_refused(self):
        with self.assertRaises(SystemExit) as e:
            Demonstrations(self.root, horizon=4, motion_views=["agentview", "wirst"], future_offset=3)
        self.assertIn("'wirst'", str(e.exception))
        self.assertIn("['agentview', 'wrist']", str(e.exception))
        with self.assertRaises(SystemExit) as e:
            Demonstrations(self.root, horizon=4, motion_views=["wrist", "wrist"], future_offset=3)
        self.assertIn("twice", str(e.exception))
        # The dataset's own view list is what counts.
        meta = json.loads((self.root / "meta.json").read_text())
        (self.root / "meta.json").write_text(json.dumps({**meta, "views": ["agentview", "side"]}))
        with self.assertRaises(SystemExit) as e:
            Demonstrations(self.root, horizon=4, motion_views=["wrist"], future_offset=3)
        self.assertIn("'wrist' is not one of the dataset's views ['agentview', 'side']", str(e.exception))

    def test_no_motion_views_for_an_action_only_model(self):
        d = Demonstrations(self.root, horizon=4, motion_views=[], future_offset=3)
        self.assertEqual(d.chunks(np.array([0, 1]))[1].shape, (2, 4, 0, 10))
        n = d.fit_normalisers()
        self.assertEqual((n["motion_offset"], n["motion_scale"]), ([0.0] * 10, [1.0] * 10))

    def test_normalisers_fit_the_data_with_floors(self):
        d = Demonstrations(self.root, horizon=4, motion_views=["agentview"], future_offset=3)
        n = d.fit_normalisers()
        np.testing.assert_allclose(n["state_offset"], d.state.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(n["state_scale"], d.state.std(0), rtol=1e-5)
        self.assertTrue(all(s >= ACTION_SCALE_FLOOR for s in n["action_scale"]))
        self.assertEqual(len(n["motion_offset"]), 10)

    def test_unknown_format_is_refused(self):
        (self.root / "meta.json").write_text(json.dumps({"format": 2, "episodes": []}))
        with self.assertRaises(SystemExit) as e:
            Demonstrations(self.root, horizon=4, motion_views=["agentview"], future_offset=3)
        self.assertIn("format 2", str(e.exception))


@unittest.skipUnless((MINI / "mowam.toml").exists(), "models/mowam-mini is not built")
class MiniBundleTest(unittest.TestCase):
    def test_instruction_files_are_the_embeddings_of_their_texts(self):
        manifest = tomllib.loads((MINI / "mowam.toml").read_text())
        lang = manifest["language"]
        embedder = HashingEmbedder(lang["tokens"], lang["dim"])
        texts = [i["text"] for i in lang["instructions"]]
        self.assertEqual(texts, ["reach the red cube", "push the blue block to the left", "reach the green ball"])
        for entry in lang["instructions"]:
            want_lang, want_mask = embedder.embed(entry["text"], fill=False)
            with np.load(MINI / entry["file"]) as f:
                np.testing.assert_array_equal(f["lang"], want_lang)
                np.testing.assert_array_equal(f["mask"], want_mask)

    def test_normalisers_are_fitted_not_hand_set(self):
        manifest = tomllib.loads((MINI / "mowam.toml").read_text())
        # The sim's home TCP height is ~0.49 m and objects lie below it: a fitted z mean sits
        # between the table and home, unlike the hand-set tiny values (1.05).
        z = manifest["observation"]["state_offset"][2]
        self.assertTrue(0.05 < z < 0.45, z)
        self.assertTrue(all(s > 0 for s in manifest["action"]["scale"]))


if __name__ == "__main__":
    unittest.main()
