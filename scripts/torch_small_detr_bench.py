#!/usr/bin/env python3
"""Times the small ResNet-18 D3G model of the CPU speed goal in PyTorch, for docs/benchmarks.md.

The model (as the Rust bench `detr/resnet18_small/forward_backward/B8_128`): ResNet-18 to
layer3 (stride 16, batch norm in training mode), 1x1 input projection 256 -> 128, sine
positional encoding, post-norm transformer d=128, 8 heads, FFN 512, 2 encoder + 2 decoder
layers, 16 learned queries, class (98 + 1) and 3-layer box heads on both decoder layers,
and the D3G graph head (F=128, 2 heads, 2 dense layers, concat edges) on both decoder
layers. Batch 8 of 128x128 random images; the backward pass starts from the same
surrogate loss as the Rust bench: mean(logits^2) + mean(boxes) per decoder layer +
mean(graph_logits^2).

    python scripts/torch_small_detr_bench.py [threads]

Prints the median (and min) of 10 forward+backward passes after 2 warm-up passes. Not
used by tests; needs torch.
"""
import math, sys, time
import torch, torch.nn as nn, torch.nn.functional as F

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
torch.manual_seed(0)


class Basic(nn.Module):
    def __init__(s, cin, cout, stride):
        super().__init__()
        s.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False); s.b1 = nn.BatchNorm2d(cout)
        s.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False); s.b2 = nn.BatchNorm2d(cout)
        s.down = None
        if stride != 1 or cin != cout:
            s.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(s, x):
        y = F.relu(s.b1(s.c1(x))); y = s.b2(s.c2(y))
        return F.relu(y + (x if s.down is None else s.down(x)))


class ResNet18To3(nn.Module):
    def __init__(s):
        super().__init__()
        s.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        s.layers = nn.Sequential(Basic(64, 64, 1), Basic(64, 64, 1), Basic(64, 128, 2), Basic(128, 128, 1),
                                 Basic(128, 256, 2), Basic(256, 256, 1))

    def forward(s, x):
        return s.layers(s.stem(x))


def sine_pe(h, w, d):
    npf = d // 2; eps, scale = 1e-6, 2 * math.pi
    y = torch.arange(1, h + 1, dtype=torch.float32)[:, None].expand(h, w); x = torch.arange(1, w + 1, dtype=torch.float32)[None].expand(h, w)
    y = y / (h + eps) * scale; x = x / (w + eps) * scale
    t = 10000 ** (2 * (torch.arange(npf) // 2) / npf)
    px = x[..., None] / t; py = y[..., None] / t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), -1).flatten(2); py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), -1).flatten(2)
    return torch.cat((py, px), -1).flatten(0, 1)[None]


class Enc(nn.Module):
    def __init__(s, d, nh, ff):
        super().__init__(); s.sa = nn.MultiheadAttention(d, nh, batch_first=True)
        s.l1 = nn.Linear(d, ff); s.l2 = nn.Linear(ff, d); s.n1 = nn.LayerNorm(d); s.n2 = nn.LayerNorm(d)

    def forward(s, x, pos):
        q = x + pos; x = s.n1(x + s.sa(q, q, x)[0]); return s.n2(x + s.l2(F.relu(s.l1(x))))


class Dec(nn.Module):
    def __init__(s, d, nh, ff):
        super().__init__(); s.sa = nn.MultiheadAttention(d, nh, batch_first=True); s.ca = nn.MultiheadAttention(d, nh, batch_first=True)
        s.l1 = nn.Linear(d, ff); s.l2 = nn.Linear(ff, d); s.n1 = nn.LayerNorm(d); s.n2 = nn.LayerNorm(d); s.n3 = nn.LayerNorm(d)

    def forward(s, t, mem, pos, qpos):
        q = t + qpos; t = s.n1(t + s.sa(q, q, t)[0]); t = s.n2(t + s.ca(t + qpos, mem + pos, mem)[0]); return s.n3(t + s.l2(F.relu(s.l1(t))))


class GraphLayer(nn.Module):
    """D3G's dense graph-transformer layer (as scripts/torch_graph_layer_bench.py)."""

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
        q = s.Q(h).view(b, n, s.h, s.z); k = s.K(h).view(b, n, s.h, s.z); v = s.V(h).view(b, n, s.h, s.z)
        pe = s.E(e).view(b, n, n, s.h, s.z)
        score = q[:, :, None] * k[:, None] / s.z ** 0.5 * pe
        att = torch.softmax(score.sum(-1).clamp(-5, 5), dim=1)
        h_out = torch.einsum("bijh,bihz->bjhz", att, v).reshape(b, n, f)
        e_out = score.reshape(b, n, n, f)
        h1 = s.n1h(h + s.O_h(h_out)); e1 = s.n1e(e + s.O_e(e_out))
        return s.n2h(h1 + s.f2h(torch.relu(s.f1h(h1)))), s.n2e(e1 + s.f2e(torch.relu(s.f1e(e1))))


class GraphHead(nn.Module):
    def __init__(s, f0, f, heads, layers):
        super().__init__()
        s.e1, s.e2, s.node = nn.Linear(f0, f // 2), nn.Linear(f0, f // 2), nn.Linear(f0, f)
        s.layers = nn.ModuleList(GraphLayer(f, heads) for _ in range(layers))
        s.cls = nn.Sequential(nn.Linear(f, f // 2), nn.ReLU(), nn.Linear(f // 2, f // 2), nn.ReLU(), nn.Linear(f // 2, 1))

    def forward(s, x):
        b, n, _ = x.shape
        a, c = s.e1(x), s.e2(x)
        e = torch.cat((a[:, :, None].expand(b, n, n, -1), c[:, None].expand(b, n, n, -1)), -1)
        h = s.node(x)
        for l in s.layers:
            h, e = l(h, e)
        return s.cls(e).squeeze(-1)


class Model(nn.Module):
    def __init__(s, d=128, nh=8, ff=512, Q=16, C=98):
        super().__init__()
        s.backbone = ResNet18To3(); s.input_proj = nn.Conv2d(256, d, 1)
        s.enc = nn.ModuleList(Enc(d, nh, ff) for _ in range(2)); s.dec = nn.ModuleList(Dec(d, nh, ff) for _ in range(2))
        s.dnorm = nn.LayerNorm(d); s.query = nn.Embedding(Q, d)
        s.class_embed = nn.Linear(d, C + 1)
        s.bbox_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 4))
        s.graph = GraphHead(d, 128, 2, 2)

    def forward(s, x):
        f = s.input_proj(s.backbone(x)); B, d, h, w = f.shape
        mem = f.flatten(2).transpose(1, 2); pos = sine_pe(h, w, d)
        for l in s.enc: mem = l(mem, pos)
        qpos = s.query.weight[None].expand(B, -1, -1); t = torch.zeros_like(qpos)
        hs = []
        for l in s.dec:
            t = l(t, mem, pos, qpos); hs.append(s.dnorm(t))
        hs = torch.stack(hs)  # (L, B, Q, d)
        logits, boxes = s.class_embed(hs), s.bbox_embed(hs).sigmoid()
        L = hs.shape[0]
        graph = s.graph(hs.flatten(0, 1)).view(L, B, hs.shape[2], hs.shape[2])
        return logits, boxes, graph


model = Model().train()
x = torch.randn(8, 3, 128, 128)
times = []
for it in range(12):
    t0 = time.perf_counter()
    logits, boxes, graph = model(x)
    loss = sum((logits[l] ** 2).mean() + boxes[l].mean() for l in range(logits.shape[0])) + (graph ** 2).mean()
    loss.backward()
    model.zero_grad(set_to_none=True)
    if it >= 2:
        times.append(time.perf_counter() - t0)
times.sort()
print(f"resnet18_small forward_backward B8_128: median {times[len(times) // 2] * 1e3:.0f} ms (min {times[0] * 1e3:.0f})")
