#!/usr/bin/env bash
# The daemon figures of results/daemon.md: encoder throughput at three Q, and the demo.
# Run alone on the machine (other load skews every figure); about 10 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-.venv/bin/python}
for q in 20 50 100; do
  "$py" benchmarks/encoder_throughput.py --q "$q" --frames 300 --rates 10,15,20,25,30,40,50,60 > /dev/null
done
# The demo's meshes and logs go to a scratch folder; only the summaries are kept.
scratch=$(mktemp -d)
mkdir -p results/demo
for run in "30 20" "30 5" "15 20"; do
  set -- $run
  "$py" -m surfpatch demo --frames 600 --fps "$1" --q "$2" --out "$scratch/q$2_$1fps" --json \
    > "results/demo/q$2_$1fps.json" || true      # exit 1 = frames were lost: still a figure
done
