#!/usr/bin/env bash
# Builds d3g with CUDA on a machine without a GPU (and without a CUDA install).
#
#   scripts/build-cuda.sh            # release binary + CUDA test binaries → dist/cuda/
#   D3G_CUDA_BUNDLE_LIBS=1 scripts/build-cuda.sh   # also copy the CUDA runtime libraries
#   D3G_CUDA_FEATURES=nccl scripts/build-cuda.sh   # with NCCL for multi-GPU training
#
# What it does:
#   1. A venv (.venv-cuda) with the CUDA 13.0 toolkit pieces from PyPI: nvcc, crt, nvvm
#      (compile candle-kernels), cccl, runtime, nvrtc, curand, cublas (headers, link targets).
#      They all install under one root, site-packages/nvidia/cu13/{bin,include,lib}.
#   2. A link directory (cu13/lib/stubs, which cudarc searches): unversioned symlinks
#      (libcublas.so → libcublas.so.13, …) and a stub libcuda.so.1, compiled here from the
#      driver symbols cudarc declares. candle-core links cudarc with `dynamic-linking`, so the
#      binaries name libcuda.so.1 (the driver's), libcudart.so.13, libcublas.so.13,
#      libcublasLt.so.13, libcurand.so.10 and libnvrtc.so.13, resolved at run time.
#   3. CUDA_COMPUTE_CAP=90 (H100/H200; no GPU to query) and the toolkit variables, then
#      `cargo build --release -p d3g-cli --features cuda` and the workspace test binaries.
#   4. dist/cuda/: bin/d3g, tests/<crate>-<target> (test binaries), gpu-check.sh and, with
#      D3G_CUDA_BUNDLE_LIBS=1, lib/ (~0.9 GB, for a machine with a driver but no toolkit).
#
# Target dir: $CARGO_TARGET_DIR (default target/cuda, apart from the CPU build's target/).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
venv=${D3G_CUDA_VENV:-$root/.venv-cuda}
dist=${D3G_CUDA_DIST:-$root/dist/cuda}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$root/target/cuda}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}

# CUDA 13.0.x throughout: PTX from a newer nvvm would not load on a 13.0 driver (580).
wheels=(
    'nvidia-cuda-nvcc==13.0.88' 'nvidia-cuda-crt==13.0.88' 'nvidia-nvvm==13.0.88'
    'nvidia-cuda-runtime==13.0.96' 'nvidia-cuda-nvrtc==13.0.88'
    'nvidia-cuda-cccl==13.0.85' 'nvidia-curand==10.4.0.35' 'nvidia-cublas==13.0.2.14'
)
# D3G_CUDA_FEATURES=nccl adds NCCL's all-reduce for `d3g train --devices cuda:0,cuda:1,…`;
# cudarc links libnccl, so the build takes it from PyTorch's NCCL wheel for CUDA 13.
features=${D3G_CUDA_FEATURES:-cuda}
nccl=0
[[ ",$features," == *,nccl,* ]] && nccl=1 && wheels+=('nvidia-nccl-cu13==2.28.9')
[ -x "$venv/bin/pip" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q "${wheels[@]}"
cu=$("$venv/bin/python" -c 'import os, nvidia; print(os.path.join(nvidia.__path__[0], "cu13"))')

stubs=$cu/lib/stubs
mkdir -p "$stubs"
for so in cudart.so.13 cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13; do
    ln -sf "../lib$so" "$stubs/lib${so%.so.*}.so"
done
if [ "$nccl" = 1 ]; then
    ln -sf "$cu/../nccl/lib/libnccl.so.2" "$stubs/libnccl.so"
fi
if [ ! -e "$stubs/libcuda.so" ]; then
    sys=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.*/src/driver/sys | tail -1) || {
        echo "cudarc sources missing: run 'cargo fetch' first" >&2
        exit 1
    }
    grep -o 'pub unsafe fn cu[A-Za-z0-9_]*' "$sys/mod.rs" | sed 's/.* fn \(.*\)/void \1(void) {}/' |
        sort -u >"$stubs/libcuda-stub.c"
    cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$stubs/libcuda.so" "$stubs/libcuda-stub.c"
fi

export PATH=$cu/bin:$PATH
export CUDA_HOME=$cu CUDA_PATH=$cu CUDA_ROOT=$cu NVCC=$cu/bin/nvcc
export LIBRARY_PATH=$stubs${LIBRARY_PATH:+:$LIBRARY_PATH}
nvcc --version | tail -2

cd "$root"
cargo build --release -p d3g-cli --features "$features"
tests=$(cargo test --release --workspace --features "$(sed 's/[^,]*/d3g-cli\/&/g' <<<"$features")" \
    --no-run --message-format=json |
    "$venv/bin/python" -c '
import json, os, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("profile", {}).get("test") and m.get("executable"):
        print(m["target"]["name"], os.path.basename(os.path.dirname(m["manifest_path"])), m["executable"])
')

rm -rf "$dist"
mkdir -p "$dist/bin" "$dist/tests"
cp "$CARGO_TARGET_DIR/release/d3g" "$dist/bin/"
while read -r name pkg exe; do
    cp "$exe" "$dist/tests/$pkg-$name"
done <<<"$tests"
cp scripts/gpu-check.sh "$dist/"
if [ "${D3G_CUDA_BUNDLE_LIBS:-0}" = 1 ]; then
    mkdir -p "$dist/lib"
    cp -L "$cu"/lib/{libcudart.so.13,libcublas.so.13,libcublasLt.so.13,libcurand.so.10} "$dist/lib/"
    cp -L "$cu"/lib/{libnvrtc.so.13,libnvrtc-builtins.so.13.0} "$dist/lib/"
    [ "$nccl" = 1 ] && cp -L "$cu/../nccl/lib/libnccl.so.2" "$dist/lib/"
fi
echo "CUDA build in $dist:"
ls "$dist" "$dist/bin" "$dist/tests"
