#!/usr/bin/env bash
# The daemon figures of results/daemon.md and results/pipeline.md: the pipeline in steady
# state (compact 1 mm, both worker kinds), the paper profile's highest sustained rates,
# and the demo.  Run alone on the machine (other load skews every figure); about 35 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-.venv/bin/python}
"$py" -m benchmarks.pipeline > /dev/null                       # results/pipeline.{json,md}
for q in 20 50 100; do                                          # results/pipeline_paper_q*.{json,md}
  "$py" -m benchmarks.pipeline --profile paper --q "$q" --rates "" --pipeline-rates "" --kinds threads \
    --sweep 10,15,20,25,30,40,50,60,90 --sweep-frames 300 --out "results/pipeline_paper_q$q.json" > /dev/null
done
# The demo's meshes and logs go to a scratch folder; only the summaries are kept.
scratch=$(mktemp -d)
mkdir -p results/demo
for run in "150 30" "1800 30" "1800 60"; do
  set -- $run
  "$py" -m surfpatch demo --frames "$1" --fps "$2" --out "$scratch/compact_$1_$2" --json \
    > "results/demo/compact_1mm_$2fps_$1frames.json" || true   # exit 1 = frames were lost: still a figure
done
"$py" -m surfpatch demo --frames 600 --fps 30 --profile paper --q 20 --out "$scratch/paper" --json \
  > results/demo/paper_q20_30fps_600frames.json || true
