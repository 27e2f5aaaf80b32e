"""The object reader (what `evaluate` and `Evaluator.add` parse records with) against
`serde_json` (what `evaluate_jsonl` and `d3g eval` parse): for the objects `json.loads`
makes of a text, both give the same record or the same message; and what JSON text cannot
carry (tuples, non-finite floats, `tolist()` values, objects `json` cannot write)."""

import json

import pytest

from d3g_metrics import _parse_json, _parse_object

VALID = """{"image_id": "a", "subset": "easy",
        "gt": {"boxes": [[0, 0, 10, 10], [5, 5, 20.5, 20]], "labels": [1, 2], "graph": [[0, 1], [0, 0]]},
        "pred": {"boxes": [[0, 0, 10, 10]], "labels": [1], "scores": [0.9], "graph": [[0.25]]}}"""

# Each: a JSON text whose parse result (record or message) must be serde_json's.
CASES = [
    VALID,
    '{"image_id": "a", "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "subset": null, "extra": {"x": [1, {"y": null}]}, "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": [[], [], []], "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": [[], []], "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": [[], [], [], []], "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": 7, "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": null, "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "subset": 3, "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1]], "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1, 5]], "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, "1", 1]], "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [{"x": 1}], "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": {"x": 1}, "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [-1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [1.0], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [1.5], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [4294967296], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [1], "graph": [[true]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [1], "graph": [[300]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 1, 1]], "labels": [1], "graph": [null]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [[0, 0, 123456789012345678901234567890, 1]], "labels": [1], "graph": [[0]]}, "pred": {"boxes": [], "labels": [], "scores": [], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": [true], "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [], "labels": [], "graph": []}, "pred": {"boxes": [], "labels": [], "scores": "0.5", "graph": []}}',
    '{"image_id": "a", "gt": {"boxes": [], "labels": [], "graph": []}, "pred": null}',
    '{"image_id": "a", "gt": {"boxes": [], "labels": [], "graph": []}, "pred": 3}',
    '[]',
    '["a", null, {"boxes": [], "labels": [], "graph": []}, {"boxes": [], "labels": [], "scores": [], "graph": []}]',
    '"a"',
    'null',
]


def answer(parse, *args):
    try:
        return ("ok", parse(*args))
    except ValueError as e:
        return ("error", str(e))


@pytest.mark.parametrize("text", CASES)
def test_python_objects_parse_as_serde_json_parses_their_json(text):
    assert answer(_parse_object, "record", json.loads(text)) == answer(_parse_json, "record", text)


def test_valid_case_parses():
    kind, value = answer(_parse_object, "record", json.loads(VALID))
    assert kind == "ok" and value.startswith("ImageRecord {"), value


def test_tuples_and_non_finite_floats_are_read():
    gt = {"boxes": ((0, 0, 1, float("inf")),), "labels": (3,), "graph": ((0,),)}
    assert _parse_object("gt", gt) == "GroundTruth { boxes: [[0.0, 0.0, 1.0, inf]], labels: [3], graph: [[0]] }"


class Array:
    """The one thing the reader asks of a numpy array: `tolist()`."""

    def __init__(self, v):
        self.v = v

    def tolist(self):
        return self.v


def test_tolist_values_take_whole_floats_and_booleans_as_integers():
    gt = {"boxes": Array([[0.0, 0.0, 1.5, 2.0]]), "labels": Array([7.0]), "graph": Array([[False]])}
    assert _parse_object("gt", gt) == "GroundTruth { boxes: [[0.0, 0.0, 1.5, 2.0]], labels: [7], graph: [[0]] }"
    gt["labels"] = Array([7.5])
    with pytest.raises(ValueError) as e:
        _parse_object("gt", gt)
    assert str(e.value) == "invalid type: floating point `7.5`, expected u32"
    # Plain Python floats keep JSON's meaning: not an integer.
    gt["labels"] = [7.0]
    with pytest.raises(ValueError) as e:
        _parse_object("gt", gt)
    assert str(e.value) == "invalid type: floating point `7.0`, expected u32"


def test_objects_json_cannot_write_are_refused_unless_ignored():
    gt = {"boxes": [], "labels": {1}, "graph": [], "extra": {2}}
    with pytest.raises(ValueError) as e:
        _parse_object("gt", gt)
    assert str(e.value) == "Object of type set is not JSON serializable"
    gt["labels"] = []
    assert _parse_object("gt", gt) == "GroundTruth { boxes: [], labels: [], graph: [] }"
