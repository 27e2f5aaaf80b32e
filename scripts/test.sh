#!/usr/bin/env bash
# The project's test command (README, .ci/run): installs the pycocotools reference into
# .venv if it is missing, checks that no crate's modules depend on each other in a cycle,
# then runs the whole test suite in the release profile; then
# builds the Python bindings (crates/d3g-metrics-py) into a wheel, installs it into .venv
# and runs their pytest suite against target/release/d3g.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! .venv/bin/python -c "import pycocotools" >/dev/null 2>&1; then
    python3 -m venv .venv
    .venv/bin/pip install --quiet --disable-pip-version-check "numpy<3" "pycocotools==2.0.11"
fi
export D3G_PYTHON="$PWD/.venv/bin/python"
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}" CANDLE_NUM_THREADS="${CANDLE_NUM_THREADS:-1}"
# No module of a crate may use a module that uses it, directly or through others
# (docs/ARCHITECTURE.md, "Module layers"): any cycle fails the run, before anything builds.
python3 scripts/module_cycles.py --self-test
python3 scripts/module_cycles.py
# The Python bindings are tested by pytest below, not by cargo (their build needs maturin's
# settings; leaving them out also keeps PyO3's features out of the other crates' build).
cargo test --release --workspace --exclude d3g-metrics-py "$@"

# Python bindings. The wheel is rebuilt and reinstalled only when its sources changed.
if [ ! -x .venv/bin/maturin ] || ! .venv/bin/python -c "import pytest, numpy" >/dev/null 2>&1; then
    .venv/bin/pip install --quiet --disable-pip-version-check "maturin==1.16.0" "pytest==9.2.0" "numpy<3"
fi
# The pytest suite compares with target/release/d3g. `cargo test` above built it, unless
# narrowed by arguments; this is then a no-op (d3g-cli enables the features the test build
# does, so both builds share every dependency).
cargo build --release --quiet -p d3g-cli --bin d3g
wheels=target/wheels/d3g-metrics
sources=$(find Cargo.toml Cargo.lock crates/d3g-metrics/Cargo.toml crates/d3g-metrics/src \
    crates/d3g-metrics-py/Cargo.toml crates/d3g-metrics-py/pyproject.toml \
    crates/d3g-metrics-py/d3g_metrics.pyi crates/d3g-metrics-py/src -type f -print0 \
    | sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)
if [ "$(cat "$wheels/sources.sha256" 2>/dev/null)" != "$sources" ] \
    || ! .venv/bin/python -c "import d3g_metrics" >/dev/null 2>&1; then
    rm -rf "$wheels"
    .venv/bin/maturin build --quiet --release -m crates/d3g-metrics-py/Cargo.toml \
        --interpreter .venv/bin/python -o "$wheels"
    .venv/bin/pip install --quiet --disable-pip-version-check --no-deps --force-reinstall \
        "$wheels"/d3g_metrics-*.whl
    echo "$sources" >"$wheels/sources.sha256"
fi
D3G_BIN="$PWD/target/release/d3g" PYTHONDONTWRITEBYTECODE=1 \
    .venv/bin/python -m pytest crates/d3g-metrics-py/tests -q -p no:cacheprovider
