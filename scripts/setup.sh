#!/usr/bin/env bash
# One-time (idempotent) set-up: a project-local Python env with ONNX Runtime, and the
# ONNX Runtime shared library linked where mowam-run looks for it (.ort/lib).
#   scripts/setup.sh            test/runtime env (.venv: onnxruntime, numpy, onnx)
#   scripts/setup.sh --export   also the exporter env (.venv-export: torch, onnxscript)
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

make_venv .venv models/requirements-test.txt
if [ "$want_export" = 1 ]; then
  make_venv .venv-export models/requirements-export.txt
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
