"""A real `mowam-run run --record` recording through third-party readers: the `mcap` reader with
its protobuf decoder (every topic decodes, sizes add up), docs/mowam.proto against the
descriptor stored in the file (so the doc cannot drift), and Rerun's MCAP import (cameras
become images, the TCP a transform, events a text log, mowam.Chunk messages survive).

Needs the mowam-run binary: $MOWAM_RUN, else the newer of target/release/mowam-run and
target/debug/mowam-run (`cargo build --release --bin mowam-run`)."""

import os
import re
import shutil
import subprocess
import sys
import tempfile
import unittest
from collections import Counter, defaultdict
from pathlib import Path

from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

sys.path.insert(0, str(Path(__file__).resolve().parent))  # also runs as `-m unittest tests.test_recording_readers`
from _common import MODELS  # noqa: E402

REPO = MODELS.parent
PROTO_DOC = REPO / "docs" / "mowam.proto"
BUNDLE = MODELS / "mowam-mini-v3"
VENV_BIN = Path(sys.executable).parent
CANDIDATES = 4
MOTION_DIM = 10  # docs/bundle-format.md, "Motion"

# What the recording of a `run` must hold at least once (the summary and log topics can be
# empty: `run` sends no Summary record, and a clean run logs nothing).
REQUIRED_TOPICS = {
    "/mowam/observation/state": "mowam.ObservationState",
    "/mowam/chunk": "mowam.Chunk",
    "/mowam/action": "mowam.Action",
    "/mowam/tcp": "foxglove.FrameTransform",
    "/mowam/events": "foxglove.Log",
}


def mowam_run() -> Path:
    env = os.environ.get("MOWAM_RUN")
    if env:
        return Path(env)
    built = [p for p in (REPO / "target/release/mowam-run", REPO / "target/debug/mowam-run") if p.exists()]
    if not built:
        raise AssertionError(
            "no mowam-run binary: build it with `cargo build --release --bin mowam-run` "
            "(or set MOWAM_RUN=/path/to/mowam-run)"
        )
    return max(built, key=lambda p: p.stat().st_mtime)


def record_run(out: Path) -> subprocess.CompletedProcess:
    cmd = [
        str(mowam_run()), "run", "--model", str(BUNDLE), "--candidates", str(CANDIDATES),
        "--fast", "--record", str(out), "--quiet",
    ]  # fmt: skip
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    if p.returncode != 0 or not out.exists():
        raise AssertionError(f"{' '.join(cmd)} failed (exit {p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


# -- docs/mowam.proto, parsed (the subset the file uses: proto3 messages with scalar, string and
# message fields, `repeated`) --

SCALAR_TYPES = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    "uint64": descriptor_pb2.FieldDescriptorProto.TYPE_UINT64,
    "int32": descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    "uint32": descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "bytes": descriptor_pb2.FieldDescriptorProto.TYPE_BYTES,
}
TYPE_NAMES = {v: k for k, v in SCALAR_TYPES.items()}
TYPE_NAMES[descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE] = "message"

FIELD_RE = re.compile(r"^\s*(repeated\s+|optional\s+)?([A-Za-z_][\w.]*)\s+([A-Za-z_]\w*)\s*=\s*(\d+)\s*;\s*(//.*)?$")


def parse_proto(text: str) -> dict:
    """{"syntax", "package", "messages": [(name, [field dicts])], "uncommented": [...]}.
    A field dict: name, number, label ("repeated" or "optional"), type (scalar name or the
    message's name). Raises on a line it does not understand, so the parser cannot skip a
    field silently."""
    syntax = re.search(r'^\s*syntax\s*=\s*"(\w+)"\s*;', text, re.M)
    package = re.search(r"^\s*package\s+([\w.]+)\s*;", text, re.M)
    messages, uncommented = [], []
    current, fields, comment = None, None, False
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("syntax") or line.startswith("package"):
            comment = False if not line else comment
            continue
        if line.startswith("//"):
            comment = True
            continue
        m = re.match(r"^message\s+(\w+)\s*\{$", line)
        if m:
            if current is not None:
                raise ValueError(f"mowam.proto:{n}: nested messages are not expected")
            current, fields, comment = m.group(1), [], False
            continue
        if line == "}":
            if current is None:
                raise ValueError(f"mowam.proto:{n}: unmatched }}")
            messages.append((current, fields))
            current, fields, comment = None, None, False
            continue
        m = FIELD_RE.match(raw)
        if m and current is not None:
            label = "repeated" if (m.group(1) or "").strip() == "repeated" else "optional"
            if (m.group(1) or "").strip() == "optional":
                raise ValueError(f"mowam.proto:{n}: proto3 `optional` is not in the descriptor")
            fields.append({"name": m.group(3), "number": int(m.group(4)), "label": label, "type": m.group(2)})
            if not comment and not m.group(5):
                uncommented.append(f"{current}.{m.group(3)}")
            comment = False
            continue
        raise ValueError(f"mowam.proto:{n}: cannot parse {raw!r}")
    if current is not None:
        raise ValueError(f"mowam.proto: message {current} is not closed")
    return {
        "syntax": syntax and syntax.group(1),
        "package": package and package.group(1),
        "messages": messages,
        "uncommented": uncommented,
    }


def descriptor_messages(fds: descriptor_pb2.FileDescriptorSet, package: str) -> tuple:
    """(syntax, [(message name, [field dicts])]) of the file of `package`, in parse_proto's form."""
    files = [f for f in fds.file if f.package == package]
    if len(files) != 1:
        raise AssertionError(f"{len(files)} files of package {package} in the stored descriptor")
    f = files[0]
    out = []
    for m in f.message_type:
        fields = []
        for fd in m.field:
            if fd.type == descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE:
                prefix = f".{package}."
                if not fd.type_name.startswith(prefix):
                    raise AssertionError(f"{m.name}.{fd.name}: type {fd.type_name} is outside {package}")
                ty = fd.type_name[len(prefix) :]
            else:
                ty = TYPE_NAMES.get(fd.type, f"type#{fd.type}")
            label = {
                descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED: "repeated",
                descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL: "optional",
            }.get(fd.label, f"label#{fd.label}")
            if fd.HasField("proto3_optional") and fd.proto3_optional:
                label = "proto3 optional"
            fields.append({"name": fd.name, "number": fd.number, "label": label, "type": ty})
        if m.nested_type or m.enum_type or m.oneof_decl:
            raise AssertionError(f"{m.name}: nested types, enums or oneofs are not in docs/mowam.proto")
        out.append((m.name, fields))
    return f.syntax, out


class RecordingReadersTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="mowam-readers-")
        cls.dir = Path(cls.tmp.name)
        cls.mcap = cls.dir / "run.mcap"
        record_run(cls.mcap)
        cls.schemas, cls.channels, cls.messages = {}, {}, []
        with open(cls.mcap, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is None:
                raise AssertionError(f"{cls.mcap} has no MCAP summary: the recorder did not finish it")
            cls.schemas = dict(summary.schemas)
            cls.channels = dict(summary.channels)
            for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
                cls.messages.append((channel.topic, schema.name, message.log_time, decoded))

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def on(self, topic):
        return [m[3] for m in self.messages if m[0] == topic]

    # -- (a) the mcap reader --

    def test_every_channel_is_protobuf_with_a_descriptor_and_decodes(self):
        self.assertTrue(self.channels, "no channels")
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            self.assertIsNotNone(schema, f"{ch.topic}: no schema")
            self.assertEqual(ch.message_encoding, "protobuf", ch.topic)
            self.assertEqual(schema.encoding, "protobuf", ch.topic)
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            names = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
            self.assertIn(schema.name, names, f"{ch.topic}: schema {schema.name} not in its descriptor")
        counts = Counter(m[0] for m in self.messages)
        for topic, schema in REQUIRED_TOPICS.items():
            self.assertGreater(counts[topic], 0, f"no messages on {topic}")
            self.assertEqual({m[1] for m in self.messages if m[0] == topic}, {schema}, topic)
        # Every message decoded to an object of its schema (iter_decoded_messages raises otherwise).
        for topic, schema, _, decoded in self.messages:
            self.assertEqual(decoded.DESCRIPTOR.full_name, schema, topic)
        times = [m[2] for m in self.messages]
        self.assertEqual(times, sorted(times))

    def test_chunk_sizes_add_up(self):
        chunks = self.on("/mowam/chunk")
        self.assertGreaterEqual(len(chunks), 5, "a 10 s run makes many chunks")
        state_dim = len(self.on("/mowam/observation/state")[0].state)
        for c in chunks:
            k, h, a, vm = c.candidates, c.horizon, c.action_dim, len(c.motion_views)
            what = f"chunk {c.chunk_id}"
            self.assertEqual(k, CANDIDATES, what)
            self.assertLess(c.chosen, k, what)
            self.assertEqual(len(c.scores), k, f"{what}: one score per candidate")
            self.assertGreater(h * a, 0, what)
            self.assertEqual(len(c.action), h * a, f"{what}: action is [horizon, action_dim]")
            self.assertEqual(len(c.candidates_action), k * h * a, f"{what}: candidates_action is [K, H, A]")
            self.assertGreater(vm, 0, f"{what}: MoWAM-mini predicts motion")
            self.assertEqual(len(c.motion), h * vm * MOTION_DIM, f"{what}: motion is [H, Vm, 10]")
            self.assertEqual(
                len(c.candidates_motion), k * h * vm * MOTION_DIM, f"{what}: candidates_motion is [K, H, Vm, 10]"
            )
            # The chosen candidate is the chunk's action and motion.
            stride_a, stride_m = h * a, h * vm * MOTION_DIM
            self.assertEqual(list(c.candidates_action[c.chosen * stride_a : (c.chosen + 1) * stride_a]), list(c.action))
            self.assertEqual(
                list(c.candidates_motion[c.chosen * stride_m : (c.chosen + 1) * stride_m]), list(c.motion)
            )
            self.assertEqual(len(c.input_state), state_dim, f"{what}: input_state")
            self.assertEqual(len(c.input_frames), 2, f"{what}: one input frame per view")
            self.assertGreater(c.latency_ms, 0.0, what)
        ids = [c.chunk_id for c in chunks]
        self.assertEqual(len(set(ids)), len(ids), "chunk ids are unique")
        # Every chunk's input images: one per view, at the chunk's log time.
        for view in ("agentview", "wrist"):
            self.assertEqual(len(self.on(f"/mowam/chunk/input/{view}")), len(chunks), view)

    def test_actions_refer_to_chunks(self):
        chunks = {c.chunk_id: c for c in self.on("/mowam/chunk")}
        actions = self.on("/mowam/action")
        self.assertGreater(len(actions), 100)
        sources = Counter(a.source for a in actions)
        self.assertEqual(set(sources) - {"chunk", "hold"}, set(), sources)
        self.assertGreater(sources["chunk"], 0)
        for a in actions:
            if a.source == "hold":
                self.assertEqual((a.chunk_id, a.index), (0, 0), f"step {a.step}: a hold names no chunk row")
                continue
            c = chunks.get(a.chunk_id)
            self.assertIsNotNone(c, f"step {a.step}: chunk {a.chunk_id} was not recorded")
            self.assertLess(a.index, c.horizon)
            self.assertEqual(a.index, a.step - c.obs_step, f"step {a.step}: row now - obs_step")
            self.assertEqual(len(a.action), c.action_dim)

    def test_images_and_annotations(self):
        images = [(m[0], m[3]) for m in self.messages if m[1] == "foxglove.RawImage"]
        self.assertTrue(images)
        for topic, img in images:
            self.assertEqual(img.encoding, "rgb8", topic)
            self.assertEqual(img.step, img.width * 3, topic)
            self.assertEqual(len(img.data), img.width * img.height * 3, f"{topic}: width*height*3 bytes")
            self.assertEqual(topic.rsplit("/", 1)[1], img.frame_id)
        first_chunk = min(m[2] for m in self.messages if m[0] == "/mowam/chunk")
        strips = 0
        for view in ("agentview", "wrist"):
            anns = [(m[2], m[3]) for m in self.messages if m[0] == f"/mowam/camera/{view}/annotations"]
            self.assertEqual(len(anns), len(self.on(f"/mowam/camera/{view}")), f"{view}: one annotation per image")
            for t, ann in anns:
                kinds = Counter(
                    p.DESCRIPTOR.fields_by_name["type"].enum_type.values_by_number[p.type].name for p in ann.points
                )
                if t > first_chunk:
                    self.assertGreater(kinds["LINE_STRIP"], CANDIDATES - 1, f"{view} at {t}: tracks per candidate")
                    self.assertTrue(any("candidates" in x.text for x in ann.texts), f"{view} at {t}: no chunk text")
                    strips += kinds["LINE_STRIP"]
                self.assertEqual(kinds["POINTS"], 1, f"{view} at {t}: the simulator's keypoints")
        self.assertGreater(strips, 0, "no image after the first chunk has line strips")

    def test_observations_and_tcp(self):
        states = self.on("/mowam/observation/state")
        tcps = self.on("/mowam/tcp")
        self.assertEqual(len(tcps), len(states))
        for s in states:
            self.assertEqual(len(s.frames), 2)
            self.assertEqual({k.view for k in s.keypoints}, {"agentview", "wrist"})
            self.assertTrue(all(len(k.xy) == 6 for k in s.keypoints))
        for s, t in zip(states, tcps):
            self.assertEqual((t.parent_frame_id, t.child_frame_id), ("base", "tcp"))
            self.assertAlmostEqual(t.translation.x, s.state[0], places=5)
            q = t.rotation
            self.assertAlmostEqual(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, places=5)

    # -- (b) docs/mowam.proto is the stored descriptor --

    def test_the_proto_doc_matches_the_stored_descriptor(self):
        doc = parse_proto(PROTO_DOC.read_text())
        mowam = [ch for ch in self.channels.values() if self.schemas[ch.schema_id].name.startswith("mowam.")]
        self.assertTrue(mowam, "no mowam.* channels")
        blobs = {self.schemas[ch.schema_id].data for ch in mowam}
        self.assertEqual(len(blobs), 1, "every mowam.* channel stores the same descriptor")
        fds = descriptor_pb2.FileDescriptorSet.FromString(blobs.pop())
        syntax, stored = descriptor_messages(fds, "mowam")
        self.assertEqual(doc["package"], "mowam", "docs/mowam.proto: package")
        self.assertEqual(doc["syntax"], syntax or "proto2", "docs/mowam.proto: syntax")
        self.assertEqual(
            [m[0] for m in doc["messages"]], [m[0] for m in stored], "docs/mowam.proto: messages (names, order)"
        )
        for (name, doc_fields), (_, stored_fields) in zip(doc["messages"], stored):
            self.assertEqual(
                doc_fields,
                stored_fields,
                f"docs/mowam.proto: message {name} differs from the descriptor in the recording "
                "(src/record/proto.rs MESSAGES)",
            )
        self.assertEqual(doc["uncommented"], [], "docs/mowam.proto: every field has a comment (units, layout)")
        # And each mowam.* channel's schema names a message of it.
        for ch in mowam:
            self.assertIn(self.schemas[ch.schema_id].name[len("mowam.") :], [m[0] for m in stored], ch.topic)

    def test_the_parser_sees_a_drift(self):
        doc = PROTO_DOC.read_text()
        drifted = doc.replace("uint32 delay_steps = 15;", "uint64 delay_steps = 15;")
        self.assertNotEqual(doc, drifted, "docs/mowam.proto no longer has `uint32 delay_steps = 15;`")
        fields = dict(parse_proto(drifted)["messages"])["Chunk"]
        self.assertIn({"name": "delay_steps", "number": 15, "label": "optional", "type": "uint64"}, fields)
        with self.assertRaises(ValueError):
            parse_proto(doc.replace("uint64 step = 1;", "uint64 step = 1 [packed = true];"))

    # -- (c) Rerun's MCAP import --

    def test_rerun_imports_the_recording(self):
        rerun = VENV_BIN / "rerun"
        if not rerun.exists():
            rerun = Path(shutil.which("rerun") or "")
        self.assertTrue(rerun.is_file(), "no `rerun` CLI next to this Python: pip install -r models/requirements-test.txt")
        from rerun.chunk import RrdReader  # rerun-sdk 0.46

        rrd = self.dir / "run.rrd"
        p = subprocess.run(
            [str(rerun), "mcap", "convert", str(self.mcap), "-o", str(rrd)],
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        self.assertEqual(p.returncode, 0, f"rerun mcap convert failed:\n{p.stdout}\n{p.stderr}")
        self.assertIsNone(re.search(r"\bERROR\b", p.stderr), f"rerun mcap convert logged errors:\n{p.stderr}")
        store = RrdReader(rrd).store()
        archetypes = defaultdict(set)
        for col in store.schema().component_columns():
            if not col.is_static:
                archetypes[col.entity_path].add(col.archetype)
        rows = Counter()
        chunk_ids = []
        for chunk in store.stream():
            if chunk.is_static:
                continue
            rows[chunk.entity_path] += chunk.num_rows
            if chunk.entity_path == "/mowam/chunk":
                batch = chunk.to_record_batch()
                self.assertIn("mowam.Chunk:message", batch.schema.names)
                for cell in batch.column("mowam.Chunk:message").to_pylist():
                    chunk_ids.extend(m["chunk_id"] for m in cell)
        want = {
            "/mowam/camera/agentview": "rerun.archetypes.Image",
            "/mowam/camera/wrist": "rerun.archetypes.Image",
            "/mowam/chunk/input/agentview": "rerun.archetypes.Image",
            "/mowam/tcp": "rerun.archetypes.Transform3D",
            "/mowam/events": "rerun.archetypes.TextLog",
            "/mowam/chunk": "mowam.Chunk",
            "/mowam/action": "mowam.Action",
            "/mowam/observation/state": "mowam.ObservationState",
        }
        for entity, archetype in want.items():
            self.assertIn(archetype, archetypes.get(entity, set()), f"Rerun: {entity} has {archetypes.get(entity)}")
        counts = Counter(m[0] for m in self.messages)
        for entity in want:
            self.assertEqual(rows[entity], counts[entity], f"Rerun: rows of {entity} vs MCAP messages")
        self.assertEqual(chunk_ids, [c.chunk_id for c in self.on("/mowam/chunk")], "Rerun: mowam.Chunk messages")


if __name__ == "__main__":
    unittest.main()
