#!/usr/bin/env bash
# Runs every test: set-up, the Rust workspace tests (including the parity test against the
# Python reference sampler), and the Python tooling tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo test --workspace --all-targets
cargo test --workspace --doc
(cd models && ../.venv/bin/python -m unittest discover -s tests)
