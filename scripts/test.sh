#!/usr/bin/env bash
# The project's test command (README, .ci/run): installs the pycocotools reference into
# .venv if it is missing, then runs the whole test suite in the release profile.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! .venv/bin/python -c "import pycocotools" >/dev/null 2>&1; then
    python3 -m venv .venv
    .venv/bin/pip install --quiet --disable-pip-version-check "numpy<3" "pycocotools==2.0.11"
fi
export D3G_PYTHON="$PWD/.venv/bin/python"
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}" CANDLE_NUM_THREADS="${CANDLE_NUM_THREADS:-1}"
cargo test --release --workspace "$@"
