import tempfile
import tomllib
import unittest
from pathlib import Path

from dataclasses import replace

from mowam_ref import config as C
from mowam_ref.config import PRESETS
from mowam_ref.manifest import bundle_sections, checksums_table, motion_normalisers, named_files, read_manifest, replace_checksums, sha256_file, toml_value

from _common import TINY


class ManifestTest(unittest.TestCase):
    def test_values_round_trip(self):
        values = {"a": 1, "b": 0.05, "c": 1e-7, "d": "x \"q\" \\ é", "e": [1.0, -2.5, 3e20], "f": True}
        text = "\n".join(f"{k} = {toml_value(v)}" for k, v in values.items())
        self.assertEqual(tomllib.loads(text), values)

    def test_replace_checksums_keeps_the_rest(self):
        text = '# top\nformat = 1\n\n[checksums]\n"a" = "1"\n\n[later]\nx = 2 # kept\n'
        new = replace_checksums(text, '[checksums]\n"b" = "2"\n')
        parsed = tomllib.loads(new)
        self.assertEqual(parsed["checksums"], {"b": "2"})
        self.assertEqual(parsed["later"], {"x": 2})
        self.assertIn("# kept", new)
        self.assertEqual(tomllib.loads(replace_checksums("format = 1\n", '[checksums]\n"c" = "3"\n'))["checksums"], {"c": "3"})

    def test_checksums_table(self):
        with tempfile.TemporaryDirectory() as d:
            (Path(d) / "x.bin").write_bytes(b"abc")
            table = tomllib.loads(checksums_table(Path(d), ["x.bin"]))
        self.assertEqual(table["checksums"]["x.bin"], "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad")

    def test_bundle_sections_action_only(self):
        """motion_views = 0 writes the contract's action-only manifest: no [motion], no verifier."""
        norm = {
            "state_offset": C.STATE_OFFSET, "state_scale": C.STATE_SCALE, "action_offset": C.ACTION_OFFSET,
            "action_scale": C.ACTION_SCALE, "motion_offset": C.MOTION_OFFSET, "motion_scale": C.MOTION_SCALE,
        }

        def sections(cfg, motion_views):
            lines = bundle_sections(cfg, C.OBSERVATION_VIEWS, motion_views, norm, C.SAMPLER, C.CONTROL, [])
            return tomllib.loads("\n".join(lines))

        full = sections(PRESETS["tiny"], C.MOTION_VIEWS)
        self.assertEqual(full["motion"]["views"], ["agentview"])
        self.assertEqual(sorted(full["graphs"]), ["denoiser", "encoder", "verifier"])
        action_only = sections(replace(PRESETS["tiny"], motion_views=0), C.MOTION_VIEWS)
        self.assertNotIn("motion", action_only)
        self.assertEqual(action_only["graphs"], {"encoder": "encoder.onnx", "denoiser": "denoiser.onnx"})
        self.assertEqual({k: v for k, v in full.items() if k not in ("motion", "graphs")}, {k: v for k, v in action_only.items() if k != "graphs"})
        with self.assertRaisesRegex(ValueError, "motion view names"):
            sections(replace(PRESETS["tiny"], motion_views=2), C.MOTION_VIEWS)


    def test_motion_normalisers_per_view_or_shared(self):
        norm = {
            "state_offset": C.STATE_OFFSET, "state_scale": C.STATE_SCALE, "action_offset": C.ACTION_OFFSET,
            "action_scale": C.ACTION_SCALE, "motion_offset": C.MOTION_OFFSET, "motion_scale": C.MOTION_SCALE,
        }
        two = replace(PRESETS["tiny"], motion_views=2, motion_view_names=("agentview", "wrist"))
        views = ["agentview", "wrist"]

        def motion(cfg, motion_views, **n):
            lines = bundle_sections(cfg, C.OBSERVATION_VIEWS, motion_views, norm | n, C.SAMPLER, C.CONTROL, [])
            return tomllib.loads("\n".join(lines))["motion"], [l for l in lines if l.startswith("# per view") or l.startswith("# shared")]

        # One view: the 10 numbers and lines of before, no form comment.
        one, comments = motion(PRESETS["tiny"], ["agentview"])
        self.assertEqual((one["offset"], one["scale"], comments), (C.MOTION_OFFSET, C.MOTION_SCALE, []))
        text = "\n".join(bundle_sections(PRESETS["tiny"], C.OBSERVATION_VIEWS, ["agentview"], norm, C.SAMPLER, C.CONTROL, []))
        self.assertIn(f"\noffset = {toml_value(C.MOTION_OFFSET)}\nscale = {toml_value(C.MOTION_SCALE)}\n", text)
        # Two views with different numbers: 20 per key, view by view, and said so.
        wrist_scale = [s * 10 for s in C.MOTION_SCALE]
        got, comments = motion(two, views, motion_offset=C.MOTION_OFFSET * 2, motion_scale=C.MOTION_SCALE + wrist_scale)
        self.assertEqual((got["offset"], got["scale"]), (C.MOTION_OFFSET * 2, C.MOTION_SCALE + wrist_scale))
        self.assertEqual(len(comments), 1)
        self.assertIn("per view: 2 x 10", comments[0])
        # Nested [Vm][10] rows are written flat; a shared key next to a per-view one is repeated.
        got, _ = motion(two, views, motion_offset=C.MOTION_OFFSET, motion_scale=[C.MOTION_SCALE, wrist_scale])
        self.assertEqual((got["offset"], got["scale"]), (C.MOTION_OFFSET * 2, C.MOTION_SCALE + wrist_scale))
        # Every view the same (hand-set, or a checkpoint from before per-view normalisers): 10.
        for offset, scale in ((C.MOTION_OFFSET, C.MOTION_SCALE), (C.MOTION_OFFSET * 2, C.MOTION_SCALE * 2)):
            got, comments = motion(two, views, motion_offset=offset, motion_scale=scale)
            self.assertEqual((got["offset"], got["scale"]), (C.MOTION_OFFSET, C.MOTION_SCALE))
            self.assertEqual(comments, ["# shared: 10 numbers for all 2 views"])
        # Any other length is refused, naming the key.
        for n, key in (({"motion_offset": C.MOTION_OFFSET * 3}, "offset"), ({"motion_scale": C.MOTION_SCALE[:9]}, "scale")):
            with self.assertRaisesRegex(ValueError, f"motion.{key} has {len(next(iter(n.values())))} numbers; want 10 .* or 20"):
                motion(two, views, **n)
        with self.assertRaisesRegex(ValueError, "motion.offset has 20 numbers; want 10"):
            motion(PRESETS["tiny"], ["agentview"], motion_offset=C.MOTION_OFFSET * 2)
        self.assertEqual(motion_normalisers([1] * 10, [2] * 10, 1), ([1] * 10, [2] * 10, False))

class TinyBundleTest(unittest.TestCase):
    """The committed tiny bundle follows the spec's manifest."""

    def test_manifest_fields(self):
        m = read_manifest(TINY)
        self.assertEqual(m["format"], 1)
        self.assertEqual(m["name"], "mowam-tiny")
        obs = m["observation"]
        self.assertEqual((obs["views"], obs["height"], obs["width"], obs["state_dim"]), (["agentview", "wrist"], 64, 64, 8))
        self.assertEqual((len(obs["state_offset"]), len(obs["state_scale"])), (8, 8))
        self.assertEqual((m["language"]["tokens"], m["language"]["dim"]), (16, 64))
        self.assertGreaterEqual(len(m["language"]["instructions"]), 3)
        self.assertEqual((m["action"]["dim"], m["action"]["horizon"]), (7, 32))
        self.assertEqual((len(m["action"]["offset"]), len(m["action"]["scale"])), (7, 7))
        self.assertNotEqual(m["action"]["scale"], [1.0] * 7)
        self.assertEqual(m["motion"]["views"], ["agentview"])
        self.assertEqual((len(m["motion"]["offset"]), len(m["motion"]["scale"])), (10, 10))
        self.assertEqual(m["sampler"], {"steps": 10, "shift": 5.0, "time_scale": 1000.0})
        self.assertEqual(m["control"], {"rate_hz": 20.0, "execute": 10})
        self.assertEqual(m["graphs"], {"encoder": "encoder.onnx", "denoiser": "denoiser.onnx", "verifier": "verifier.onnx"})

    def test_checksums_cover_every_named_file(self):
        m = read_manifest(TINY)
        self.assertEqual(sorted(m["checksums"]), sorted(named_files(m)))
        for rel, digest in m["checksums"].items():
            self.assertEqual(sha256_file(TINY / rel), digest, rel)

    def test_graph_io(self):
        """The I/O documented in models/README.md, as exported."""
        import onnx
        from onnx import TensorProto as T

        kv = [1, 129, 128]
        want = {
            "encoder": (
                [("images", T.UINT8, [1, 2, 64, 64, 3]), ("lang", T.FLOAT, [1, 16, 64]), ("lang_mask", T.BOOL, [1, 16]),
                 ("state", T.FLOAT, [1, 8])],
                [("obs_k_0", T.FLOAT, kv), ("obs_v_0", T.FLOAT, kv), ("obs_k_1", T.FLOAT, kv), ("obs_v_1", T.FLOAT, kv),
                 ("obs_pooled", T.FLOAT, [1, 128])],
            ),
            "denoiser": (
                [("x_action", T.FLOAT, ["K", 32, 7]), ("x_motion", T.FLOAT, ["K", 32, 1, 10]), ("t", T.FLOAT, ["K"]),
                 ("state", T.FLOAT, [1, 8]), ("lang", T.FLOAT, [1, 16, 64]), ("lang_mask", T.BOOL, [1, 16]),
                 ("obs_k_0", T.FLOAT, kv), ("obs_v_0", T.FLOAT, kv), ("obs_k_1", T.FLOAT, kv), ("obs_v_1", T.FLOAT, kv)],
                [("v_action", T.FLOAT, ["K", 32, 7]), ("v_motion", T.FLOAT, ["K", 32, 1, 10])],
            ),
            "verifier": (
                [("motion", T.FLOAT, ["K", 32, 1, 10]), ("lang", T.FLOAT, [1, 16, 64]), ("lang_mask", T.BOOL, [1, 16]),
                 ("obs_pooled", T.FLOAT, [1, 128])],
                [("score", T.FLOAT, ["K"])],
            ),
        }

        def sig(values):
            return [
                (v.name, v.type.tensor_type.elem_type, [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim])
                for v in values
            ]

        for graph, (inputs, outputs) in want.items():
            model = onnx.load(TINY / f"{graph}.onnx")
            self.assertLessEqual(model.ir_version, 10, graph)
            self.assertEqual([(o.domain, o.version) for o in model.opset_import], [("", 18)], graph)
            self.assertEqual(sig(model.graph.input), inputs, graph)
            self.assertEqual(sig(model.graph.output), outputs, graph)
            self.assertFalse(any(t.data_location == T.EXTERNAL for t in model.graph.initializer), graph)

    def test_instruction_files(self):
        import numpy as np

        m = read_manifest(TINY)
        kinds = set()
        for entry in m["language"]["instructions"]:
            path = TINY / entry["file"]
            kinds.add(path.suffix)
            if path.suffix == ".npy":
                lang = np.load(path)
                self.assertEqual((lang.dtype, lang.shape), (np.float32, (16, 64)))
                self.assertTrue(np.all(np.abs(lang).sum(axis=1) > 0), "every token of a .npy is valid")
            else:
                with np.load(path) as f:
                    lang, mask = f["lang"], f["mask"]
                self.assertEqual((lang.dtype, lang.shape, mask.dtype, mask.shape), (np.float32, (16, 64), np.bool_, (16,)))
                self.assertTrue(mask[0] and not mask[-1])
        self.assertEqual(kinds, {".npy", ".npz"})


if __name__ == "__main__":
    unittest.main()
