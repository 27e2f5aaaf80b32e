"""The incremental API: `Evaluator.add` record by record, then `summary()`, equals
`evaluate` on the same records."""

import pytest

import d3g_metrics
from conftest import CONFIGS, config_id, random_records


def add_all(ev, records):
    for r in records:
        ev.add(r["image_id"], r["gt"], r["pred"], subset=r.get("subset"))


@pytest.mark.parametrize("cfg", CONFIGS, ids=config_id)
def test_incremental_equals_evaluate(cfg):
    records = random_records(21, n_images=30)
    ev = d3g_metrics.Evaluator(**cfg)
    add_all(ev, records)
    assert len(ev) == 30
    assert ev.summary() == d3g_metrics.evaluate(records, **cfg)


def test_summary_ends_the_evaluation_and_repeats_its_report():
    records = random_records(22, n_images=5)
    ev = d3g_metrics.Evaluator()
    add_all(ev, records)
    first = ev.summary()
    first["overall"]["map"] = "changed by the caller"
    assert ev.summary() == d3g_metrics.evaluate(records)  # a new dict each time
    with pytest.raises(RuntimeError, match="summary"):
        ev.add(**records[0])
    assert len(ev) == 5
    assert "finished" in repr(ev)


def test_summary_without_records_raises_and_keeps_the_evaluator_open():
    ev = d3g_metrics.Evaluator(protocol="clean")
    with pytest.raises(ValueError, match="^no image record was given to the evaluator$"):
        ev.summary()
    records = random_records(23, n_images=3)
    add_all(ev, records)
    assert ev.summary() == d3g_metrics.evaluate(records, protocol="clean")


def test_a_refused_record_is_not_added():
    records = random_records(24, n_images=6)
    ev = d3g_metrics.Evaluator()
    add_all(ev, records[:3])
    broken = dict(records[3]["pred"], scores=[2.0] * len(records[3]["pred"]["scores"]))
    if broken["scores"]:
        with pytest.raises(ValueError, match=r"^record 4: image .*: field `pred\.scores\[0\]`"):
            ev.add(records[3]["image_id"], records[3]["gt"], broken)
    with pytest.raises(ValueError, match=r"^record 4: malformed JSON record: missing field"):
        ev.add("x", {"boxes": []}, records[3]["pred"])
    assert len(ev) == 3
    add_all(ev, records[3:])
    assert ev.summary() == d3g_metrics.evaluate(records)


def test_repr_names_the_settings():
    ev = d3g_metrics.Evaluator(protocol="clean", score_thresh=0.25, classless=True)
    assert repr(ev).startswith(
        "Evaluator(protocol='clean', score_thresh=0.25, classless=True, rank_by_edge_prob=False)"
    )


def test_module_is_documented():
    assert d3g_metrics.__version__
    for obj in (d3g_metrics, d3g_metrics.evaluate, d3g_metrics.evaluate_jsonl,
                d3g_metrics.Evaluator, d3g_metrics.Evaluator.add, d3g_metrics.Evaluator.summary):
        assert obj.__doc__ and len(obj.__doc__) > 40, obj
