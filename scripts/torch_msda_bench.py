#!/usr/bin/env python3
"""Times Deformable DETR's pure-PyTorch MSDA core (`grid_sample`) for docs/benchmarks.md.

The core as `ms_deform_attn_core_pytorch` computes it (one `F.grid_sample` per level on
2*loc - 1, bilinear, zero padding, align_corners=False, then the weighted sum over levels
and points), at the cases of the Rust bench `crates/d3g-model/benches/msda.rs`, with the
same inputs: B = 1, 8 heads, 4 points, locations uniform in [0, 1], softmaxed weights, all
three inputs requiring grad; backward of the output's sum.

    python scripts/torch_msda_bench.py [threads] [runs]   # defaults 2 threads, 10 runs

Prints one JSON line per case and pass with the median and minimum in ms, after 2 warm-up
runs. Not used by tests; needs torch.
"""
import json, sys, time

import torch
import torch.nn.functional as F

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
RUNS = int(sys.argv[2]) if len(sys.argv) > 2 else 10
torch.manual_seed(0)
BIG = [(40, 40), (20, 20), (10, 10), (5, 5)]
SMALL = [(16, 16), (8, 8), (4, 4), (2, 2)]
CASES = [("enc320", BIG, 256, 2125), ("dec320", BIG, 256, 100),
         ("enc_small", SMALL, 128, 340), ("dec_small", SMALL, 128, 20)]
M, P = 8, 4


def core(value, shapes, loc, attw):
    b, _, m, dh = value.shape
    _, lq, _, l, p, _ = loc.shape
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grid = 2 * loc - 1
    samples = []
    for i, (h, w) in enumerate(shapes):
        v = per_level[i].flatten(2).transpose(1, 2).reshape(b * m, dh, h, w)
        g = grid[:, :, :, i].transpose(1, 2).flatten(0, 1)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    a = attw.transpose(1, 2).reshape(b * m, 1, lq, l * p)
    out = (torch.stack(samples, dim=-2).flatten(-2) * a).sum(-1)
    return out.view(b, m * dh, lq).transpose(1, 2).contiguous()


def timed(f):
    ts = []
    for i in range(RUNS + 2):
        t0 = time.perf_counter()
        f()
        if i >= 2:
            ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2], ts[0]


for name, shapes, d, lq in CASES:
    s, l, dh = sum(h * w for h, w in shapes), len(shapes), d // M
    value = torch.randn(1, s, M, dh, requires_grad=True)
    loc = torch.rand(1, lq, M, l, P, 2, requires_grad=True)
    attw = torch.softmax(torch.randn(1, lq, M, l * P), -1).view(1, lq, M, l, P).requires_grad_()

    def fwd():
        with torch.no_grad():
            core(value, shapes, loc, attw)

    def fwd_bwd():
        core(value, shapes, loc, attw).sum().backward()

    for what, f in (("forward", fwd), ("forward_backward", fwd_bwd)):
        med, low = timed(f)
        print(json.dumps({"case": name, "pass": what, "median_ms": round(med, 3), "min_ms": round(low, 3),
                          "threads": torch.get_num_threads(), "torch": torch.__version__}), flush=True)
