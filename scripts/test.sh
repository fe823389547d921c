#!/usr/bin/env bash
# Runs every test: set-up, the Rust workspace tests (including the parity test against the
# Python reference sampler), and the Python tooling tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# With the GStreamer camera source (its packages come from setup.sh); the doc tests take the
# same features, so the library is built once.
cargo test --workspace --all-targets --features mowam/gstreamer
cargo test --workspace --doc --features mowam/gstreamer
(cd models && ../.venv/bin/python -m unittest discover -s tests)
# The LeRobot export through LeRobot's own reader needs torch: it runs where the export env
# exists (scripts/setup.sh --export; CI's setup makes only .venv, so there it is skipped above).
if [ -x .venv-export/bin/python ] && .venv-export/bin/python -c 'import ledataset' 2>/dev/null; then
  (cd models && ../.venv-export/bin/python -m unittest discover -s tests -p test_lerobot_export.py)
fi
