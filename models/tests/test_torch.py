"""Tests that need torch (run them with the export env); they skip in the light test env."""

import math
import tempfile
import unittest
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, NOISE_K4, OBS

if HAS_TORCH:
    import torch

    from mowam_ref import reference_sampler as rs
    from mowam_ref.config import MOTION_OFFSET, MOTION_SCALE, PRESETS
    from mowam_ref.export import export_bundle
    from mowam_ref.losses import MotionNormalizer, _rebuild, motion_from_keypoints, motion_negatives, training_losses
    from mowam_ref.model import MoWAM


def keypoint_motion(b, h, vm, gen):
    """Pixel motion from smooth random keypoint tracks, as a data loader would compute it."""
    steps = torch.randn(b, h + 1, vm, 2, generator=gen).cumsum(dim=1) * 0.7
    centre = 32 + steps
    half_span = torch.tensor([3.0, 0.0]) + 0.3 * torch.randn(b, h + 1, vm, 2, generator=gen).cumsum(dim=1) * 0.1
    left, right = centre - half_span, centre + half_span
    palm = centre + torch.tensor([0.0, -4.0])
    return motion_from_keypoints(left, right, palm)


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class LossTest(unittest.TestCase):
    def test_motion_layout_and_negatives(self):
        gen = torch.Generator().manual_seed(0)
        motion = keypoint_motion(3, 32, 1, gen)
        self.assertEqual(motion.shape, (3, 32, 1, 10))
        geometry0 = motion[:, :1, :, 6:] - motion[:, :1, :, 2:6]
        torch.testing.assert_close(_rebuild(geometry0, motion[..., :6]), motion)
        negatives = motion_negatives(motion, gen)
        self.assertEqual(sorted(negatives), ["reduced", "shifted", "truncated"])
        for name, neg in negatives.items():
            self.assertEqual(neg.shape, motion.shape, name)
            self.assertFalse(torch.allclose(neg, motion), name)
            # Same initial end-effector geometry as the demonstration.
            torch.testing.assert_close(neg[:, :1, :, 6:] - neg[:, :1, :, 2:6], geometry0, msg=name)
        self.assertTrue(torch.all(negatives["truncated"][:, -1, :, :6] == 0))
        self.assertTrue(torch.all(negatives["reduced"][..., :6].abs() <= motion[..., :6].abs() + 1e-6))
        # The shift ends 4..10 px away from the demonstrated end point.
        drift = (negatives["shifted"][..., :2] - motion[..., :2]).sum(dim=1).norm(dim=-1)
        self.assertTrue(torch.all((drift > 3.99) & (drift < 10.01)))

    def test_one_optimizer_step(self):
        cfg = PRESETS["tiny"]
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(1)
        model = MoWAM(cfg).train()
        b = 2
        norm = MotionNormalizer(MOTION_OFFSET, MOTION_SCALE)
        mask = torch.ones(b, cfg.lang_tokens, dtype=torch.bool)
        mask[1, 6:] = False
        batch = {
            "images": torch.randint(0, 256, (b, cfg.views, cfg.height, cfg.width, 3), generator=gen, dtype=torch.uint8),
            "future_images": torch.randint(
                0, 256, (b, cfg.future_frames, cfg.views, cfg.height, cfg.width, 3), generator=gen, dtype=torch.uint8
            ),
            "state": torch.randn(b, cfg.state_dim, generator=gen),
            "lang": torch.randn(b, cfg.lang_tokens, cfg.lang_dim, generator=gen),
            "lang_mask": mask,
            "action": torch.randn(b, cfg.horizon, cfg.action_dim, generator=gen),
            "motion": norm.normalize(keypoint_motion(b, cfg.horizon, cfg.motion_views, gen)),
        }
        optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
        before = {n: p.detach().clone() for n, p in model.named_parameters()}
        losses = training_losses(model, batch, norm, generator=gen)
        self.assertEqual(sorted(losses), ["action", "future", "motion_dyn", "motion_str", "rank", "total"])
        for name, value in losses.items():
            self.assertTrue(math.isfinite(value.item()), name)
        optim.zero_grad()
        losses["total"].backward()
        optim.step()
        changed = {n.split(".")[0] for n, p in model.named_parameters() if not torch.equal(p, before[n])}
        self.assertEqual(changed, {"video", "action_motion", "verifier"})
        self.assertTrue(all(torch.isfinite(p).all() for p in model.parameters()))


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class ExportTest(unittest.TestCase):
    def test_export_parity_and_sampling(self):
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "bundle"
            report = export_bundle("tiny", out, seed=3, log=lambda *_: None)
            for graph, r in report.items():
                self.assertLessEqual(r["max_abs_diff"], 1e-4, graph)
            # The whole chunk: the reference sampler on the graphs vs the same loop in torch.
            bundle = rs.load_bundle(out, threads=1)
            images, raw_state = rs.load_observation(bundle, OBS)
            lang, mask = rs.load_instruction(bundle, "push the blue block to the left")
            noise = rs.load_noise(bundle, NOISE_K4)
            chunk = rs.infer(bundle, images, raw_state, lang, mask, *noise)

            torch.manual_seed(3)
            model = MoWAM(PRESETS["tiny"]).eval()
            t = torch.from_numpy
            state = t(rs.normalise_state(bundle, raw_state))
            sig = rs.sigmas(10, 5.0)
            with torch.no_grad():
                kv, pooled = model.observe(t(images[None]), t(lang), t(mask), state)
                xa, xm = t(noise[0].copy()), t(noise[1].copy())
                for i in range(10):
                    tt = torch.full((4,), float(np.float32(sig[i] * 1000.0)))
                    va, vm = model.denoise(xa, xm, tt, state, t(lang), t(mask), kv)
                    xa, xm = xa + float(sig[i + 1] - sig[i]) * va, xm + float(sig[i + 1] - sig[i]) * vm
                scores = model.score(xm, t(lang), t(mask), pooled)
            np.testing.assert_allclose(chunk.x_action, xa.numpy(), atol=1e-4)
            np.testing.assert_allclose(chunk.x_motion, xm.numpy(), atol=1e-4)
            np.testing.assert_allclose(chunk.scores, scores.numpy(), atol=1e-4)


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class StemTest(unittest.TestCase):
    def test_conv_stem_tokens_and_export(self):
        from dataclasses import replace

        from mowam_ref.export import EncoderGraph, check_graph, export_graph, graph_args, random_inputs

        torch.set_num_threads(1)
        for patch, summary in ((8, False), (16, True)):
            cfg = replace(PRESETS["tiny"], stem="conv", patch=patch, summary_token=summary)
            model = MoWAM(cfg).eval()
            images = torch.randint(0, 256, (2, cfg.views, cfg.height, cfg.width, 3), dtype=torch.uint8)
            lang = torch.randn(1, cfg.lang_tokens, cfg.lang_dim)
            tokens = model.video.observation_tokens(images, torch.zeros(2, cfg.state_dim), lang, torch.ones(1, cfg.lang_tokens, dtype=torch.bool))
            self.assertEqual(tokens.shape, (2, cfg.video_tokens, cfg.hidden_video))
            self.assertEqual(cfg.video_tokens, 2 * (64 // patch) ** 2 + 1 + summary)
        # The FiLM stem and the summary token are part of the encoder graph: torch and
        # onnxruntime agree (cfg is the last one: 16x16 patches with the summary token).
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "encoder.onnx"
            example = random_inputs(cfg, 2, torch.Generator().manual_seed(0))
            import onnx

            onnx.save_model(export_graph("encoder", EncoderGraph(model).eval(), graph_args("encoder", model, example), cfg), path)
            self.assertLessEqual(check_graph(path, "encoder", model, cfg, 0), 1e-4)
        with self.assertRaisesRegex(ValueError, "stem 'vae'"):
            MoWAM(replace(PRESETS["tiny"], stem="vae"))
        with self.assertRaisesRegex(ValueError, "multiple of 4"):
            MoWAM(replace(PRESETS["tiny"], stem="conv", patch=2))

    def test_probe_overrides_are_typed_and_checked(self):
        from mowam_ref.probe import parse_override

        cfg = PRESETS["tiny"]
        self.assertEqual(parse_override("summary_token=true", cfg), ("summary_token", True))
        self.assertEqual(parse_override("patch=16", cfg), ("patch", 16))
        self.assertEqual(parse_override("stem=conv", cfg), ("stem", "conv"))
        for bad in ("patches=16", "patch", "patch=x", "summary_token=yes"):
            with self.assertRaises(SystemExit, msg=bad):
                parse_override(bad, cfg)


if __name__ == "__main__":
    unittest.main()
