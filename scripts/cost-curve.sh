#!/usr/bin/env bash
# The cost curve (paper Fig. 4) on this machine: chunk latency and peak memory against K for
# MoWAM, the action-only (Fast-WAM-like) baseline and a video-generating (Joint-WAM-style)
# variant of the same backbone, measured in one `mowam-run profile` run.
#
#   scripts/cost-curve.sh [--mini] [OUT_DIR] [extra profile flags, e.g. --provider cuda]
#
# Default: the three bundles are exported here with the same seeded random weights of the tiny
# preset (timing does not depend on training); MoWAM is the committed models/mowam-tiny's
# exporter output. Writes OUT_DIR/cost-curve.{json,svg,txt} (default models/results).
# --mini: the trained MoWAM-mini network (configs/mini.toml: conv stem, 16-pixel patches, both
# motion views): the committed models/mowam-mini-v3 and models/mowam-mini-nomotion, and the
# video-generating variant of configs/mini.toml exported here with seeded weights; writes
# OUT_DIR/cost-curve-mini.{json,svg,txt}.
# Needs the export env: scripts/setup.sh --export. Run it on a quiet machine: it is a benchmark.
set -euo pipefail
cd "$(dirname "$0")/.."
mini=0
if [ "${1:-}" = --mini ]; then mini=1; shift; fi
out=${1:-models/results}
shift || true
mkdir -p "$out"
[ -x .venv-export/bin/python ] || scripts/setup.sh --export
cargo build --release --bin mowam-run  # up to date: a no-op
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
if [ $mini = 1 ]; then
  name=cost-curve-mini
  mowam=models/mowam-mini-v3
  nomotion=models/mowam-mini-nomotion
  (cd models && ../.venv-export/bin/python -m mowam_ref.export_videogen --config configs/mini.toml --seed 0 --out "$work/videogen") \
    >"$work/export.log" 2>&1 || { cat "$work/export.log" >&2; exit 1; }
else
  name=cost-curve
  mowam=$work/mowam
  nomotion=$work/nomotion
  (
    cd models
    ../.venv-export/bin/python -m mowam_ref.export --preset tiny --seed 0 --out "$work/mowam" --name mowam-tiny
    ../.venv-export/bin/python -m mowam_ref.export --preset tiny --seed 0 --no-motion --out "$work/nomotion"
    ../.venv-export/bin/python -m mowam_ref.export_videogen --preset tiny --seed 0 --out "$work/videogen"
  ) >"$work/export.log" 2>&1 || { cat "$work/export.log" >&2; exit 1; }
fi
target/release/mowam-run profile --model "$mowam" --compare "$nomotion" --compare "$work/videogen" \
  --unverified -k 1,2,4,8,16,32 --iters 20 --warmup 3 --quiet \
  --json "$out/$name.json" --plot "$out/$name.svg" "$@" | tee "$out/$name.txt"
