"""A small Foxglove WebSocket client for mowam's live view (`mowam-run run --live`), used by the
tests as a stand-in for the Foxglove app.

    python models/tests/live_client.py ws://127.0.0.1:8765 [--count N --topic T] [--show T]...
                                       [--slow SECONDS] [--interval S] [--timeout S]

It connects with subprotocol `foxglove.sdk.v1`, subscribes to every advertised channel (and to
channels advertised later), decodes each protobuf message with the descriptor its channel
advertised, and prints one JSON object per line to stdout (flushed):

    {"event": "connected", "url": ..., "subprotocol": ..., "server": ...}
    {"event": "subscribed", "topic": ..., "channel": C, "subscription": S, "schema": ...}
    {"event": "resubscribed", "topic": ..., ...}   the server did not know the channel yet: asked again
    {"event": "message", "topic": ..., "log_time": NS, "message": {...}}   (topics given by --show)
    {"event": "counts", "counts": {topic: n}, "bytes": B, "decode_errors": E}   (every --interval s)
    {"event": "error", ...}        a message that does not decode, a server status of level error
    {"event": "status", ...}       other server status messages
    {"event": "closed", "code": ..., "reason": ...}    the server closed the connection
    {"event": "done", "topic": T, "count": N}          --count messages of --topic arrived

It runs until killed (SIGTERM/SIGINT: a last "counts" line), until the server closes the
connection (exit 0; 3 when --count was not reached), until --count messages of --topic have
arrived (exit 0) or until --timeout seconds (exit 2). `--slow S` sleeps S seconds after each
frame read and keeps the client's receive queue short: a stalled viewer, whose socket the server
sees fill up.

Wire format (foxglove crate 0.30, src/protocol/v1 and src/protocol/common/server): text frames
are JSON with an "op" (`serverInfo`, `advertise` {channels: [{id, topic, encoding, schemaName,
schema, schemaEncoding}]} with the schema base64 for binary encodings, `unadvertise`
{channelIds}, `status`); the client sends {"op": "subscribe", "subscriptions": [{"id", "channelId"}]};
binary frames are opcode 0x01 (message data), u32 LE subscription id, u64 LE log time (ns),
then the message.
"""

from __future__ import annotations

import argparse
import base64
import json
import re
import signal
import struct
import sys
import time

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


def emit(event: str, **fields) -> None:
    print(json.dumps({"event": event, **fields}, allow_nan=True), flush=True)


def message_class(schema_name: str, schema: bytes):
    """The protobuf class of `schema_name` from a serialized FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    added, pending = set(), list(fds.file)
    # Add files once their dependencies are in the pool (the set need not be ordered).
    while pending:
        ready = [f for f in pending if all(d in added for d in f.dependency)]
        if not ready:
            missing = sorted({d for f in pending for d in f.dependency} - added)
            raise ValueError(f"{schema_name}: the descriptor set lacks {missing}")
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class Client:
    def __init__(self, args):
        self.args = args
        self.channels = {}  # channel id -> (topic, class or None, schema name)
        self.subscriptions = {}  # subscription id -> channel id
        self.next_sub = 1
        self.counts = {}
        self.bytes = 0
        self.decode_errors = 0
        self.retries = 0
        self.stop = False

    def counts_line(self) -> None:
        emit("counts", counts=dict(sorted(self.counts.items())), bytes=self.bytes, decode_errors=self.decode_errors)

    def on_advertise(self, ws, channels) -> None:
        subs = []
        for ch in channels:
            cid = ch["id"]
            if cid in self.channels:
                continue
            cls, error = None, None
            if ch.get("encoding") == "protobuf":
                try:
                    schema = base64.b64decode(ch.get("schema", ""))
                    cls = message_class(ch["schemaName"], schema)
                except Exception as e:  # noqa: BLE001 - reported, the channel is still counted
                    error = f"{type(e).__name__}: {e}"
            else:
                error = f"encoding {ch.get('encoding')!r} is not decoded here"
            self.channels[cid] = (ch["topic"], cls, ch.get("schemaName", ""))
            if error:
                emit("error", topic=ch["topic"], channel=cid, what="schema", reason=error)
            sid = self.next_sub
            self.next_sub += 1
            self.subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        if subs:
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            for s in subs:
                topic, _, schema = self.channels[s["channelId"]]
                emit("subscribed", topic=topic, channel=s["channelId"], subscription=s["id"], schema=schema)

    def on_text(self, ws, text: str) -> None:
        msg = json.loads(text)
        op = msg.get("op")
        if op == "serverInfo":
            emit("server_info", name=msg.get("name"), capabilities=msg.get("capabilities", []))
        elif op == "advertise":
            self.on_advertise(ws, msg.get("channels", []))
        elif op == "unadvertise":
            for cid in msg.get("channelIds", []):
                self.channels.pop(cid, None)
                for sid in [s for s, c in self.subscriptions.items() if c == cid]:
                    del self.subscriptions[sid]
        elif op == "status":
            # The foxglove crate (0.30) queues a channel's advertisement before it records the
            # channel as advertised to this client, so a subscription sent at once can be refused
            # as unknown (channels mowam creates while a client is connected). Ask again.
            m = re.match(r"Unknown channel ID: (\d+)", msg.get("message", ""))
            if m and int(m.group(1)) in self.channels and self.retries < 50:
                self.retries += 1
                self.resubscribe(ws, int(m.group(1)))
                return
            # Levels: 0 info, 1 warning, 2 error.
            emit("error" if msg.get("level") == 2 else "status", what="status", level=msg.get("level"),
                 message=msg.get("message"))  # fmt: skip

    def resubscribe(self, ws, cid: int) -> None:
        for sid in [s for s, c in self.subscriptions.items() if c == cid]:
            del self.subscriptions[sid]
        time.sleep(0.02)
        sid = self.next_sub
        self.next_sub += 1
        self.subscriptions[sid] = cid
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": cid}]}))
        emit("resubscribed", topic=self.channels[cid][0], channel=cid, subscription=sid)

    def on_binary(self, data: bytes) -> bool:
        """Handles one binary frame; True when --count messages of --topic have arrived."""
        if not data or data[0] != MESSAGE_DATA or len(data) < 13:
            return False
        sid, log_time = struct.unpack_from("<IQ", data, 1)
        payload = data[13:]
        cid = self.subscriptions.get(sid)
        if cid is None or cid not in self.channels:
            return False
        topic, cls, schema = self.channels[cid]
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.bytes += len(payload)
        if cls is not None:
            try:
                decoded = cls.FromString(payload)
            except Exception as e:  # noqa: BLE001 - reported and counted
                self.decode_errors += 1
                emit("error", topic=topic, what="decode", schema=schema, reason=f"{type(e).__name__}: {e}")
                decoded = None
            if decoded is not None and topic in self.args.show:
                body = json_format.MessageToDict(decoded, preserving_proto_field_name=True)
                emit("message", topic=topic, log_time=log_time, message=body)
        a = self.args
        return a.count is not None and topic == a.topic and self.counts[topic] >= a.count

    def run(self) -> int:
        a = self.args
        # A stalled viewer keeps its receive queue short, so that its socket (and the server's
        # queue for it) fills instead of this process's memory.
        max_queue = 1 if a.slow else 256
        deadline = time.monotonic() + a.timeout if a.timeout else None
        with connect(a.url, subprotocols=[SUBPROTOCOL], max_size=None, max_queue=max_queue,
                     open_timeout=10) as ws:  # fmt: skip
            emit("connected", url=a.url, subprotocol=ws.subprotocol)
            next_counts = time.monotonic() + a.interval
            while not self.stop:
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    self.counts_line()
                    emit("timeout", seconds=a.timeout)
                    return 2
                wait = max(0.0, min(next_counts, deadline or next_counts) - now)
                try:
                    frame = ws.recv(timeout=wait)
                except TimeoutError:
                    frame = None
                except ConnectionClosed as e:
                    self.counts_line()
                    rcvd = e.rcvd
                    emit("closed", code=rcvd.code if rcvd else None, reason=rcvd.reason if rcvd else "")
                    return 3 if a.count is not None else 0
                if isinstance(frame, str):
                    self.on_text(ws, frame)
                elif isinstance(frame, bytes):
                    if self.on_binary(frame):
                        self.counts_line()
                        emit("done", topic=a.topic, count=self.counts[a.topic])
                        return 0
                    if a.slow:
                        time.sleep(a.slow)
                if time.monotonic() >= next_counts:
                    self.counts_line()
                    next_counts = time.monotonic() + a.interval
        self.counts_line()
        return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("url", help="ws://HOST:PORT of `mowam-run run --live`")
    p.add_argument("--count", type=int, help="exit after this many messages of --topic")
    p.add_argument("--topic", help="the topic --count counts")
    p.add_argument("--show", action="append", default=[], help="print every decoded message of this topic")
    p.add_argument("--slow", type=float, default=0.0, help="sleep this long after each frame (a stalled viewer)")
    p.add_argument("--interval", type=float, default=1.0, help="seconds between counts lines")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this long (0: never)")
    args = p.parse_args(argv)
    if (args.count is None) != (args.topic is None):
        p.error("--count and --topic go together")
    client = Client(args)

    def stop(*_):
        client.stop = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        return client.run()
    except KeyboardInterrupt:
        client.counts_line()
        return 0
    except OSError as e:
        emit("error", what="connect", reason=f"{type(e).__name__}: {e}")
        return 1


if __name__ == "__main__":
    sys.exit(main())
