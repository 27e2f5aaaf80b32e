#!/usr/bin/env python3
"""Duplicate rate of the predictions in an interchange JSON Lines file (docs/metrics.md).

A prediction is a duplicate when its box overlaps a higher-scoring prediction of the same
image at IoU > 0.5, whatever the labels. Printed for every prediction and for those with
score > 0.5 (the OR/OP/IA threshold). Standard library only.

    python3 scripts/duplicate_rate.py run/predictions.jsonl [more.jsonl ...]
"""
import json
import sys


def iou(a, b):
    x1, y1, x2, y2 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def duplicate_rate(path, min_score):
    kept = duplicates = 0
    with open(path) as lines:
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                pred = json.loads(line)["pred"]
                boxes, scores = pred["boxes"], pred["scores"]
            except (ValueError, KeyError, TypeError) as err:
                sys.exit(f"{path} line {number}: not an interchange record ({err})")
            order = sorted((k for k in range(len(scores)) if scores[k] > min_score),
                           key=lambda k: -scores[k])
            for rank, k in enumerate(order):
                kept += 1
                if any(iou(boxes[k], boxes[j]) > 0.5 for j in order[:rank]):
                    duplicates += 1
    return duplicates, kept


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for path in sys.argv[1:]:
        for min_score in (float("-inf"), 0.5):
            dup, n = duplicate_rate(path, min_score)
            label = "all predictions" if min_score == float("-inf") else f"score > {min_score}"
            print(f"{path}, {label}: {dup} of {n} are duplicates ({100 * dup / max(n, 1):.1f} %)")
