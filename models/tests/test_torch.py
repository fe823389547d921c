"""Tests that need torch (run them with the export env); they skip in the light test env."""

import contextlib
import io
import json
import math
import tempfile
import tomllib
import unittest
from dataclasses import replace
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, MODELS, NOISE_K4, OBS, TINY

if HAS_TORCH:
    import torch

    from mowam_ref import reference_sampler as rs
    from mowam_ref.config import MOTION_OFFSET, MOTION_SCALE, PRESETS, ModelConfig
    from mowam_ref.config import SAMPLER as C_SAMPLER
    from mowam_ref.export import check_graph, export_bundle
    from mowam_ref.losses import MotionNormalizer, _rebuild, motion_from_keypoints, motion_negatives, training_losses
    from mowam_ref.manifest import read_manifest
    from mowam_ref.model import MoWAM, param_count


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

    def test_motion_normalizer_per_view(self):
        gen = torch.Generator().manual_seed(0)
        pixels = keypoint_motion(2, 8, 2, gen)
        wrist_offset, wrist_scale = [o + 3.0 for o in MOTION_OFFSET], [s * 4.0 for s in MOTION_SCALE]
        # Flat view by view (checkpoints, manifests) and [Vm, 10] rows are the same normaliser.
        flat = MotionNormalizer(MOTION_OFFSET + wrist_offset, MOTION_SCALE + wrist_scale, views=2)
        rows = MotionNormalizer([MOTION_OFFSET, wrist_offset], [MOTION_SCALE, wrist_scale])
        self.assertEqual(tuple(flat.scale.shape), (2, 10))
        torch.testing.assert_close(flat.normalize(pixels), rows.normalize(pixels))
        model = flat.normalize(pixels)
        for v, (o, sc) in enumerate(((MOTION_OFFSET, MOTION_SCALE), (wrist_offset, wrist_scale))):
            torch.testing.assert_close(model[:, :, v], (pixels[:, :, v] - torch.tensor(o)) / torch.tensor(sc))
        torch.testing.assert_close(flat.denormalize(model), pixels)
        # 10 numbers (a checkpoint from before per-view normalisers) are shared by the views.
        shared = MotionNormalizer(MOTION_OFFSET, MOTION_SCALE, views=2)
        self.assertEqual(tuple(shared.scale.shape), (10,))
        torch.testing.assert_close(shared.normalize(pixels), MotionNormalizer(MOTION_OFFSET * 2, MOTION_SCALE * 2).normalize(pixels))
        for bad, views in ((MOTION_SCALE * 3, 2), (MOTION_SCALE[:7], None), ([MOTION_SCALE] * 2, 3)):
            with self.assertRaisesRegex(ValueError, "motion normaliser"):
                MotionNormalizer(MOTION_OFFSET, bad, views=views)

    def one_optimizer_step(self, cfg):
        """Losses of one step on a random batch, and the top-level modules the step changed."""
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
            # The data loader gives motion to both kinds of model; an action-only one ignores it.
            "motion": norm.normalize(keypoint_motion(b, cfg.horizon, max(cfg.motion_views, 1), gen)),
        }
        optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
        before = {n: p.detach().clone() for n, p in model.named_parameters()}
        losses = training_losses(model, batch, norm, generator=gen)
        for name, value in losses.items():
            self.assertTrue(math.isfinite(value.item()), name)
        optim.zero_grad()
        losses["total"].backward()
        optim.step()
        changed = {n.split(".")[0] for n, p in model.named_parameters() if not torch.equal(p, before[n])}
        self.assertTrue(all(torch.isfinite(p).all() for p in model.parameters()))
        return losses, changed

    def test_one_optimizer_step(self):
        losses, changed = self.one_optimizer_step(PRESETS["tiny"])
        self.assertEqual(sorted(losses), ["action", "future", "motion_dyn", "motion_str", "rank", "total"])
        self.assertEqual(changed, {"video", "action_motion", "verifier"})

    def test_one_optimizer_step_action_only(self):
        # No motion terms and no ranking loss; action and future frames as for the motion model.
        losses, changed = self.one_optimizer_step(replace(PRESETS["tiny"], motion_views=0))
        self.assertEqual(sorted(losses), ["action", "future", "total"])
        torch.testing.assert_close(losses["total"], losses["action"] + losses["future"])
        self.assertEqual(changed, {"video", "action_motion"})


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class ActionOnlyModelTest(unittest.TestCase):
    def test_no_motion_parameters_and_no_verifier(self):
        cfg = replace(PRESETS["tiny"], motion_views=0)
        torch.manual_seed(0)
        model = MoWAM(cfg).eval()
        self.assertIsNone(model.verifier)
        names = [n for n, _ in model.named_parameters()]
        self.assertFalse([n for n in names if "motion_" in n or n.startswith("verifier")], names)
        self.assertEqual(model.action_motion.type_embed.shape, (2, cfg.hidden_am))  # state, action
        torch.manual_seed(0)
        full = MoWAM(PRESETS["tiny"])
        # Exactly the motion model's motion parameters are gone: embed, view embed, one type row, head.
        h, m = cfg.hidden_am, cfg.motion_dim
        self.assertEqual(param_count(full.action_motion) - param_count(model.action_motion), (m * h + h) + h + h + (h * m + m))
        self.assertEqual(param_count(model.video), param_count(full.video))

        gen = torch.Generator().manual_seed(0)
        k = 3
        lang = torch.randn(1, cfg.lang_tokens, cfg.lang_dim, generator=gen)
        mask = torch.ones(1, cfg.lang_tokens, dtype=torch.bool)
        state = torch.randn(1, cfg.state_dim, generator=gen)
        images = torch.randint(0, 256, (1, cfg.views, cfg.height, cfg.width, 3), generator=gen, dtype=torch.uint8)
        with torch.no_grad():
            kv, pooled = model.observe(images, lang, mask, state)
            x = torch.randn(k, cfg.horizon, cfg.action_dim, generator=gen)
            v = model.denoise(x, torch.full((k,), 500.0), state, lang, mask, kv)
        self.assertEqual(v.shape, x.shape)
        with self.assertRaisesRegex(RuntimeError, "action-only"):
            model.score(torch.zeros(k, cfg.horizon, 1, 10), lang, mask, pooled)
        with self.assertRaisesRegex(TypeError, "action-only"):
            model.denoise(x, torch.zeros(k, cfg.horizon, 1, 10), torch.full((k,), 500.0), state, lang, mask, kv)
        with self.assertRaisesRegex(ValueError, "motion_views"):
            MoWAM(replace(PRESETS["tiny"], motion_views=-1))


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class CommittedTinyTest(unittest.TestCase):
    def test_seeded_tiny_model_is_the_committed_bundle(self):
        # mowam-tiny is `export --preset tiny --seed 0`: the model rebuilt from that seed
        # must still give its graphs' outputs (the action-only option must not move the
        # motion model's parameter creation order or its forward).
        torch.set_num_threads(1)
        cfg = PRESETS["tiny"]
        torch.manual_seed(0)
        model = MoWAM(cfg).eval()
        for graph in ("encoder", "denoiser", "verifier"):
            self.assertLessEqual(check_graph(TINY / f"{graph}.onnx", graph, model, cfg, 0), 1e-4, graph)
        counts = f"{param_count(model.video)} + {param_count(model.action_motion)} + {param_count(model.verifier)} parameters"
        self.assertIn(counts, (TINY / "mowam.toml").read_text())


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


def check_action_only_bundle(test: unittest.TestCase, out: Path, instruction: str) -> tuple:
    """The bundle contract's action-only shape, K = 1 runs, K = 4 is refused; returns the K = 1
    chunk, the loaded bundle and its inputs."""
    m = read_manifest(out)
    test.assertNotIn("motion", m)
    test.assertEqual(m["graphs"], {"encoder": "encoder.onnx", "denoiser": "denoiser.onnx"})
    test.assertFalse((out / "verifier.onnx").exists())
    test.assertIn("# ACTION-ONLY", (out / "mowam.toml").read_text())
    import onnx

    den = onnx.load(out / "denoiser.onnx")
    inputs = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in den.graph.input}
    test.assertNotIn("x_motion", inputs)
    test.assertEqual(inputs["x_action"][0], "K")
    test.assertEqual(inputs["t"], ["K"])
    test.assertEqual([o.name for o in den.graph.output], ["v_action"])
    bundle = rs.load_bundle(out, threads=1)
    images, raw_state = rs.load_observation(bundle, OBS)
    lang, mask = rs.load_instruction(bundle, instruction)
    noise = rs.default_noise(bundle, 1, 0)
    test.assertEqual(noise[1].shape, (1, 32, 0, 10))
    chunk = rs.infer(bundle, images, raw_state, lang, mask, *noise)
    test.assertEqual(chunk.outputs()["motion"].shape, (32, 0, 10))
    test.assertEqual(chunk.action.shape, (32, 7))
    test.assertTrue(np.all(np.isfinite(chunk.action)))
    with test.assertRaisesRegex(rs.SamplerError, "action-only"):
        rs.infer(bundle, images, raw_state, lang, mask, *rs.default_noise(bundle, 4, 0))
    return chunk, bundle, (images, raw_state, lang, mask, noise)


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class ActionOnlyExportTest(unittest.TestCase):
    def test_export_loads_runs_k1_and_refuses_k4(self):
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "bundle"
            report = export_bundle("tiny", out, seed=3, log=lambda *_: None, motion=False)
            self.assertEqual(sorted(report), ["denoiser", "encoder"])
            for graph, r in report.items():
                self.assertLessEqual(r["max_abs_diff"], 1e-4, graph)
            self.assertEqual(read_manifest(out)["name"], "mowam-tiny-nomotion")
            chunk, bundle, (images, raw_state, lang, mask, noise) = check_action_only_bundle(self, out, "pick up the red cube")

            # The whole chunk through the graphs vs the same loop in torch.
            torch.manual_seed(3)
            model = MoWAM(replace(PRESETS["tiny"], motion_views=0)).eval()
            t = torch.from_numpy
            state = t(rs.normalise_state(bundle, raw_state))
            sig = rs.sigmas(10, 5.0)
            with torch.no_grad():
                kv, _ = model.observe(t(images[None]), t(lang), t(mask), state)
                xa = t(noise[0].copy())
                for i in range(10):
                    tt = torch.full((1,), float(np.float32(sig[i] * 1000.0)))
                    xa = xa + float(sig[i + 1] - sig[i]) * model.denoise(xa, tt, state, t(lang), t(mask), kv)
            np.testing.assert_allclose(chunk.x_action, xa.numpy(), atol=1e-4)


def write_demonstrations(root: Path, episodes: int, steps: int, wrist_motion: tuple[float, float] = (1.0, 0.0)) -> None:
    """A tiny `mowam-run collect`-shaped dataset (docs/dataset.md) at the model's 64x64;
    wrist_motion (scale, shift) makes the wrist view's motion statistics differ from agentview's."""
    names = ["red cube", "blue block"]
    meta = []
    for i in range(episodes):
        rng = np.random.default_rng(i)
        task = f"pick up the {names[i % 2]}"
        motion = rng.normal(size=(steps, 2, 10)).astype(np.float32)  # every view, as collect writes
        motion[:, 1] = motion[:, 1] * wrist_motion[0] + wrist_motion[1]
        np.savez(
            root / f"episode_{i:05}.npz",
            images=rng.integers(0, 256, (steps, 2, 64, 64, 3), dtype=np.uint8),
            state=rng.normal(size=(steps, 8)).astype(np.float32),
            action=rng.normal(size=(steps, 7)).astype(np.float32),
            motion=motion,
            objects=rng.normal(size=(steps + 1, 2, 3)).astype(np.float32),
        )
        meta.append({"file": f"episode_{i:05}.npz", "task": task, "seed": i, "steps": steps, "success": True, "success_tick": steps - 1})
    (root / "meta.json").write_text(json.dumps({"format": 1, "views": ["agentview", "wrist"], "objects": names, "episodes": meta}))


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class ActionOnlyTrainingTest(unittest.TestCase):
    def test_a_few_steps_then_export_trained(self):
        from mowam_ref.export_trained import export_checkpoint
        from mowam_ref.train import train

        with open(MODELS / "configs" / "mini-nomotion.toml", "rb") as f:
            cfg = tomllib.load(f)
        with open(MODELS / "configs" / "mini.toml", "rb") as f:
            mini = tomllib.load(f)
        # The baseline's training budget and data settings are mini.toml's.
        self.assertEqual(cfg["train"], mini["train"])
        self.assertEqual(cfg["sampler"], mini["sampler"])
        self.assertEqual(
            {k: v for k, v in cfg["model"].items() if k != "motion_views"},
            {k: v for k, v in mini["model"].items() if not k.startswith("verifier") and k != "motion_views"},
        )
        self.assertEqual(cfg["model"]["motion_views"], 0)
        # A smoke run, not the 7000-step budget.
        cfg["train"].update(steps=4, batch=4, warmup=1, log_every=2, threads=1)
        with tempfile.TemporaryDirectory() as d:
            root = Path(d)
            (root / "data").mkdir()
            write_demonstrations(root / "data", episodes=2, steps=40)
            logs = []
            ckpt = train(cfg, root / "data", root / "run", None, log=logs.append)
            saved = torch.load(ckpt, map_location="cpu", weights_only=False)
            self.assertEqual(saved["steps"], 4)
            self.assertFalse([k for k in saved["model"] if k.startswith("verifier") or "motion_" in k])
            self.assertEqual(len(saved["history"]), 2)
            for row in saved["history"]:
                self.assertEqual(sorted(k for k in row if k not in ("step", "elapsed_s")), ["action", "future", "goal", "total"])
                self.assertTrue(all(math.isfinite(v) for v in row.values()), row)
            self.assertTrue(any("action-only" in line for line in logs), logs)

            out = root / "bundle"
            export_checkpoint(ckpt, out, log=lambda *_: None)
            self.assertEqual(read_manifest(out)["name"], "mowam-mini-nomotion")
            self.assertIn("configs/mini-nomotion.toml", (out / "mowam.toml").read_text())
            check_action_only_bundle(self, out, "pick up the red cube")


def graph_dims(path: Path) -> dict[str, list]:
    import onnx

    g = onnx.load(path).graph
    return {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in [*g.input, *g.output]}


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class MotionViewsTest(unittest.TestCase):
    def test_mini_trains_both_views_and_exports_vm_2(self):
        from mowam_ref.dataset import Demonstrations
        from mowam_ref.export_trained import export_checkpoint, load, manifest_text
        from mowam_ref.train import make_batch, train

        with open(MODELS / "configs" / "mini.toml", "rb") as f:
            cfg = tomllib.load(f)
        self.assertEqual(cfg["model"]["motion_views"], ["agentview", "wrist"])
        cfg["train"].update(steps=4, batch=4, warmup=1, log_every=2, threads=1)  # a smoke run
        with tempfile.TemporaryDirectory() as d:
            root = Path(d)
            (root / "data").mkdir()
            write_demonstrations(root / "data", episodes=2, steps=40, wrist_motion=(20.0, 30.0))
            logs = []
            ckpt = train(cfg, root / "data", root / "run", None, log=logs.append)
            saved = torch.load(ckpt, map_location="cpu", weights_only=False)
            self.assertEqual(saved["model_config"]["motion_views"], 2)
            self.assertEqual(saved["model_config"]["motion_view_names"], ("agentview", "wrist"))
            self.assertEqual(saved["model"]["action_motion.motion_view_embed"].shape[2], 2)
            # One normaliser per view, flat view by view; the wrist's is its own (x20, +30).
            n = saved["normalisers"]
            self.assertEqual((len(n["motion_offset"]), len(n["motion_scale"])), (20, 20))
            offset, scale = np.reshape(n["motion_offset"], (2, 10)), np.reshape(n["motion_scale"], (2, 10))
            self.assertTrue(np.all(offset[1] > 10) and np.all(np.abs(offset[0]) < 1), offset)  # held steps: m_dyn 0
            self.assertTrue(np.all(scale[1] > 10 * scale[0]), scale)
            # The trainer's targets are each view's own standardisation.
            data = Demonstrations(root / "data", 32, ["agentview", "wrist"], future_offset=16)
            lang = {t: (np.zeros((16, 64), np.float32), np.ones(16, bool)) for t in data.instructions}
            target = make_batch(data, np.arange(len(data)), n, lang, None)["motion"].numpy()
            np.testing.assert_allclose(target.reshape(-1, 2, 10).mean(0), 0.0, atol=1e-4)
            np.testing.assert_allclose(target.reshape(-1, 2, 10).std(0), 1.0, rtol=1e-3)
            for row in saved["history"]:
                self.assertEqual(
                    sorted(k for k in row if k not in ("step", "elapsed_s")),
                    ["action", "future", "goal", "motion_dyn", "motion_str", "rank", "total"],
                )
                self.assertTrue(all(math.isfinite(v) for v in row.values()), row)
            self.assertTrue(any("motion views ['agentview', 'wrist']" in line for line in logs), logs)

            out = root / "bundle"
            export_checkpoint(ckpt, out, log=lambda *_: None)
            m = read_manifest(out)
            self.assertEqual(m["motion"]["views"], ["agentview", "wrist"])
            self.assertEqual((len(m["motion"]["offset"]), len(m["motion"]["scale"])), (20, 20))
            np.testing.assert_allclose(m["motion"]["offset"], n["motion_offset"], rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(m["motion"]["scale"], n["motion_scale"], rtol=1e-5)
            self.assertIn("# per view: 2 x 10 numbers", (out / "mowam.toml").read_text())
            want = ["K", 32, 2, 10]
            den, ver = graph_dims(out / "denoiser.onnx"), graph_dims(out / "verifier.onnx")
            self.assertEqual((den["x_motion"], den["v_motion"], ver["motion"]), (want, want, want))

            bundle = rs.load_bundle(out, threads=1)
            images, raw_state = rs.load_observation(bundle, OBS)
            lang, mask = rs.load_instruction(bundle, "pick up the red cube")
            chunk = rs.infer(bundle, images, raw_state, lang, mask, *rs.default_noise(bundle, 4, 0))
            self.assertEqual(chunk.outputs()["motion"].shape, (32, 2, 10))
            self.assertEqual(chunk.scores.shape, (4,))
            self.assertTrue(np.all(np.isfinite(chunk.outputs()["motion"])))
            # Each view decodes with its own numbers: x_motion * scale_v + offset_v ...
            x = chunk.x_motion[chunk.chosen]
            mo = np.reshape(m["motion"]["offset"], (2, 10)).astype(np.float32)
            ms = np.reshape(m["motion"]["scale"], (2, 10)).astype(np.float32)
            for v in range(2):
                np.testing.assert_array_equal(chunk.motion[:, v], x[:, v] * ms[v] + mo[v])
            # ... which is the trainer's denormalize (up to the manifest's 6 digits).
            trained = MotionNormalizer(n["motion_offset"], n["motion_scale"], views=2).denormalize(torch.from_numpy(x))
            np.testing.assert_allclose(chunk.motion, trained.numpy(), rtol=1e-5, atol=1e-4)

            # An old checkpoint (10 numbers shared by both views) still loads and resumes,
            # and exports the 10-number form.
            old = dict(saved, normalisers=dict(n, motion_offset=n["motion_offset"][:10], motion_scale=n["motion_scale"][:10]))
            torch.save(old, root / "old.pt")
            resumed = dict(cfg, train=dict(cfg["train"], steps=2, resume=str(root / "old.pt")))
            ckpt2 = train(resumed, root / "data", root / "run2", None, log=lambda *_: None)
            again = torch.load(ckpt2, map_location="cpu", weights_only=False)
            self.assertEqual(again["normalisers"]["motion_scale"], n["motion_scale"][:10])
            model2, cfg2, _ = load(ckpt2)
            text = manifest_text("old", ckpt2, cfg2, model2, again, m["language"]["instructions"])
            self.assertIn("# shared: 10 numbers for all 2 views", text)
            got = tomllib.loads(text)["motion"]
            self.assertEqual((len(got["offset"]), len(got["scale"])), (10, 10))
            # A normaliser for another number of views is refused when resuming.
            bad = dict(saved, normalisers=dict(n, motion_scale=n["motion_scale"] + n["motion_scale"][:10]))
            torch.save(bad, root / "bad.pt")
            with self.assertRaisesRegex(SystemExit, "motion normaliser"):
                train(dict(cfg, train=dict(cfg["train"], steps=2, resume=str(root / "bad.pt"))), root / "data", root / "run3", None, log=lambda *_: None)

    def test_old_checkpoint_exports_agentview_only_as_mowam_mini(self):
        # mowam-mini's checkpoint predates motion_view_names: rebuilt from the committed
        # manifest, its model config without the key must give that manifest again.
        from mowam_ref.export_trained import manifest_text
        from mowam_ref.manifest import replace_checksums
        from mowam_ref.train import model_config

        mini = MODELS / "mowam-mini"
        if not (mini / "mowam.toml").exists():
            self.skipTest("models/mowam-mini is not built")
        text = (mini / "mowam.toml").read_text()
        m = tomllib.loads(text)
        with open(MODELS / "configs" / "mini.toml", "rb") as f:
            cfg = tomllib.load(f)
        old_table = {k: v for k, v in cfg["model"].items() if k != "motion_views"}  # mini.toml as trained
        mcfg = model_config({"model": old_table})
        old = ModelConfig(**{k: v for k, v in mcfg.__dict__.items() if k != "motion_view_names"})
        self.assertEqual(old.resolved_motion_views, ["agentview"])
        ckpt = {
            "normalisers": {
                "state_offset": m["observation"]["state_offset"], "state_scale": m["observation"]["state_scale"],
                "action_offset": m["action"]["offset"], "action_scale": m["action"]["scale"],
                "motion_offset": m["motion"]["offset"], "motion_scale": m["motion"]["scale"],
            },
            "data": {"episodes": 1500, "frames": 170000, "skipped": 0},
            "config": {"sampler": cfg["sampler"]},
            "steps": 7000,
        }
        torch.manual_seed(0)
        got = manifest_text("mowam-mini", Path("final.pt"), old, MoWAM(old), ckpt, m["language"]["instructions"])
        # The committed manifest predates `[observation] resize` (the default, stretch).
        got = "".join(line for line in got.splitlines(True) if not line.startswith(("resize = ", "# how a camera frame is fitted")))
        self.assertEqual(replace_checksums(got, ""), replace_checksums(text, ""))
        self.assertEqual(graph_dims(mini / "denoiser.onnx")["x_motion"], ["K", 32, 1, 10])

    def test_one_view_fit_exports_ten_numbers(self):
        # A one-view model's fitted normaliser is the 10 numbers of before, written as before.
        from mowam_ref.dataset import Demonstrations
        from mowam_ref.export_trained import manifest_text

        cfg = replace(PRESETS["tiny"], motion_views=1, motion_view_names=("wrist",))
        with tempfile.TemporaryDirectory() as d:
            write_demonstrations(Path(d), episodes=2, steps=40, wrist_motion=(20.0, 30.0))
            n = Demonstrations(Path(d), 32, ["wrist"], future_offset=16).fit_normalisers()
        self.assertEqual((len(n["motion_offset"]), len(n["motion_scale"])), (10, 10))
        ckpt = {"normalisers": n, "data": {"episodes": 2, "frames": 80, "skipped": 0}, "config": {"sampler": C_SAMPLER}, "steps": 4}
        torch.manual_seed(0)
        text = manifest_text("one", Path("c.pt"), cfg, MoWAM(cfg), ckpt, [])
        got = tomllib.loads(text)["motion"]
        self.assertEqual(got["views"], ["wrist"])
        self.assertEqual(got["offset"], [float(f"{x:.6g}") for x in n["motion_offset"]])
        self.assertEqual(len(got["scale"]), 10)
        self.assertNotIn("# per view", text)
        self.assertNotIn("# shared", text)
        # The header names the training config: the default, or the file given.
        self.assertIn("--config configs/mini.toml`", text)
        named = manifest_text("one", Path("c.pt"), cfg, MoWAM(cfg), ckpt, [], config="configs/ablation/no-mdyn.toml")
        self.assertIn("--config configs/ablation/no-mdyn.toml`", named)
        self.assertEqual(named.split("\n", 3)[3], text.split("\n", 3)[3])

    def test_export_cli_refuses_bad_motion_views(self):
        from mowam_ref.export import main

        with tempfile.TemporaryDirectory() as d:
            for args in (["--motion-views", "agentview,wirst"], ["--motion-views", "wrist,wrist"], ["--motion-views", "wrist", "--no-motion"]):
                with self.assertRaises(SystemExit, msg=args), contextlib.redirect_stderr(io.StringIO()) as err:
                    main(["--preset", "tiny", "--out", str(Path(d) / "b"), *args])
                self.assertIn("--motion-views", err.getvalue(), args)
            self.assertFalse((Path(d) / "b").exists())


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
