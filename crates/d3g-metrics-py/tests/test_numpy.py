"""numpy arrays and scalars, of any int, float or bool dtype, give the report of the lists
holding the same values."""

import copy

import numpy as np
import pytest

import d3g_metrics
from conftest import random_records

DTYPES = {
    "float64": dict(boxes=np.float64, labels=np.int64, scores=np.float64, gt_graph=np.int64,
                    pred_graph=np.float64),
    "float32": dict(boxes=np.float32, labels=np.int32, scores=np.float32, gt_graph=np.uint8,
                    pred_graph=np.float32),
    "float_labels_bool_graph": dict(boxes=np.float64, labels=np.float64, scores=np.float64,
                                    gt_graph=np.bool_, pred_graph=np.float64),
    "small_ints": dict(boxes=np.int32, labels=np.uint8, scores=np.float16, gt_graph=np.float32,
                       pred_graph=np.float16),
}


def to_numpy(record, dtypes):
    r = copy.deepcopy(record)
    gt, pred = r["gt"], r["pred"]
    n_gt, n_pred = len(gt["boxes"]), len(pred["boxes"])
    gt["boxes"] = np.asarray(gt["boxes"], dtype=dtypes["boxes"]).reshape(n_gt, 4)
    gt["labels"] = np.asarray(gt["labels"], dtype=dtypes["labels"])
    gt["graph"] = np.asarray(gt["graph"], dtype=dtypes["gt_graph"]).reshape(n_gt, n_gt)
    pred["boxes"] = np.asarray(pred["boxes"], dtype=dtypes["boxes"]).reshape(n_pred, 4)
    pred["labels"] = np.asarray(pred["labels"], dtype=dtypes["labels"])
    pred["scores"] = np.asarray(pred["scores"], dtype=dtypes["scores"])
    pred["graph"] = np.asarray(pred["graph"], dtype=dtypes["pred_graph"]).reshape(n_pred, n_pred)
    return r


def to_lists(record):
    """The values numpy holds, as JSON-compatible lists (labels and GT graph as ints)."""
    r = copy.deepcopy(record)
    for part in ("gt", "pred"):
        for key, value in r[part].items():
            if isinstance(value, np.ndarray):
                if key == "labels" or (part == "gt" and key == "graph"):
                    value = value.astype(np.int64)
                r[part][key] = value.tolist()
    return r


@pytest.mark.parametrize("name", DTYPES)
@pytest.mark.parametrize("protocol", ["d3g", "clean"])
def test_numpy_input_equals_list_input(name, protocol):
    records = random_records(11, n_images=25)
    if DTYPES[name]["boxes"] == np.int32:
        for r in records:
            for part in ("gt", "pred"):
                r[part]["boxes"] = [[float(round(v)) for v in b] for b in r[part]["boxes"]]
    arrays = [to_numpy(r, DTYPES[name]) for r in records]
    lists = [to_lists(r) for r in arrays]
    expected = d3g_metrics.evaluate(lists, protocol=protocol)
    assert d3g_metrics.evaluate(arrays, protocol=protocol) == expected
    ev = d3g_metrics.Evaluator(protocol=protocol)
    for r in arrays:
        ev.add(r["image_id"], r["gt"], r["pred"], r.get("subset"))
    assert ev.summary() == expected


def test_float64_arrays_equal_the_original_lists(cli):
    records = random_records(12, n_images=20)
    arrays = [to_numpy(r, DTYPES["float64"]) for r in records]
    expected = cli.run_records(records)
    assert d3g_metrics.evaluate(arrays) == expected


def test_numpy_scalars_and_tuples_are_read():
    records = random_records(13, n_images=10)
    mixed = copy.deepcopy(records)
    for r in mixed:
        pred = r["pred"]
        pred["scores"] = [np.float64(s) for s in pred["scores"]]
        pred["labels"] = tuple(np.int64(v) for v in pred["labels"])
        pred["boxes"] = [np.asarray(b) for b in pred["boxes"]]
        r["gt"]["graph"] = [np.asarray(row, dtype=np.uint8) for row in r["gt"]["graph"]]
    assert d3g_metrics.evaluate(mixed) == d3g_metrics.evaluate(records)


def test_empty_arrays():
    record = {
        "image_id": "empty",
        "gt": {"boxes": np.zeros((1, 4)) + [0, 0, 5, 5], "labels": np.zeros(1, np.int64),
               "graph": np.zeros((1, 1))},
        "pred": {"boxes": np.zeros((0, 4)), "labels": np.zeros(0, np.int64),
                 "scores": np.zeros(0), "graph": np.zeros((0, 0))},
    }
    report = d3g_metrics.evaluate([record])
    assert report["overall"]["predictions"] == 0
    assert report == d3g_metrics.evaluate([to_lists(record)])


def test_a_fractional_float_label_is_refused():
    r = to_numpy(random_records(14, n_images=1)[0], DTYPES["float_labels_bool_graph"])
    r["gt"]["boxes"] = np.array([[0.0, 0.0, 1.0, 1.0]])
    r["gt"]["labels"] = np.array([1.5])
    r["gt"]["graph"] = np.zeros((1, 1), dtype=bool)
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate([r])
    assert str(err.value) == (
        "record 1: malformed JSON record: invalid type: floating point `1.5`, expected u32"
    )


def test_numpy_nan_score_is_named():
    r = to_numpy(random_records(15, n_images=1)[0], DTYPES["float64"])
    r["pred"]["boxes"] = np.array([[0.0, 0.0, 1.0, 1.0]])
    r["pred"]["labels"] = np.array([0])
    r["pred"]["scores"] = np.array([np.nan])
    r["pred"]["graph"] = np.zeros((1, 1))
    with pytest.raises(ValueError, match=r"field `pred.scores\[0\]`: is NaN$"):
        d3g_metrics.evaluate([r])
