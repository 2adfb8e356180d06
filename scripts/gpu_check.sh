#!/usr/bin/env bash
# The GPU check: the `paper` preset end to end on CUDA (field, SAM/MobileSAM, CLIP; random CLIP weights when none are
# found locally), printing ONE JSON line: fps with perception, seconds per stage, GPU memory peak, device name
# (o2vmap.bench.gpu). Without CUDA it prints {"cuda": false, "reason": ...} and exits with 2: no figure is made up.
#
#   bash scripts/gpu_check.sh [--frames 30] [--sam-checkpoint sam_vit_b_01ec64.pth] [--device cuda:0]
#
# Exit status: 0 measured on the device, 1 a part did not run on the device (see "devices") or the run failed,
# 2 no CUDA. Frames: the 7-Scenes kitchen under $O2V_DATA when present, else the built-in tabletop simulator.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
# the JSON line is the last line of stdout; the models' log lines go to stderr
exec python3 -m o2vmap.bench.gpu "$@"
