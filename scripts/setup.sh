#!/usr/bin/env bash
# One-time (idempotent) set-up: a project-local Python env with ONNX Runtime, the ONNX Runtime
# shared library linked where mowam-run looks for it (.ort/lib), Debian's GStreamer
# development packages and test plugins for the `gstreamer` feature, and ffmpeg for
# `export-lerobot` / `collect --format lerobot` videos (installed when missing).
#   scripts/setup.sh            test/runtime env (.venv: onnxruntime, numpy, onnx)
#   scripts/setup.sh --export   also the exporter env (.venv-export: torch, onnxscript, and
#                               LeRobot's dataset reader for the export round-trip test)
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
want_export=0
for a in "$@"; do
  case "$a" in
    --export) want_export=1 ;;
    *) echo "setup.sh: unknown option $a" >&2; exit 2 ;;
  esac
done

make_venv() { # dir requirements
  local dir=$1 req=$2 stamp="$1/.mowam-req"
  if [ -x "$dir/bin/python" ] && [ -f "$stamp" ] && cmp -s "$stamp" "$req"; then
    return 0
  fi
  echo "setup: creating $dir from $req" >&2
  "$PY" -m venv "$dir"
  "$dir/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
  cp "$req" "$stamp"
}

add_reqs() { # dir requirements: exact pins installed into an existing env without resolving
  local dir=$1 req=$2 stamp="$1/.mowam-req-$(basename "$2")"
  if [ -f "$stamp" ] && cmp -s "$stamp" "$req"; then
    return 0
  fi
  echo "setup: adding $req to $dir" >&2
  "$dir/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -r "$req"
  cp "$req" "$stamp"
}

# GStreamer for the `gstreamer` feature (scripts/test.sh builds with it): the headers and
# pkg-config files the -sys crates link against, and the plugins tests/camera_gst.rs uses
# (videotestsrc, videoconvert, appsink: plugins-base; jpegenc: plugins-good).
# ffmpeg: the command-line encoder of the LeRobot export's videos (libx264rgb), and the
# FFmpeg libraries LeRobot's reader (torchcodec) decodes them with.
gst_packages=(pkg-config libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev
              gstreamer1.0-plugins-base gstreamer1.0-plugins-good ffmpeg)
missing=()
for p in "${gst_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if ! command -v apt-get >/dev/null; then
    echo "setup: install GStreamer 1.x development files and plugins, and ffmpeg (${missing[*]})" >&2
    exit 1
  fi
  sudo=()
  [ "$(id -u)" = 0 ] || sudo=(sudo)
  echo "setup: installing ${missing[*]}" >&2
  "${sudo[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq --no-install-recommends \
    "${missing[@]}" >/dev/null
fi

make_venv .venv models/requirements-test.txt
if [ "$want_export" = 1 ]; then
  make_venv .venv-export models/requirements-export.txt
  add_reqs .venv-export models/requirements-lerobot.txt
fi

lib=$(.venv/bin/python - <<'PY'
import glob, os, onnxruntime
capi = os.path.join(os.path.dirname(onnxruntime.__file__), "capi")
libs = sorted(glob.glob(os.path.join(capi, "libonnxruntime.so*")))
print(libs[-1] if libs else "")
PY
)
if [ -z "$lib" ]; then
  echo "setup: the onnxruntime wheel has no libonnxruntime.so in onnxruntime/capi" >&2
  exit 1
fi
mkdir -p .ort/lib
ln -sf "$(realpath "$lib")" .ort/lib/libonnxruntime.so
echo "setup: ONNX Runtime $(.venv/bin/python -c 'import onnxruntime; print(onnxruntime.__version__)') -> .ort/lib/libonnxruntime.so" >&2
