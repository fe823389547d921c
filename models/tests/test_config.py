"""Training configs' `[model] motion_views`: a count or view names (torch-free)."""

import tomllib
import unittest
from dataclasses import asdict, replace

from _common import MODELS
from mowam_ref.config import PRESETS, ModelConfig, model_config_from_table


def load(name: str) -> dict:
    with open(MODELS / "configs" / name, "rb") as f:
        return tomllib.load(f)


class MotionViewsTest(unittest.TestCase):
    def test_names_fix_the_views_and_their_order(self):
        cfg = model_config_from_table({"preset": "tiny", "motion_views": ["wrist", "agentview"]})
        self.assertEqual((cfg.motion_views, cfg.resolved_motion_views), (2, ["wrist", "agentview"]))
        self.assertEqual(cfg.motion_view_names, ("wrist", "agentview"))  # a tuple: the config stays hashable
        hash(cfg)

    def test_a_count_means_the_first_views(self):
        self.assertEqual(PRESETS["tiny"].resolved_motion_views, ["agentview"])
        self.assertEqual(model_config_from_table({"preset": "tiny"}).resolved_motion_views, ["agentview"])
        self.assertEqual(model_config_from_table({"preset": "tiny", "motion_views": 2}).resolved_motion_views, ["agentview", "wrist"])
        action_only = model_config_from_table({"preset": "tiny", "motion_views": 0})
        self.assertEqual((action_only.motion_views, action_only.resolved_motion_views), (0, []))

    def test_a_checkpoint_without_the_key_is_agentview_only(self):
        # mowam-mini's checkpoint predates motion_view_names: its saved dict lacks the key.
        saved = {k: v for k, v in asdict(replace(PRESETS["tiny"], patch=16)).items() if k != "motion_view_names"}
        self.assertEqual(ModelConfig(**saved).resolved_motion_views, ["agentview"])

    def test_bad_views_are_refused_naming_them(self):
        with self.assertRaisesRegex(ValueError, "'wirst' is not an observation view"):
            model_config_from_table({"preset": "tiny", "motion_views": ["agentview", "wirst"]})
        with self.assertRaisesRegex(ValueError, "'wrist' is named twice"):
            model_config_from_table({"preset": "tiny", "motion_views": ["wrist", "wrist"]})
        with self.assertRaisesRegex(ValueError, "motion_views = 0"):
            model_config_from_table({"preset": "tiny", "motion_views": []})
        with self.assertRaisesRegex(ValueError, "only 2 observation views"):
            model_config_from_table({"preset": "tiny", "motion_views": 3})
        with self.assertRaisesRegex(ValueError, "count"):
            model_config_from_table({"preset": "tiny", "motion_views": "wrist"})
        with self.assertRaisesRegex(ValueError, "motion_views = \\["):
            model_config_from_table({"preset": "tiny", "motion_view_names": ["wrist"]})
        with self.assertRaisesRegex(ValueError, "2 motion view names"):
            replace(PRESETS["tiny"], motion_views=1, motion_view_names=("agentview", "wrist"))

    def test_mini_configs(self):
        # The next MoWAM-mini run trains motion for every view; its baseline stays action-only.
        mini = model_config_from_table(load("mini.toml")["model"])
        self.assertEqual(mini.resolved_motion_views, ["agentview", "wrist"])
        nomotion = model_config_from_table(load("mini-nomotion.toml")["model"])
        self.assertEqual((nomotion.motion_views, nomotion.resolved_motion_views), (0, []))


if __name__ == "__main__":
    unittest.main()
