#!/usr/bin/env python3
"""Writes the NMS and ROIAlign fixtures of fixtures/rcnn/ (torchvision.ops as the reference).

- nms.safetensors: for case i, `nms.{i}.boxes` (n, 4) f32 `[x1, y1, x2, y2]`, `nms.{i}.scores`
  (n,) f32, `nms.{i}.iou` (1,) f64 threshold and `nms.{i}.keep` i64, torchvision.ops.nms's kept
  indices; `bnms.{i}.*` the same with `bnms.{i}.idxs` (n,) u8 class ids for
  torchvision.ops.batched_nms. The cases hold tied scores, thresholds equal to an IoU of the case
  (a box at exactly the threshold is kept: the rule is IoU > threshold), zero-area boxes, and one
  batched case large enough (> 1000 boxes) for torchvision's per-class path.
- roi_align.safetensors: for case i, `ra.{i}.input` (N, C, H, W), `ra.{i}.rois` (K, 5)
  `[batch, x1, y1, x2, y2]`, `ra.{i}.params` (5,) f64 `[ph, pw, spatial_scale, sampling_ratio,
  aligned]`, `ra.{i}.out` torchvision.ops.roi_align's output, `ra.{i}.grad_out` a random
  upstream gradient and `ra.{i}.grad_input` the gradient of sum(out * grad_out) w.r.t. the
  input. Cases 0-5 are f64, 6-7 f32.
- multi_scale.safetensors: torchvision.ops.MultiScaleRoIAlign (f64, sampling_ratio 2): for case
  i, `ms.{i}.feat.{l}` (N, C, H_l, W_l) the levels in order, `ms.{i}.rois` (K, 5)
  `[batch, x1, y1, x2, y2]` (the image's boxes concatenated, as torchvision's rois),
  `ms.{i}.image_shapes` (N, 2) `(h, w)`, `ms.{i}.params` (4,) f64 `[ph, pw, sampling_ratio,
  canonical_scale]`, `ms.{i}.out`, `ms.{i}.grad_out` and `ms.{i}.grad_feat.{l}` as for ROIAlign,
  and `ms.{i}.levels` (K,) i64 the LevelMapper's level index of each ROI.

    PYTHONPATH=/tmp/tvlib /work/torchenv/bin/python scripts/torch_reference_rcnn_ops.py [out_dir]
"""
import os, sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch  # noqa: E402
from torchvision.ops import MultiScaleRoIAlign, batched_nms, box_iou, nms, roi_align  # noqa: E402

from torch_reference_msda import save  # noqa: E402  (the repo's safetensors writer)

torch.set_default_dtype(torch.float32)  # the writer's module sets float64 on import

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")


def random_boxes(g, n, size=20.0, max_wh=8.0):
    xy = torch.rand(n, 2, generator=g, dtype=torch.float32) * size
    wh = torch.rand(n, 2, generator=g, dtype=torch.float32) * max_wh
    return torch.cat([xy, xy + wh], 1)


def nms_cases(g):
    cases = []
    # 0: random boxes, scores with many ties (coarse levels).
    b = random_boxes(g, 40)
    s = (torch.rand(40, generator=g) * 5).floor().to(torch.float32) / 5
    cases.append((b, s, 0.3))
    # 1: thresholds equal to an IoU of the case (the f32 IoU, as a double).
    b = random_boxes(g, 30, size=10.0)
    s = torch.rand(30, generator=g, dtype=torch.float32)
    iou = box_iou(b, b)
    off = iou[(iou > 0.2) & (iou < 0.8)]
    cases.append((b, s, float(off[0])))
    cases.append((b, s, float(off[1])))
    # 3: zero-area and degenerate boxes among normal ones, tied scores.
    b = random_boxes(g, 20, size=6.0)
    b[3, 2] = b[3, 0]  # zero width
    b[7, 3] = b[7, 1]  # zero height
    b[11] = b[12]  # duplicates
    b[15] = torch.tensor([2.0, 2.0, 2.0, 2.0])
    b[16] = torch.tensor([2.0, 2.0, 2.0, 2.0])
    s = torch.full((20,), 0.5)
    s[::3] = 0.9
    cases.append((b, s, 0.5))
    # 4: all identical boxes and scores, threshold 0 (keeps the first index only)
    b = torch.tensor([[1.0, 1.0, 4.0, 5.0]]).repeat(6, 1)
    s = torch.ones(6)
    cases.append((b, s, 0.0))
    # 5: many boxes, detector-like threshold.
    b = random_boxes(g, 200, size=48.0, max_wh=24.0)
    s = torch.rand(200, generator=g, dtype=torch.float32)
    cases.append((b, s, 0.7))
    out = {}
    for i, (b, s, t) in enumerate(cases):
        out[f"nms.{i}.boxes"], out[f"nms.{i}.scores"] = b, s
        out[f"nms.{i}.iou"] = torch.tensor([t], dtype=torch.float64)
        out[f"nms.{i}.keep"] = nms(b, s, t)
    bcases = []
    b = random_boxes(g, 60, size=12.0)
    s = (torch.rand(60, generator=g) * 4).floor().to(torch.float32) / 4
    c = torch.randint(0, 4, (60,), generator=g)
    bcases.append((b, s, c, 0.5))
    b = random_boxes(g, 50, size=200.0, max_wh=60.0)
    s = torch.rand(50, generator=g, dtype=torch.float32)
    c = torch.randint(0, 7, (50,), generator=g) * 3  # sparse class ids
    bcases.append((b, s, c, 0.4))
    # > 1000 boxes: torchvision takes its per-class (vanilla) path.
    b = random_boxes(g, 1001, size=30.0, max_wh=40.0)
    s = torch.rand(1001, generator=g, dtype=torch.float32)
    c = torch.randint(0, 5, (1001,), generator=g)
    bcases.append((b, s, c, 0.5))
    for i, (b, s, c, t) in enumerate(bcases):
        out[f"bnms.{i}.boxes"], out[f"bnms.{i}.scores"] = b, s
        out[f"bnms.{i}.idxs"] = c.to(torch.uint8)  # small ids; u8 keeps the file small
        out[f"bnms.{i}.iou"] = torch.tensor([t], dtype=torch.float64)
        out[f"bnms.{i}.keep"] = batched_nms(b, s, c, t)
    return out


def roi_cases(g):
    def rois(k, n, w, h, scale=1.0, margin=3.0, dtype=torch.float64):
        bi = torch.randint(0, n, (k, 1), generator=g).to(dtype)
        x = (torch.rand(k, 2, generator=g, dtype=dtype) * (w + 2 * margin) - margin) / scale
        y = (torch.rand(k, 2, generator=g, dtype=dtype) * (h + 2 * margin) - margin) / scale
        x, _ = x.sort(1)
        y, _ = y.sort(1)
        return torch.cat([bi, x[:, :1], y[:, :1], x[:, 1:], y[:, 1:]], 1)

    cases = []
    f64 = torch.float64
    # (input shape, rois, (ph, pw), scale, sampling_ratio, aligned)
    r = rois(4, 2, 9, 7)
    r[0] = torch.tensor([0, 2.3, 1.7, 2.4, 1.75], dtype=f64)  # tiny
    r[1] = torch.tensor([1, -4.0, -3.0, 12.0, 10.0], dtype=f64)  # covers and exceeds the map
    r[2] = torch.tensor([1, -6.0, -5.0, -1.5, -1.2], dtype=f64)  # fully outside (top-left)
    cases.append(((2, 2, 7, 9), r, (7, 7), 1.0, -1, True))
    cases.append(((2, 2, 7, 9), r, (7, 7), 1.0, -1, False))
    cases.append(((2, 1, 7, 9), r, (3, 2), 1.0, 2, True))
    cases.append(((2, 1, 7, 9), r, (3, 2), 1.0, 2, False))
    r = rois(5, 1, 11, 6, scale=0.25)
    r[0] = torch.tensor([0, 10.0, 8.0, 10.5, 8.2], dtype=f64)  # tiny after scaling
    cases.append(((1, 2, 6, 11), r, (7, 7), 0.25, -1, True))
    cases.append(((1, 2, 6, 11), r, (2, 3), 0.25, 0, False))  # 0 is adaptive too
    r32 = rois(5, 2, 9, 7, dtype=torch.float32)
    r32[0] = torch.tensor([1, 8.5, 6.5, 9.5, 7.5])  # past the last pixel
    cases.append(((2, 3, 7, 9), r32, (7, 7), 1.0, -1, True))
    cases.append(((2, 3, 7, 9), r32, (4, 5), 0.5, 2, False))
    out = {}
    for i, (shape, r, (ph, pw), sc, sr, al) in enumerate(cases):
        x = torch.randn(*shape, generator=g, dtype=r.dtype).requires_grad_(True)
        y = roi_align(x, r, (ph, pw), spatial_scale=sc, sampling_ratio=sr, aligned=al)
        go = torch.randn(y.shape, generator=g, dtype=r.dtype)
        (gx,) = torch.autograd.grad((y * go).sum(), [x])
        out[f"ra.{i}.input"], out[f"ra.{i}.rois"], out[f"ra.{i}.out"] = x, r, y
        out[f"ra.{i}.params"] = torch.tensor([ph, pw, sc, sr, float(al)], dtype=f64)
        out[f"ra.{i}.grad_out"], out[f"ra.{i}.grad_input"] = go, gx
    return out


def multi_scale_cases(g):
    f64 = torch.float64
    cases = []
    # 0: one 64x64 image, 4 levels (strides 4-32), canonical scale 28 so that boxes of the
    # image span every level: level 2 for sqrt(area) < 14, 3 up to 28, 4 up to 56, 5 above.
    b = torch.tensor(
        [
            [10.0, 12.0, 15.0, 16.0],  # small: level 2
            [3.0, 4.0, 3.0, 9.0],  # zero area: log2(0) = -inf, clamped to level 2
            [20.0, 20.0, 34.0, 34.0],  # sqrt(area) = 14 exactly: level 3
            [5.5, 7.25, 27.0, 30.5],  # level 3
            [0.0, 0.0, 40.0, 38.0],  # level 4
            [30.0, 2.0, 63.0, 60.0],  # level 4
            [-8.0, -6.0, 70.0, 66.0],  # level 5, past the image
            [0.0, 0.0, 64.0, 64.0],  # level 5
        ],
        dtype=f64,
    )
    cases.append(([(1, 2, 16, 16), (1, 2, 8, 8), (1, 2, 4, 4), (1, 2, 2, 2)], [b], [(64, 64)], (7, 7), 28))
    # 1: two images of different sizes (the scales come from the largest height, 32), heights not
    # a power of two times the image's (7/32 rounds to 1/4), default canonical scale 224 (level 3
    # from sqrt(area) = 112, boxes far past the image), two levels, 3x2 bins.
    b0 = torch.tensor([[1.0, 2.0, 20.0, 25.0], [-40.0, -30.0, 80.0, 80.0], [-50.0, -50.0, 62.0, 62.0]], dtype=f64)
    b1 = torch.tensor([[2.0, 3.0, 12.0, 9.0], [-60.0, -40.0, 60.0, 90.0]], dtype=f64)
    cases.append(([(2, 1, 7, 6), (2, 1, 4, 3)], [b0, b1], [(30, 25), (32, 20)], (3, 2), 224))
    out = {}
    for i, (shapes, boxes, image_shapes, size, cs) in enumerate(cases):
        names = [f"p{l}" for l in range(len(shapes))]
        feats = [torch.randn(*s, generator=g, dtype=f64).requires_grad_(True) for s in shapes]
        m = MultiScaleRoIAlign(names, size, 2, canonical_scale=cs)
        y = m(dict(zip(names, feats)), boxes, image_shapes)
        go = torch.randn(y.shape, generator=g, dtype=f64)
        gfeats = torch.autograd.grad((y * go).sum(), feats)
        for l, (f, gf) in enumerate(zip(feats, gfeats)):
            out[f"ms.{i}.feat.{l}"], out[f"ms.{i}.grad_feat.{l}"] = f, gf
        ids = torch.cat([torch.full((len(bb), 1), j, dtype=f64) for j, bb in enumerate(boxes)])
        out[f"ms.{i}.rois"] = torch.cat([ids, torch.cat(boxes)], 1)
        out[f"ms.{i}.image_shapes"] = torch.tensor(image_shapes, dtype=torch.int64)
        out[f"ms.{i}.params"] = torch.tensor([size[0], size[1], 2, cs], dtype=f64)
        out[f"ms.{i}.out"], out[f"ms.{i}.grad_out"] = y, go
        out[f"ms.{i}.levels"] = m.map_levels(boxes)
    return out


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    g = torch.Generator().manual_seed(20240611)
    save(os.path.join(OUT, "nms.safetensors"), nms_cases(g))
    save(os.path.join(OUT, "roi_align.safetensors"), roi_cases(g))
    save(os.path.join(OUT, "multi_scale.safetensors"), multi_scale_cases(g))
