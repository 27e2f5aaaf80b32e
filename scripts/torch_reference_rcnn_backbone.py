#!/usr/bin/env python3
"""Writes the R-CNN backbone fixtures: detectron2's ResNet (bottleneck blocks) + FPN (LastLevelMaxPool),
in plain PyTorch, at the `tiny` width, f64.

Written from detectron2's definitions (`modeling/backbone/resnet.py`: `BasicStem`, `BottleneckBlock`,
`ResNet`; `modeling/backbone/fpn.py`: `FPN`, `LastLevelMaxPool`; `layers/batch_norm.py`:
`FrozenBatchNorm2d`), under detectron2's state-dict names with a detector's prefixes
(`backbone.bottom_up.*`, `backbone.fpn_*`):

- stem: `conv1` 7x7 stride 2 padding 3 without bias, its `norm`, ReLU, max pool 3x3 stride 2 padding 1;
- stages res2..res5 (stride 1, 2, 2, 2 in their first block), each `BottleneckBlock`: `conv1` 1x1,
  `conv2` 3x3 padding 1, `conv3` 1x1, each with a `norm`; ReLU after conv1 and conv2 and after the
  sum with the shortcut; the stride in conv1 when `stride_in_1x1`, else in conv2; `shortcut` (1x1 with
  the stride, with a norm) where the input and output widths differ, else the identity;
- FPN: `fpn_lateral{2..5}` 1x1 and `fpn_output{2..5}` 3x3 padding 1, both with bias and no norm; the
  top-down pass from res5 with nearest x2 upsampling and a sum; p6 = max_pool2d(p5, 1, stride 2).

Widths (the `tiny` preset): stem 4, bottleneck 2/2/3/3, outputs 4/6/8/10, one block per stage, FPN 4.
Random weights, random norm statistics (running_mean ~ N(0, 0.2), running_var ~ U(0.5, 1.5), weight
~ U(0.5, 1.5), bias ~ N(0, 0.2)), an input rounded to float32 values (stored as F32 to keep the files
small; computed in f64).

- `backbone_fpn.safetensors`: 3 input planes, `stride_in_1x1 = True`, input (1, 3, 64, 32); `p2..p6`
  with FrozenBatchNorm2d, and `train.p2..train.p6` with the same tensors in torch.nn.BatchNorm2d in
  train mode (batch statistics).
- `backbone_fpn_rgbd_3x3.safetensors`: 4 input planes (only the stem weight changes), `stride_in_1x1 =
  False`, input (1, 4, 32, 32); `p2..p6` with FrozenBatchNorm2d.

Each holds the weights under their detectron2 names (no `num_batches_tracked`), `input` and the outputs.

- `detectron2_checkpoint.pth`: a small `torch.save` checkpoint for the converter's test (see `torch_checkpoint`).

    /work/torchenv/bin/python scripts/torch_reference_rcnn_backbone.py [out_dir]   # default fixtures/rcnn
"""
import collections
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convert_detectron2_to_safetensors import write_safetensors  # noqa: E402

torch.set_default_dtype(torch.float64)
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")
STEM, BOTTLENECK, OUTS, BLOCKS, FPN_CH = 4, (2, 2, 3, 3), (4, 6, 8, 10), (1, 1, 1, 1), 4


class FrozenBatchNorm2d(nn.Module):
    """detectron2.layers.FrozenBatchNorm2d: fixed buffers, eps 1e-5."""

    def __init__(self, n, eps=1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(n))
        self.register_buffer("bias", torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n) - eps)

    def forward(self, x):
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        bias = self.bias - self.running_mean * scale
        return x * scale.reshape(1, -1, 1, 1) + bias.reshape(1, -1, 1, 1)


class Conv2d(nn.Conv2d):
    """detectron2.layers.Conv2d: a torch conv with an optional `norm` applied after it."""

    def __init__(self, *args, norm=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.norm = norm

    def forward(self, x):
        x = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        return self.norm(x) if self.norm is not None else x


class BasicStem(nn.Module):
    def __init__(self, in_channels, out_channels, norm):
        super().__init__()
        self.conv1 = Conv2d(in_channels, out_channels, 7, stride=2, padding=3, bias=False, norm=norm(out_channels))

    def forward(self, x):
        return F.max_pool2d(F.relu_(self.conv1(x)), kernel_size=3, stride=2, padding=1)


class BottleneckBlock(nn.Module):
    def __init__(self, in_channels, out_channels, bottleneck_channels, stride, stride_in_1x1, norm):
        super().__init__()
        if in_channels != out_channels:
            self.shortcut = Conv2d(in_channels, out_channels, 1, stride=stride, bias=False, norm=norm(out_channels))
        else:
            self.shortcut = None
        stride_1x1, stride_3x3 = (stride, 1) if stride_in_1x1 else (1, stride)
        self.conv1 = Conv2d(in_channels, bottleneck_channels, 1, stride=stride_1x1, bias=False,
                            norm=norm(bottleneck_channels))
        self.conv2 = Conv2d(bottleneck_channels, bottleneck_channels, 3, stride=stride_3x3, padding=1,
                            bias=False, norm=norm(bottleneck_channels))
        self.conv3 = Conv2d(bottleneck_channels, out_channels, 1, bias=False, norm=norm(out_channels))

    def forward(self, x):
        out = F.relu_(self.conv1(x))
        out = F.relu_(self.conv2(out))
        out = self.conv3(out)
        shortcut = self.shortcut(x) if self.shortcut is not None else x
        return F.relu_(out + shortcut)


class ResNet(nn.Module):
    def __init__(self, in_channels, stride_in_1x1, norm):
        super().__init__()
        self.stem = BasicStem(in_channels, STEM, norm)
        self.stage_names = []
        c_in = STEM
        for i in range(4):
            blocks = []
            for k in range(BLOCKS[i]):
                stride = 2 if (k == 0 and i > 0) else 1
                blocks.append(BottleneckBlock(c_in, OUTS[i], BOTTLENECK[i], stride, stride_in_1x1, norm))
                c_in = OUTS[i]
            name = f"res{i + 2}"
            self.add_module(name, nn.Sequential(*blocks))
            self.stage_names.append(name)

    def forward(self, x):
        x = self.stem(x)
        outs = []
        for name in self.stage_names:
            x = getattr(self, name)(x)
            outs.append(x)
        return outs


class FPN(nn.Module):
    def __init__(self, bottom_up, in_channels, out_channels):
        super().__init__()
        self.bottom_up = bottom_up
        self.lateral, self.output = [], []
        for i, c in enumerate(in_channels):
            lateral = Conv2d(c, out_channels, 1, bias=True)
            output = Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=True)
            self.add_module(f"fpn_lateral{i + 2}", lateral)
            self.add_module(f"fpn_output{i + 2}", output)
            self.lateral.append(lateral)
            self.output.append(output)
        # detectron2 keeps them top-down (res5 first).
        self.lateral, self.output = self.lateral[::-1], self.output[::-1]

    def forward(self, x):
        feats = self.bottom_up(x)[::-1]  # res5, res4, res3, res2
        prev = self.lateral[0](feats[0])
        results = [self.output[0](prev)]
        for feat, lateral, output in zip(feats[1:], self.lateral[1:], self.output[1:]):
            top_down = F.interpolate(prev, scale_factor=2.0, mode="nearest")
            prev = lateral(feat) + top_down
            results.insert(0, output(prev))
        results.append(F.max_pool2d(results[-1], kernel_size=1, stride=2, padding=0))  # LastLevelMaxPool
        return results  # p2..p6


def build(in_channels, stride_in_1x1, norm):
    return nn.ModuleDict({"backbone": FPN(ResNet(in_channels, stride_in_1x1, norm), OUTS, FPN_CH)})


def randomise(model, g):
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            elif name.endswith("running_mean") or (name.endswith("bias") and ".norm." in name):
                t.copy_(torch.randn(t.shape, generator=g) * 0.2)
            elif name.endswith("weight") and t.dim() == 1:  # norm scale
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            elif name.endswith("weight"):  # conv kernel: He-scaled, so activations stay O(1)
                fan_in = t[0].numel()
                t.copy_(torch.randn(t.shape, generator=g) * (2.0 / fan_in) ** 0.5)
            else:  # FPN conv bias
                t.copy_(torch.randn(t.shape, generator=g) * 0.2)


def weights(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}


def fixture(path, seed, in_channels, stride_in_1x1, size, with_train):
    g = torch.Generator().manual_seed(seed)
    frozen = build(in_channels, stride_in_1x1, FrozenBatchNorm2d)
    randomise(frozen, g)
    state = weights(frozen)
    x = torch.randn(1, in_channels, *size, generator=g).float().double()
    with torch.no_grad():
        p = frozen["backbone"](x)
    tensors = dict(state)
    tensors["input"] = x.float()
    tensors.update({f"p{i + 2}": t for i, t in enumerate(p)})
    if with_train:
        bn = build(in_channels, stride_in_1x1, nn.BatchNorm2d)
        missing, unexpected = bn.load_state_dict(state, strict=False)
        assert not unexpected and all(k.endswith("num_batches_tracked") for k in missing), (missing, unexpected)
        bn.train()
        with torch.no_grad():
            pt = bn["backbone"](x)
        tensors.update({f"train.p{i + 2}": t for i, t in enumerate(pt)})
    tensors = {k: v.numpy() for k, v in tensors.items()}
    write_safetensors(path, tensors)
    print(f"{path}: {os.path.getsize(path)} bytes; shapes {[tuple(t.shape) for t in p]}")


def torch_checkpoint(path):
    """A small detectron2 training checkpoint as torch.save writes it (zip format), for the
    converter's test without torch: values by formula (the test knows them), a float64 and a
    non-contiguous tensor, the non-parameters it must drop, an optimizer state beside the model."""
    lateral = torch.nn.Parameter(torch.arange(16, dtype=torch.float32).reshape(4, 4, 1, 1) * 0.25)
    model = collections.OrderedDict([
        ("backbone.fpn_lateral2.weight", lateral),
        ("backbone.fpn_lateral2.bias", torch.arange(4, dtype=torch.float64) - 1.5),
        ("backbone.fpn_output2.weight", torch.arange(6, dtype=torch.float32).reshape(3, 2).t()),
        ("backbone.bottom_up.res2.0.conv1.norm.num_batches_tracked", torch.tensor(7)),
        ("pixel_mean", torch.tensor([103.53, 116.28, 123.675]).reshape(3, 1, 1)),
        ("pixel_std", torch.ones(3, 1, 1)),
    ])
    opt = torch.optim.SGD([lateral], lr=0.1, momentum=0.9)
    lateral.grad = torch.ones_like(lateral)
    opt.step()
    with torch.no_grad():
        lateral.copy_(torch.arange(16, dtype=torch.float32).reshape(4, 4, 1, 1) * 0.25)
    torch.save({"model": model, "optimizer": opt.state_dict(), "iteration": 7}, path)
    print(f"{path}: {os.path.getsize(path)} bytes")


def main():
    os.makedirs(OUT, exist_ok=True)
    torch_checkpoint(os.path.join(OUT, "detectron2_checkpoint.pth"))
    fixture(os.path.join(OUT, "backbone_fpn.safetensors"), 20241224, 3, True, (64, 32), True)
    fixture(os.path.join(OUT, "backbone_fpn_rgbd_3x3.safetensors"), 20241225, 4, False, (32, 32), False)


if __name__ == "__main__":
    main()
