#!/usr/bin/env bash
# Run every test: cargo tests of the Rust workspace (unit, property, doc tests) and the pytest suite.
# Slow benchmarks are not part of this run (see `o2vmap bench --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --exclude o2v_py --release
python3 -m pytest -q "$@"
