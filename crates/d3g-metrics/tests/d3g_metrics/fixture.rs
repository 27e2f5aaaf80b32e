//! The committed multi-image fixture is exactly what the seeded generator writes, and it
//! exercises every part of the report.

use crate::common;

use std::path::PathBuf;

use d3g_metrics::{evaluate_jsonl, EvalConfig, Protocol};

fn path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(common::FIXTURE)
}

#[test]
fn committed_fixture_is_regenerated_exactly() {
    let committed = std::fs::read_to_string(path()).expect("run the make_fixture example");
    assert!(
        committed == common::to_jsonl(&common::fixture_records()),
        "fixture is stale: cargo run --release -p d3g-metrics --example make_fixture"
    );
}

#[test]
fn fixture_report_has_every_group_and_metric() {
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let report = evaluate_jsonl(&path(), &EvalConfig::new(protocol)).unwrap();
        let names: Vec<&str> = report.subsets.iter().map(|g| g.name.as_str()).collect();
        assert_eq!(names.len(), 3, "{names:?}");
        for g in report.subsets.iter().chain([&report.overall]) {
            for v in [
                g.map,
                g.map_50,
                g.voc07_map_50,
                g.ap_rel,
                g.phrase_ap,
                g.recall_at_k,
                g.or,
                g.op,
                g.ia,
            ] {
                let v = v.unwrap_or_else(|| panic!("{} has an undefined metric", g.name));
                assert!((0.0..=1.0).contains(&v));
            }
        }
        let o = &report.overall;
        // a noisy prediction: neither perfect nor useless
        assert!(
            o.map.unwrap() > 0.2 && o.map.unwrap() < 0.95,
            "{}",
            o.map.unwrap()
        );
        assert!(
            o.ap_rel.unwrap() > 0.05 && o.ap_rel.unwrap() < 0.95,
            "{}",
            o.ap_rel.unwrap()
        );
        let table = report.to_table();
        assert!(table.contains(&format!("protocol: {protocol}")));
        assert_eq!(
            table.lines().filter(|l| l.starts_with("overall")).count(),
            1
        );
    }
}
