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
