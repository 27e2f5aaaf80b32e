#!/usr/bin/env bash
# CPU-seconds of a cold build of the test command's Rust part, and the workspace's share of it.
#
#   scripts/cold_build_cpu.sh REPO OUT_PREFIX
#
# In the clone REPO (use a fresh `git clone`; its target/ is deleted first):
#   1. `cargo test --release --workspace --exclude d3g-metrics-py --no-run --timings` from an
#      empty target folder: OUT_PREFIX.full holds "wall user system" seconds (GNU time), and
#      OUT_PREFIX.full.html cargo's timing report;
#   2. `cargo clean --release -p <every workspace package>`, then the same build again:
#      OUT_PREFIX.ws holds the workspace's own share (the dependencies stay built);
#   OUT_PREFIX.load-start / .load-end: `uptime` around the measurement (CPU-seconds are less
#   disturbed by other work than wall time, but not immune to it).
set -euo pipefail
repo=$(cd "$1" && pwd)
out=$2
cd "$repo"
export CARGO_TARGET_DIR="$repo/target"
rm -rf "$CARGO_TARGET_DIR"
uptime >"$out.load-start"
/usr/bin/time -f "%e %U %S" -o "$out.full" \
    cargo test --release --workspace --exclude d3g-metrics-py --no-run --timings >"$out.full.log" 2>&1
cp target/cargo-timings/cargo-timing.html "$out.full.html" 2>/dev/null || true
pkgs=$(cargo metadata --no-deps --format-version 1 \
    | python3 -c 'import json,sys; print(" ".join("-p " + p["name"] for p in json.load(sys.stdin)["packages"]))')
# shellcheck disable=SC2086
cargo clean --release $pkgs >/dev/null 2>&1
/usr/bin/time -f "%e %U %S" -o "$out.ws" \
    cargo test --release --workspace --exclude d3g-metrics-py --no-run >"$out.ws.log" 2>&1
uptime >"$out.load-end"
