"""Reference COCO mAP for the cross-check in pycocotools.rs.

Usage: pycocotools_check.py CASES.jsonl MODE THRESHOLDS.json OUT.json

Reads the d3g interchange JSONL (the same file the Rust evaluator reads) and runs
pycocotools COCOeval (bbox) on it, writing {"map", "map_50", "map_75", "per_class"}.
MODE "torchmetrics" reproduces what torchmetrics' MeanAveragePrecision hands pycocotools:
float32 boxes converted to xywh in float32, float32 scores, and its float32 linspace
thresholds (read from THRESHOLDS.json). MODE "pycocotools" uses float64 inputs and
pycocotools' own default thresholds.
"""
import json
import sys

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


def xywh(box, mode):
    if mode == "torchmetrics":
        b = np.asarray(box, dtype=np.float32)
        return [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]
    return [box[0], box[1], box[2] - box[0], box[3] - box[1]]


def score(s, mode):
    return float(np.float32(s)) if mode == "torchmetrics" else s


def main():
    cases, mode, thresholds, out = sys.argv[1:5]
    images, anns, dets, cats = [], [], [], set()
    with open(cases) as f:
        lines = [line for line in f if line.strip()]
    for img_id, line in enumerate(lines):
        r = json.loads(line)
        images.append({"id": img_id})
        for box, label in zip(r["gt"]["boxes"], r["gt"]["labels"]):
            b = xywh(box, mode)
            anns.append({"id": len(anns) + 1, "image_id": img_id, "category_id": label,
                         "bbox": b, "area": b[2] * b[3], "iscrowd": 0})
            cats.add(label)
        p = r["pred"]
        for box, label, s in zip(p["boxes"], p["labels"], p["scores"]):
            dets.append({"image_id": img_id, "category_id": label,
                         "bbox": xywh(box, mode), "score": score(s, mode)})
            cats.add(label)
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns,
                  "categories": [{"id": c} for c in sorted(cats)]}
    gt.createIndex()
    dt = gt.loadRes(dets)
    ev = COCOeval(gt, dt, "bbox")
    if mode == "torchmetrics":
        with open(thresholds) as f:
            t = json.load(f)
        ev.params.iouThrs = np.array(t["iou_thresholds"], dtype=np.float64)
        ev.params.recThrs = np.array(t["rec_thresholds"], dtype=np.float64)
    ev.evaluate()
    ev.accumulate()
    prec = ev.eval["precision"][:, :, :, 0, -1]  # area "all", maxDets 100
    i50 = int(np.where(ev.params.iouThrs == 0.5)[0][0])
    i75 = int(np.where(ev.params.iouThrs == 0.75)[0][0])

    def mean(s):
        s = s[s > -1]
        return float(np.mean(s)) if s.size else None

    per_class = {str(c): mean(prec[:, :, k]) for k, c in enumerate(ev.params.catIds)}
    res = {"map": mean(prec), "map_50": mean(prec[i50]), "map_75": mean(prec[i75]),
           "per_class": per_class}
    with open(out, "w") as f:
        json.dump(res, f)


if __name__ == "__main__":
    main()
