//! The evaluator shares one IoU matrix and one score order between the matchings of
//! relation quality, class confusion and (clean) OR/OP/IA, ranks the d3g candidates
//! without listing every triplet, sorts each pooled list once for all groups, and scores
//! batches of records in parallel. These tests compare its report with the crate's
//! one-metric functions applied image by image, and with itself on one and on several
//! threads, record by record and in batches; and pin the numbers of a crowded image of 60
//! objects of one class.

use crate::common;

use d3g_metrics::confusion::ConfusionCounts;
use d3g_metrics::relation::{
    gt_triplets, match_candidates, pred_triplets, rank_candidates, relation_ap, MatchMode, Side,
};
use d3g_metrics::relation_quality::{edge_summary, image_pairs, match_detections, oracle_graph};
use d3g_metrics::vmrn::{image_counts, VmrnImage, VmrnTotals};
use d3g_metrics::{
    evaluate_jsonl, read_jsonl, EvalConfig, Evaluator, GroupReport, ImageRecord, MetricsError,
    Protocol, Report,
};

fn evaluate(records: &[ImageRecord], cfg: &EvalConfig) -> Report {
    let mut ev = Evaluator::new(cfg.clone());
    for r in records {
        ev.add(r).unwrap();
    }
    ev.finish().unwrap()
}

fn bits(v: Option<f64>) -> Option<u64> {
    v.map(f64::to_bits)
}

/// The AP of candidates pooled over images, `(score, image, rank, tp)`, in the pooled
/// order: score descending (stable), then image, then rank.
fn pooled_ap(mut entries: Vec<(f64, usize, usize, bool)>, npos: usize, eps: f64) -> Option<f64> {
    entries.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    relation_ap(entries.iter().map(|e| e.3), npos, eps).map(|a| a.0)
}

/// Checks one group of the report against the one-metric functions on its records (labels
/// already made classless where the configuration says so).
fn check_group(g: &GroupReport, records: &[ImageRecord], cfg: &EvalConfig, ctx: &str) {
    let eps = match cfg.protocol {
        Protocol::D3g => 1e-12,
        Protocol::Clean => 0.0,
    };
    let mut vmrn = VmrnTotals::default();
    let mut confusion = ConfusionCounts::default();
    let (mut pairs, mut matched, mut one_way, mut one_way_correct) = (Vec::new(), 0, 0, 0);
    let (mut rel, mut phr, mut oracle) = (Vec::new(), Vec::new(), Vec::new());
    let mut npos = 0;
    for (img, r) in records.iter().enumerate() {
        let (gt, pred) = (&r.gt, &r.pred);
        let img_v = VmrnImage {
            gt_boxes: &gt.boxes,
            gt_labels: &gt.labels,
            gt_graph: &gt.graph,
            pred_boxes: &pred.boxes,
            pred_labels: &pred.labels,
            pred_scores: &pred.scores,
            pred_graph: &pred.graph,
        };
        if let Some(c) = image_counts(&img_v, cfg.score_thresh, cfg.edge_thresh, cfg.protocol) {
            vmrn.add(&c);
        }
        confusion.add_image(
            &gt.boxes,
            &gt.labels,
            &pred.boxes,
            &pred.labels,
            &pred.scores,
            cfg.score_thresh,
        );
        let matches = match_detections(
            &gt.boxes,
            &gt.labels,
            &pred.boxes,
            &pred.labels,
            &pred.scores,
        );
        let q = image_pairs(&matches, &gt.graph, &pred.graph);
        pairs.extend(q.pairs);
        matched += q.matched;
        one_way += q.one_way;
        one_way_correct += q.one_way_correct;

        let gts = gt_triplets(&gt.graph);
        npos += gts.len();
        let pside = Side {
            boxes: &pred.boxes,
            labels: &pred.labels,
        };
        let gside = Side {
            boxes: &gt.boxes,
            labels: &gt.labels,
        };
        let rank = |graph: &[Vec<f64>]| {
            rank_candidates(
                &pred_triplets(graph, cfg.edge_thresh, cfg.protocol),
                &pred.scores,
                cfg.protocol,
                cfg.rel_top_k,
                cfg.rank_by_edge_prob,
            )
        };
        let cands = rank(&pred.graph);
        let oracle_cands = rank(&oracle_graph(&matches, &gt.graph));
        for (list, cands, mode) in [
            (&mut rel, &cands, MatchMode::Relationship),
            (&mut phr, &cands, MatchMode::Phrase),
            (&mut oracle, &oracle_cands, MatchMode::Relationship),
        ] {
            let tps = match_candidates(cands, pside, &gts, gside, mode, cfg.protocol);
            list.extend(
                cands
                    .iter()
                    .zip(tps)
                    .enumerate()
                    .map(|(rank, (c, tp))| (c.score, img, rank, tp)),
            );
        }
    }
    assert_eq!(g.or, vmrn.object_recall(), "{ctx}: OR");
    assert_eq!(g.op, vmrn.object_precision(), "{ctx}: OP");
    assert_eq!(g.ia, vmrn.image_accuracy(), "{ctx}: IA");
    assert_eq!(g.vmrn_images, vmrn.images, "{ctx}: OR/OP/IA images");
    assert_eq!(g.confusion, confusion.summary(), "{ctx}: confusion");
    let e = edge_summary(&pairs, cfg.edge_thresh);
    assert_eq!(
        [
            bits(g.edge_ap),
            bits(g.edge_auc),
            bits(g.edge_precision),
            bits(g.edge_recall),
            bits(g.edge_f1)
        ],
        [
            bits(e.ap),
            bits(e.auc),
            bits(e.precision),
            bits(e.recall),
            bits(e.f1)
        ],
        "{ctx}: edge metrics"
    );
    assert_eq!(
        (g.matched_objects, g.matched_pairs, g.matched_edges),
        (matched, e.pairs, e.edges),
        "{ctx}: matched counts"
    );
    assert_eq!(
        bits(g.direction_accuracy),
        bits((one_way > 0).then(|| one_way_correct as f64 / one_way as f64)),
        "{ctx}: direction accuracy"
    );
    assert_eq!(
        bits(g.ap_rel),
        bits(pooled_ap(rel, npos, eps)),
        "{ctx}: AP_rel"
    );
    assert_eq!(
        bits(g.phrase_ap),
        bits(pooled_ap(phr, npos, eps)),
        "{ctx}: phrase AP"
    );
    assert_eq!(
        bits(g.oracle_ap_rel),
        bits(pooled_ap(oracle, npos, eps)),
        "{ctx}: oracle AP_rel"
    );
}

#[test]
fn the_report_equals_the_one_metric_functions_image_by_image() {
    for seed in 0..6u64 {
        // Seed 0: lists long enough to be sorted by radix.
        let mut records = match seed {
            0 => common::dataset(seed, 60, 35, 100, 20),
            _ => common::dataset(seed, 30, 15, 20, 3),
        };
        let mut crowded = common::crowded_image(seed, 40, 0.5, 0.5);
        crowded.subset = Some("crowded".into());
        records.push(crowded);
        for protocol in [Protocol::D3g, Protocol::Clean] {
            for classless in [false, true] {
                let mut cfg = EvalConfig::new(protocol);
                cfg.classless = classless;
                if seed % 2 == 1 {
                    cfg.score_thresh = 0.3;
                    cfg.rel_top_k = Some(2 * seed as usize + 1);
                }
                let report = evaluate(&records, &cfg);
                let mut scored = records.clone();
                if classless {
                    scored.iter_mut().for_each(ImageRecord::make_classless);
                }
                let ctx = format!("seed {seed} {protocol} classless {classless}");
                check_group(&report.overall, &scored, &cfg, &format!("{ctx} overall"));
                for g in &report.subsets {
                    let subset: Vec<ImageRecord> = scored
                        .iter()
                        .filter(|r| r.subset.as_deref() == Some(g.name.as_str()))
                        .cloned()
                        .collect();
                    check_group(g, &subset, &cfg, &format!("{ctx} {}", g.name));
                }
            }
        }
    }
}

fn json(report: &Report) -> String {
    serde_json::to_string(report).unwrap()
}

#[test]
fn threads_and_batches_do_not_change_the_report() {
    let records = common::dataset(9, 120, 35, 100, 20);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("records.jsonl");
    std::fs::write(&path, common::to_jsonl(&records)).unwrap();
    let pool = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    };
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let want = json(&evaluate(&records, &cfg));
        for threads in [1, 3] {
            let got = pool(threads).install(|| {
                let mut whole = Evaluator::new(cfg.clone());
                whole.add_batch(&records).unwrap();
                let mut pieces = Evaluator::new(cfg.clone());
                for chunk in records.chunks(7) {
                    pieces.add_batch(chunk).unwrap();
                }
                [
                    json(&whole.finish().unwrap()),
                    json(&pieces.finish().unwrap()),
                    json(&evaluate_jsonl(&path, &cfg).unwrap()),
                    json(&evaluate(&records, &cfg)),
                    json(&read_jsonl(&path).unwrap().evaluate(&cfg).unwrap()),
                ]
            });
            for (how, got) in ["one batch", "batches of 7", "jsonl", "add", "read_jsonl"]
                .iter()
                .zip(got)
            {
                assert!(got == want, "{protocol}, {threads} threads, {how}");
            }
        }
    }
}

#[test]
fn a_bad_record_ends_a_batch_as_it_ends_a_loop_of_adds() {
    let mut records = common::dataset(4, 12, 10, 20, 3);
    records[7].pred.scores[0] = 1.5;
    records[9].image_id = records[2].image_id.clone();
    let cfg = EvalConfig::new(Protocol::Clean);
    let mut batch = Evaluator::new(cfg.clone());
    let err = batch.add_batch(&records).unwrap_err();
    assert!(
        matches!(&err, MetricsError::InvalidRecord { location, .. } if location == "record 8"),
        "{err}"
    );
    assert_eq!(batch.len(), 7);
    // The evaluator goes on from there, as after a refused `add`.
    let err = batch.add_batch(&records[8..]).unwrap_err();
    assert!(
        matches!(&err, MetricsError::DuplicateImage { location, first, .. }
            if location == "record 9" && first == "record 3"),
        "{err}"
    );
    batch.add_batch(&records[10..]).unwrap();
    let mut one_by_one = Evaluator::new(cfg);
    for (i, r) in records.iter().enumerate() {
        assert_eq!(one_by_one.add(r).is_ok(), i != 7 && i != 9);
    }
    assert_eq!(
        json(&batch.finish().unwrap()),
        json(&one_by_one.finish().unwrap())
    );
}

#[test]
fn long_batches_kept_in_parts_give_the_report_of_single_adds() {
    // Runs of 64 images or more stay parts of their own until `finish`.
    let records = common::dataset(11, 700, 8, 12, 5);
    for protocol in [Protocol::D3g, Protocol::Clean] {
        let cfg = EvalConfig::new(protocol);
        let want = json(&evaluate(&records, &cfg));
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let got = pool.install(|| {
                let mut ev = Evaluator::new(cfg.clone());
                ev.add_batch(&records[..650]).unwrap();
                for r in &records[650..] {
                    ev.add(r).unwrap();
                }
                json(&ev.finish().unwrap())
            });
            assert!(got == want, "{protocol}, {threads} threads");
        }
    }
}

#[test]
fn a_refused_record_leaves_no_subset_or_id_behind_on_any_number_of_threads() {
    // Record 6 is invalid; record 7 (refused with it) names a subset no record before it
    // does, and record 9 repeats the id of record 7. Adding the rest afterwards must give
    // what adds one at a time give: "real" first named by record 7, record 9 a duplicate.
    let mut records = common::dataset(5, 14, 10, 20, 3);
    records[6].gt.labels.pop();
    records[7].subset = Some("real".into());
    records[9].image_id = records[7].image_id.clone();
    records[11].subset = Some("other".into());
    let cfg = EvalConfig::new(Protocol::D3g);
    let mut one_by_one = Evaluator::new(cfg.clone());
    let outcomes: Vec<bool> = records.iter().map(|r| one_by_one.add(r).is_ok()).collect();
    assert_eq!(outcomes.iter().filter(|ok| !**ok).count(), 2);
    let want = json(&one_by_one.finish().unwrap());
    for threads in [1, 2, 5] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let got = pool.install(|| {
            let mut batch = Evaluator::new(cfg.clone());
            let err = batch.add_batch(&records).unwrap_err();
            assert!(
                matches!(&err, MetricsError::InvalidRecord { location, .. } if location == "record 7"),
                "{err}"
            );
            assert_eq!(batch.len(), 6);
            let err = batch.add_batch(&records[7..]).unwrap_err();
            assert!(
                matches!(&err, MetricsError::DuplicateImage { location, first, .. }
                    if location == "record 9" && first == "record 7"),
                "{err}"
            );
            assert_eq!(batch.len(), 8);
            batch.add_batch(&records[10..]).unwrap();
            json(&batch.finish().unwrap())
        });
        assert!(got == want, "{threads} threads");
    }
}

#[test]
fn sixty_objects_of_one_class_keep_their_numbers() {
    // Computed by the evaluator that matched every candidate against every GT relation of
    // its labels, and matched each image once per metric.
    let record = common::crowded_image(1, 60, 0.6, 0.5);
    let shared: [(f64, &str); 12] = [
        (0.6356237147243347, "map"),
        (0.9385492897115796, "map_50"),
        (0.6897028305771754, "map_75"),
        (0.9284644867648821, "voc07_map_50"),
        (0.9330102868146346, "voc_map_50"),
        (0.0, "ia"),
        (0.13145012913280693, "edge_ap"),
        (0.6952209132010679, "edge_auc"),
        (0.13443072702331962, "edge_precision"),
        (0.9032258064516129, "edge_recall"),
        (0.23402985074626867, "edge_f1"),
        (0.7004608294930875, "direction_accuracy"),
    ];
    let d3g: [(f64, &str); 7] = [
        (0.0023558897243107684, "ap_rel"),
        (0.04770732312656071, "phrase_ap"),
        (0.014035087719298196, "recall_at_k"),
        (0.02283230268420823, "score"),
        (0.12372881355932204, "or"),
        (0.25435540069686413, "op"),
        (0.16656770130454293, "oracle_ap_rel"),
    ];
    let clean: [(f64, &str); 7] = [
        (0.10733161849339279, "ap_rel"),
        (0.27581597122472024, "phrase_ap"),
        (0.021052631578947368, "recall_at_k"),
        (0.15746956220303468, "score"),
        (0.14350282485875707, "or"),
        (0.29500580720092917, "op"),
        (0.7309920287848979, "oracle_ap_rel"),
    ];
    for (protocol, own, curve) in [(Protocol::D3g, d3g, 50), (Protocol::Clean, clean, 1387)] {
        let g = evaluate(std::slice::from_ref(&record), &EvalConfig::new(protocol)).overall;
        assert_eq!(
            (g.gt_relations, g.matched_objects, g.matched_pairs),
            (285, 53, 2756)
        );
        assert_eq!((g.confusion.matched, g.confusion.correct), (41, 38));
        assert_eq!(g.ap_rel_curve.len(), curve, "{protocol}");
        let value = |name: &str| match name {
            "map" => g.map,
            "map_50" => g.map_50,
            "map_75" => g.map_75,
            "voc07_map_50" => g.voc07_map_50,
            "voc_map_50" => g.voc_map_50,
            "ia" => g.ia,
            "edge_ap" => g.edge_ap,
            "edge_auc" => g.edge_auc,
            "edge_precision" => g.edge_precision,
            "edge_recall" => g.edge_recall,
            "edge_f1" => g.edge_f1,
            "direction_accuracy" => g.direction_accuracy,
            "ap_rel" => g.ap_rel,
            "phrase_ap" => g.phrase_ap,
            "recall_at_k" => g.recall_at_k,
            "score" => g.score,
            "or" => g.or,
            "op" => g.op,
            "oracle_ap_rel" => g.oracle_ap_rel,
            other => panic!("no field {other}"),
        };
        for (want, name) in shared.iter().chain(&own) {
            assert_eq!(bits(value(name)), Some(want.to_bits()), "{protocol} {name}");
        }
    }
}
