#!/usr/bin/env python3
"""Writes fixtures/rcnn/rpn.safetensors: detectron2's RPN steps, re-written in PyTorch from
detectron2's definitions (DefaultAnchorGenerator, StandardRPNHead, RPN.forward's flattening,
Matcher, RPN.losses with smooth_l1_beta 0, find_top_rpn_proposals with
torchvision.ops.batched_nms), on a fixed small input.

Setup: image (24, 20) (h, w), two levels of strides 4 and 8 with feature maps (6, 5) and (3, 3),
one anchor size per level (8, 16), aspect ratios (0.5, 1, 2), offset 0; C = 4 channels, N = 3
images (the third without ground truth). The head and the losses run in float64, the proposals
in float32 (as detectron2, from the float32 cast of the head's outputs).

Tensors:
- `feat.{l}` (N, C, H_l, W_l) f64, the features; `proposal_generator.rpn_head.*` the head's
  weights under detectron2's names (f64).
- `anchors` (R, 4) f32, all anchors in level order; `objectness` (N, R) and `deltas` (N, R, 4)
  f64, the head's flattened outputs.
- `gt.{n}` (G_n, 4) f32 per image (G_2 = 0); `match_labels` (N, R) i64, the matcher's labels
  (IoU 0.3 / 0.7, low-quality matches on) before sampling; `labels` (N, R) i64, a fixed sample
  of them (a random part of the non-ignored entries set to -1, standing in for
  subsample_labels' draw); `matched` (N, R, 4) f32, each anchor's matched ground-truth box
  (zeros without ground truth).
- `params` (5,) f64 `[batch_size_per_image, pre_nms_topk, post_nms_topk, nms_thresh,
  min_box_size]`; `loss_cls`, `loss_loc` (1,) f64; `grad_feat.{l}` the gradient of
  loss_cls + loss_loc w.r.t. the features; `grad_objectness`, `grad_deltas` w.r.t. the head's
  flattened outputs.
- `prop_boxes.{n}` (K_n, 4) f32 and `prop_scores.{n}` (K_n,) f32, find_top_rpn_proposals' output
  per image (test mode).

    PYTHONPATH=/tmp/tvlib /work/torchenv/bin/python scripts/torch_reference_rpn.py [out_dir]
"""
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torchvision.ops import batched_nms  # noqa: E402

from torch_reference_msda import save  # noqa: E402  (the repo's safetensors writer)

torch.set_default_dtype(torch.float32)

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")

IMAGE = (24, 20)
STRIDES = [4, 8]
FEAT = [(6, 5), (3, 3)]
SIZES = [[8.0], [16.0]]
RATIOS = [0.5, 1.0, 2.0]
C, N = 4, 3
BATCH_PER_IMAGE, PRE, POST, NMS, MIN_SIZE = 16, 20, 18, 0.5, 0.0
SCALE_CLAMP = math.log(1000.0 / 16)


# DefaultAnchorGenerator
def generate_cell_anchors(sizes, aspect_ratios):
    anchors = []
    for size in sizes:
        area = size**2.0
        for aspect_ratio in aspect_ratios:
            w = math.sqrt(area / aspect_ratio)
            h = aspect_ratio * w
            anchors.append([-w / 2.0, -h / 2.0, w / 2.0, h / 2.0])
    return torch.tensor(anchors, dtype=torch.float32)


def grid_anchors(feat_sizes):
    out = []
    for (gh, gw), stride, sizes in zip(feat_sizes, STRIDES, SIZES):
        base = generate_cell_anchors(sizes, RATIOS)
        shifts_x = torch.arange(0.0, gw * stride, step=stride, dtype=torch.float32)
        shifts_y = torch.arange(0.0, gh * stride, step=stride, dtype=torch.float32)
        shift_y, shift_x = torch.meshgrid(shifts_y, shifts_x, indexing="ij")
        shift_x, shift_y = shift_x.reshape(-1), shift_y.reshape(-1)
        shifts = torch.stack((shift_x, shift_y, shift_x, shift_y), dim=1)
        out.append((shifts.view(-1, 1, 4) + base.view(1, -1, 4)).reshape(-1, 4))
    return out


# Box2BoxTransform, weights (1, 1, 1, 1)
def get_deltas(src, target):
    sw = src[:, 2] - src[:, 0]
    sh = src[:, 3] - src[:, 1]
    sx = src[:, 0] + 0.5 * sw
    sy = src[:, 1] + 0.5 * sh
    tw = target[:, 2] - target[:, 0]
    th = target[:, 3] - target[:, 1]
    tx = target[:, 0] + 0.5 * tw
    ty = target[:, 1] + 0.5 * th
    return torch.stack(((tx - sx) / sw, (ty - sy) / sh, torch.log(tw / sw), torch.log(th / sh)), dim=1)


def apply_deltas(deltas, boxes):
    deltas = deltas.float()
    boxes = boxes.to(deltas.dtype)
    widths = boxes[:, 2] - boxes[:, 0]
    heights = boxes[:, 3] - boxes[:, 1]
    ctr_x = boxes[:, 0] + 0.5 * widths
    ctr_y = boxes[:, 1] + 0.5 * heights
    dx, dy = deltas[:, 0::4], deltas[:, 1::4]
    dw = torch.clamp(deltas[:, 2::4], max=SCALE_CLAMP)
    dh = torch.clamp(deltas[:, 3::4], max=SCALE_CLAMP)
    px = dx * widths[:, None] + ctr_x[:, None]
    py = dy * heights[:, None] + ctr_y[:, None]
    pw = torch.exp(dw) * widths[:, None]
    ph = torch.exp(dh) * heights[:, None]
    return torch.cat((px - 0.5 * pw, py - 0.5 * ph, px + 0.5 * pw, py + 0.5 * ph), dim=1)


# pairwise_iou and Matcher([0.3, 0.7], [0, -1, 1], allow_low_quality_matches=True)
def pairwise_iou(b1, b2):
    area1 = (b1[:, 2] - b1[:, 0]) * (b1[:, 3] - b1[:, 1])
    area2 = (b2[:, 2] - b2[:, 0]) * (b2[:, 3] - b2[:, 1])
    wh = torch.min(b1[:, None, 2:], b2[:, 2:]) - torch.max(b1[:, None, :2], b2[:, :2])
    inter = wh.clamp(min=0).prod(dim=2)
    return torch.where(inter > 0, inter / (area1[:, None] + area2 - inter), torch.zeros(1, dtype=inter.dtype))


def match(q):
    r = q.shape[1]
    if q.numel() == 0:
        return torch.zeros(r, dtype=torch.int64), torch.zeros(r, dtype=torch.int64)
    vals, idx = q.max(dim=0)
    labels = torch.ones(r, dtype=torch.int64)
    for l, lo, hi in zip([0, -1, 1], [-float("inf"), 0.3, 0.7], [0.3, 0.7, float("inf")]):
        labels[(vals >= lo) & (vals < hi)] = l
    best, _ = q.max(dim=1)
    _, pred = torch.nonzero(q == best[:, None], as_tuple=True)
    labels[pred] = 1
    return idx, labels


def main():
    g = torch.Generator().manual_seed(20240611)
    feats = [torch.randn(N, C, h, w, generator=g, dtype=torch.float64).requires_grad_() for h, w in FEAT]
    a = len(SIZES[0]) * len(RATIOS)
    p = "proposal_generator.rpn_head"
    wts = {
        f"{p}.conv.weight": torch.randn(C, C, 3, 3, generator=g, dtype=torch.float64) * 0.3,
        f"{p}.conv.bias": torch.randn(C, generator=g, dtype=torch.float64) * 0.1,
        f"{p}.objectness_logits.weight": torch.randn(a, C, 1, 1, generator=g, dtype=torch.float64) * 0.8,
        f"{p}.objectness_logits.bias": torch.randn(a, generator=g, dtype=torch.float64) * 0.1,
        f"{p}.anchor_deltas.weight": torch.randn(4 * a, C, 1, 1, generator=g, dtype=torch.float64) * 0.3,
        f"{p}.anchor_deltas.bias": torch.randn(4 * a, generator=g, dtype=torch.float64) * 0.1,
    }
    # StandardRPNHead and RPN.forward's flattening.
    logits, deltas = [], []
    for x in feats:
        t = F.relu(F.conv2d(x, wts[f"{p}.conv.weight"], wts[f"{p}.conv.bias"], padding=1))
        o = F.conv2d(t, wts[f"{p}.objectness_logits.weight"], wts[f"{p}.objectness_logits.bias"])
        d = F.conv2d(t, wts[f"{p}.anchor_deltas.weight"], wts[f"{p}.anchor_deltas.bias"])
        logits.append(o.permute(0, 2, 3, 1).flatten(1))
        deltas.append(d.view(d.shape[0], -1, 4, d.shape[-2], d.shape[-1]).permute(0, 3, 4, 1, 2).flatten(1, -2))
    for t in logits + deltas:
        t.retain_grad()
    anchors_l = grid_anchors(FEAT)
    anchors = torch.cat(anchors_l)
    r = anchors.shape[0]

    # Ground truth and the matcher's labels, then a fixed sample.
    gts = [
        torch.tensor([[1.0, 2.0, 9.0, 11.0], [8.5, 4.0, 19.0, 22.0], [3.0, 14.0, 7.5, 17.0]]),
        torch.tensor([[2.0, 1.0, 18.0, 21.0], [4.0, 4.0, 12.0, 12.0]]),
        torch.zeros(0, 4),
    ]
    match_labels, labels, matched = [], [], []
    for gt in gts:
        idx, lab = match(pairwise_iou(gt, anchors))
        match_labels.append(lab)
        sampled = lab.clone()
        drop = (torch.rand(r, generator=g) < 0.4) & (lab >= 0)
        sampled[drop] = -1
        labels.append(sampled)
        matched.append(gt[idx] if len(gt) else torch.zeros(r, 4))
    labels_t = torch.stack(labels)
    matched_t = torch.stack(matched)

    # RPN.losses (smooth L1 with beta 0 is L1).
    obj_cat = torch.cat(logits, dim=1)
    del_cat = torch.cat(deltas, dim=1)
    pos = labels_t == 1
    gt_deltas = torch.stack([get_deltas(anchors, m) for m in matched_t]).double()
    loss_loc = (del_cat[pos] - gt_deltas[pos]).abs().sum()
    valid = labels_t >= 0
    loss_cls = F.binary_cross_entropy_with_logits(obj_cat[valid], labels_t[valid].double(), reduction="sum")
    norm = BATCH_PER_IMAGE * N
    loss_cls, loss_loc = loss_cls / norm, loss_loc / norm
    obj_cat.retain_grad()
    del_cat.retain_grad()
    (loss_cls + loss_loc).backward()

    # find_top_rpn_proposals (test mode), from the float32 outputs.
    props = []
    with torch.no_grad():
        proposals = [
            apply_deltas(d.float().reshape(-1, 4), al.unsqueeze(0).expand(N, -1, -1).reshape(-1, 4)).view(N, -1, 4)
            for d, al in zip(deltas, anchors_l)
        ]
        tk_s, tk_p, lvl = [], [], []
        batch_idx = torch.arange(N)
        for level_id, (pi, li) in enumerate(zip(proposals, logits)):
            li = li.float()
            k = min(li.shape[1], PRE)
            s, ix = li.topk(k, dim=1)
            tk_p.append(pi[batch_idx[:, None], ix])
            tk_s.append(s)
            lvl.append(torch.full((k,), level_id, dtype=torch.int64))
        tk_s, tk_p, lvl = torch.cat(tk_s, 1), torch.cat(tk_p, 1), torch.cat(lvl)
        for n in range(N):
            boxes, scores, lv = tk_p[n].clone(), tk_s[n], lvl
            h, w = IMAGE
            boxes[:, 0].clamp_(min=0, max=w)
            boxes[:, 1].clamp_(min=0, max=h)
            boxes[:, 2].clamp_(min=0, max=w)
            boxes[:, 3].clamp_(min=0, max=h)
            keep = ((boxes[:, 2] - boxes[:, 0]) > MIN_SIZE) & ((boxes[:, 3] - boxes[:, 1]) > MIN_SIZE)
            boxes, scores, lv = boxes[keep], scores[keep], lv[keep]
            kept = batched_nms(boxes, scores, lv, NMS)[:POST]
            print(f"image {n}: {len(tk_s[n])} top-k, {int(keep.sum())} non-empty, "
                  f"{len(batched_nms(boxes, scores, lv, NMS))} after NMS, {len(kept)} kept")
            props.append((boxes[kept], scores[kept]))

    out = {f"feat.{l}": x.detach() for l, x in enumerate(feats)}
    out.update(wts)
    out.update({
        "anchors": anchors,
        "objectness": obj_cat.detach(),
        "deltas": del_cat.detach(),
        "match_labels": torch.stack(match_labels),
        "labels": labels_t,
        "matched": matched_t,
        "params": torch.tensor([BATCH_PER_IMAGE, PRE, POST, NMS, MIN_SIZE], dtype=torch.float64),
        "loss_cls": loss_cls.detach().reshape(1),
        "loss_loc": loss_loc.detach().reshape(1),
        "grad_objectness": obj_cat.grad,
        "grad_deltas": del_cat.grad,
    })
    for n, gt in enumerate(gts):
        out[f"gt.{n}"] = gt
    for l, x in enumerate(feats):
        out[f"grad_feat.{l}"] = x.grad
    for n, (b, s) in enumerate(props):
        out[f"prop_boxes.{n}"] = b
        out[f"prop_scores.{n}"] = s
    print("fg per image", [int((x == 1).sum()) for x in labels], "sampled", [int((x >= 0).sum()) for x in labels])
    print("losses", loss_cls.item(), loss_loc.item())
    save(os.path.join(OUT, "rpn.safetensors"), out)


if __name__ == "__main__":
    main()
