#!/usr/bin/env bash
# The main job: set up, build, then drive the built-in simulated arm in closed loop with the
# committed tiny MoWAM bundle through ONNX Runtime (CPU), 4 candidates picked by the verifier,
# inpainted chunk transitions, for 10 s of real time. Extra arguments go to `mowam-run run`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --quiet --bin mowam-run
exec target/release/mowam-run run --model models/mowam-tiny --candidates 4 --duration 10 "$@"
