"""openpi's remote-policy wire protocol (WebSocket + msgpack-numpy), in Python.

    python -m mowam_ref.openpi_wire infer --url ws://HOST:PORT --obs OBS.npz --instruction TEXT
        [--seed N] [--candidates K] [--noise NOISE.npz] [--api-key-file F] [--views v1,v2]
        --out OUT.npz
    python -m mowam_ref.openpi_wire serve-actions --port P [--host 127.0.0.1] [--horizon 32]
        [--action-dim 7] [--api-key-file F] [--delay-ms D]

The contract is docs/remote-policy.md. This module exists so that the Rust side
(`mowam-run serve`, `mowam-run run --policy remote:...`) can be checked against an
independent implementation of both ends:

- `packb` / `unpackb`: the msgpack-numpy codec, byte-compatible with openpi's client.
- `Client`: a synchronous client, what a Python robot script would use against `mowam-run serve`.
- `infer`: one request from the same files as `mowam-run infer`, written in the same layout.
- `serve-actions`: a server that is *not* mowam (plain openpi metadata, only `actions` in the
  reply), with a scripted reaching controller, to test the robot side's openpi fallback.
"""

from __future__ import annotations

import argparse
import hmac
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from http import HTTPStatus
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.http11 import Request, Response
from websockets.sync.client import connect
from websockets.sync.server import Server, ServerConnection, serve

from .npz import write_npz

# Array element kinds the codec carries: bool, signed/unsigned int, float. Anything else
# (object, str, void, datetime; complex, which no peer reads) is refused both ways.
_KINDS = "biuf"
_NDARRAY, _NPGENERIC = "__ndarray__", "__npgeneric__"
MAX_MESSAGE_BYTES = 64 << 20  # serve-actions' frame limit, the same default as `mowam-run serve`

# ---------------------------------------------------------------------------------------------
# codec


def _encode(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars become marker maps with bin keys.

    Keys are `bytes` so that msgpack writes them as bin, exactly as openpi's client does; a
    peer that compares raw bytes (the doc's worked example) sees the same message.
    """
    if isinstance(obj, np.ndarray):
        arr = np.asarray(obj)
        if arr.dtype.kind not in _KINDS:
            raise TypeError(f"cannot send a numpy array of dtype {arr.dtype} (only bool, int, float)")
        if arr.dtype.byteorder == ">":  # the wire is little-endian in practice; keep it so
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        return {
            b"__ndarray__": True,
            b"data": arr.tobytes(order="C"),
            b"dtype": arr.dtype.str,
            b"shape": list(arr.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _KINDS:
            raise TypeError(f"cannot send a numpy scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    # strict_types hands subclasses of the plain types here (that is what makes np.float64, a
    # float subclass, arrive above and be tagged); the rest go as their base type.
    if isinstance(obj, (list, tuple)):
        return list(obj)
    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, str):
        return str.__str__(obj)
    for base in (int, float, bytes):
        if isinstance(obj, base):
            return base(obj)
    raise TypeError(f"cannot send a {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """msgpack bytes of `obj`, numpy arrays and scalars in openpi's encoding."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True, strict_types=True)


def _dtype(value: Any) -> np.dtype:
    if not isinstance(value, str):
        raise ValueError(f"array dtype must be a str such as '<f4', got {value!r}")
    try:
        dtype = np.dtype(value)
    except TypeError as e:
        raise ValueError(f"unknown array dtype {value!r}") from e
    if dtype.kind not in _KINDS:
        raise ValueError(f"array dtype {value!r} is not supported (only bool, int, float)")
    return dtype


def _decode_map(m: dict) -> Any:
    """msgpack `object_hook`: marker maps back to numpy; marker keys may be bin or str."""
    if not any(k in m for k in (b"__ndarray__", _NDARRAY, b"__npgeneric__", _NPGENERIC)):
        return m
    m = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k: v for k, v in m.items()}
    if m.get("zlib"):
        raise ValueError("compressed arrays are not supported")
    dtype = _dtype(m.get("dtype"))
    if m.get(_NPGENERIC):
        return dtype.type(m.get("data"))
    data, shape = m.get("data"), m.get("shape")
    if not isinstance(data, bytes):
        raise ValueError("array `data` must be bin")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ValueError(f"array `shape` must be a list of non-negative ints, got {shape!r}")
    want = math.prod(shape) * dtype.itemsize
    if len(data) != want:
        raise ValueError(f"array of shape {shape} and dtype {dtype.str} needs {want} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def unpackb(data: bytes) -> Any:
    """The object of msgpack bytes, marker maps as numpy. Arrays are read-only views of `data`."""
    return msgpack.unpackb(data, object_hook=_decode_map, raw=False)


# ---------------------------------------------------------------------------------------------
# client


class Refused(RuntimeError):
    """The server answered the upgrade with an HTTP error (401 wrong key, 503 full, ...)."""

    def __init__(self, url: str, status: int, body: str):
        super().__init__(f"{url} refused the connection: HTTP {status}: {body}")
        self.status, self.body = status, body


class Client:
    """One connection to an openpi-protocol server (`mowam-run serve`, openpi's own, ...).

    Blocking and single-request, as the protocol is: `infer` sends one observation and waits
    for its reply. A refused upgrade raises `Refused` (a RuntimeError) and a text frame (the
    server's error, after which it closes) RuntimeError, both with the server's words.
    `ws` is the websockets connection, for its close code.
    """

    def __init__(self, url: str, api_key: str | None = None, timeout: float = 10.0):
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.timeout = timeout
        try:
            # No compression (the spec has none) and no frame cap: images are big and the
            # server is trusted. No proxy: a lab URL must not go through $HTTP_PROXY.
            self.ws = connect(
                url,
                additional_headers=headers,
                compression=None,
                max_size=None,
                proxy=None,
                open_timeout=timeout,
                close_timeout=timeout,
                legacy=True,  # a plain connection that this object closes, not a reconnect loop
            )
        except InvalidStatus as e:
            body = (e.response.body or b"").decode("utf-8", "replace").strip()
            raise Refused(url, e.response.status_code, body) from None
        self.metadata: dict = self._recv("the metadata")

    def _recv(self, what: str) -> dict:
        try:
            message = self.ws.recv(timeout=self.timeout)
        except ConnectionClosed as e:
            raise RuntimeError(f"server closed the connection while waiting for {what}: {e}") from None
        except TimeoutError:
            self.ws.close()
            raise TimeoutError(f"{what} did not come within {self.timeout} s; connection closed") from None
        if isinstance(message, str):
            raise RuntimeError(f"server error: {message}")
        reply = unpackb(message)
        if not isinstance(reply, dict):
            raise RuntimeError(f"server sent a {type(reply).__name__} as {what}, not a map")
        return reply

    def infer(self, obs: dict) -> dict:
        """Sends one observation map and returns the server's reply map."""
        self.ws.send(packb(obs))
        return self._recv("the reply")

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_api_key(path: str | os.PathLike) -> str:
    """The shared secret in a key file: its text without surrounding whitespace (a trailing
    newline from `echo` is not part of the key)."""
    key = Path(path).read_text(encoding="utf-8").strip()
    if not key:
        raise ValueError(f"{path}: the API key file is empty")
    return key


# ---------------------------------------------------------------------------------------------
# infer CLI


def _float32(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
        raise RuntimeError(f"reply `{name}` must be a float array, got {type(value).__name__}")
    return value.astype(np.float32)


def reply_arrays(reply: dict) -> dict[str, np.ndarray]:
    """A reply's arrays under the names `mowam-run infer --out` uses; absent keys are left out
    (an openpi server sends only `actions`)."""
    if "actions" not in reply:
        raise RuntimeError(f"reply has no `actions` (keys: {sorted(reply)})")
    out = {"action": _float32(reply["actions"], "actions")}
    if "motion" in reply:
        out["motion"] = _float32(reply["motion"], "motion")
    if reply.get("scores") is not None:
        out["scores"] = _float32(reply["scores"], "scores")
    if "chosen" in reply:
        out["chosen"] = np.asarray(int(reply["chosen"]), dtype=np.int64)
    if "candidates_actions" in reply:
        out["candidates_action"] = _float32(reply["candidates_actions"], "candidates_actions")
    return out


def _write_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like `mowam-run infer --out`: the file appears whole or not at all."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    os.close(fd)
    try:
        write_npz(Path(tmp), **arrays)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def cmd_infer(args: argparse.Namespace) -> int:
    obs_file = np.load(args.obs)
    images, state = obs_file["images"], obs_file["state"]
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{args.obs}: `images` must be uint8 [V, H, W, 3], got {images.dtype} {list(images.shape)}")
    if state.dtype.kind != "f" or state.ndim != 1:
        raise ValueError(f"{args.obs}: `state` must be float [S], got {state.dtype} {list(state.shape)}")
    api_key = read_api_key(args.api_key_file) if args.api_key_file else None
    with Client(args.url, api_key=api_key, timeout=args.timeout) as client:
        views = args.views.split(",") if args.views else client.metadata.get("views")
        if not views:
            raise ValueError("the server's metadata has no `views`; name them with --views")
        if len(views) != len(images):
            raise ValueError(f"{args.obs} holds {len(images)} images but the views are {views}")
        obs: dict[str, Any] = {f"observation/{v}": images[i] for i, v in enumerate(views)}
        obs["observation/state"] = state.astype(np.float32)
        obs["prompt"] = args.instruction
        if args.seed is not None:
            obs["mowam/seed"] = args.seed
        if args.candidates is not None:
            obs["mowam/candidates"] = args.candidates
        if args.noise:
            noise = np.load(args.noise)
            obs["mowam/noise_action"] = noise["action"].astype(np.float32)
            obs["mowam/noise_motion"] = noise["motion"].astype(np.float32)
        reply = client.infer(obs)
    arrays = reply_arrays(reply)
    _write_atomic(Path(args.out), arrays)
    timing = reply.get("server_timing") or {}
    print("server_timing " + (" ".join(f"{k}={v:.3f}" for k, v in timing.items()) or "(none)"))
    print(f"wrote {args.out}: " + ", ".join(f"{k} {list(a.shape)}" for k, a in arrays.items()))
    return 0


# ---------------------------------------------------------------------------------------------
# serve-actions: an openpi server that is not mowam

TARGET = np.array([0.50, 0.00, 0.20])  # m, base frame: above the table centre
MAX_STEP = 0.002  # m per action row


def scripted_reach(state: np.ndarray, horizon: int, action_dim: int) -> np.ndarray:
    """float32 [horizon, action_dim] in the mini bundle's action space: the TCP moves from
    state[0:3] toward TARGET by at most MAX_STEP (Euclidean) per row, each row starting where
    the previous one ended; rotation deltas zero; the gripper (last column) -1, open."""
    actions = np.zeros((horizon, action_dim), dtype=np.float64)
    pos = np.asarray(state[:3], dtype=np.float64).copy()
    for row in actions:
        step = TARGET - pos
        norm = float(np.linalg.norm(step))
        if norm > MAX_STEP:
            step *= MAX_STEP / norm
        row[:3] = step
        pos += step
    actions[:, -1] = -1.0
    return actions.astype(np.float32)


def _observation_state(message: Any) -> np.ndarray:
    """The state of an observation, or ValueError with the reason a client should read."""
    if isinstance(message, str):
        raise ValueError("observations must be binary msgpack frames, not text")
    try:
        obs = unpackb(message)
    except Exception as e:  # msgpack raises several types; all mean the same to the client
        raise ValueError(f"observation is not valid msgpack-numpy: {e}") from None
    if not isinstance(obs, dict):
        raise ValueError(f"observation must be a map, got {type(obs).__name__}")
    state = obs.get("observation/state")
    if state is None:
        raise ValueError("observation has no `observation/state`")
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.ndim != 1 or len(state) < 3:
        got = f"{state.dtype} {list(state.shape)}" if isinstance(state, np.ndarray) else type(state).__name__
        raise ValueError(f"`observation/state` must be a float array [S] with S >= 3, got {got}")
    if not np.all(np.isfinite(state[:3])):
        raise ValueError("`observation/state` holds NaN or Inf")
    return state


def _close_reason(text: str) -> str:
    """A close frame's reason is at most 123 bytes of UTF-8."""
    return text.encode()[:123].decode("utf-8", "ignore")


def make_action_server(
    host: str = "127.0.0.1",
    port: int = 0,
    horizon: int = 32,
    action_dim: int = 7,
    api_key: str | None = None,
    delay_ms: float = 0.0,
) -> Server:
    """A listening (not yet serving) scripted-reach server; call `serve_forever()` on it and
    `shutdown()` from another thread. Split from the CLI so tests can run it in a thread."""
    if horizon < 1 or action_dim < 4:
        raise ValueError("horizon must be >= 1 and action_dim >= 4 (xyz, ..., gripper)")
    metadata = packb({"policy": "scripted-reach", "action_horizon": horizon})

    def process_request(conn: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return conn.respond(HTTPStatus.OK, "OK\n")
        if "websocket" not in request.headers.get("Upgrade", "").lower():
            if path == "/":
                return conn.respond(HTTPStatus.BAD_REQUEST, "this is a WebSocket endpoint; send an upgrade request\n")
            return conn.respond(HTTPStatus.NOT_FOUND, f"no such path: {path}\n")
        if api_key is not None:
            given = request.headers.get("Authorization")
            if given is None:
                return conn.respond(HTTPStatus.UNAUTHORIZED, "missing header: Authorization: Api-Key <key>\n")
            if not hmac.compare_digest(given.encode(), f"Api-Key {api_key}".encode()):
                return conn.respond(HTTPStatus.UNAUTHORIZED, "wrong API key\n")
        return None

    def handler(ws: ServerConnection) -> None:
        ws.send(metadata)
        try:
            for message in ws:
                start = time.perf_counter()
                try:
                    state = _observation_state(message)
                except ValueError as e:
                    ws.send(str(e))
                    ws.close(1008, _close_reason(str(e)))
                    return
                actions = scripted_reach(state, horizon, action_dim)
                if delay_ms > 0:
                    time.sleep(delay_ms / 1000)
                infer_ms = (time.perf_counter() - start) * 1000
                ws.send(packb({"actions": actions, "server_timing": {"infer_ms": infer_ms}}))
        except ConnectionClosed:
            pass  # the client went away; nothing to tell anyone

    return serve(
        handler,
        host,
        port,
        process_request=process_request,
        compression=None,
        max_size=MAX_MESSAGE_BYTES,
    )


def ws_url(server: Server) -> str:
    """ws://HOST:PORT of a listening server, with the port the OS chose for port 0."""
    host, port = server.socket.getsockname()[:2]
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def cmd_serve_actions(args: argparse.Namespace) -> int:
    api_key = read_api_key(args.api_key_file) if args.api_key_file else None
    server = make_action_server(args.host, args.port, args.horizon, args.action_dim, api_key, args.delay_ms)
    stopper: list[threading.Thread] = []

    def stop(signum: int, frame: object) -> None:
        # shutdown() waits for serve_forever() to return, so it cannot run in this thread.
        if not stopper:
            stopper.append(threading.Thread(target=server.shutdown))
            stopper[0].start()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(f"listening on {ws_url(server)}", flush=True)
    server.serve_forever()
    if stopper:
        stopper[0].join()
    return 0


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mowam_ref.openpi_wire", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    i = sub.add_parser("infer", help="send one observation, write the reply like `mowam-run infer --out`")
    i.add_argument("--url", required=True, help="ws://HOST:PORT")
    i.add_argument("--obs", required=True, help="npz: images uint8 [V,H,W,3], state float32 [S]")
    i.add_argument("--instruction", required=True)
    i.add_argument("--seed", type=int)
    i.add_argument("--candidates", type=int)
    i.add_argument("--noise", help="npz: action [K,H,A], motion [K,H,Vm,10]")
    i.add_argument("--api-key-file")
    i.add_argument("--views", help="comma-separated view names (default: the server metadata's)")
    i.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the server (default 30)")
    i.add_argument("--out", required=True)

    s = sub.add_parser("serve-actions", help="an openpi server with a scripted reaching controller")
    s.add_argument("--port", type=int, required=True, help="0 lets the OS choose (printed)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--horizon", type=int, default=32)
    s.add_argument("--action-dim", type=int, default=7)
    s.add_argument("--api-key-file")
    s.add_argument("--delay-ms", type=float, default=0.0, help="extra time before each reply")

    args = p.parse_args(argv)
    try:
        return cmd_infer(args) if args.command == "infer" else cmd_serve_actions(args)
    except (RuntimeError, TimeoutError, ValueError, OSError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
