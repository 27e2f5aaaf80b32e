#!/usr/bin/env python3
"""Times torchvision's ROIAlign and one R-CNN relation step in PyTorch, for
docs/benchmarks.md, at the cases of the Rust bench `crates/d3g-rcnn/benches/rcnn.rs`.

Cases (batch 1, f32, inputs drawn with a fixed seed, the same shapes as the Rust bench):

- `roi_align_box_head`: `torchvision.ops.roi_align` of the box head's 512 sampled ROIs per
  image on one 256 × 128 × 128 map (p2 of a 512² input, scale 1/4), 7 × 7, aligned,
  sampling ratio 0 (adaptive, detectron2's ROIAlignV2); forward, and forward + backward of
  the output's sum w.r.t. the map.
- `vmrn_step_n{N}`: one relation step of VMRN at the paper's widths on N objects: the
  detectron2 pooler (levels p2–p5 by `floor(4 + log2(sqrt(area)/224 + 1e-8))`, ROIAlignV2)
  of the N object boxes and the N(N-1)/2 union boxes, VMRN's head (grouped convolutions
  per role, BatchNorm in train mode, the 3-way classifier) and the weighted relation
  cross-entropy (0.1, 1, 1), forward + backward.

    python scripts/torch_rcnn_bench.py [threads] [runs]   # defaults 2 threads, 10 runs

Needs torch and torchvision (PYTHONPATH to a torchvision install). Prints one JSON line per
case and pass with the median and minimum in ms, after 2 warm-up runs. Not used by tests.
"""
import json, math, sys, time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.ops import roi_align

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
RUNS = int(sys.argv[2]) if len(sys.argv) > 2 else 10
torch.manual_seed(0)
SIZE, C = 512, 256


def timed(f):
    ts = []
    for i in range(RUNS + 2):
        t0 = time.perf_counter()
        f()
        if i >= 2:
            ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2], ts[0]


def random_boxes(n, gen):
    xy = torch.rand(n, 2, generator=gen) * (SIZE - 40)
    wh = 8 + torch.rand(n, 2, generator=gen) * 200
    return torch.cat([xy, (xy + wh).clamp(max=SIZE)], 1)


def report(case, pass_, median, minimum):
    print(json.dumps({"case": case, "pass": pass_, "median_ms": round(median, 3),
                      "min_ms": round(minimum, 3), "threads": torch.get_num_threads()}))


gen = torch.Generator().manual_seed(1)
feat = torch.randn(1, C, SIZE // 4, SIZE // 4, requires_grad=True)
boxes = random_boxes(512, gen)
rois = torch.cat([torch.zeros(512, 1), boxes], 1)
fwd = lambda: roi_align(feat, rois, 7, 0.25, 0, True)
report("roi_align_box_head", "forward", *timed(lambda: fwd().detach()))
def fwd_bwd():
    feat.grad = None
    fwd().sum().backward()
report("roi_align_box_head", "forward_backward", *timed(fwd_bwd))


def pool(levels, b):
    """detectron2's ROIPooler (ROIAlignV2 7×7) of boxes b over p2..p5."""
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    lvl = torch.floor(4 + torch.log2(torch.sqrt(area) / 224 + 1e-8)).clamp(2, 5).long() - 2
    out = torch.zeros(len(b), C, 7, 7)
    for l, f in enumerate(levels):
        idx = torch.nonzero(lvl == l).flatten()
        if len(idx):
            r = torch.cat([torch.zeros(len(idx), 1), b[idx]], 1)
            out[idx] = roi_align(f, r, 7, 1.0 / 2 ** (l + 2), 0, True)
    return out


class VmrnHead(nn.Module):
    def __init__(self):
        super().__init__()
        w = [256, 256, 512, 64]
        layers, cin = [], C
        for k, cout in zip([1, 3, 1, 3], w):
            layers += [nn.Conv2d(3 * cin, 3 * cout, k, groups=3), nn.BatchNorm2d(3 * cout), nn.ReLU()]
            cin = cout
        self.relation_branch = nn.Sequential(*layers)
        self.relation_head = nn.Sequential(nn.Linear(192, 4096), nn.BatchNorm1d(4096), nn.ReLU(),
                                           nn.Linear(4096, 1024), nn.BatchNorm1d(1024), nn.ReLU(),
                                           nn.Linear(1024, 3))

    def forward(self, x):
        return self.relation_head(self.relation_branch(x).mean((2, 3)))


head = VmrnHead().train()
levels = [torch.randn(1, C, SIZE // 2 ** k, SIZE // 2 ** k, requires_grad=True) for k in range(2, 6)]
weight = torch.tensor([0.1, 1.0, 1.0])
for n in [8]:
    obj = random_boxes(n, gen)
    i, j = torch.triu_indices(n, n, 1)
    union = torch.stack([torch.minimum(obj[i, 0], obj[j, 0]), torch.minimum(obj[i, 1], obj[j, 1]),
                         torch.maximum(obj[i, 2], obj[j, 2]), torch.maximum(obj[i, 3], obj[j, 3])], 1)
    labels = torch.randint(0, 3, (len(i),), generator=gen)

    def step():
        head.zero_grad()
        for f in levels:
            f.grad = None
        o = pool(levels, obj)
        u = pool(levels, union)
        x = torch.cat([o[i], o[j], u], 1)
        F.cross_entropy(head(x), labels, weight=weight).backward()
    report(f"vmrn_step_n{n}", "forward_backward", *timed(step))
