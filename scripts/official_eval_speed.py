#!/usr/bin/env python3
"""Speed of the released D3G evaluation next to d3g-metrics, on the same JSON Lines file.

What it measures
----------------
Three evaluators score the same interchange JSON Lines file (docs/metrics.md, "Input"):

* **released**: the evaluation of paolotron/D3G at commit 3e1e3d4, as its
  `GraphEvaluator` (data/eval_metagraspnet.py) runs it at test time: `process()` once per
  image (torchmetrics `MeanAveragePrecision` and `IntersectionOverUnion` forward passes,
  the graph conversion, `pack_instance`, the VMRN `RelationshipEval`), then `evaluate()`
  (torchmetrics mAP over the data set, VMRN OR/OP/IA, and `metrics.oi_eval.eval_rel_results`,
  the OpenImages AP_rel / phrase AP / R@50). Its files are extracted with `git show` from
  the read-only mirror into a temporary folder and patched as little as needed to run
  (`PATCHES` below says what and why; the run prints them). Two timings are reported:
  *metric only* (constructing the evaluator, `process()` for every image, `evaluate()`)
  and *with parsing* (also reading the file, `json.loads` of every line and building the
  tensors and detectron2-like structures that `GraphEvaluator` reads). A per-component
  breakdown of the metric-only time is printed for the fastest round.
* **d3g eval**: `d3g eval --input FILE --protocol d3g --json REPORT` as a subprocess, timed with
  `time.perf_counter` around the whole subprocess. Nothing is subtracted: the time includes
  process start, reading and parsing the file, scoring, and writing the table and the JSON
  report. The d3g protocol (the default) is the one that reproduces the released code.
  A first run after some seconds of other work or idleness takes longer than back-to-back
  repeats (on the machine this was written on, about 0.3 s against 0.15 s, the difference
  being system time); the interleaving measures the first kind.
* **d3g_metrics**: the Python binding of the crate, if the interpreter given by
  `--d3g-python` imports it. A short child process imports it and times, in-process
  (`perf_counter` around each call only, so interpreter start and import are excluded):
  `records = d3g_metrics.load_jsonl(FILE)` (reading and parsing the file into records
  kept in Rust), then `d3g_metrics.evaluate(records, protocol="d3g")`: **d3g scoring
  only**, the counterpart of the released *metric only* time (checking and scoring every
  image, the data-set metrics, and the report handed back as a dict); then
  `d3g_metrics.evaluate_jsonl(FILE)`, reading, parsing and scoring in one call. The
  binding checks that the two reports are the same.

Each evaluator runs `--rounds` times (default 3), alternating (released, d3g eval,
d3g_metrics, then again). Before each round the script waits until the 1-minute load
average (`os.getloadavg()`, what `uptime` prints) is below `--max-load` (default 2.5),
polling every 10 s for up to 10 minutes, then goes on and notes the load. It reports the
min and the median of each, their ratios, and, as a check that the same thing was
computed, the released numbers (mAP, mAP@50, AP_rel, phrase AP, R@50, OR, OP, IA) next to
the `overall` group of the d3g report. The like-for-like ratio is released metric only over
d3g scoring only (both exclude reading and parsing the file); the whole-process ratios are
released metric only over `d3g eval` and over `evaluate_jsonl`. After the timing (not timed) it reruns the released
`eval_rel_results` once as released and once with its numpy argsorts made stable: the
released code sorts with numpy's default quicksort, which orders exact score ties
arbitrarily, where d3g sorts stably (docs/metrics.md, Q7), so AP_rel, phrase AP and R@50
may differ on ties; with stable sorts they should equal d3g's (`--no-tie-check` skips it).

The released code runs single-process Python (torch with its default intra-op threads);
d3g parses and scores on every core (rayon). Both are timed as they ship.

Environment
-----------
The released code needs torch, numpy, torchmetrics, pycocotools and tqdm; it imports
torchvision and detectron2, which are replaced by shims (below). With the CPU torch in
/work/torchenv, put the other packages in a side folder (nothing is installed into the
torch environment itself):

    /work/torchenv/bin/python -m pip install --no-deps --target /work/official-eval-deps \\
        torchmetrics==1.3.2 lightning-utilities==0.15.3 pycocotools==2.0.11 tqdm packaging

torchmetrics 1.3.2 is the release that went with the torch 2.2.0 pinned in the released
requirements.txt. lightning-utilities 0.15 (rather than the 0.11 of that time) finds
packages through importlib.metadata, which the shim below satisfies, where 0.11 needs
pkg_resources, which the current setuptools no longer ships.

Where OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE are set (as on this machine), they select
older OpenBLAS kernels that slow a current numpy; unset both for the timing command. The
released evaluation does little BLAS work, and the run prints their values.

Shims, written into the temporary folder and put first on sys.path:

* `torchvision` (not installed): `torchvision.ops.box_iou`, `box_area` and `box_convert`
  implemented with torch, line for line the formulas of torchvision 0.17 (standard IoU,
  `w = x2 - x1`, no +1; `_upcast` of the same dtypes), plus a `torchvision-0.17.0.dist-info`
  so that torchmetrics' `RequirementCache("torchvision>=0.8.0")` sees a version and
  defines `MeanAveragePrecision` and `IntersectionOverUnion`. The released code calls
  `box_iou` in vrmn_relationship.py (OR/OP/IA matching); torchmetrics calls `box_iou` in
  `IntersectionOverUnion` and `box_convert` (xyxy -> xywh) in `MeanAveragePrecision`.
* `detectron2.evaluation.DatasetEvaluator` (not installed): the empty base class of
  `GraphEvaluator` (detectron2's own defines `reset`, `process` and `evaluate` as no-ops).
  The records are handed over in stand-ins for detectron2's `Instances` and `Boxes`, which
  offer what `GraphEvaluator` reads: `get_fields()` and `.tensor`.

How each record becomes the released code's input (data/eval_metagraspnet.py and the
dataset mappers): GT boxes float32 `[N, 4]` (detectron2 `Boxes`), GT labels int64,
`dense_gt` = the transpose of the interchange `gt.graph` as int64 (the released code's
`A[a][b] = 1`: a lies on b; interchange `G[i][j] = 1`: i is blocked by j, so A = Gᵀ);
predictions: every slot, boxes float32, scores float32, labels int64, and
`graph_all` = (pred.graph > 0.5)ᵀ as bool (the model thresholds `sigmoid > 0.5` before
the evaluator sees the graph). The data set name has no "real" in it, so labels are kept
(`classless` false), and `thresh` = 0.5 (`cfg.TEST.GRAPH_THRESH` of utils/configs.py).

How to run
----------
From the workspace root, with `target/release/d3g` built (`cargo build --release -p
d3g-cli`) and, optionally, `.venv` holding the d3g_metrics binding: write the evaluator
benchmark's data set (1,000 images, 100 slots, 1-35 GT objects, 20 classes) and time it
(unsetting the OPENBLAS_* variables for this command only, see the environment notes):

    CARGO_TARGET_DIR=/work/target-metrics nice -n 10 cargo run --release -p d3g-metrics \\
        --example bench_dataset > /tmp/bench1000.jsonl   # sha256 1f92f82a...
    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE /work/torchenv/bin/python \\
        scripts/official_eval_speed.py --input /tmp/bench1000.jsonl \\
        --deps /work/official-eval-deps --d3g target/release/d3g \\
        --d3g-python .venv/bin/python --out /tmp/official_eval_speed.json

`--quick` runs one round without the load wait (a smoke test). `--out` also writes every
measurement as JSON.

Measured on an AMD EPYC Zen 5, 2 vCPUs, AVX-512 (EPYC-Zen5-AVX512), shared, 1-minute load
1.6-2.4 before the rounds: released 27.7 s metric only (min and median of 3; 29.3 s with
parsing), `d3g eval` 0.33 / 0.34 s (min / median), `evaluate_jsonl` 0.22 / 0.23 s: the
released evaluation takes about 85x as long as `d3g eval` (127x the in-process call). The
numbers agree (OR, OP, IA exactly; mAP, mAP@50 to 1e-8, torchmetrics' float32 output;
AP_rel, phrase AP, R@50 exactly once the released sorts are made stable, Q7). A later run
with the scoring-only time, at load 3.4-3.5 (other builds on both vCPUs: released 61-89 s
metric only), measured d3g scoring only at 0.132 / 0.134 s, 461x / 487x faster than the
released metric-only time (docs/results/2026-12-24-amd-epyc-zen5-avx512-official-eval-
speed.json).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import io
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MIRROR = "/work/.mirror/paolotron+D3G/repo"
COMMIT = "3e1e3d4"
DATASET_NAME = "meta_graspnet_v2_synth_test"  # no "real": labels kept (classless false)
GRAPH_THRESH = 0.5  # cfg.TEST.GRAPH_THRESH (utils/configs.py)

# The released files the evaluation imports (metrics/__init__.py is empty).
FILES = [
    "metrics/__init__.py",
    "metrics/ap_eval_rel.py",
    "metrics/bounding_box.py",
    "metrics/calculate_ap_results.py",
    "metrics/common.py",
    "metrics/oi_eval.py",
    "metrics/sg_eval.py",
    "metrics/vrmn_relationship.py",
    "data/eval_metagraspnet.py",
]

# (file, old text, new text, what and why). Each old text must occur exactly once.
PATCHES = [
    (
        "data/eval_metagraspnet.py",
        "        self.det_only = det_only\n",
        "        self.det_only = det_only\n        self.save_all = False\n",
        "GraphEvaluator.__init__: set `self.save_all = False`. process() reads "
        "`self.save_all`, which the released code never sets (AttributeError on the "
        "first image); False skips the optional dump of raw predictions, which also "
        "needs the never-created `self.save_list`. No metric depends on it.",
    ),
    (
        "data/eval_metagraspnet.py",
        "        overall_accuracy = self.OverallAccuracy.compute()\n",
        "",
        "GraphEvaluator.evaluate: drop `self.OverallAccuracy.compute()`. No "
        "`OverallAccuracy` metric is defined anywhere in the released code "
        "(AttributeError).",
    ),
    (
        "data/eval_metagraspnet.py",
        "            'eval/overall_accuracy': overall_accuracy.item(),\n",
        "",
        "GraphEvaluator.evaluate: drop the 'eval/overall_accuracy' key that reads the "
        "value removed above.",
    ),
    (
        "metrics/vrmn_relationship.py",
        "            'all_correct': 0\n        }",
        "            'all_correct': 0,\n            'ngt_rel': ngt_rel,\n        }",
        "do_rel_single_image_eval, early return (no kept prediction pair): add "
        "'ngt_rel': n_gt(n_gt-1)/2. RelationshipEval.compute() divides by the summed "
        "'ngt_rel', which no result dict carries (KeyError); the commented-out "
        "`return 0, 0, num_gt * (num_gt - 1) /2` above it shows the intent.",
    ),
    (
        "metrics/vrmn_relationship.py",
        "        'all_correct': fp == 0 and tp == ngt_rel\n    }",
        "        'all_correct': fp == 0 and tp == ngt_rel,\n        'ngt_rel': ngt_rel,\n    }",
        "do_rel_single_image_eval, main return: add 'ngt_rel' likewise (the dead "
        "`return tp, fp, ngt_rel` after it shows the intent: OR = sum TP / sum "
        "n_gt(n_gt-1)/2, the VMRN definition).",
    ),
]

REPLACED = [
    (
        "data/__init__.py",
        "not copied: an empty package __init__ is used. The released one imports the "
        "dataset mappers (detectron2, augmentations), which the evaluation does not use.",
    ),
]

TORCHVISION_OPS = '''"""Shim of torchvision.ops for the released D3G evaluation: box_area, box_iou and
box_convert written with torch as in torchvision 0.17 (torchvision/ops/boxes.py)."""
import torch


def _upcast(t):
    # torchvision: protects from numerical overflows in multiplications
    if t.is_floating_point():
        return t if t.dtype in (torch.float32, torch.float64) else t.float()
    return t if t.dtype in (torch.int32, torch.int64) else t.int()


def box_area(boxes):
    boxes = _upcast(boxes)
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def _box_inter_union(boxes1, boxes2):
    area1 = box_area(boxes1)
    area2 = box_area(boxes2)
    lt = torch.max(boxes1[:, None, :2], boxes2[:, :2])  # [N,M,2]
    rb = torch.min(boxes1[:, None, 2:], boxes2[:, 2:])  # [N,M,2]
    wh = _upcast(rb - lt).clamp(min=0)  # [N,M,2]
    inter = wh[:, :, 0] * wh[:, :, 1]  # [N,M]
    union = area1[:, None] + area2 - inter
    return inter, union


def box_iou(boxes1, boxes2):
    inter, union = _box_inter_union(boxes1, boxes2)
    return inter / union


def _box_cxcywh_to_xyxy(boxes):
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), dim=-1)


def _box_xyxy_to_cxcywh(boxes):
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack(((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1), dim=-1)


def _box_xywh_to_xyxy(boxes):
    x, y, w, h = boxes.unbind(-1)
    return torch.stack([x, y, x + w, y + h], dim=-1)


def _box_xyxy_to_xywh(boxes):
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack((x1, y1, x2 - x1, y2 - y1), dim=-1)


def box_convert(boxes, in_fmt, out_fmt):
    allowed = ("xyxy", "xywh", "cxcywh")
    if in_fmt not in allowed or out_fmt not in allowed:
        raise ValueError("Unsupported Bounding Box Conversions for given in_fmt and out_fmt")
    if in_fmt == out_fmt:
        return boxes.clone()
    if in_fmt != "xyxy" and out_fmt != "xyxy":
        boxes = _box_xywh_to_xyxy(boxes) if in_fmt == "xywh" else _box_cxcywh_to_xyxy(boxes)
        in_fmt = "xyxy"
    if in_fmt == "xyxy":
        if out_fmt == "xywh":
            return _box_xyxy_to_xywh(boxes)
        return _box_xyxy_to_cxcywh(boxes)
    if out_fmt == "xyxy":
        if in_fmt == "xywh":
            return _box_xywh_to_xyxy(boxes)
        return _box_cxcywh_to_xyxy(boxes)
    raise ValueError("unreachable")
'''

DETECTRON2_EVALUATION = '''"""Shim of detectron2.evaluation for the released D3G evaluation: the base class only."""


class DatasetEvaluator:
    def reset(self):
        pass

    def process(self, inputs, outputs):
        pass

    def evaluate(self):
        pass
'''


# --------------------------------------------------------------------------------------
# the released code


def extract_reference(mirror: str, commit: str, dest: Path) -> str:
    """Copies FILES at `commit` into dest, applies PATCHES, writes the shims; returns the
    full commit hash."""
    full = subprocess.run(
        ["git", "-C", mirror, "rev-parse", commit], check=True, capture_output=True, text=True
    ).stdout.strip()
    for rel in FILES:
        text = subprocess.run(
            ["git", "-C", mirror, "show", f"{full}:{rel}"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        path = dest / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (dest / "data/__init__.py").write_text("")
    for rel, old, new, _why in PATCHES:
        path = dest / rel
        text = path.read_text()
        n = text.count(old)
        if n != 1:
            raise SystemExit(f"patch of {rel} expects its text once, found {n}: {old!r}")
        path.write_text(text.replace(old, new))
    shims = dest / "_shims"
    (shims / "torchvision/ops").mkdir(parents=True)
    (shims / "torchvision/__init__.py").write_text(
        '"""Shim: see torchvision/ops."""\n__version__ = "0.17.0"\nfrom . import ops\n'
    )
    (shims / "torchvision/ops/__init__.py").write_text(TORCHVISION_OPS)
    meta = shims / "torchvision-0.17.0.dist-info"
    meta.mkdir()
    (meta / "METADATA").write_text("Metadata-Version: 2.1\nName: torchvision\nVersion: 0.17.0\n")
    (shims / "detectron2/evaluation").mkdir(parents=True)
    (shims / "detectron2/__init__.py").write_text("")
    (shims / "detectron2/evaluation/__init__.py").write_text(DETECTRON2_EVALUATION)
    return full


class Fields:
    """Stand-in for detectron2.structures.Instances: GraphEvaluator reads get_fields()."""

    __slots__ = ("_fields",)

    def __init__(self, **fields):
        self._fields = fields

    def get_fields(self):
        return self._fields


class Boxes:
    """Stand-in for detectron2.structures.Boxes: GraphEvaluator reads .tensor."""

    __slots__ = ("tensor",)

    def __init__(self, tensor):
        self.tensor = tensor


def to_released_inputs(rec: dict, torch):
    """One interchange record -> (inputs, outputs) of GraphEvaluator.process (batch of 1)."""
    gt, pred = rec["gt"], rec["pred"]
    n_gt, n_pred = len(gt["boxes"]), len(pred["boxes"])
    gt_boxes = torch.tensor(gt["boxes"], dtype=torch.float32).reshape(n_gt, 4)
    gt_labels = torch.tensor(gt["labels"], dtype=torch.int64).reshape(n_gt)
    # released A[a][b] = 1: a lies on b; interchange G[i][j] = 1: i blocked by j; A = G^T
    dense_gt = torch.tensor(gt["graph"], dtype=torch.int64).reshape(n_gt, n_gt).T.contiguous()
    pred_boxes = torch.tensor(pred["boxes"], dtype=torch.float32).reshape(n_pred, 4)
    scores = torch.tensor(pred["scores"], dtype=torch.float32).reshape(n_pred)
    labels = torch.tensor(pred["labels"], dtype=torch.int64).reshape(n_pred)
    probs = torch.tensor(pred["graph"], dtype=torch.float64).reshape(n_pred, n_pred)
    graph_all = (probs > 0.5).T.contiguous()  # the model's (sigmoid > 0.5), A orientation
    inputs = [
        {
            "instances": Fields(gt_boxes=Boxes(gt_boxes), gt_classes=gt_labels),
            "dense_gt": dense_gt,
            "image_id": rec["image_id"],
        }
    ]
    outputs = [
        {
            "instances": Fields(pred_boxes=Boxes(pred_boxes), scores=scores, pred_classes=labels),
            "graph_all": graph_all,
        }
    ]
    return inputs, outputs


class Timed:
    """Wraps a callable (and forwards attributes) to add up the time spent in it."""

    def __init__(self, inner, totals: dict, key: str, compute_key: str | None = None):
        self._inner, self._totals, self._key = inner, totals, key
        self._compute_key = compute_key

    def __call__(self, *a, **k):
        t = time.perf_counter()
        try:
            return self._inner(*a, **k)
        finally:
            self._totals[self._key] = self._totals.get(self._key, 0.0) + time.perf_counter() - t

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if name == "compute" and self._compute_key:
            return Timed(attr, self._totals, self._compute_key)
        return attr


def run_released(path: str, mods: dict, torch) -> dict:
    """One timed run of the released evaluation on the file."""
    gc.collect()
    t0 = time.perf_counter()
    with open(path, encoding="utf-8-sig") as f:
        records = [json.loads(line) for line in f if line.strip()]
    t1 = time.perf_counter()
    batches = [to_released_inputs(r, torch) for r in records]
    t2 = time.perf_counter()
    n_images = len(records)
    del records
    gc.collect()

    em, oi = mods["eval_metagraspnet"], mods["oi_eval"]
    parts: dict = {}
    orig_pack, orig_eval_rel = em.pack_instance, oi.eval_rel_results
    em.pack_instance = Timed(orig_pack, parts, "pack_instance")
    oi.eval_rel_results = Timed(orig_eval_rel, parts, "eval_rel_results (AP_rel, phrase AP, R@50)")
    log = io.StringIO()  # tqdm bars and warnings of the released code
    try:
        with contextlib.redirect_stderr(log):
            t3 = time.perf_counter()
            ev = em.GraphEvaluator(DATASET_NAME, None, thresh=GRAPH_THRESH)
            ev.m_ap = Timed(ev.m_ap, parts, "MeanAveragePrecision forward, per image",
                            "MeanAveragePrecision.compute, data set")
            ev.IoU = Timed(ev.IoU, parts, "IntersectionOverUnion forward, per image (unreported)")
            ev.VRMNRel = Timed(ev.VRMNRel, parts, "RelationshipEval forward, per image (OR/OP/IA)",
                               "RelationshipEval.compute, data set")
            ev.reset()
            for inputs, outputs in batches:
                ev.process(inputs, outputs)
            res = ev.evaluate()
            t4 = time.perf_counter()
    except BaseException:
        sys.stderr.write(log.getvalue()[-4000:])
        raise
    finally:
        em.pack_instance, oi.eval_rel_results = orig_pack, orig_eval_rel
    del batches, ev
    metric = t4 - t3
    named = {k: v for k, v in parts.items()}
    named["other (graph conversion, loop, evaluator setup)"] = metric - sum(parts.values())
    return {
        "images": n_images,
        "parse_s": t1 - t0,
        "convert_s": t2 - t1,
        "metric_s": metric,
        "with_parsing_s": (t2 - t0) + metric,
        "breakdown_s": named,
        "result": {k: float(v) for k, v in res.items()},
    }


class _StableArgsortNumpy:
    """numpy, except that argsort defaults to kind="stable" (for the tie check only)."""

    def __init__(self, np):
        self._np = np

    def argsort(self, a, *args, **kw):
        kw.setdefault("kind", "stable")
        return self._np.argsort(a, *args, **kw)

    def __getattr__(self, name):
        return getattr(self._np, name)


def tie_check(path: str, mods: dict, torch, numpy) -> dict:
    """AP_rel, phrase AP and R@50 of the released eval_rel_results on the file, as released
    (numpy's default quicksort, unstable on ties) and with every numpy argsort of
    metrics/oi_eval.py and metrics/ap_eval_rel.py made stable, as d3g sorts (Q7). The
    inputs are packed by GraphEvaluator's own conversion methods and pack_instance."""
    em, oi, aer = mods["eval_metagraspnet"], mods["oi_eval"], mods["ap_eval_rel"]
    ev = em.GraphEvaluator(DATASET_NAME, None, thresh=GRAPH_THRESH)
    packs = []
    with open(path, encoding="utf-8-sig") as f:
        for line in f:
            if not line.strip():
                continue
            inputs, outputs = to_released_inputs(json.loads(line), torch)
            gt = ev._convert_gt(inputs[0]["instances"])
            pred = ev._convert_predictions(outputs[0]["instances"])
            graph_gt = ev._convert_graph_pred(inputs[0]["dense_gt"])
            graph_pred = ev._convert_graph_pred(outputs[0]["graph_all"])
            packs.append(em.pack_instance(
                pred_bboxes=pred["boxes"].numpy(),
                pred_labels=pred["labels"].numpy(),
                pred_scores=pred["scores"].numpy(),
                pred_graph=graph_pred[0].cpu().numpy(),
                gt_bbox=gt["boxes"].numpy(),
                gt_label=gt["labels"].numpy(),
                gt_graph=torch.argmax(graph_gt[0].float(), 1).numpy(),
            ))
    out = {}
    with contextlib.redirect_stderr(io.StringIO()):
        out["released"] = oi.eval_rel_results(packs, ["background", "rel"])
        try:
            oi.np = aer.np = _StableArgsortNumpy(numpy)
            out["stable"] = oi.eval_rel_results(packs, ["background", "rel"])
        finally:
            oi.np = aer.np = numpy
    return {k: {m: float(v) for m, v in r.items()} for k, r in out.items()}


# --------------------------------------------------------------------------------------
# d3g


def run_d3g_cli(binary: str, path: str, report: str) -> dict:
    t = time.perf_counter()
    p = subprocess.run(
        [binary, "eval", "--input", path, "--protocol", "d3g", "--json", report],
        capture_output=True,
        text=True,
    )
    dt = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"d3g eval failed ({p.returncode}):\n{p.stderr[-4000:]}")
    return {"wall_s": dt}


PY_CHILD = r"""
import json, sys, time
import d3g_metrics
t0 = time.perf_counter()
records = d3g_metrics.load_jsonl(sys.argv[1])
t1 = time.perf_counter()
scored = d3g_metrics.evaluate(records, protocol="d3g")
t2 = time.perf_counter()
report = d3g_metrics.evaluate_jsonl(sys.argv[1], protocol="d3g")
t3 = time.perf_counter()
print(json.dumps({"load_s": t1 - t0, "score_s": t2 - t1, "call_s": t3 - t2,
                  "same_report": scored == report,
                  "version": getattr(d3g_metrics, "__version__", "?"),
                  "overall": report["overall"]}))
"""


def d3g_python_ok(python: str | None) -> bool:
    """Whether `python` imports a d3g_metrics that has load_jsonl (the scoring-only time)."""
    if not python or not Path(python).exists():
        return False
    p = subprocess.run([python, "-c", "import d3g_metrics; d3g_metrics.load_jsonl"],
                       capture_output=True)
    return p.returncode == 0


def run_d3g_py(python: str, path: str) -> dict:
    t = time.perf_counter()
    p = subprocess.run([python, "-c", PY_CHILD, path], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"d3g_metrics failed:\n{p.stderr[-4000:]}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if not out["same_report"]:
        raise SystemExit("d3g_metrics: evaluate(load_jsonl(FILE)) differs from evaluate_jsonl(FILE)")
    return {"load_s": out["load_s"], "score_s": out["score_s"], "call_s": out["call_s"],
            "process_wall_s": wall, "version": out["version"], "overall": out["overall"]}


# --------------------------------------------------------------------------------------
# driver


def wait_for_load(max_load: float, poll_s: float = 10.0, max_wait_s: float = 600.0) -> dict:
    t0 = time.monotonic()
    while True:
        l1, l5, l15 = os.getloadavg()
        waited = time.monotonic() - t0
        if l1 < max_load:
            return {"load1": l1, "load5": l5, "load15": l15, "waited_s": waited, "below": True}
        if waited >= max_wait_s:
            return {"load1": l1, "load5": l5, "load15": l15, "waited_s": waited, "below": False}
        time.sleep(poll_s)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def summary(xs: list[float]) -> tuple[float, float]:
    return min(xs), statistics.median(xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", required=True, help="interchange JSON Lines file")
    ap.add_argument("--deps", help="folder with torchmetrics, pycocotools, tqdm (pip --target)")
    ap.add_argument("--mirror", default=MIRROR, help="git dir of paolotron/D3G")
    ap.add_argument("--commit", default=COMMIT)
    ap.add_argument("--d3g", default="target/release/d3g", help="the d3g binary")
    ap.add_argument("--d3g-python", default=".venv/bin/python",
                    help="interpreter that imports d3g_metrics (skipped if it does not)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-load", type=float, default=2.5)
    ap.add_argument("--quick", action="store_true", help="one round, no load wait")
    ap.add_argument("--no-tie-check", action="store_true",
                    help="skip rerunning eval_rel_results with stable sorts after the timing")
    ap.add_argument("--out", help="also write every measurement here (JSON)")
    ap.add_argument("--machine", default=None,
                    help="the machine's name in the JSON (default: the CPU's model name)")
    args = ap.parse_args()
    rounds = 1 if args.quick else args.rounds
    path = str(Path(args.input).resolve())

    tmp = Path(tempfile.mkdtemp(prefix="d3g-released-eval-"))
    full_commit = extract_reference(args.mirror, args.commit, tmp)
    sys.path[:0] = [str(tmp / "_shims"), str(tmp)] + ([args.deps] if args.deps else [])
    try:
        import numpy
        import torch
        import pycocotools
        import torchmetrics
        import tqdm  # noqa: F401
    except ImportError as e:
        raise SystemExit(
            f"{e}: the released code needs torch, numpy, torchmetrics, pycocotools and tqdm; "
            "see the docstring for the pip --target command and pass --deps") from e
    import importlib
    import importlib.metadata

    mods = {
        "eval_metagraspnet": importlib.import_module("data.eval_metagraspnet"),
        "oi_eval": importlib.import_module("metrics.oi_eval"),
        "ap_eval_rel": importlib.import_module("metrics.ap_eval_rel"),
    }
    import torchvision  # the shim, already imported by torchmetrics

    if not str(Path(torchvision.__file__)).startswith(str(tmp)):
        raise SystemExit(f"torchvision is not the shim: {torchvision.__file__}")

    use_py = d3g_python_ok(args.d3g_python)
    report_dir = Path(tempfile.mkdtemp(prefix="d3g-report-"))
    report_path = str(report_dir / "report.json")

    env = {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": numpy.__version__,
        "torchmetrics": torchmetrics.__version__,
        "pycocotools": importlib.metadata.version("pycocotools"),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE"),
        "released_commit": full_commit,
        "d3g_binary": os.path.abspath(args.d3g),
        "d3g_version": subprocess.run([args.d3g, "--version"], capture_output=True,
                                      text=True).stdout.strip(),
        "d3g_python": os.path.abspath(args.d3g_python) if use_py else None,
        "input": path,
        "input_bytes": os.path.getsize(path),
    }
    print("== environment")
    for k, v in env.items():
        print(f"  {k}: {v}")
    print("== patches applied to the released code (extracted to a temporary folder)")
    for rel, _old, _new, why in PATCHES:
        print(f"  {rel}: {why}")
    for rel, why in REPLACED:
        print(f"  {rel}: {why}")
    print("  shims: torchvision.ops (box_iou, box_area, box_convert, with torch) + dist-info 0.17.0;"
          " detectron2.evaluation.DatasetEvaluator (empty base class)")
    if not use_py:
        print(f"  d3g_metrics (with load_jsonl) not importable from {args.d3g_python}:"
              " its timings are skipped")
    sys.stdout.flush()

    released, cli, py, loads = [], [], [], []
    for r in range(rounds):
        load = {"load1": os.getloadavg()[0], "waited_s": 0.0, "below": True} if args.quick \
            else wait_for_load(args.max_load)
        load["round"] = r + 1
        loads.append(load)
        print(f"== round {r + 1}/{rounds}: 1-min load {load['load1']:.2f}"
              f" (waited {load['waited_s']:.0f} s{'' if load['below'] else ', still above the limit'})",
              flush=True)
        rel = run_released(path, mods, torch)
        rel["load1_after"] = os.getloadavg()[0]
        released.append(rel)
        print(f"  released: metric {rel['metric_s']:.3f} s, with parsing {rel['with_parsing_s']:.3f} s"
              f" (json {rel['parse_s']:.3f} s, tensors {rel['convert_s']:.3f} s)", flush=True)
        c = run_d3g_cli(args.d3g, path, report_path)
        c["load1_after"] = os.getloadavg()[0]
        cli.append(c)
        print(f"  d3g eval: {c['wall_s']:.3f} s (process start, parsing, scoring, output)", flush=True)
        if use_py:
            p = run_d3g_py(args.d3g_python, path)
            p["load1_after"] = os.getloadavg()[0]
            py.append(p)
            print(f"  d3g_metrics: load_jsonl {p['load_s']:.3f} s, evaluate(records)"
                  f" {p['score_s']:.4f} s (scoring only); evaluate_jsonl {p['call_s']:.3f} s"
                  f" ({p['process_wall_s']:.3f} s the child process)", flush=True)

    # ---- times
    rm, rmed = summary([x["metric_s"] for x in released])
    pm, pmed = summary([x["with_parsing_s"] for x in released])
    cm, cmed = summary([x["wall_s"] for x in cli])
    print(f"\n== times over {rounds} round(s), min / median (s); {released[0]['images']} images")
    print(f"  released, metric only          {rm:9.3f} / {rmed:9.3f}")
    print(f"  released, with parsing         {pm:9.3f} / {pmed:9.3f}")
    print(f"  d3g eval (whole process)       {cm:9.3f} / {cmed:9.3f}")
    times = {
        "released_metric_only_s": (rm, rmed),
        "released_with_parsing_s": (pm, pmed),
        "d3g_eval_process_s": (cm, cmed),
    }
    ratios = {
        "released_metric_over_d3g_eval": (rm / cm, rmed / cmed),
        "released_with_parsing_over_d3g_eval": (pm / cm, pmed / cmed),
    }
    if py:
        sm, smed = summary([x["score_s"] for x in py])
        lm, lmed = summary([x["load_s"] for x in py])
        qm, qmed = summary([x["call_s"] for x in py])
        print(f"  d3g scoring only (evaluate)    {sm:9.4f} / {smed:9.4f}"
              f"   (d3g_metrics {py[0]['version']}, records already loaded)")
        print(f"  d3g_metrics.load_jsonl         {lm:9.3f} / {lmed:9.3f}")
        print(f"  d3g_metrics.evaluate_jsonl     {qm:9.3f} / {qmed:9.3f}   (call only)")
        times["d3g_scoring_only_s"] = (sm, smed)
        times["d3g_metrics_load_jsonl_s"] = (lm, lmed)
        times["d3g_metrics_evaluate_jsonl_s"] = (qm, qmed)
        # Like for like first: neither side reads or parses the file.
        ratios = {"released_metric_over_d3g_scoring": (rm / sm, rmed / smed), **ratios}
        ratios["released_metric_over_evaluate_jsonl"] = (rm / qm, rmed / qmed)
        ratios["released_with_parsing_over_evaluate_jsonl"] = (pm / qm, pmed / qmed)
    print("== ratios (min/min, median/median)")
    for k, (a, b) in ratios.items():
        print(f"  {k:44s} {a:8.1f}x  {b:8.1f}x")
    best = min(released, key=lambda x: x["metric_s"])
    print("== released, breakdown of the fastest metric-only run (s)")
    for k, v in sorted(best["breakdown_s"].items(), key=lambda kv: -kv[1]):
        print(f"  {k:56s} {v:8.3f}")
    print("  load (1-min) before each round: "
          + ", ".join(f"{x['load1']:.2f}" for x in loads))

    # ---- sanity check
    d3g = json.loads(Path(report_path).read_text())
    o = d3g["overall"]
    res = best["result"]
    rows = [
        ("mAP", res["eval/map"], o["map"]),
        ("mAP@50", res["eval/map_50"], o["map_50"]),
        ("AP_rel", res["eval/w_rel_mAP"], o["ap_rel"]),
        ("phrase AP", res["eval/w_phr_mAP"], o["phrase_ap"]),
        ("R@50", res["eval/microR@50"], o["recall_at_k"]),
        ("OR", res["eval/OR"], o["or"]),
        ("OP", res["eval/OP"], o["op"]),
        ("IA", res["eval/IA"], o["ia"]),
    ]
    print(f"== sanity check: released vs d3g --protocol {d3g.get('protocol')} (overall, %)")
    print(f"  {'metric':10s} {'released':>12s} {'d3g':>12s} {'d3g - rel':>12s}")
    for name, a, b in rows:
        b = float("nan") if b is None else b
        print(f"  {name:10s} {100 * a:12.6f} {100 * b:12.6f} {100 * (b - a):12.2e}")
    if py:
        same = all(py[-1]["overall"].get(k) == o.get(k) for k in
                   ("map", "map_50", "ap_rel", "phrase_ap", "recall_at_k", "or", "op", "ia"))
        print(f"  d3g_metrics report equals the d3g eval report on these: {same}")

    ties = None
    if not args.no_tie_check:
        ties = tie_check(path, mods, torch, numpy)
        print("== tie check: released eval_rel_results with stable argsorts (Q7) vs d3g (overall, %)")
        print(f"  {'metric':10s} {'released':>16s} {'stable sorts':>16s} {'d3g':>16s}")
        for name, key, dkey in [("AP_rel", "w_rel_mAP", "ap_rel"),
                                ("phrase AP", "w_phr_mAP", "phrase_ap"),
                                ("R@50", "microR@50", "recall_at_k")]:
            print(f"  {name:10s} {100 * ties['released'][key]:16.12f}"
                  f" {100 * ties['stable'][key]:16.12f} {100 * o[dkey]:16.12f}")

    if args.out:
        Path(args.out).write_text(json.dumps({
            "machine": args.machine or env["cpu"],
            "command": shlex.join([Path(sys.executable).name, *sys.argv]),
            "environment": env,
            "patches": [{"file": f, "why": w} for f, _o, _n, w in PATCHES]
            + [{"file": f, "why": w} for f, w in REPLACED],
            "loads": loads,
            "released": released,
            "d3g_eval": cli,
            "d3g_metrics": [{k: v for k, v in x.items() if k != "overall"} for x in py],
            "times": {k: {"min": a, "median": b} for k, (a, b) in times.items()},
            "ratios": {k: {"min": a, "median": b} for k, (a, b) in ratios.items()},
            "sanity": [{"metric": n, "released": a, "d3g": b} for n, a, b in rows],
            "tie_check": ties,
        }, indent=2))
        print(f"wrote {args.out}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(report_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
