"""Reading a file first and scoring it second: `evaluate(load_jsonl(path))` equals
`evaluate_jsonl(path)`, report and errors alike."""

import json
import os

import pytest

import d3g_metrics
from conftest import CONFIGS, config_id, random_records, write_jsonl
from test_errors import BAD_RECORDS, bad, good


@pytest.mark.parametrize("cfg", CONFIGS, ids=config_id)
def test_loaded_records_score_as_the_file(tmp_path, cfg):
    records = random_records(31, n_images=40)
    path = write_jsonl(tmp_path / "records.jsonl", records)
    loaded = d3g_metrics.load_jsonl(path)
    assert len(loaded) == 40
    assert d3g_metrics.evaluate(loaded, **cfg) == d3g_metrics.evaluate_jsonl(path, **cfg)
    # The records stay: scoring them again gives the same report.
    assert d3g_metrics.evaluate(loaded, **cfg) == d3g_metrics.evaluate(records, **cfg)


def test_records_know_their_file(tmp_path):
    path = write_jsonl(tmp_path / "two.jsonl", [good("a"), good("b")])
    loaded = d3g_metrics.load_jsonl(str(path))
    assert len(loaded) == 2
    assert os.fspath(loaded.path) == str(path)
    assert repr(loaded) == f"<d3g_metrics.Records: 2 records of {path}>"
    with pytest.raises(AttributeError):
        loaded.path = "elsewhere"


@pytest.mark.parametrize("name", ["score outside [0, 1]", "ragged graph", "labels count"])
def test_a_record_that_fails_a_check_fails_when_scored(tmp_path, name):
    path = write_jsonl(tmp_path / "bad.jsonl", [good(), bad(BAD_RECORDS[name])])
    loaded = d3g_metrics.load_jsonl(path)
    with pytest.raises(ValueError) as scored:
        d3g_metrics.evaluate(loaded)
    with pytest.raises(ValueError) as whole:
        d3g_metrics.evaluate_jsonl(path)
    assert str(scored.value) == str(whole.value)
    assert str(scored.value).startswith(f"{path} line 2: ")


def test_a_repeated_image_id_fails_when_scored(tmp_path):
    path = write_jsonl(tmp_path / "dup.jsonl", [good("a"), good("a")])
    loaded = d3g_metrics.load_jsonl(path)
    with pytest.raises(ValueError, match="duplicate `image_id`") as scored:
        d3g_metrics.evaluate(loaded, protocol="clean")
    with pytest.raises(ValueError) as whole:
        d3g_metrics.evaluate_jsonl(path, protocol="clean")
    assert str(scored.value) == str(whole.value)


def test_a_file_that_does_not_parse_fails_when_loaded(tmp_path, cli):
    path = tmp_path / "broken.jsonl"
    path.write_text(json.dumps(good()) + "\n{\"image_id\": \n")
    with pytest.raises(ValueError) as err:
        d3g_metrics.load_jsonl(path)
    assert str(err.value) == cli.run(path)
    assert str(err.value).startswith(f"{path} line 2: malformed JSON record: ")
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n\n")
    with pytest.raises(ValueError, match="no image record"):
        d3g_metrics.load_jsonl(empty)


def test_a_missing_file_raises_file_not_found_with_the_cli_message(tmp_path, cli):
    path = tmp_path / "absent.jsonl"
    with pytest.raises(FileNotFoundError) as err:
        d3g_metrics.load_jsonl(path)
    assert str(err.value) == cli.run(path)
    assert str(err.value).startswith(f"cannot read {path}: ")


def test_an_invalid_setting_is_refused_before_scoring(tmp_path):
    path = write_jsonl(tmp_path / "one.jsonl", [good()])
    with pytest.raises(ValueError, match="unknown protocol"):
        d3g_metrics.evaluate(d3g_metrics.load_jsonl(path), protocol="nope")
