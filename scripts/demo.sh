#!/usr/bin/env bash
# The main job: set up, build, then drive the built-in simulated arm in closed loop with the
# committed MoWAM-mini bundle (trained on the simulator) through ONNX Runtime (CPU) on its
# first task, "reach the red cube": 3 episodes of 6 s in real time, 4 candidates picked by the
# verifier, inpainted chunk transitions; each episode ends with the task's success test.
# Extra arguments go to `mowam-run run`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --quiet --bin mowam-run
exec target/release/mowam-run run --model models/mowam-mini --candidates 4 --episodes 3 --duration 6 "$@"
