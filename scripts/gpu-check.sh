#!/usr/bin/env bash
# GPU check of a CUDA build — NOT YET RUN ON A GPU: written and built on a CPU-only machine;
# expect to fix small things on its first run.
#
# Runs from the folder scripts/build-cuda.sh fills (dist/cuda/: bin/d3g, tests/, this
# script, lib/ when bundled); needs no Rust and no network, only the NVIDIA driver (and the
# CUDA 13 libraries: a toolkit install, or lib/ from D3G_CUDA_BUNDLE_LIBS=1). About 5
# minutes on an H100:
#   1. the CUDA test binaries' GPU-vs-CPU checks (padded max pool, the small model's outputs
#      and every gradient; the candle-op paths against the CPU kernels),
#   2. detr_r50 + graph head at 512²: inference at batch 1 and 8, a training step
#      (forward + backward) at batch 8,
#   3. with python3 + torch: the same-shape PyTorch DETR-R50 (ResNet-50 + 6+6 transformer,
#      100 queries, no graph head) for comparison,
#   4. the multi-device training checks (one GPU against the CPU, two GPUs against one, the
#      NCCL all-reduce) and 300-step tiny training runs on cuda:0 in f32, bf16 and f16
#      (mixed precision, `--dtype`) that must lower their loss,
# then prints a table. Usage: ./gpu-check.sh  (CUDA_VISIBLE_DEVICES picks the GPU).
set -uo pipefail

here=$(cd "$(dirname "$0")" && pwd)
export LD_LIBRARY_PATH=$here/lib:/usr/local/cuda/lib64:/usr/local/cuda/targets/x86_64-linux/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
log=$(mktemp -d)/gpu-check
mkdir -p "$log"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
missing=$(ldd "$here/bin/d3g" | grep 'not found') && {
    echo "libraries not found (install CUDA 13 or rebuild with D3G_CUDA_BUNDLE_LIBS=1):"
    echo "$missing"
    exit 1
}

status=0
gpu_test=$(ls "$here"/tests/d3g-model-gpu 2>/dev/null)
if [ -n "$gpu_test" ]; then
    echo "== GPU vs CPU checks and timings ($gpu_test)"
    timeout 400 "$gpu_test" --ignored --nocapture --test-threads 1 2>&1 | tee "$log/model.txt"
    [ "${PIPESTATUS[0]}" = 0 ] || status=1
else
    echo "tests/d3g-model-gpu missing" && status=1
fi
train_test=$(ls "$here"/tests/d3g-train-d3g_train 2>/dev/null)
if [ -n "$train_test" ]; then
    echo "== multi-device training: one GPU vs the CPU, two GPUs vs one, NCCL ($train_test)"
    timeout 120 "$train_test" --ignored --nocapture --test-threads 1 data_parallel::tests::gpu 2>&1 |
        tee "$log/train.txt"
    [ "${PIPESTATUS[0]}" = 0 ] || status=1
else
    echo "tests/d3g-train-d3g_train missing" && status=1
fi
echo "== d3g --device cuda:0 (argument check)"
"$here/bin/d3g" predict --device cuda:0 --checkpoint /nonexistent x.png 2>&1 | tail -1

if python3 -c 'import torch, torchvision; assert torch.cuda.is_available()' 2>/dev/null; then
    echo "== PyTorch DETR-R50 (same shapes, no graph head)"
    timeout 240 python3 - <<'EOF' 2>&1 | tee "$log/torch.txt"
import time, torch, torch.nn as nn, torchvision
dev = torch.device("cuda")
class Detr(nn.Module):
    def __init__(s):
        super().__init__()
        r = torchvision.models.resnet50()
        s.body = nn.Sequential(*list(r.children())[:-2])
        s.proj = nn.Conv2d(2048, 256, 1)
        s.tr = nn.Transformer(256, 8, 6, 6, 2048, 0.1)
        s.query = nn.Parameter(torch.randn(100, 256))
        s.cls = nn.Linear(256, 92)
        s.box = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 4))
    def forward(s, x):
        f = s.proj(s.body(x)).flatten(2).permute(2, 0, 1)
        q = s.query.unsqueeze(1).repeat(1, x.shape[0], 1)
        h = s.tr(f, q)
        return s.cls(h), s.box(h).sigmoid()
m = Detr().to(dev)
def timed(f, n):
    for _ in range(2): f()
    torch.cuda.synchronize(); ms = []
    for _ in range(n):
        t = time.perf_counter(); f(); torch.cuda.synchronize(); ms.append((time.perf_counter() - t) * 1e3)
    return sorted(ms)[n // 2]
m.eval()
for b in (1, 8):
    x = torch.randn(b, 3, 512, 512, device=dev)
    with torch.no_grad():
        print(f"TIMING torch_detr_r50_forward_B{b}_512 {timed(lambda: m(x), 10):.1f}")
m.train(); x = torch.randn(8, 3, 512, 512, device=dev)
def step():
    l, b = m(x); (l.square().mean() + b.mean()).backward()
print(f"TIMING torch_detr_r50_train_step_B8_512 {timed(step, 5):.1f}")
EOF
else
    echo "== no python3 with torch + torchvision + CUDA: PyTorch comparison skipped"
fi

for dtype in f32 bf16 f16; do
    echo "== a short training run on cuda:0 in $dtype (tiny preset, synthetic data)"
    run=$log/run-$dtype
    D3G_CACHE=$log/cache timeout 240 "$here/bin/d3g" train --devices cuda:0 --preset tiny \
        --dtype "$dtype" --steps 300 --eval-every 0 --out "$run" >"$run.log" 2>&1 || status=1
    if [ -f "$run/metrics.jsonl" ] && command -v python3 >/dev/null; then
        python3 - "$run/metrics.jsonl" "$dtype" <<'EOF' | tee "$log/train-run-$dtype.txt"
import json, sys
steps = [r for r in map(json.loads, open(sys.argv[1])) if r.get("kind") == "step"]
first = sum(r["loss"] for r in steps[:30]) / 30
last = sum(r["loss"] for r in steps[-30:]) / 30
dtype = sys.argv[2]
skipped = sum(1 for r in steps if r.get("skipped"))
print(f"CHECK tiny training on cuda:0 in {dtype}: mean loss of the first 30 steps {first:.3f}, last 30 {last:.3f}:",
      "lowered" if last < first else "NOT LOWERED", f"({skipped} steps skipped by loss scaling)")
print(f"TIMING tiny_train_step_cuda_{dtype} {1000 * steps[-1]['elapsed_s'] / len(steps):.1f}")
EOF
    else
        echo "training run in $dtype failed: see $run.log" && tail -5 "$run.log" && status=1
    fi
done

echo
echo "| what | ms |"
echo "|---|---|"
cat "$log"/*.txt 2>/dev/null | awk '/^TIMING /{printf "| %s | %s |\n", $2, $3}'
echo
grep -h '^CHECK ' "$log"/*.txt 2>/dev/null
grep -h '^test .*\(ok\|FAILED\)$' "$log"/*.txt 2>/dev/null
echo "logs in $log"
exit $status
