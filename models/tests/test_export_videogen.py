"""The video-generating (timing-only) export: mowam_ref.export_videogen. Needs torch; skips in
the light test env, as test_torch.py does."""

import logging
import tempfile
import tomllib
import unittest
from dataclasses import replace
from pathlib import Path

import numpy as np

from _common import HAS_TORCH, NOISE_K4, OBS, TINY

if HAS_TORCH:
    import onnx
    import onnxruntime as ort
    import torch

    from mowam_ref import reference_sampler as rs
    from mowam_ref.config import PRESETS
    from mowam_ref.export import graph_args, random_inputs
    from mowam_ref.export_videogen import VideogenDenoiserGraph, export_videogen, matmul_flops
    from mowam_ref.model import MoWAM


def seeded_tiny():
    torch.manual_seed(0)
    return MoWAM(PRESETS["tiny"]).eval()


def session(path):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_graph(path, args, names):
    """Runs a graph on torch graph_args (obs K/V flattened), returns its outputs by name."""
    sess = session(path)
    flat = [a for x in args for a in (x if isinstance(x, list) else [x])]
    feeds = {i.name: t.numpy() for i, t in zip(sess.get_inputs(), flat)}
    return dict(zip(names, sess.run(names, feeds)))


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class VideogenBundleTest(unittest.TestCase):
    """One tiny bundle (seed 0, the weights of the committed mowam-tiny), exported once."""

    @classmethod
    def setUpClass(cls):
        torch.set_num_threads(1)
        # The exporter warns once per torchvision op it cannot register; none are used here.
        logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
        cls.tmp = tempfile.TemporaryDirectory()
        cls.out = Path(cls.tmp.name) / "videogen"
        cls.report = export_videogen(cls.out, "tiny", seed=0, log=lambda *_: None)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_contract_and_a_k4_chunk(self):
        for graph, r in self.report.items():
            self.assertLessEqual(r["max_abs_diff"], 1e-4, graph)
        bundle = rs.load_bundle(self.out, threads=1)  # the contract check: signatures, routing, checksums
        images, raw_state = rs.load_observation(bundle, OBS)
        lang, mask = rs.load_instruction(bundle, "pick up the red cube")
        chunk = rs.infer(bundle, images, raw_state, lang, mask, *rs.load_noise(bundle, NOISE_K4))
        self.assertEqual(chunk.x_action.shape, (4, 32, 7))
        self.assertEqual(chunk.scores.shape, (4,))
        self.assertTrue(np.isfinite(chunk.x_action).all() and np.isfinite(chunk.x_motion).all())

    def test_manifest_says_timing_only(self):
        text = (self.out / "mowam.toml").read_text()
        self.assertIn("# TIMING ONLY: the denoiser also denoises 1 future frame(s) (Joint-WAM-style)", text)
        self.assertIn("do not deploy", text)
        self.assertEqual(tomllib.loads(text)["name"], "mowam-tiny-videogen")
        # Everything but the header and the denoiser's checksum is the plain bundle's.
        plain = tomllib.loads((TINY / "mowam.toml").read_text())
        mine = tomllib.loads(text)
        for table in ("observation", "language", "action", "motion", "sampler", "control", "graphs"):
            if table == "observation":  # the committed bundle predates the optional resize key
                mine[table].pop("resize", None), plain[table].pop("resize", None)
            self.assertEqual(mine[table], plain[table], table)

    def test_v_future_output_has_k_leading(self):
        proto = onnx.load(self.out / "denoiser.onnx")
        self.assertEqual([i.name for i in proto.graph.input], [i.name for i in onnx.load(TINY / "denoiser.onnx").graph.input])
        outs = {o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim] for o in proto.graph.output}
        cfg = PRESETS["tiny"]
        self.assertEqual(list(outs), ["v_action", "v_motion", "v_future"])
        self.assertEqual(outs["v_future"], ["K", 1, cfg.views, cfg.patches_per_view, cfg.latent_dim])
        model = seeded_tiny()
        args = graph_args("denoiser", model, random_inputs(cfg, 3, torch.Generator().manual_seed(5)))
        got = run_graph(self.out / "denoiser.onnx", args, ["v_future"])
        self.assertEqual(got["v_future"].shape, (3, 1, cfg.views, cfg.patches_per_view, cfg.latent_dim))

    def test_per_step_compute_is_larger(self):
        plain_nodes, plain_flops = matmul_flops(TINY / "denoiser.onnx", 4)
        nodes, flops = matmul_flops(self.out / "denoiser.onnx", 4)
        self.assertGreater(nodes, plain_nodes)
        # 128 future tokens per candidate through both video layers against 65 action-motion
        # tokens: about 3.4x the plain step's MatMul FLOPs at tiny (no wall-time assertion).
        self.assertGreater(flops, 2.5 * plain_flops)
        params = lambda p: sum(int(np.prod(i.dims)) for i in onnx.load(p).graph.initializer)  # noqa: E731
        self.assertGreater(params(self.out / "denoiser.onnx"), params(TINY / "denoiser.onnx"))

    def test_encoder_and_verifier_are_the_plain_graphs(self):
        # Same seed, same weights: the committed mowam-tiny's encoder and verifier outputs.
        cfg = PRESETS["tiny"]
        model = seeded_tiny()
        x = random_inputs(cfg, 3, torch.Generator().manual_seed(7))
        for graph, names in (("encoder", ["obs_k_0", "obs_v_1", "obs_pooled"]), ("verifier", ["score"])):
            args = graph_args(graph, model, x)
            mine = run_graph(self.out / f"{graph}.onnx", args, names)
            plain = run_graph(TINY / f"{graph}.onnx", args, names)
            for n in names:
                np.testing.assert_allclose(mine[n], plain[n], atol=1e-5, err_msg=f"{graph}.{n}")


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class VideogenDenoiserTest(unittest.TestCase):
    """The denoiser module in torch (no export): what its extra path computes."""

    def setUp(self):
        torch.set_num_threads(1)
        self.cfg = PRESETS["tiny"]
        self.model = seeded_tiny()
        self.args = graph_args("denoiser", self.model, random_inputs(self.cfg, 4, torch.Generator().manual_seed(11)))

    def run_module(self, frames=1, attention="joint"):
        with torch.no_grad():
            return VideogenDenoiserGraph(self.model, frames, attention).eval()(*self.args)

    def test_v_future_is_predict_future(self):
        x_action, x_motion, t, state, lang, mask, obs = self.args
        kv = [(obs[2 * i], obs[2 * i + 1]) for i in range(len(obs) // 2)]
        module = VideogenDenoiserGraph(self.model, 1)
        with torch.no_grad():
            expected = self.model.video.predict_future(kv, module.x_future.expand(4, -1, -1, -1, -1), t, lang, mask)
        for attention in ("joint", "separate"):  # the future tokens never see the action tokens
            torch.testing.assert_close(self.run_module(attention=attention)[2], expected, atol=1e-5, rtol=0)

    def test_separate_keeps_the_action_path_joint_changes_it(self):
        plain = run_graph(TINY / "denoiser.onnx", self.args, ["v_action", "v_motion"])
        v_action, v_motion, _ = self.run_module(attention="separate")
        np.testing.assert_allclose(v_action.numpy(), plain["v_action"], atol=1e-5)
        np.testing.assert_allclose(v_motion.numpy(), plain["v_motion"], atol=1e-5)
        # Joint attention: the action-motion tokens also read the future K/V, so v_action moves.
        joint = self.run_module(attention="joint")[0].numpy()
        self.assertGreater(float(np.abs(joint - plain["v_action"]).max()), 1e-3)

    def test_more_frames(self):
        v_future = self.run_module(frames=3)[2]
        self.assertEqual(tuple(v_future.shape), (4, 3, self.cfg.views, self.cfg.patches_per_view, self.cfg.latent_dim))
        table = VideogenDenoiserGraph(self.model, 3).frame_table
        torch.testing.assert_close(table[:, :1], self.model.video.frame_embed.detach())  # the model's own row first

    def test_action_only_model_is_refused(self):
        torch.manual_seed(0)
        with self.assertRaisesRegex(ValueError, "action-only"):
            VideogenDenoiserGraph(MoWAM(replace(self.cfg, motion_views=0)), 1)


@unittest.skipUnless(HAS_TORCH, "torch is not installed in this env")
class VideogenFromConfigTest(unittest.TestCase):
    """--config: a training config's network (here configs/mini.toml: both motion views, conv
    stem, 16-pixel patches), untrained, for the cost curve of mini-sized bundles."""

    def test_mini_config_exports_with_its_motion_views(self):
        torch.set_num_threads(1)
        configs = Path(__file__).resolve().parents[1] / "configs"
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "videogen"
            export_videogen(out, None, seed=0, log=lambda *_: None, config=configs / "mini.toml")
            manifest = tomllib.loads((out / "mowam.toml").read_text())
            self.assertEqual(manifest["name"], "mowam-mini-videogen")
            self.assertEqual(manifest["motion"]["views"], ["agentview", "wrist"])
            outs = {o.name for o in onnx.load(out / "denoiser.onnx").graph.output}
            self.assertIn("v_future", outs)
            nomotion = Path(tmp) / "nomotion-videogen"
            with self.assertRaisesRegex(SystemExit, "action-only"):
                export_videogen(nomotion, None, log=lambda *_: None, config=configs / "mini-nomotion.toml")


if __name__ == "__main__":
    unittest.main()
