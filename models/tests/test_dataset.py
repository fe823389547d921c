"""The trainer's dataset reader and the committed mini bundle's language files (numpy only)."""

import json
import tempfile
import tomllib
import unittest
from pathlib import Path

import numpy as np

from _common import MODELS
from mowam_ref.dataset import ACTION_SCALE_FLOOR, Demonstrations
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
        d = Demonstrations(self.root, horizon=4, motion_view=0, future_offset=3)
        self.assertEqual(len(d), 16)
        self.assertEqual(d.skipped, 1)
        self.assertEqual(d.instructions, ["task 0", "task 1"])

    def test_chunks_stay_in_their_episode_and_hold_past_its_end(self):
        d = Demonstrations(self.root, horizon=4, motion_view=0, future_offset=3)
        # Frame 12 is step 2 of episode 1 (6 steps): steps 2..5 are inside it.
        action, motion, future = d.chunks(np.array([12, 15]))
        np.testing.assert_array_equal(motion[0, :, 0], [102, 103, 104, 105])
        np.testing.assert_array_equal(action[0], d.action[12:16])
        # Frame 15 is the last step: one real step, then holding still with the last
        # gripper command and geometry.
        np.testing.assert_array_equal(motion[1, :, 0], [105, 0, 0, 0])
        np.testing.assert_array_equal(motion[1, :, 6], [6, 6, 6, 6])
        np.testing.assert_array_equal(action[1, 1:, :6], 0)
        np.testing.assert_array_equal(action[1, :, 6], 1.0)
        self.assertEqual(list(future), [15, 15])

    def test_normalisers_fit_the_data_with_floors(self):
        d = Demonstrations(self.root, horizon=4, motion_view=0, future_offset=3)
        n = d.fit_normalisers()
        np.testing.assert_allclose(n["state_offset"], d.state.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(n["state_scale"], d.state.std(0), rtol=1e-5)
        self.assertTrue(all(s >= ACTION_SCALE_FLOOR for s in n["action_scale"]))
        self.assertEqual(len(n["motion_offset"]), 10)

    def test_unknown_format_is_refused(self):
        (self.root / "meta.json").write_text(json.dumps({"format": 2, "episodes": []}))
        with self.assertRaises(SystemExit) as e:
            Demonstrations(self.root, horizon=4, motion_view=0, future_offset=3)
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
