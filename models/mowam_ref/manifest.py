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


def _flat_numbers(values) -> list:
    """A flat list of numbers, or a list of rows (e.g. [Vm][10]) flattened row by row."""
    out = []
    for x in values:
        out.extend(_flat_numbers(x) if isinstance(x, (list, tuple)) else [x])
    return out


def motion_normalisers(offset, scale, views: int) -> tuple[list, list, bool]:
    """`[motion] offset` and `scale` as the manifest writes them, and whether they are per view.

    Each is 10 numbers shared by every motion view or Vm x 10, view by view (numbers
    10v..10v+9 are view v's; nested [Vm][10] is accepted too). Both keys get one form
    (docs/bundle-format.md): 10 numbers when every view's offsets and scales are the same
    (always for Vm = 1, so a one-view bundle reads as before per-view scales), else Vm x 10,
    a shared key repeated per view. Any other length is a ValueError naming the key."""
    rows = {}
    for key, values in (("offset", offset), ("scale", scale)):
        flat = _flat_numbers(values)
        if len(flat) == 10:
            rows[key] = [flat] * views
        elif len(flat) == 10 * views:
            rows[key] = [flat[10 * i : 10 * i + 10] for i in range(views)]
        else:
            per_view = f" or {10 * views} (10 per view, {views} views)" if views > 1 else " (one motion view)"
            raise ValueError(f"motion.{key} has {len(flat)} numbers; want 10{' (shared by every view)' if views > 1 else ''}{per_view}")
    if all(row == rows[key][0] for key in rows for row in rows[key]):
        return rows["offset"][0], rows["scale"][0], False
    return _flat_numbers(rows["offset"]), _flat_numbers(rows["scale"]), True


def bundle_sections(cfg, views: list[str], motion_views: list[str], normalisers: dict, sampler: dict, control: dict, instructions: list[dict], resize: str = DEFAULT_RESIZE) -> list[str]:
    """Manifest lines from `format` down to `[graphs]`, shared by both exporters.

    cfg: a ModelConfig; motion_views: the `[motion] views` names, in the graphs' Vm order
    (cfg.resolved_motion_views); normalisers: state/action/motion offset and scale lists; sampler:
    steps, shift, time_scale; control: rate_hz, execute; instructions: {text, file} entries;
    resize: how camera frames were fitted to height x width in training (RESIZE_MODES).
    The motion offset/scale are 10 numbers or Vm x 10 (view by view); see motion_normalisers.
    An action-only cfg (motion_views = 0) gets no [motion] table and no graphs.verifier, as
    the bundle contract requires; `motion_views` and the motion normalisers are then unused.
    """
    v = toml_value
    n = normalisers
    has_motion = cfg.motion_views > 0
    if has_motion and len(motion_views) != cfg.motion_views:
        raise ValueError(f"{len(motion_views)} motion view names for a model with motion_views = {cfg.motion_views}")
    if has_motion:
        # What the runtime refuses at load (docs/bundle-format.md, motion.views).
        for name in motion_views:
            if name not in views:
                raise ValueError(f"motion view {name!r} is not in observation.views {list(views)}")
        if len(set(motion_views)) != len(motion_views):
            raise ValueError(f"motion.views {list(motion_views)} names a view twice")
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
    ]
    if has_motion:
        offset, scale, per_view = motion_normalisers(n["motion_offset"], n["motion_scale"], cfg.motion_views)
        lines += [
            "[motion]",
            f"views = {v(motion_views)}",
            f"# pixels of the {cfg.width}x{cfg.height} view: [dc, ds, dr (per-step deltas), s, r]; pixels = model * scale + offset",
        ]
        # One view keeps the old lines byte for byte; with more, say which form follows.
        if per_view:
            lines.append(f"# per view: {cfg.motion_views} x 10 numbers, view by view in views order (10v..10v+9 are view v's)")
        elif cfg.motion_views > 1:
            lines.append(f"# shared: 10 numbers for all {cfg.motion_views} views")
        lines += [f"offset = {v(offset)}", f"scale = {v(scale)}", ""]
    lines += [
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
    ]
    if has_motion:
        lines.append('verifier = "verifier.onnx"')
    lines += ["", ""]
    return lines


def write_manifest(bundle: Path, text: str) -> None:
    """Writes manifest text plus the `[checksums]` of every file it names."""
    manifest = tomllib.loads(text)
    (Path(bundle) / MANIFEST).write_text(text + checksums_table(bundle, named_files(manifest)))
