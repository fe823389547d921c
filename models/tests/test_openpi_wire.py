"""openpi wire protocol (mowam_ref.openpi_wire) against docs/remote-policy.md: the codec, the
worked byte example, and the scripted openpi server end to end (in a thread and as a CLI)."""

import re
import select
import signal
import subprocess
import sys
import tempfile
import threading
import unittest
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosedError

from mowam_ref.openpi_wire import (
    MAX_STEP,
    TARGET,
    Client,
    Refused,
    make_action_server,
    packb,
    scripted_reach,
    unpackb,
    ws_url,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # also runs as `-m unittest tests.test_openpi_wire`
from _common import MODELS, NOISE_K4, OBS, run_module  # noqa: E402

DOC = MODELS.parent / "docs" / "remote-policy.md"
EXAMPLE = {"observation/state": np.array([0.5, -1.0], dtype="<f4"), "prompt": "reach"}


def assert_same(test, got, want):
    """Equal values with equal types, arrays with equal dtype and shape, recursively."""
    test.assertIs(type(got), type(want))
    if isinstance(want, np.ndarray):
        test.assertEqual((got.dtype, got.shape), (want.dtype, want.shape))
        np.testing.assert_array_equal(got, want)
    elif isinstance(want, dict):
        test.assertEqual(list(got), list(want))
        for k in want:
            assert_same(test, got[k], want[k])
    elif isinstance(want, list):
        test.assertEqual(len(got), len(want))
        for g, w in zip(got, want):
            assert_same(test, g, w)
    else:
        test.assertEqual(got, want)


def tiny_obs(state=None) -> dict:
    f = np.load(OBS)
    return {
        "observation/agentview": f["images"][0],
        "observation/wrist": f["images"][1],
        "observation/state": f["state"] if state is None else np.asarray(state, dtype=np.float32),
        "prompt": "reach the red cube",
    }


class CodecTest(unittest.TestCase):
    def test_arrays_round_trip_with_dtype_and_shape(self):
        arrays = [
            np.arange(6, dtype="<f4").reshape(2, 3) / 7,
            np.array([1e300, -0.0, np.inf], dtype="<f8"),
            np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3),
            np.array([-(2**62), 0, 2**62], dtype="<i8"),
            np.array([-5, 7], dtype="<i4"),
            np.array([[True, False], [False, True]]),
            np.array(3.25, dtype="<f4"),  # 0-d
            np.zeros((0, 3), dtype="<f4"),  # empty
            np.zeros((2, 0), dtype=np.uint8),
            np.arange(12, dtype="<f4").reshape(3, 4).T,  # not C-contiguous: sent in C order
        ]
        for a in arrays:
            with self.subTest(dtype=a.dtype.str, shape=a.shape):
                assert_same(self, unpackb(packb(a)), np.array(a, order="C"))

    def test_big_endian_arrays_go_little_endian(self):
        got = unpackb(packb(np.array([1.5, -2.0], dtype=">f4")))
        assert_same(self, got, np.array([1.5, -2.0], dtype="<f4"))

    def test_scalars_and_plain_values_round_trip(self):
        values = [
            np.float32(0.5),
            np.float64(-1.25),
            np.int64(-3),
            np.uint8(200),
            np.bool_(True),
            1,
            -(2**40),
            2.5,
            True,
            None,
            "reach",
            b"\x00\xff",
            [1, "a", None],
            {"server_timing": {"infer_ms": 1.5}, "nested": [np.arange(3, dtype="<i8")]},
        ]
        for v in values:
            with self.subTest(value=repr(v)):
                assert_same(self, unpackb(packb(v)), v)
        assert_same(self, unpackb(packb((1, 2))), [1, 2])  # tuples travel as arrays

    def test_marker_keys_are_bin_and_map_keys_str_on_the_wire(self):
        raw = packb({"k": np.zeros(2, dtype="<f4"), "s": np.float32(1)})
        for key in (b"__ndarray__", b"data", b"dtype", b"shape", b"__npgeneric__"):
            self.assertIn(bytes([0xC4, len(key)]) + key, raw, key)  # bin 8
            self.assertNotIn(bytes([0xA0 | len(key)]) + key, raw, key)  # not fixstr
        self.assertTrue(raw.startswith(b"\x82\xa1k\x84"))  # str map keys
        self.assertIn(b"\xa3<f4", raw)  # dtype value is str
        # The array map's entries come in openpi's order.
        m = msgpack.unpackb(packb(np.zeros(1, dtype="<f4")), raw=True)
        self.assertEqual(list(m), [b"__ndarray__", b"data", b"dtype", b"shape"])

    def test_str_marker_keys_are_accepted(self):
        raw = msgpack.packb(
            {
                "a": {"shape": [2], "dtype": "<f4", "__ndarray__": True, "data": EXAMPLE["observation/state"].tobytes()},
                "s": {"__npgeneric__": True, "data": 7, "dtype": "<i8"},
            },
            use_bin_type=True,
        )
        got = unpackb(raw)
        assert_same(self, got["a"], EXAMPLE["observation/state"])
        assert_same(self, got["s"], np.int64(7))

    def test_zlib_arrays_are_refused(self):
        for key in (b"zlib", "zlib"):
            m = {b"__ndarray__": True, b"data": b"x", b"dtype": "|u1", b"shape": [1], key: True}
            with self.subTest(key=key), self.assertRaisesRegex(ValueError, "compressed arrays are not supported"):
                unpackb(msgpack.packb(m, use_bin_type=True))

    def test_malformed_arrays_are_refused(self):
        def array(**over):
            m = {"__ndarray__": True, "data": b"\0" * 8, "dtype": "<f4", "shape": [2]} | over
            return msgpack.packb(m, use_bin_type=True)

        for over, why in [
            ({"data": b"\0" * 7}, "needs 8 bytes, got 7"),
            ({"dtype": "|O"}, "not supported"),
            ({"dtype": "<U1"}, "not supported"),
            ({"dtype": "nonsense"}, "unknown array dtype"),
            ({"shape": [-2]}, "non-negative"),
            ({"data": "text"}, "must be bin"),
        ]:
            with self.subTest(over=over), self.assertRaisesRegex(ValueError, why):
                unpackb(array(**over))
        with self.assertRaises(TypeError):
            packb(np.array(["a"]))
        with self.assertRaises(TypeError):
            packb(object())


class WorkedExampleTest(unittest.TestCase):
    def test_the_docs_hex_block_is_packb_of_the_example(self):
        text = DOC.read_text(encoding="utf-8")
        blocks = re.findall(r"^```hex\n(.*?)^```", text, re.S | re.M)
        self.assertEqual(len(blocks), 1, "docs/remote-policy.md must hold one ```hex block")
        self.assertRegex(blocks[0], r"\A(?:[0-9a-f]{2}|\s)+\Z", "only hex byte pairs and whitespace")
        raw = bytes.fromhex(" ".join(blocks[0].split()))
        self.assertEqual(raw, packb(EXAMPLE))
        assert_same(self, unpackb(raw), EXAMPLE)
        self.assertIn(f"is these {len(raw)} bytes", text)
        # The doc's claim: the same bytes with str marker keys decode the same.
        strkeys = raw
        for key in (b"__ndarray__", b"data", b"dtype", b"shape"):
            strkeys = strkeys.replace(bytes([0xC4, len(key)]) + key, bytes([0xA0 | len(key)]) + key)
        self.assertIn(b"\xab__ndarray__", strkeys)
        assert_same(self, unpackb(strkeys), EXAMPLE)


class ScriptedReachTest(unittest.TestCase):
    def test_steps_reach_the_target_and_stop(self):
        start = TARGET + [-0.03, 0.04, 0.0]  # 0.05 m away: 25 full steps, then none
        a = scripted_reach(np.array([*start, 3.1, 0, 0, 0.02, -0.02], dtype=np.float32), 32, 7)
        self.assertEqual((a.dtype, a.shape), (np.float32, (32, 7)))
        norms = np.linalg.norm(a[:, :3].astype(np.float64), axis=1)
        np.testing.assert_allclose(norms[:25], MAX_STEP, rtol=1e-5)
        np.testing.assert_allclose(norms[25:], 0, atol=1e-7)
        np.testing.assert_allclose(start + a[:, :3].astype(np.float64).sum(0), TARGET, atol=1e-6)
        np.testing.assert_array_equal(a[:, 3:6], 0)
        np.testing.assert_array_equal(a[:, 6], -1)


class _Served:
    """A scripted-reach server on a free port in a thread of this process."""

    def __init__(self, **kwargs):
        self.server = make_action_server(port=0, **kwargs)
        self.url = ws_url(self.server)
        self.http = "http" + self.url[2:]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self):
        self.server.shutdown()
        self.thread.join()


class ServeActionsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.served = _Served()
        cls.url = cls.served.url

    @classmethod
    def tearDownClass(cls):
        cls.served.stop()

    def test_metadata_and_actions(self):
        with Client(self.url) as c:
            self.assertEqual(c.metadata, {"policy": "scripted-reach", "action_horizon": 32})
            for state in ([0.45, 0.0, 0.2, 3.1, 0, 0, 0.02, -0.02], None):  # two on one connection
                reply = c.infer(tiny_obs(state))
                self.assertEqual(set(reply), {"actions", "server_timing"})
                a = reply["actions"]
                self.assertEqual((a.dtype, a.shape), (np.float32, (32, 7)))
                self.assertIsInstance(reply["server_timing"]["infer_ms"], float)
            np.testing.assert_array_equal(a, scripted_reach(tiny_obs()["observation/state"], 32, 7))

    def test_float64_state_and_unknown_keys_are_fine_for_an_openpi_server(self):
        with Client(self.url) as c:
            obs = {"observation/state": np.array([0.5, 0.0, 0.19]), "mowam/seed": 3}
            a = c.infer(obs)["actions"]
        np.testing.assert_allclose(a[0, :3], [0, 0, 0.002], atol=1e-7)

    def test_healthz_and_plain_http(self):
        with urllib.request.urlopen(self.served.http + "/healthz", timeout=5) as r:
            self.assertEqual((r.status, r.read()), (200, b"OK\n"))
        for path, status in (("/", 400), ("/nope", 404)):
            with self.subTest(path=path), self.assertRaises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(self.served.http + path, timeout=5)
            self.assertEqual(e.exception.code, status)
            e.exception.close()

    def test_bad_observations_get_a_text_frame_and_close_1008(self):
        bad = [
            ({"prompt": "reach"}, "no `observation/state`"),
            ({"observation/state": np.array([1, 2, 3])}, "must be a float array"),
            ({"observation/state": np.zeros(2, dtype=np.float32)}, "S >= 3"),
            ({"observation/state": np.zeros((1, 3), dtype=np.float32)}, "must be a float array"),
            ({"observation/state": [0.5, 0.0, 0.2]}, "got list"),
            ({"observation/state": np.array([np.nan, 0, 0], dtype=np.float32)}, "NaN"),
        ]
        for obs, why in bad:
            with self.subTest(obs=obs), Client(self.url) as c:
                with self.assertRaisesRegex(RuntimeError, why):
                    c.infer(obs)
                with self.assertRaises(ConnectionClosedError) as e:
                    c.ws.recv(timeout=5)
                self.assertEqual(e.exception.rcvd.code, 1008)
                self.assertIn(why.split("`")[0], e.exception.rcvd.reason)
        for frame, why in (("text", "not text"), (b"\xc1", "not valid msgpack"), (packb([1]), "must be a map")):
            with self.subTest(frame=frame), Client(self.url) as c:
                c.ws.send(frame)
                self.assertIn(why, c.ws.recv(timeout=5))
        # ...and the server goes on serving.
        with Client(self.url) as c:
            self.assertEqual(c.infer(tiny_obs())["actions"].shape, (32, 7))

    def test_a_slow_reply_times_out_on_the_client(self):
        slow = _Served(delay_ms=300)
        try:
            c = Client(slow.url, timeout=0.05)
            with self.assertRaisesRegex(TimeoutError, "the reply did not come within"):
                c.infer(tiny_obs())
        finally:
            slow.stop()


class ApiKeyTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.served = _Served(api_key="s3cret-key")

    @classmethod
    def tearDownClass(cls):
        cls.served.stop()

    def test_the_right_key_is_served_others_are_refused_with_401(self):
        with Client(self.served.url, api_key="s3cret-key") as c:
            self.assertEqual(c.infer(tiny_obs())["actions"].shape, (32, 7))
        for key, why in ((None, "missing header"), ("wrong", "wrong API key"), ("S3CRET-KEY", "wrong API key")):
            with self.subTest(key=key), self.assertRaises(Refused) as e:
                Client(self.served.url, api_key=key)
            self.assertEqual(e.exception.status, 401)
            self.assertIn(why, str(e.exception))

    def test_healthz_needs_no_key(self):
        with urllib.request.urlopen(self.served.http + "/healthz", timeout=5) as r:
            self.assertEqual((r.status, r.read()), (200, b"OK\n"))


class CliTest(unittest.TestCase):
    """`serve-actions` and `infer` as processes: the listening line, the key file, the output
    file in `mowam-run infer --out`'s layout, SIGTERM."""

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = Path(self.tmp.name)
        self.key = self.dir / "key"
        self.key.write_text("k3y\n")  # the newline is not part of the key
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mowam_ref.openpi_wire", "serve-actions", "--port", "0",
             "--api-key-file", self.key, "--horizon", "16"],
            cwd=MODELS, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 20)
        line = self.proc.stdout.readline() if ready else ""
        m = re.fullmatch(r"listening on (ws://127\.0\.0\.1:(\d+))\n", line)
        self.assertIsNotNone(m, f"{line!r}; stderr: {self.proc.stderr.read() if not ready else ''}")
        self.assertNotEqual(m[2], "0")
        self.url = m[1]

    def tearDown(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.proc.stdout.close()
        self.proc.stderr.close()
        self.tmp.cleanup()

    def test_infer_writes_the_reply_and_sigterm_stops_the_server(self):
        out = self.dir / "out.npz"
        r = run_module(
            "mowam_ref.openpi_wire", "infer", "--url", self.url, "--obs", OBS, "--instruction",
            "reach the red cube", "--seed", 5, "--noise", NOISE_K4, "--api-key-file", self.key,
            "--views", "agentview,wrist", "--out", out,
        )
        self.assertEqual(r.returncode, 0, r.stderr)
        self.assertRegex(r.stdout, r"server_timing infer_ms=\d+\.\d{3}")
        with np.load(out) as f:
            self.assertEqual(list(f), ["action"])  # an openpi server sends only actions
            self.assertEqual((f["action"].dtype, f["action"].shape), (np.float32, (16, 7)))
            np.testing.assert_array_equal(f["action"], scripted_reach(np.load(OBS)["state"], 16, 7))

        # Without --views (the metadata has none) and with a wrong key: errors, exit 2.
        r = run_module("mowam_ref.openpi_wire", "infer", "--url", self.url, "--obs", OBS,
                       "--instruction", "x", "--api-key-file", self.key, "--out", out)
        self.assertEqual(r.returncode, 2)
        self.assertIn("--views", r.stderr)
        bad_key = self.dir / "bad"
        bad_key.write_text("nope")
        r = run_module("mowam_ref.openpi_wire", "infer", "--url", self.url, "--obs", OBS,
                       "--instruction", "x", "--api-key-file", bad_key, "--views", "a,b", "--out", out)
        self.assertEqual(r.returncode, 2)
        self.assertIn("HTTP 401", r.stderr)

        self.proc.send_signal(signal.SIGTERM)
        self.assertEqual(self.proc.wait(timeout=10), 0, self.proc.stderr.read())


if __name__ == "__main__":
    unittest.main()
