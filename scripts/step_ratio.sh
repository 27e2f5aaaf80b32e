#!/usr/bin/env bash
# The training step of `d3g train` against the PyTorch reference (scripts/torch_reference_detr.py)
# on the same manifest and machine, in interleaved rounds (docs/benchmarks.md, "Training step"):
#
#   scripts/step_ratio.sh ROUNDS STEPS [d3g train flags...]
#
# Each round runs `d3g train --stop-after STEPS` (phase 1, the flags given, e.g. --config) and
# then the reference for STEPS steps (TH=2, and STRIDE / O2M from the environment), and
# prints both medians of the per-step times of the last 150 steps (the reference's own
# report; STEPS a multiple of 150, at least 300) and their ratio.
# Needs target/release/d3g, the synthetic cache ($D3G_CACHE, made by the first `d3g train`)
# and $TORCH_PYTHON (a python with torch, scipy, numpy and pillow). Not used by the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=$1 steps=$2; shift 2
py=${TORCH_PYTHON:?set TORCH_PYTHON to a python with torch}
cache=${D3G_CACHE:-$HOME/.cache/d3g}
manifest=$(dirname "$(ls "$cache"/synth-v1/*/manifest.json | head -1)")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
export RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1
for r in $(seq 1 "$rounds"); do
    rm -rf "$work/run"
    target/release/d3g train --stop-after "$steps" --out "$work/run" "$@" >/dev/null 2>&1
    ours=$(python3 - "$work/run/metrics.jsonl" <<'PY'
import json, statistics, sys
steps = [json.loads(l) for l in open(sys.argv[1])]
t = [s["elapsed_s"] for s in steps if s.get("kind") == "step"]
last = t[-151:]
print(statistics.median(b - a for a, b in zip(last, last[1:])))
PY
)
    theirs=$(TH=2 STOP="$steps" "$py" scripts/torch_reference_detr.py "$manifest" 3600 "$work/ref.jsonl" \
        | python3 -c "import sys,re; print([float(m) for m in re.findall(r'last 150: ([0-9.]+)', sys.stdin.read())][-1])")
    python3 -c "print(f'round $r: d3g {$ours:.4f} s, PyTorch {$theirs:.4f} s, ratio {$ours/$theirs:.2f}')"
done
