"""Shared helpers: the `d3g` binary (the reference the module must equal) and a seeded
generator of interchange records."""

import json
import os
import random
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
FIXTURES = ROOT / "fixtures" / "metrics"

# The settings the tests run under: every option of `d3g eval` at least once.
CONFIGS = [
    {},
    {"protocol": "clean"},
    {"protocol": "clean", "rank_by_edge_prob": True},
    {"classless": True},
    {"score_thresh": 0.3},
    {"protocol": "clean", "classless": True, "score_thresh": 0.7},
]


def config_id(cfg):
    return ",".join(f"{k}={v}" for k, v in cfg.items()) or "default"


@pytest.fixture(scope="session")
def d3g_bin():
    """`$D3G_BIN`, else target/release/d3g. Missing: the test is skipped, or fails in CI."""
    path = Path(os.environ.get("D3G_BIN", ROOT / "target" / "release" / "d3g"))
    if not path.is_file():
        message = f"{path} not found: build it with `cargo build --release -p d3g-cli`"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


class Cli:
    """Runs `d3g eval --input FILE --json REPORT` with the options of a config."""

    def __init__(self, binary, tmp_path):
        self.binary = binary
        self.tmp_path = tmp_path
        self.runs = 0

    def run(self, input_path, protocol="d3g", score_thresh=0.5, classless=False,
            rank_by_edge_prob=False):
        """The report dict, or the error message (stderr less `d3g: error: `) as a str."""
        self.runs += 1
        report = self.tmp_path / f"report{self.runs}.json"
        args = [str(self.binary), "eval", "--input", str(input_path), "--json", str(report),
                "--protocol", protocol, "--score-thresh", repr(score_thresh)]
        if classless:
            args.append("--classless")
        if rank_by_edge_prob:
            args.append("--rank-by-edge-prob")
        done = subprocess.run(args, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            return done.stderr.strip().removeprefix("d3g: error: ")
        return json.loads(report.read_text())

    def run_records(self, records, **cfg):
        """As `run`, on records written as JSONL with Python's `json` module."""
        path = write_jsonl(self.tmp_path / f"input{self.runs + 1}.jsonl", records)
        return self.run(path, **cfg)


@pytest.fixture
def cli(d3g_bin, tmp_path):
    return Cli(d3g_bin, tmp_path)


def write_jsonl(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def as_record_location(cli_message, path):
    """A CLI message with `<path> line <n>` as `record <n>` and without the parser's
    `(column c)`, i.e. as the module words it for records given as objects."""
    message = cli_message.replace(f"{path} line ", "record ")
    return re.sub(r" \(column \d+\)$", "", message)


def random_box(rng, size=400.0):
    x1, y1 = rng.uniform(0, size), rng.uniform(0, size)
    return [x1, y1, x1 + rng.uniform(1, 150), y1 + rng.uniform(1, 150)]


def jitter(rng, box, amount):
    x1, y1, x2, y2 = (max(0.0, v + rng.uniform(-amount, amount)) for v in box)
    return [min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2)]


def random_record(rng, image_id, n_classes=5, max_gt=7, extra_slots=4):
    """One image with noisy DETR-like predictions: jittered copies of most GT objects (some
    mislabelled), false positives, slots in random order, tied and threshold-valued scores
    and edge probabilities, GT graphs with and without cycles."""
    n_gt = rng.randint(0, max_gt)
    gt_boxes = [random_box(rng) for _ in range(n_gt)]
    for b in gt_boxes:
        if rng.random() < 0.2:  # whole-pixel boxes, as many annotations are
            b[:] = [float(round(v)) for v in b]
    gt_labels = [rng.randrange(n_classes) for _ in range(n_gt)]
    gt_graph = [[int(i != j and rng.random() < 0.25) for j in range(n_gt)] for i in range(n_gt)]

    slots = []  # (box, label, index of the GT object or None)
    for i in range(n_gt):
        if rng.random() < 0.85:
            label = gt_labels[i] if rng.random() < 0.85 else rng.randrange(n_classes)
            slots.append((jitter(rng, gt_boxes[i], rng.choice([0.5, 3.0, 12.0])), label, i))
            if rng.random() < 0.15:  # a duplicate detection
                slots.append((jitter(rng, gt_boxes[i], 5.0), gt_labels[i], i))
    for _ in range(rng.randint(0, extra_slots)):
        slots.append((random_box(rng), rng.randrange(n_classes), None))
    rng.shuffle(slots)

    def score():
        r = rng.random()
        if r < 0.1:
            return 0.5
        if r < 0.4:
            return round(rng.random(), 1)  # ties
        return rng.random()

    def prob(gi, gj):
        if gi is not None and gj is not None and gt_graph[gi][gj] and rng.random() < 0.8:
            return rng.uniform(0.5, 1.0)
        r = rng.random()
        return 0.5 if r < 0.05 else rng.uniform(0.0, 0.7)

    n = len(slots)
    record = {
        "image_id": image_id,
        "gt": {"boxes": gt_boxes, "labels": gt_labels, "graph": gt_graph},
        "pred": {
            "boxes": [s[0] for s in slots],
            "labels": [s[1] for s in slots],
            "scores": [score() for _ in slots],
            "graph": [[0.0 if i == j else prob(slots[i][2], slots[j][2]) for j in range(n)]
                      for i in range(n)],
        },
    }
    subset = rng.choice(["easy", "medium", "hard", "real", "other", None, None])
    if subset is not None:
        record["subset"] = subset
    return record


def random_records(seed, n_images=40):
    rng = random.Random(seed)
    return [random_record(rng, f"scene{seed}/{k}") for k in range(n_images)]
