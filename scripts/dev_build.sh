#!/usr/bin/env bash
# Developer build without installing: compile the extension and copy it into python/o2vmap/,
# then `PYTHONPATH=python python3 -m pytest` uses this tree. Honors CARGO_TARGET_DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYO3_PYTHON="${PYO3_PYTHON:-python3}"
cargo build --release -p o2v_py
target="${CARGO_TARGET_DIR:-target}"
suffix="$("$PYO3_PYTHON" -c 'import sysconfig; print(sysconfig.get_config_var("EXT_SUFFIX"))')"
cp "$target/release/lib_core.so" "python/o2vmap/_core$suffix"
echo "built python/o2vmap/_core$suffix"
