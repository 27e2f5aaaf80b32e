#!/usr/bin/env python3
"""Times D3G's dense graph-transformer layer in PyTorch, for the ratio in docs/benchmarks.md.

The layer as paolotron/D3G implements it (and `d3g_model::graph_head::layer`): per head
z = F/S, Q, K, V and edge projection E without bias; score_ij = Q_i * K_j / sqrt(z) * E(e_ij);
attention = softmax over i of the z-summed score clamped to [-5, 5]; h_out = attention . V;
e_out = the unsummed score; O_h, O_e with bias, residual, LayerNorm, FFN F->2F->F with ReLU
on both streams, residual, LayerNorm. Forward + backward of `sum(h) + sum(e)`
(random weights and inputs, as the Rust bench `graph_layer`), inputs without gradient.

    python scripts/torch_graph_layer_bench.py [B N F S] [threads]

Prints the median of 10 runs after 2 warm-up runs, and the peak RSS. Not used by tests;
needs torch.
"""
import resource, sys, time
import torch, torch.nn as nn

B, N, F, S = (int(x) for x in (sys.argv[1:5] if len(sys.argv) >= 5 else (8, 100, 256, 2)))
torch.set_num_threads(int(sys.argv[5]) if len(sys.argv) >= 6 else 2)
torch.manual_seed(0)


class Layer(nn.Module):
    def __init__(s, f, heads):
        super().__init__()
        s.h, s.z = heads, f // heads
        s.Q, s.K, s.V, s.E = (nn.Linear(f, f, bias=False) for _ in range(4))
        s.O_h, s.O_e = nn.Linear(f, f), nn.Linear(f, f)
        s.n1h, s.n1e, s.n2h, s.n2e = (nn.LayerNorm(f) for _ in range(4))
        s.f1h, s.f2h = nn.Linear(f, 2 * f), nn.Linear(2 * f, f)
        s.f1e, s.f2e = nn.Linear(f, 2 * f), nn.Linear(2 * f, f)

    def forward(s, h, e):
        b, n, f = h.shape
        q = s.Q(h).view(b, n, s.h, s.z)
        k = s.K(h).view(b, n, s.h, s.z)
        v = s.V(h).view(b, n, s.h, s.z)
        pe = s.E(e).view(b, n, n, s.h, s.z)
        score = q[:, :, None] * k[:, None] / s.z ** 0.5 * pe  # (b, i, j, heads, z)
        att = torch.softmax(score.sum(-1).clamp(-5, 5), dim=1)  # over i
        h_out = torch.einsum("bijh,bihz->bjhz", att, v).reshape(b, n, f)
        e_out = score.reshape(b, n, n, f)
        h1 = s.n1h(h + s.O_h(h_out))
        e1 = s.n1e(e + s.O_e(e_out))
        h2 = s.n2h(h1 + s.f2h(torch.relu(s.f1h(h1))))
        e2 = s.n2e(e1 + s.f2e(torch.relu(s.f1e(e1))))
        return h2, e2


layer = Layer(F, S)
h = torch.randn(B, N, F)
e = torch.randn(B, N, N, F)
times = {"forward": [], "forward_backward": []}
for it in range(12):
    t0 = time.perf_counter()
    with torch.no_grad():
        layer(h, e)
    t1 = time.perf_counter()
    h2, e2 = layer(h, e)
    (h2.sum() + e2.sum()).backward()
    layer.zero_grad(set_to_none=True)
    t2 = time.perf_counter()
    if it >= 2:
        times["forward"].append(t1 - t0)
        times["forward_backward"].append(t2 - t1)
for k, v in times.items():
    v.sort()
    print(f"{k} B{B}_N{N}_F{F}_S{S}: median {v[len(v) // 2] * 1e3:.0f} ms (min {v[0] * 1e3:.0f})")
print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB")
