#!/usr/bin/env python3
"""Writes fixtures/rcnn/vmrn_head.safetensors: VMRN's relation head (`VMN_Head` of the D3G
code, `relation_branch` + `relation_head`) at a small width, f64, eval mode (PyTorch).

The layers are those of baselines-spec §2, at widths in 4 per role, 4 / 3 / 6 / 2, FC 16 / 8 (to keep the file small):

- relation_branch: Conv2d(3c, 3w0, 1, groups=3), BatchNorm2d, ReLU; Conv2d(3w0, 3w1, 3,
  groups=3), BN, ReLU; Conv2d(3w1, 3w2, 1, groups=3), BN, ReLU; Conv2d(3w2, 3w3, 3, groups=3),
  BN, ReLU; AdaptiveAvgPool2d(1).
- relation_head: Linear(3w3, f0), BatchNorm1d, ReLU, Linear(f0, f1), BatchNorm1d, ReLU,
  Linear(f1, 3).

Random weights, random BatchNorm running statistics (mean ~ N(0, 0.3), var ~ U(0.5, 1.5)),
P = 5 pairs of (3c, 7, 7) inputs. Tensors: the state dict under its names (without
`num_batches_tracked`), `input` (P, 3c, 7, 7) and `logits` (P, 3).

    /work/torchenv/bin/python scripts/torch_reference_vmrn_head.py [out_dir]   # default fixtures/rcnn
"""
import os, sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_reference_msda import save  # noqa: E402  (sets the default dtype to float64)

torch.set_default_dtype(torch.float64)
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")
C, W, FC, P = 4, (4, 3, 6, 2), (16, 8), 5


def head():
    w0, w1, w2, w3 = W
    branch = nn.Sequential(
        nn.Conv2d(3 * C, 3 * w0, 1, groups=3), nn.BatchNorm2d(3 * w0), nn.ReLU(),
        nn.Conv2d(3 * w0, 3 * w1, 3, groups=3), nn.BatchNorm2d(3 * w1), nn.ReLU(),
        nn.Conv2d(3 * w1, 3 * w2, 1, groups=3), nn.BatchNorm2d(3 * w2), nn.ReLU(),
        nn.Conv2d(3 * w2, 3 * w3, 3, groups=3), nn.BatchNorm2d(3 * w3), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1),
    )
    cls = nn.Sequential(
        nn.Linear(3 * w3, FC[0]), nn.BatchNorm1d(FC[0]), nn.ReLU(),
        nn.Linear(FC[0], FC[1]), nn.BatchNorm1d(FC[1]), nn.ReLU(),
        nn.Linear(FC[1], 3),
    )
    return nn.ModuleDict({"relation_branch": branch, "relation_head": cls})


def main():
    g = torch.Generator().manual_seed(20240611)
    m = head()
    with torch.no_grad():
        for name, t in m.state_dict().items():
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            elif name.endswith("running_mean"):
                t.copy_(torch.randn(t.shape, generator=g) * 0.3)
            elif "weight" in name and t.dim() == 1:  # BatchNorm gamma
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            else:
                t.copy_(torch.randn(t.shape, generator=g) * 0.4)
    m.eval()
    x = torch.randn(P, 3 * C, 7, 7, generator=g)
    with torch.no_grad():
        logits = m["relation_head"](m["relation_branch"](x).flatten(1))
    tensors = {k: v for k, v in m.state_dict().items() if not k.endswith("num_batches_tracked")}
    tensors.update({"input": x, "logits": logits})
    os.makedirs(OUT, exist_ok=True)
    save(os.path.join(OUT, "vmrn_head.safetensors"), tensors)


if __name__ == "__main__":
    main()
