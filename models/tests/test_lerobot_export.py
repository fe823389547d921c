"""The LeRobot v3.0 export through LeRobot's own reader (the `lerobot-dataset` package).

`mowam-run collect` writes two episodes, `mowam-run export-lerobot` turns them into a LeRobot
dataset, and `ledataset.datasets.lerobot_dataset.LeRobotDataset(root=OUT)` (local files only,
no hub access) must give back every frame's images (lossless video: exactly), state, action
and task as the source `.npz` episodes hold them. `collect --format lerobot` must read back
the same.

Needs the export env, where scripts/setup.sh --export installs lerobot-dataset and its
reader's dependencies (models/requirements-lerobot.txt), and the Rust binary; it skips
without them (the light test env has neither torch nor the reader):

    scripts/setup.sh --export && cargo build --bin mowam-run
    (cd models && ../.venv-export/bin/python -m unittest discover -s tests -p test_lerobot_export.py -v)
"""

import importlib.util
import json
import os
import shutil
import subprocess
import tempfile
import unittest
from pathlib import Path

import numpy as np

from _common import MODELS

HAS_READER = importlib.util.find_spec("ledataset") is not None and importlib.util.find_spec("torch") is not None


def _binary() -> Path | None:
    """MOWAM_RUN, else the debug build (what cargo test builds), else the release build."""
    if os.environ.get("MOWAM_RUN"):
        return Path(os.environ["MOWAM_RUN"])
    for profile in ("debug", "release"):
        p = MODELS.parent / "target" / profile / "mowam-run"
        if p.is_file():
            return p
    return None


MOWAM_RUN = _binary()
TASK = "reach the red cube"
EPISODES = 2
SIZE = 32


def mowam(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(MOWAM_RUN), *map(str, args)], capture_output=True, text=True, timeout=600, check=False)


@unittest.skipUnless(HAS_READER, "lerobot-dataset (and torch) are not installed in this env; use .venv-export")
@unittest.skipUnless(MOWAM_RUN is not None, "the mowam-run binary is not built (cargo build --bin mowam-run)")
@unittest.skipUnless(shutil.which(os.environ.get("MOWAM_FFMPEG") or "ffmpeg"), "ffmpeg is not installed (scripts/setup.sh installs it)")
class LeRobotRoundTrip(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        root = Path(cls.tmp.name)
        # The reader's caches (datasets' arrow cache) go here, and nothing asks the hub.
        os.environ["HF_HOME"] = str(root / "hf")
        os.environ["HF_HUB_OFFLINE"] = "1"
        os.environ["HF_DATASETS_OFFLINE"] = "1"
        cls.demos = root / "demos"
        done = mowam("collect", "--task", TASK, "--task", "reach-green-ball", "--episodes", EPISODES // 2 or 1,
                     "--seed", 11, "--size", SIZE, "--out", cls.demos)
        assert done.returncode == 0, done.stderr
        cls.out = root / "lerobot"
        done = mowam("export-lerobot", cls.demos, cls.out)
        assert done.returncode == 0, done.stderr
        cls.export_report = done.stdout
        cls.meta = json.loads((cls.demos / "meta.json").read_text())

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def load(self, root: Path):
        from ledataset.datasets.lerobot_dataset import LeRobotDataset

        return LeRobotDataset("mowam/export-test", root=root)

    def check_against_source(self, ds) -> float:
        """Every frame of `ds` against the npz episodes; returns the largest pixel difference."""
        episodes = self.meta["episodes"]
        self.assertEqual(ds.num_episodes, len(episodes))
        self.assertEqual(ds.fps, 20)
        self.assertEqual(sorted(ds.meta.video_keys), ["observation.images.agentview", "observation.images.wrist"])
        total = sum(e["steps"] for e in episodes)
        self.assertEqual(len(ds), total)
        worst = 0
        index = 0
        for e, ep in enumerate(episodes):
            with np.load(self.demos / ep["file"]) as z:
                images, state, action = z["images"], z["state"], z["action"]
            self.assertEqual(len(state), ep["steps"])
            for t in range(ep["steps"]):
                item = ds[index]
                self.assertEqual(int(item["episode_index"]), e)
                self.assertEqual(int(item["frame_index"]), t)
                self.assertEqual(int(item["index"]), index)
                self.assertAlmostEqual(float(item["timestamp"]), t / 20, places=5)
                self.assertEqual(item["task"], ep["task"])
                np.testing.assert_array_equal(item["observation.state"].numpy(), state[t])
                np.testing.assert_array_equal(item["action"].numpy(), action[t])
                for v, view in enumerate(self.meta["views"]):
                    frame = item[f"observation.images.{view}"]  # float [3, h, w] in 0..1
                    self.assertEqual(tuple(frame.shape), (3, SIZE, SIZE))
                    got = np.rint(frame.numpy() * 255).astype(np.int16).transpose(1, 2, 0)
                    worst = max(worst, int(np.abs(got - images[t, v].astype(np.int16)).max()))
                index += 1
        return worst

    def test_export_reads_back_through_lerobot_dataset(self):
        ds = self.load(self.out)
        self.assertEqual(ds.meta.info["codebase_version"], "v3.0")
        self.assertEqual(list(ds.meta.tasks.index), [TASK, "reach the green ball"])
        worst = self.check_against_source(ds)
        print(f"\nexport-lerobot: {len(ds)} frames, {ds.num_episodes} episodes, largest pixel difference {worst}")
        self.assertEqual(worst, 0, "the videos are lossless")
        # LeRobot's own statistics loader reads stats.json.
        self.assertEqual(ds.meta.stats["action"]["mean"].shape, (7,))
        self.assertEqual(ds.meta.stats["observation.images.agentview"]["mean"].shape, (3, 1, 1))

    def test_collect_format_lerobot_reads_back_the_same(self):
        direct = Path(self.tmp.name) / "direct"
        done = mowam("collect", "--task", TASK, "--task", "reach-green-ball", "--episodes", EPISODES // 2 or 1,
                     "--seed", 11, "--size", SIZE, "--out", direct, "--format", "lerobot")
        self.assertEqual(done.returncode, 0, done.stderr)
        worst = self.check_against_source(self.load(direct))
        self.assertEqual(worst, 0)

    def test_an_existing_dataset_is_kept_without_force(self):
        done = mowam("export-lerobot", self.demos, self.out)
        self.assertEqual(done.returncode, 2)
        self.assertIn("--force", done.stderr)
        self.assertTrue((self.out / "meta" / "info.json").is_file())


if __name__ == "__main__":
    unittest.main()
