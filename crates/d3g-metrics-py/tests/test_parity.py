"""The module's reports equal `d3g eval --json`, whole, on seeded random records and on the
committed fixtures, under every option."""

import json

import pytest

import d3g_metrics
from conftest import CONFIGS, FIXTURES, config_id, random_records, write_jsonl

SEEDS = [1, 2, 3]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cfg", CONFIGS, ids=config_id)
def test_evaluate_equals_cli_on_random_records(cli, tmp_path, seed, cfg):
    records = random_records(seed)
    path = write_jsonl(tmp_path / "records.jsonl", records)
    expected = cli.run(path, **cfg)
    assert isinstance(expected, dict), expected
    assert d3g_metrics.evaluate(records, **cfg) == expected
    assert d3g_metrics.evaluate_jsonl(path, **cfg) == expected
    assert d3g_metrics.evaluate_jsonl(str(path), **cfg) == expected


FIXTURE_FILES = sorted(FIXTURES.glob("*.jsonl"))


def test_fixtures_are_found():
    assert len(FIXTURE_FILES) >= 10


@pytest.mark.parametrize("path", FIXTURE_FILES, ids=lambda p: p.name)
@pytest.mark.parametrize("protocol", ["d3g", "clean"])
def test_evaluate_equals_cli_on_fixtures(cli, path, protocol):
    expected = cli.run(path, protocol=protocol)
    assert isinstance(expected, dict), expected
    assert d3g_metrics.evaluate_jsonl(path, protocol=protocol) == expected
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    assert d3g_metrics.evaluate(records, protocol=protocol) == expected


def test_report_has_the_cli_layout():
    report = d3g_metrics.evaluate(random_records(4, n_images=8))
    assert set(report) == {"protocol", "config", "subsets", "overall"}
    assert report["protocol"] == "d3g"
    assert report["overall"]["name"] == "overall"
    assert report["overall"]["images"] == 8
    # A report survives the JSON round trip unchanged, as the CLI's file does.
    assert json.loads(json.dumps(report)) == report


def test_records_may_come_from_any_iterable():
    records = random_records(5, n_images=6)
    assert d3g_metrics.evaluate(iter(records)) == d3g_metrics.evaluate(records)
    assert d3g_metrics.evaluate(tuple(records)) == d3g_metrics.evaluate(records)
