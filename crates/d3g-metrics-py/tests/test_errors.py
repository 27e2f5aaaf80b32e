"""Bad input raises ValueError with the message `d3g eval` prints for it (records given as
objects are named `record <n>` where the CLI says `<file> line <n>`)."""

import json
import math

import pytest

import d3g_metrics
from conftest import as_record_location, write_jsonl


def good(image_id="a"):
    return {
        "image_id": image_id,
        "gt": {"boxes": [[0, 0, 10, 10], [5, 5, 20, 20]], "labels": [1, 2],
               "graph": [[0, 1], [0, 0]]},
        "pred": {"boxes": [[0, 0, 10, 10], [5, 5, 19, 21]], "labels": [1, 2],
                 "scores": [0.9, 0.8], "graph": [[0.0, 0.7], [0.1, 0.0]]},
    }


def bad(edit, image_id="b"):
    r = good(image_id)
    edit(r)
    return r


def set_(path, value):
    def edit(r):
        *parents, last = path
        target = r
        for key in parents:
            target = target[key]
        target[last] = value
    return edit


BAD_RECORDS = {
    "ragged boxes": set_(["gt", "boxes", 1], [5, 5, 20]),
    "box of five": set_(["pred", "boxes", 0], [0, 0, 10, 10, 1]),
    "x2 < x1": set_(["pred", "boxes", 1], [30, 5, 20, 20]),
    "score outside [0, 1]": set_(["pred", "scores", 1], 1.5),
    "graph of wrong size": set_(["gt", "graph"], [[0, 1]]),
    "pred graph of wrong size": set_(["pred", "graph"], [[0.0, 0.5], [0.1, 0.0], [0.0, 0.0]]),
    "ragged graph": set_(["pred", "graph", 1], [0.1]),
    "gt graph entry 2": set_(["gt", "graph", 0, 1], 2),
    "edge probability outside [0, 1]": set_(["pred", "graph", 0, 1], -0.25),
    "labels count": set_(["gt", "labels"], [1]),
    "scores count": set_(["pred", "scores"], [0.9, 0.8, 0.7]),
    "negative label": set_(["pred", "labels", 0], -1),
    "float label": set_(["pred", "labels", 0], 1.5),
    "string score": set_(["pred", "scores", 0], "0.9"),
    "missing field": lambda r: r.pop("pred"),
    "missing nested field": lambda r: r["gt"].pop("labels"),
    "integer image_id": set_(["image_id"], 7),
    "boxes not a list": set_(["gt", "boxes"], {"x": 1}),
}


@pytest.mark.parametrize("name", BAD_RECORDS)
def test_bad_record_message_is_the_cli_message(cli, tmp_path, name):
    records = [good(), bad(BAD_RECORDS[name])]
    path = write_jsonl(tmp_path / "bad.jsonl", records)
    cli_message = cli.run(path)
    assert isinstance(cli_message, str), "the CLI accepted the file"
    assert f"{path} line 2: " in cli_message

    # evaluate_jsonl: the CLI's message, word for word.
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message

    # evaluate and Evaluator.add: located as `record 2`, without the parser's column.
    expected = as_record_location(cli_message, path)
    assert expected.startswith("record 2: ")
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate(records)
    assert str(err.value) == expected
    r = records[1]
    if isinstance(r.get("image_id"), str) and "gt" in r and "pred" in r:
        ev = d3g_metrics.Evaluator()
        ev.add(**records[0])
        with pytest.raises(ValueError) as err:
            ev.add(**r)
        assert str(err.value) == expected


def test_duplicate_image_id_is_refused_as_by_the_cli(cli, tmp_path):
    records = [good("a"), good("b"), good("a")]
    path = write_jsonl(tmp_path / "dup.jsonl", records)
    cli_message = cli.run(path)
    assert "duplicate `image_id`" in cli_message
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message
    expected = 'record 3: image "a": duplicate `image_id`, first given at record 1'
    assert as_record_location(cli_message, path) == expected
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate(records)
    assert str(err.value) == expected
    ev = d3g_metrics.Evaluator()
    ev.add(**records[0])
    ev.add(**records[1])
    with pytest.raises(ValueError) as err:
        ev.add(**records[2])
    assert str(err.value) == expected


def test_an_invalid_duplicate_is_reported_as_invalid(cli, tmp_path):
    records = [good("a"), bad(set_(["pred", "scores", 0], 2.0), image_id="a")]
    path = write_jsonl(tmp_path / "dup.jsonl", records)
    cli_message = cli.run(path)
    assert "is 2, outside [0, 1]" in cli_message
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate(records)
    assert str(err.value) == as_record_location(cli_message, path)


def test_nan_score_is_named_by_its_field(cli, tmp_path):
    records = [good(), bad(set_(["pred", "scores", 0], math.nan))]
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate(records)
    assert str(err.value) == 'record 2: image "b": field `pred.scores[0]`: is NaN'
    # JSON has no NaN: the CLI refuses the literal that `json.dumps` writes for it.
    path = write_jsonl(tmp_path / "nan.jsonl", records)
    cli_message = cli.run(path)
    assert cli_message.startswith(f"{path} line 2: malformed JSON record: ")
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message


@pytest.mark.parametrize("value, problem", [
    (math.inf, "is inf, outside [0, 1]"),
    (math.nan, "is NaN"),
])
def test_non_finite_edge_probability(value, problem):
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate([bad(set_(["pred", "graph", 1, 0], value), image_id="a")])
    assert str(err.value) == f'record 1: image "a": field `pred.graph[1][0]`: {problem}'


def test_non_finite_box():
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate([bad(set_(["gt", "boxes", 0, 2], math.inf), image_id="a")])
    assert str(err.value) == (
        'record 1: image "a": field `gt.boxes[0]`: [0.0, 0.0, inf, 10.0] has a non-finite '
        "coordinate"
    )


def test_unknown_protocol_message_is_in_the_cli_message(cli, tmp_path):
    path = write_jsonl(tmp_path / "ok.jsonl", [good()])
    cli_message = cli.run(path, protocol="D3G")
    for call in (
        lambda: d3g_metrics.evaluate([good()], protocol="D3G"),
        lambda: d3g_metrics.evaluate_jsonl(path, protocol="D3G"),
        lambda: d3g_metrics.Evaluator(protocol="D3G"),
    ):
        with pytest.raises(ValueError) as err:
            call()
        assert str(err.value) == 'unknown protocol "D3G" (expected "d3g" or "clean")'
        assert str(err.value) in cli_message


@pytest.mark.parametrize("cfg, field", [
    ({"score_thresh": 1.0}, "score_thresh"),
    ({"rank_by_edge_prob": True}, "rank_by_edge_prob"),
])
def test_invalid_setting_message_is_the_cli_message(cli, tmp_path, cfg, field):
    path = write_jsonl(tmp_path / "ok.jsonl", [good()])
    cli_message = cli.run(path, **cfg)
    assert cli_message.startswith(f"invalid evaluation setting `{field}`: ")
    for call in (
        lambda: d3g_metrics.evaluate([good()], **cfg),
        lambda: d3g_metrics.evaluate_jsonl(path, **cfg),
        lambda: d3g_metrics.Evaluator(**cfg),
    ):
        with pytest.raises(ValueError) as err:
            call()
        assert str(err.value) == cli_message


def test_no_record():
    with pytest.raises(ValueError, match="^no image record was given to the evaluator$"):
        d3g_metrics.evaluate([])


def test_empty_file_message_is_the_cli_message(cli, tmp_path):
    path = tmp_path / "empty.jsonl"
    path.write_text("\n\n")
    cli_message = cli.run(path)
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message == f"{path}: no image record (the file is empty)"


def test_missing_file_raises_file_not_found_with_the_cli_message(cli, tmp_path):
    path = tmp_path / "absent.jsonl"
    cli_message = cli.run(path)
    with pytest.raises(FileNotFoundError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message
    assert str(err.value).startswith(f"cannot read {path}: ")


def test_malformed_line_message_is_the_cli_message(cli, tmp_path):
    path = tmp_path / "broken.jsonl"
    path.write_text(json.dumps(good()) + "\n{\"image_id\": \n")
    cli_message = cli.run(path)
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate_jsonl(path)
    assert str(err.value) == cli_message
    assert cli_message.startswith(f"{path} line 2: malformed JSON record: ")


def test_objects_json_cannot_write_are_refused():
    r = good()
    r["pred"]["labels"] = {1, 2}
    with pytest.raises(ValueError) as err:
        d3g_metrics.evaluate([r])
    assert str(err.value) == (
        "record 1: malformed JSON record: Object of type set is not JSON serializable"
    )
    # Fields the format does not have are not read.
    r = good()
    r["image"] = object()
    r["pred"]["features"] = {1, 2}
    d3g_metrics.evaluate([r])


def test_errors_from_the_iterable_propagate():
    def records():
        yield good()
        raise KeyError("boom")

    with pytest.raises(KeyError):
        d3g_metrics.evaluate(records())


def test_wrong_argument_types_raise_type_error():
    with pytest.raises(TypeError):
        d3g_metrics.evaluate(3)
    with pytest.raises(TypeError):
        d3g_metrics.Evaluator().add(3, good()["gt"], good()["pred"])
