"""Reading the bundle manifest and writing its TOML (stdlib only).

tomllib reads; there is no TOML writer in the stdlib and the project adds no dependency, so
the few value kinds a manifest uses (strings, numbers, booleans, flat arrays) are written
here, and `[checksums]` is rewritten textually so comments elsewhere survive.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from pathlib import Path

MANIFEST = "mowam.toml"

# `observation.resize`: how a camera frame is fitted to the bundle's image size (optional
# key; a bundle without it means "stretch"). docs/bundle-format.md gives the exact rules.
RESIZE_MODES = ("stretch", "crop", "pad")
DEFAULT_RESIZE = "stretch"


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_manifest(bundle: Path) -> dict:
    with open(Path(bundle) / MANIFEST, "rb") as f:
        return tomllib.load(f)


def check_resize(value) -> str:
    """`value` if it is a resize mode, else ValueError naming the key and the choices."""
    if not isinstance(value, str) or value not in RESIZE_MODES:
        raise ValueError(
            f"observation.resize is {value!r}; it must be one of \"stretch\" (the default), \"crop\" or \"pad\""
        )
    return value


def observation_resize(manifest: dict) -> str:
    """The manifest's `observation.resize`, "stretch" when absent (bundles older than the key)."""
    return check_resize(manifest.get("observation", {}).get("resize", DEFAULT_RESIZE))


def named_files(manifest: dict) -> list[str]:
    """Every file the manifest names (graphs, then instruction files), bundle-relative."""
    files = [f for f in manifest.get("graphs", {}).values() if isinstance(f, str)]
    files += [i["file"] for i in manifest.get("language", {}).get("instructions", [])]
    return files


def toml_value(value) -> str:
    """One TOML value: str, bool, int, float or a flat list of those."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        # JSON string escapes are a subset of TOML basic-string escapes.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"manifest values must be finite, got {value}")
        return repr(value)  # shortest round-trip form; always has '.' or 'e'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def checksums_table(bundle: Path, files: list[str]) -> str:
    """The `[checksums]` table for `files`, hashed from disk."""
    lines = ["[checksums]"]
    lines += [f"{toml_key(f)} = {toml_value(sha256_file(Path(bundle) / f))}" for f in files]
    return "\n".join(lines) + "\n"


_CHECKSUMS_HEADER = re.compile(r"^\[checksums\][ \t]*(#.*)?$", re.MULTILINE)
_TABLE_HEADER = re.compile(r"^[ \t]*\[", re.MULTILINE)


def replace_checksums(text: str, table: str) -> str:
    """Swap the `[checksums]` table in manifest text (appending it when absent)."""
    start = _CHECKSUMS_HEADER.search(text)
    if start is None:
        return text.rstrip("\n") + "\n\n" + table
    end = _TABLE_HEADER.search(text, start.end())
    tail = text[end.start() :] if end else ""
    return text[: start.start()] + table + ("\n" + tail if tail else "")


def rewrite_checksums(bundle: Path, extra: list[str] = ()) -> None:
    """Re-hash every file already in `[checksums]` plus `extra`, in place."""
    bundle = Path(bundle)
    manifest = read_manifest(bundle)
    files = list(manifest.get("checksums", {}).keys())
    files += [f for f in extra if f not in files]
    path = bundle / MANIFEST
    path.write_text(replace_checksums(path.read_text(), checksums_table(bundle, files)))


def bundle_sections(cfg, views: list[str], motion_views: list[str], normalisers: dict, sampler: dict, control: dict, instructions: list[dict], resize: str = DEFAULT_RESIZE) -> list[str]:
    """Manifest lines from `format` down to `[graphs]`, shared by both exporters.

    cfg: a ModelConfig; normalisers: state/action/motion offset and scale lists; sampler:
    steps, shift, time_scale; control: rate_hz, execute; instructions: {text, file} entries;
    resize: how camera frames were fitted to height x width in training (RESIZE_MODES).
    """
    v = toml_value
    n = normalisers
    lines = [
        "[observation]",
        f"views = {v(views)}",
        f"height = {cfg.height}",
        f"width = {cfg.width}",
        f"state_dim = {cfg.state_dim}",
        "# tcp xyz (m, base frame), tcp axis-angle (rad), finger positions (m); model state = (raw - offset) / scale",
        f"state_offset = {v(n['state_offset'])}",
        f"state_scale = {v(n['state_scale'])}",
        "# how a camera frame is fitted to height x width: stretch | crop | pad (docs/bundle-format.md)",
        f"resize = {v(check_resize(resize))}",
        "",
        "[language]",
        f"tokens = {cfg.lang_tokens}",
        f"dim = {cfg.lang_dim}",
    ]
    for entry in instructions:
        lines += ["", "[[language.instructions]]", f"text = {v(entry['text'])}", f"file = {v(entry['file'])}"]
    lines += [
        "",
        "[action]",
        f"dim = {cfg.action_dim}",
        f"horizon = {cfg.horizon}",
        "# delta tcp xyz (m), delta axis-angle (rad), gripper (-1 open, 1 close); raw = model * scale + offset",
        f"offset = {v(n['action_offset'])}",
        f"scale = {v(n['action_scale'])}",
        "",
        "[motion]",
        f"views = {v(motion_views)}",
        f"# pixels of the {cfg.width}x{cfg.height} view: [dc, ds, dr (per-step deltas), s, r]; pixels = model * scale + offset",
        f"offset = {v(n['motion_offset'])}",
        f"scale = {v(n['motion_scale'])}",
        "",
        "[sampler]",
        f"steps = {int(sampler['steps'])}",
        f"shift = {v(float(sampler['shift']))}",
        f"time_scale = {v(float(sampler['time_scale']))}",
        "",
        "[control]",
        f"rate_hz = {v(float(control['rate_hz']))}",
        f"execute = {int(control['execute'])}",
        "",
        "[graphs]",
        'encoder = "encoder.onnx"',
        'denoiser = "denoiser.onnx"',
        'verifier = "verifier.onnx"',
        "",
        "",
    ]
    return lines


def write_manifest(bundle: Path, text: str) -> None:
    """Writes manifest text plus the `[checksums]` of every file it names."""
    manifest = tomllib.loads(text)
    (Path(bundle) / MANIFEST).write_text(text + checksums_table(bundle, named_files(manifest)))
