#!/usr/bin/env bash
# The main job: set up, build, then run the committed tiny MoWAM bundle through ONNX Runtime on
# a sample observation, with 4 candidates picked by the verifier.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --quiet --bin mowam-run
bin=target/release/mowam-run
$bin inspect --model models/mowam-tiny | head -12
echo
$bin infer --model models/mowam-tiny --obs models/samples/mowam-tiny-obs.npz \
  --instruction "pick up the red cube" --candidates 4 --seed 7 \
  --out target/demo/mowam-tiny-out.npz "$@"
