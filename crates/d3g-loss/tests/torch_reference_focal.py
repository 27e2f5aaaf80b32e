"""Reference numbers for the sigmoid focal class loss and matching cost of d3g-loss.

Prints the values pasted into `tests/d3g_loss/focal.rs` (`torch_reference_*`): Deformable
DETR's `SetCriterion.loss_labels` (torchvision's `sigmoid_focal_loss` formula, reduced as
`loss.mean(1).sum() / num_boxes * num_queries`), its gradient, and the reference
`HungarianMatcher` cost matrices with their assignment. Written out from
fundamentalvision/Deformable-DETR `models/{deformable_detr,matcher,segmentation}.py` and
facebookresearch/detr `util/box_ops.py`, so that neither repository nor torchvision is needed.

Run: python crates/d3g-loss/tests/torch_reference_focal.py  (torch and scipy; CI has neither,
hence the pasted numbers).
"""

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

torch.set_printoptions(precision=10)

# The case of the Rust test: 2 images, 4 queries, 3 classes (no no-object column).
LOGITS = [
    [[1.5, -0.5, 0.25], [-2.0, 0.75, -1.0], [15.0, -20.0, 0.0], [0.1, -0.3, 2.2]],
    [[-1.2, 0.4, 0.9], [0.0, 0.0, 0.0], [3.0, -3.0, 0.5], [-0.7, 1.8, -2.5]],
]
BOXES = [
    [[0.3, 0.3, 0.2, 0.2], [0.5, 0.5, 0.3, 0.1], [0.7, 0.6, 0.2, 0.3], [0.2, 0.8, 0.1, 0.1]],
    [[0.4, 0.4, 0.3, 0.3], [0.6, 0.3, 0.2, 0.2], [0.5, 0.7, 0.4, 0.2], [0.8, 0.8, 0.1, 0.2]],
]
# Targets: image 0 has labels [2, 0], image 1 has label [1]; the fixed matching of the loss.
TGT_LABELS = [[2, 0], [1]]
TGT_BOXES = [[[0.65, 0.6, 0.25, 0.3], [0.3, 0.35, 0.2, 0.2]], [[0.75, 0.8, 0.1, 0.25]]]
INDICES = [[(0, 1), (2, 0)], [(3, 0)]]


def sigmoid_focal_loss(inputs, targets, num_boxes, alpha=0.25, gamma=2.0):
    # Deformable DETR models/segmentation.py (torchvision's formula, then its reduction).
    prob = inputs.sigmoid()
    ce_loss = F.binary_cross_entropy_with_logits(inputs, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce_loss * ((1 - p_t) ** gamma)
    if alpha >= 0:
        alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
        loss = alpha_t * loss
    return loss.mean(1).sum() / num_boxes


def loss_labels(src_logits, alpha, gamma):
    # Deformable DETR models/deformable_detr.py SetCriterion.loss_labels.
    num_boxes = sum(len(t) for t in TGT_LABELS)
    batch_idx = torch.tensor([b for b, pairs in enumerate(INDICES) for _ in pairs])
    src_idx = torch.tensor([q for pairs in INDICES for q, _ in pairs])
    target_classes_o = torch.tensor(
        [TGT_LABELS[b][t] for b, pairs in enumerate(INDICES) for _, t in pairs]
    )
    b, q, c = src_logits.shape
    target_classes = torch.full((b, q), c, dtype=torch.int64)
    target_classes[(batch_idx, src_idx)] = target_classes_o
    onehot = torch.zeros((b, q, c + 1), dtype=src_logits.dtype)
    onehot.scatter_(2, target_classes.unsqueeze(-1), 1)
    onehot = onehot[:, :, :-1]
    return sigmoid_focal_loss(src_logits, onehot, num_boxes, alpha, gamma) * q


def box_cxcywh_to_xyxy(x):
    cx, cy, w, h = x.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def generalized_box_iou(a, b):
    # DETR util/box_ops.py.
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    lt = torch.max(a[:, None, :2], b[:, :2])
    rb = torch.min(a[:, None, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[:, :, 0] * wh[:, :, 1]
    union = area_a[:, None] + area_b - inter
    iou = inter / union
    lt = torch.min(a[:, None, :2], b[:, :2])
    rb = torch.max(a[:, None, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    area = wh[:, :, 0] * wh[:, :, 1]
    return iou - (area - union) / area


def matcher_costs(cost_class, cost_bbox, cost_giou, dtype):
    # Deformable DETR models/matcher.py HungarianMatcher.forward (α = 0.25, γ = 2 fixed there).
    logits = torch.tensor(LOGITS, dtype=dtype)
    bs, num_queries = logits.shape[:2]
    out_prob = logits.flatten(0, 1).sigmoid()
    out_bbox = torch.tensor(BOXES, dtype=dtype).flatten(0, 1)
    tgt_ids = torch.tensor([l for ls in TGT_LABELS for l in ls])
    tgt_bbox = torch.tensor([b for bs_ in TGT_BOXES for b in bs_], dtype=dtype)
    alpha, gamma = 0.25, 2.0
    neg_cost_class = (1 - alpha) * (out_prob**gamma) * (-(1 - out_prob + 1e-8).log())
    pos_cost_class = alpha * ((1 - out_prob) ** gamma) * (-(out_prob + 1e-8).log())
    class_cost = pos_cost_class[:, tgt_ids] - neg_cost_class[:, tgt_ids]
    bbox_cost = torch.cdist(out_bbox, tgt_bbox, p=1)
    giou_cost = -generalized_box_iou(box_cxcywh_to_xyxy(out_bbox), box_cxcywh_to_xyxy(tgt_bbox))
    C = cost_bbox * bbox_cost + cost_class * class_cost + cost_giou * giou_cost
    C = C.view(bs, num_queries, -1)
    class_cost = class_cost.view(bs, num_queries, -1)
    sizes = [len(t) for t in TGT_LABELS]
    out = []
    for i, (c, k) in enumerate(zip(C.split(sizes, -1), class_cost.split(sizes, -1))):
        rows, cols = linear_sum_assignment(c[i])
        out.append((k[i], c[i], list(zip(rows.tolist(), cols.tolist()))))
    return out


def main():
    for alpha, gamma in [(0.25, 2.0), (0.375, 1.5)]:  # exact in f32, as the config holds them
        for dtype in [torch.float64, torch.float32]:
            x = torch.tensor(LOGITS, dtype=dtype, requires_grad=True)
            loss = loss_labels(x, alpha, gamma)
            loss.backward()
            print(f"alpha {alpha} gamma {gamma} {dtype}: loss_ce = {loss.item()!r}")
            if dtype == torch.float64:
                print("  grad =", [round(v, 12) for v in x.grad.flatten().tolist()])
    # The matcher in f64: its f32 class cost is ill-conditioned where σ saturates
    # (σ(15) is 1 − 3.1e-7, a few f32 ulps below 1), so d3g-loss evaluates it in f64.
    for dtype in [torch.float64, torch.float32]:
        print(f"matcher in {dtype}:")
        for i, (k, c, pairs) in enumerate(matcher_costs(1.0, 5.0, 2.0, dtype)):
            print(f"  image {i} class cost =", [round(v, 9) for v in k.flatten().tolist()])
            print(f"  image {i} cost (1, 5, 2) =", [round(v, 9) for v in c.flatten().tolist()])
            print(f"  image {i} assignment =", pairs)


if __name__ == "__main__":
    main()
