#!/usr/bin/env python3
"""Writes fixtures/rcnn/roi_heads.safetensors: an independent PyTorch reference of detectron2's
ROIPooler (ROIAlignV2), the box head's losses and inference, the mask targets and loss, and the
box and mask heads' layers, written from detectron2's definitions (detectron2 itself is not
needed; torchvision.ops supplies roi_align and batched_nms).

Keys (f64 unless said otherwise):

- Pooler (`pool.*`): `pool.feat.{l}` (N, C, H_l, W_l) maps of strides 4, 8, 16, 32 of a 64×64
  input; `pool.boxes.{i}` (n_i, 4) f32 boxes of image i; `pool.canonical` (1,) the canonical box
  size; `pool.levels` (R,) i64, detectron2's `assign_boxes_to_levels` in f32 (floor(4 +
  log2(sqrt(area) / canonical + 1e-8)) clamped to [2, 5], minus 2); for S in (7, 14):
  `pool.out{S}` (R, C, S, S), the boxes pooled in input order by torchvision.ops.roi_align
  (aligned, sampling ratio 0, scale 1/stride) on their level; `pool.grad_out{S}` a random
  upstream gradient and `pool.grad_feat{S}.{l}` the gradient of sum(out * grad_out) per level
  (S = 7 only).
  The boxes include ones with sqrt(area) exactly at a level boundary and just below it.
- Box losses (`loss.*`): `loss.logits` (R, K+1), `loss.deltas` (R, 4K), `loss.boxes` (R, 4) f32
  ROI boxes, `loss.classes` (R,) i64 (K = background), `loss.gt_boxes` (R, 4) f32 (rows of
  background ROIs are unused), `loss.split` (2,) i64 ROIs per image; `loss.cls`, `loss.box_reg`
  (1,) and their gradients `loss.grad_cls_logits` (R, K+1), `loss.grad_box_deltas` (R, 4K).
- Inference (`inf.*`, f32): `inf.logits` (R, K+1), `inf.deltas` (R, 4K) (one row has an
  infinite delta, one NaN logits: both ROIs are dropped), `inf.proposals` (R, 4),
  `inf.image_size` (2,) i64 (h, w), `inf.params` (3,) f64 [score, nms, topk]; for the top-k
  variants t in (0: topk 50, 1: topk 4): `inf.{t}.boxes`, `inf.{t}.scores`, `inf.{t}.classes`
  i64, `inf.{t}.roi` i64 (the proposal row of each detection).
- Mask targets (`mask.*`): `mask.labels` (H, W) i64 label map (k + 1 on object k), `mask.boxes`
  (F, 4) f32, `mask.objects` (F,) i64, `mask.soft` (F, 28, 28) torchvision roi_align of each
  object's 0/1 mask at its box (scale 1, sampling 0, aligned).
- Mask loss (`mloss.*`): `mloss.logits` (F, K, 28, 28) (F = 3, K = 2), `mloss.classes` (F,) i64,
  `mloss.targets` (F, 28, 28) 0/1, `mloss.loss` (1,) and `mloss.grad` (F, K, 28, 28).
- Head layers (`head.*`): weights under detectron2's names (`roi_heads.box_head.fc1.weight`,
  …, `roi_heads.mask_head.deconv.weight`, …) for C = 4, box resolution 7, fc 8, K = 3, mask
  conv dim 5 with 4 convolutions; `head.box_in` (3, 4, 7, 7) → `head.cls` (3, 4),
  `head.bbox` (3, 12); `head.mask_in` (1, 4, 14, 14) → `head.mask` (1, 3, 28, 28).

    PYTHONPATH=/tmp/tvlib /work/torchenv/bin/python scripts/torch_reference_roi_heads.py [out_dir]
"""
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torchvision.ops import batched_nms, roi_align  # noqa: E402

from torch_reference_msda import save  # noqa: E402  (the repo's safetensors writer)

torch.set_default_dtype(torch.float32)

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")
STRIDES = (4, 8, 16, 32)
WEIGHTS = (10.0, 10.0, 5.0, 5.0)
SCALE_CLAMP = math.log(1000.0 / 16)


def assign_levels(boxes, canonical):
    # detectron2.modeling.poolers.assign_boxes_to_levels, on f32 boxes.
    sizes = torch.sqrt((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))
    lv = torch.floor(4 + torch.log2(sizes / canonical + 1e-8))
    return (torch.clamp(lv, min=2, max=5).to(torch.int64) - 2)


def pooler(feats, box_lists, size, canonical):
    boxes = torch.cat(box_lists)
    idx = torch.cat([torch.full((len(b), 1), float(i)) for i, b in enumerate(box_lists)])
    rois = torch.cat([idx, boxes], 1).to(torch.float64)
    levels = assign_levels(boxes, canonical)
    out = torch.zeros(len(boxes), feats[0].shape[1], size, size, dtype=torch.float64)
    for l, f in enumerate(feats):
        inds = torch.nonzero(levels == l).squeeze(1)
        if len(inds):
            out = out.index_put((inds,), roi_align(f, rois[inds], size, 1.0 / STRIDES[l], 0, True))
    return out, levels


def pool_cases(g):
    n, c, side = 2, 3, 64
    feats = [torch.randn(n, c, side // s, side // s, generator=g, dtype=torch.float64).requires_grad_()
             for s in STRIDES]
    canonical = 16.0
    b0 = torch.tensor([
        [10.0, 12.0, 18.0, 20.0],   # sqrt(area) = 8: level 3 exactly
        [10.0, 12.0, 18.0, 19.99],  # just below 8: level 2
        [0.0, 0.0, 32.0, 8.0],      # 16: level 4
        [3.0, 1.0, 19.0, 16.99],    # just below 16: level 3
        [-5.0, -4.0, 27.0, 28.0],   # 32: level 5, partly outside
        [5.0, 5.0, 5.0, 9.0],       # zero area: level 2
        [1.5, 2.25, 3.0, 4.5],      # tiny
    ])
    xy = torch.rand(6, 2, generator=g) * 56
    wh = torch.rand(6, 2, generator=g) * 40 + 1
    b1 = torch.cat([xy - 4, xy - 4 + wh], 1)
    b1 = torch.cat([b1, torch.tensor([[30.0, 30.0, 94.0, 62.0]])])  # level 5, exceeds the map
    lists = [b0, b1]
    out = {f"pool.feat.{l}": f for l, f in enumerate(feats)}
    out["pool.boxes.0"], out["pool.boxes.1"] = b0, b1
    out["pool.canonical"] = torch.tensor([canonical], dtype=torch.float64)
    for size in (7, 14):
        pooled, levels = pooler(feats, lists, size, canonical)
        out[f"pool.out{size}"], out["pool.levels"] = pooled.detach(), levels
        if size == 7:
            go = torch.randn(pooled.shape, generator=g, dtype=torch.float64)
            grads = torch.autograd.grad((pooled * go).sum(), feats)
            out["pool.grad_out7"] = go
            for l, gr in enumerate(grads):
                out[f"pool.grad_feat7.{l}"] = gr
    assert sorted(out["pool.levels"][:5].tolist()) == [0, 1, 1, 2, 3], out["pool.levels"]
    return out


def get_deltas(src, tgt):
    # detectron2 Box2BoxTransform.get_deltas
    sw, sh = src[:, 2] - src[:, 0], src[:, 3] - src[:, 1]
    sx, sy = src[:, 0] + 0.5 * sw, src[:, 1] + 0.5 * sh
    tw, th = tgt[:, 2] - tgt[:, 0], tgt[:, 3] - tgt[:, 1]
    tx, ty = tgt[:, 0] + 0.5 * tw, tgt[:, 1] + 0.5 * th
    wx, wy, ww, wh = WEIGHTS
    return torch.stack([wx * (tx - sx) / sw, wy * (ty - sy) / sh, ww * torch.log(tw / sw), wh * torch.log(th / sh)], 1)


def apply_deltas(deltas, boxes):
    # detectron2 Box2BoxTransform.apply_deltas
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    cx, cy = boxes[:, 0] + 0.5 * w, boxes[:, 1] + 0.5 * h
    wx, wy, ww, wh = WEIGHTS
    dx, dy = deltas[:, 0::4] / wx, deltas[:, 1::4] / wy
    dw = torch.clamp(deltas[:, 2::4] / ww, max=SCALE_CLAMP)
    dh = torch.clamp(deltas[:, 3::4] / wh, max=SCALE_CLAMP)
    px, py = dx * w[:, None] + cx[:, None], dy * h[:, None] + cy[:, None]
    pw, ph = torch.exp(dw) * w[:, None], torch.exp(dh) * h[:, None]
    out = torch.stack([px - 0.5 * pw, py - 0.5 * ph, px + 0.5 * pw, py + 0.5 * ph], 2)
    return out.reshape(deltas.shape)


def random_boxes(g, n, size, lo=4.0, hi=30.0):
    xy = torch.rand(n, 2, generator=g) * size
    wh = torch.rand(n, 2, generator=g) * (hi - lo) + lo
    return torch.cat([xy, xy + wh], 1)


def loss_cases(g):
    r, k = 10, 3
    logits = torch.randn(r, k + 1, generator=g, dtype=torch.float64).requires_grad_()
    deltas = torch.randn(r, 4 * k, generator=g, dtype=torch.float64).requires_grad_()
    boxes = random_boxes(g, r, 40.0)
    gt = boxes + torch.randn(r, 4, generator=g) * 2
    classes = torch.tensor([0, 2, 3, 1, 3, 3, 2, 3, 0, 3])
    # FastRCNNOutputLayers.losses: mean CE; L1 (smooth L1, beta 0) over fg of the gt class's
    # deltas against get_deltas, summed, over max(#ROIs, 1).
    loss_cls = F.cross_entropy(logits, classes, reduction="mean")
    fg = torch.nonzero((classes >= 0) & (classes < k)).squeeze(1)
    pred = deltas.view(r, k, 4)[fg, classes[fg]]
    target = get_deltas(boxes[fg].to(torch.float64), gt[fg].to(torch.float64))
    loss_box = (pred - target).abs().sum() / max(classes.numel(), 1)
    gl = torch.autograd.grad(loss_cls, logits)[0]
    gd = torch.autograd.grad(loss_box, deltas)[0]
    return {
        "loss.logits": logits.detach(), "loss.deltas": deltas.detach(), "loss.boxes": boxes,
        "loss.gt_boxes": gt, "loss.classes": classes, "loss.split": torch.tensor([6, 4]),
        "loss.cls": loss_cls.detach().reshape(1), "loss.box_reg": loss_box.detach().reshape(1),
        "loss.grad_cls_logits": gl, "loss.grad_box_deltas": gd,
    }


def inference(logits, deltas, proposals, image_size, score_thresh, nms_thresh, topk):
    # FastRCNNOutputLayers.inference -> fast_rcnn_inference_single_image
    scores = F.softmax(logits, dim=-1)
    boxes = apply_deltas(deltas, proposals)
    valid = torch.isfinite(boxes).all(dim=1) & torch.isfinite(scores).all(dim=1)
    rows = torch.nonzero(valid).squeeze(1)
    boxes, scores = boxes[valid], scores[valid]
    scores = scores[:, :-1]
    k = boxes.shape[1] // 4
    boxes = boxes.reshape(-1, 4)
    h, w = image_size
    boxes[:, 0].clamp_(min=0, max=w)
    boxes[:, 1].clamp_(min=0, max=h)
    boxes[:, 2].clamp_(min=0, max=w)
    boxes[:, 3].clamp_(min=0, max=h)
    boxes = boxes.view(-1, k, 4)
    mask = scores > score_thresh
    inds = mask.nonzero()
    boxes, scores = boxes[mask], scores[mask]
    keep = batched_nms(boxes, scores, inds[:, 1], nms_thresh)[:topk]
    return boxes[keep], scores[keep], inds[keep, 1], rows[inds[keep, 0]]


def inference_cases(g):
    r, k = 40, 3
    proposals = random_boxes(g, r, 40.0, 6.0, 26.0)
    # clustered proposals so that NMS has work to do
    proposals[20:] = proposals[:20] + torch.randn(20, 4, generator=g) * 1.5
    logits = torch.randn(r, k + 1, generator=g) * 2.0
    deltas = torch.randn(r, 4 * k, generator=g) * 0.6
    deltas[3, 4] = float("inf")
    logits[5, 1] = float("nan")
    image_size = (48, 56)
    out = {"inf.logits": logits, "inf.deltas": deltas, "inf.proposals": proposals,
           "inf.image_size": torch.tensor(image_size)}
    params = (0.05, 0.5)
    out["inf.params"] = torch.tensor([params[0], params[1], 50.0], dtype=torch.float64)
    for t, topk in enumerate((50, 4)):
        b, s, c, roi = inference(logits, deltas, proposals, image_size, params[0], params[1], topk)
        out[f"inf.{t}.boxes"], out[f"inf.{t}.scores"] = b, s
        out[f"inf.{t}.classes"], out[f"inf.{t}.roi"] = c, roi
    assert len(out["inf.0.scores"]) > 8 and 3 not in out["inf.0.roi"] and 5 not in out["inf.0.roi"]
    return out


def mask_cases(g):
    hgt, wid = 40, 36
    yy, xx = torch.meshgrid(torch.arange(hgt, dtype=torch.float64), torch.arange(wid, dtype=torch.float64),
                            indexing="ij")
    labels = torch.zeros(hgt, wid, dtype=torch.int64)
    labels[((yy - 12) / 9) ** 2 + ((xx - 10) / 7) ** 2 <= 1] = 1
    labels[(yy >= 20) & (yy < 37) & (xx >= 15) & (xx < 33)] = 2
    labels[((yy - 8) ** 2 + (xx - 28) ** 2 <= 36) & (labels == 0)] = 3
    boxes = torch.tensor([
        [2.0, 2.5, 18.0, 21.5],
        [14.0, 19.0, 33.5, 37.0],
        [21.2, 1.7, 34.9, 14.3],
        [-3.0, -2.0, 20.0, 25.0],
        [16.5, 22.25, 20.5, 26.75],
        [0.0, 0.0, 36.0, 40.0],
    ])
    objects = torch.tensor([0, 1, 2, 0, 1, 2])
    bits = (labels[None] == (objects[:, None, None] + 1)).to(torch.float64)
    rois = torch.cat([torch.arange(len(boxes), dtype=torch.float64)[:, None], boxes.to(torch.float64)], 1)
    soft = roi_align(bits[:, None], rois, (28, 28), 1.0, 0, True).squeeze(1)
    f, k = 3, 2
    logits = (torch.randn(f, k, 28, 28, generator=g, dtype=torch.float64) * 3).requires_grad_()
    classes = torch.tensor([1, 0, 1])
    targets = (torch.rand(f, 28, 28, generator=g) > 0.6).to(torch.float64)
    loss = F.binary_cross_entropy_with_logits(logits[torch.arange(f), classes], targets, reduction="mean")
    grad = torch.autograd.grad(loss, logits)[0]
    return {
        "mask.labels": labels, "mask.boxes": boxes, "mask.objects": objects, "mask.soft": soft,
        "mloss.logits": logits.detach(), "mloss.classes": classes, "mloss.targets": targets,
        "mloss.loss": loss.detach().reshape(1), "mloss.grad": grad,
    }


def head_cases(g):
    c, res, fc, k, dim = 4, 7, 8, 3, 5
    w = {}

    def p(name, *shape):
        w[name] = torch.randn(*shape, generator=g, dtype=torch.float64) * 0.3
        return w[name]

    fc1 = (p("roi_heads.box_head.fc1.weight", fc, c * res * res), p("roi_heads.box_head.fc1.bias", fc))
    fc2 = (p("roi_heads.box_head.fc2.weight", fc, fc), p("roi_heads.box_head.fc2.bias", fc))
    cls = (p("roi_heads.box_predictor.cls_score.weight", k + 1, fc), p("roi_heads.box_predictor.cls_score.bias", k + 1))
    bbox = (p("roi_heads.box_predictor.bbox_pred.weight", 4 * k, fc), p("roi_heads.box_predictor.bbox_pred.bias", 4 * k))
    x = torch.randn(3, c, res, res, generator=g, dtype=torch.float64)
    h = F.relu(F.linear(torch.flatten(x, 1), *fc1))
    h = F.relu(F.linear(h, *fc2))
    out = {"head.box_in": x, "head.cls": F.linear(h, *cls), "head.bbox": F.linear(h, *bbox)}
    convs = []
    cin = c
    for i in range(4):
        convs.append((p(f"roi_heads.mask_head.mask_fcn{i + 1}.weight", dim, cin, 3, 3),
                      p(f"roi_heads.mask_head.mask_fcn{i + 1}.bias", dim)))
        cin = dim
    deconv = (p("roi_heads.mask_head.deconv.weight", dim, dim, 2, 2), p("roi_heads.mask_head.deconv.bias", dim))
    pred = (p("roi_heads.mask_head.predictor.weight", k, dim, 1, 1), p("roi_heads.mask_head.predictor.bias", k))
    m = torch.randn(1, c, 14, 14, generator=g, dtype=torch.float64)
    y = m
    for cw, cb in convs:
        y = F.relu(F.conv2d(y, cw, cb, padding=1))
    y = F.relu(F.conv_transpose2d(y, *deconv, stride=2))
    out["head.mask_in"], out["head.mask"] = m, F.conv2d(y, *pred)
    out.update(w)
    return out


if __name__ == "__main__":
    g = torch.Generator().manual_seed(20250707)
    out = {}
    for part in (pool_cases, loss_cases, inference_cases, mask_cases, head_cases):
        out.update(part(g))
    save(os.path.join(OUT, "roi_heads.safetensors"), out)
