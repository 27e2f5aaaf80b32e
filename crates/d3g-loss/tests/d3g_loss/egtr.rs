//! EGTR's relation objective: the smoothing weights and the hard-negative sampling by
//! hand, the whole criterion on a hand-computed case, and its gradient against finite
//! differences.

use crate::common;

use candle_core::{DType, Device, Tensor, Var};
use d3g_loss::egtr::{best_cost, nonmatching_cost, sample_entries, shifted_cost, smoothing_weight};
use d3g_loss::{
    ClassLoss, EgtrLossConfig, LayerPrediction, LossConfig, LossError, RelationLoss,
    RelationPrediction, SetCriterion, Target,
};

const LN_EPS: f64 = -18.420_680_743_952_367; // ln(1e-8)

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

fn with_egtr(cfg: EgtrLossConfig) -> LossConfig {
    LossConfig {
        relation: RelationLoss::Egtr(cfg),
        ..LossConfig::egtr()
    }
}

#[test]
fn smoothing_weights_follow_the_shifted_matching_cost() {
    let loss = LossConfig::egtr();
    // Focal cost 2, GIoU 2, α 0.25: the best match costs 2·0.75·ln(1e-8) − 2.
    let best = best_cost(&loss.matcher, loss.class_loss);
    assert!((best - (1.5 * LN_EPS - 2.0)).abs() < 1e-12, "{best}");
    let softmax = best_cost(&loss.matcher, ClassLoss::SoftmaxCrossEntropy);
    assert_eq!(softmax, -4.0);
    // At smoothing 1/2 the best match maps to 0: weight 1/2; ln 3 above it, 1/(1 + 3).
    assert!((smoothing_weight(shifted_cost(best, best, 0.5)) - 0.5).abs() < 1e-15);
    let w = smoothing_weight(shifted_cost(best + 3f64.ln(), best, 0.5));
    assert!((w - 0.25).abs() < 1e-15, "{w}");
    // The official 1e-14: a perfect match weighs 1 − 1e-14.
    let w = smoothing_weight(shifted_cost(best, best, 1e-14));
    assert!((w - (1.0 - 1e-14)).abs() < 1e-16, "{w}");
    // An unmatched query: −ln(1e-8)·2 + 4·5 + 2·2 + logit(1e-14) ≈ 28.6, weight ≈ 4e-13.
    let nm = nonmatching_cost(&loss.matcher, 1e-14);
    let want = -LN_EPS * 2.0 + 20.0 + 4.0 + (1e-14f64 / (1.0 - 1e-14)).ln();
    assert!(
        (nm - want).abs() < 1e-12 && (nm - 28.605).abs() < 1e-3,
        "{nm}"
    );
    assert!(smoothing_weight(nm) < 1e-12);
}

#[test]
fn sampling_keeps_positives_and_the_hardest_negatives_of_each_kind() {
    // Q = 4, queries 0–2 matched, query 3 not; one edge at (0, 1).
    let matched = [true, true, true, false];
    let mut target = vec![0f32; 16];
    target[1] = 1.0;
    #[rustfmt::skip]
    let logits = [
        -1.0, -1.0,  0.0,  2.5,
         4.0,  0.5, -2.0,  1.0,
        -0.5,  0.1,  5.0, -3.0,
         3.0,  0.0, -1.0,  2.5f32,
    ];
    let cfg = EgtrLossConfig {
        negatives_per_positive: 2,
        nonmatching_per_positive: 3,
        ..EgtrLossConfig::OFFICIAL
    };
    // The positive; the two highest matched negatives, (2, 2) = 5 (diagonal included) and
    // (1, 0) = 4; the three highest entries with query 3: (3, 0) = 3, then the tie of
    // (0, 3) and (3, 3) at 2.5, lower index first.
    assert_eq!(
        sample_entries(&logits, &target, &matched, &cfg),
        vec![1, 10, 4, 12, 3, 15]
    );
    // Asking for more than there are: all 8 matched negatives and all 7 others.
    let all = sample_entries(&logits, &target, &matched, &EgtrLossConfig::OFFICIAL);
    assert_eq!(all.len(), 1 + 8 + 7);
    let mut sorted = all.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, (0..16).collect::<Vec<_>>());
    // Twice the positives, twice the negatives.
    target[14] = 0.0;
    target[8] = 1.0;
    let two = sample_entries(&logits, &target, &matched, &cfg);
    assert_eq!(two.len(), 2 + 4 + 6);
    // No positive: nothing.
    let none = sample_entries(&logits, &[0.0; 16], &matched, &cfg);
    assert!(none.is_empty());
}

/// One image, 3 queries, 2 focal classes; queries 0 and 2 sit exactly on the targets with
/// class logits ±30, query 1 elsewhere; object 0 is blocked by object 1.
fn hand_case() -> (Tensor, Tensor, Vec<Target>) {
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(
        &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.6, 0.3, 0.2]],
        &[0, 1],
        &[vec![0, 1], vec![0, 0]],
        &dev,
    )
    .unwrap();
    let logits = Tensor::new(&[[[30.0f64, -30.0], [-30.0, -30.0], [-30.0, 30.0]]], &dev).unwrap();
    let boxes = Tensor::new(
        &[[
            [0.3f64, 0.3, 0.2, 0.2],
            [0.5, 0.5, 0.1, 0.1],
            [0.7, 0.6, 0.3, 0.2],
        ]],
        &dev,
    )
    .unwrap();
    (logits, boxes, vec![target])
}

fn bce(x: f64, y: f64) -> f64 {
    -(y * sigmoid(x).ln() + (1.0 - y) * (1.0 - sigmoid(x)).ln())
}

#[test]
fn the_criterion_matches_a_hand_computed_case() {
    let (logits, boxes, targets) = hand_case();
    let dev = Device::Cpu;
    #[rustfmt::skip]
    let r = [
        0.4, -1.0, 0.7,
        2.0, -0.3, 1.5,
        0.9, -2.0, -0.1f64,
    ];
    #[rustfmt::skip]
    let c = [
        -0.2, 0.3, 1.1,
        0.0, -1.2, 0.6,
        0.25, -0.7, 0.8f64,
    ];
    let rel = Tensor::from_slice(&r, (1, 3, 3), &dev).unwrap();
    let conn = Tensor::from_slice(&c, (1, 3, 3), &dev).unwrap();
    // Smoothing 1/2 makes the weights visible; 1 negative and 2 unmatched per positive.
    let cfg = EgtrLossConfig {
        smoothing: 0.5,
        negatives_per_positive: 1,
        nonmatching_per_positive: 2,
        ..EgtrLossConfig::OFFICIAL
    };
    let crit = SetCriterion::new(2, with_egtr(cfg)).unwrap();
    let out = crit
        .egtr_loss(
            LayerPrediction::nodes(&logits, &boxes),
            RelationPrediction {
                relation: &rel,
                connectivity: &conn,
            },
            &targets,
        )
        .unwrap();
    assert_eq!(out.indices[0], vec![(0, 0), (2, 1)]);
    // Both matches are perfect but for the focal cost at logit 30:
    // cost − best = 2·[α σ(−30)²·(−ln(σ(30) + 1e-8)) + (1 − α)·ln(1 + σ(−30)/1e-8)].
    let s = sigmoid(-30.0);
    let excess = 2.0 * (0.25 * s * s * -(sigmoid(30.0) + 1e-8).ln() + 0.75 * (1.0 + s / 1e-8).ln());
    let w = smoothing_weight(excess); // smoothing 1/2: logit 0
                                      // Blocked-by target: entry (0, 2) is 1 (query 0 ↔ object 0 blocked by query 2 ↔ 1).
                                      // Sampled: (0, 2); the highest matched negative among (0, 0), (2, 0), (2, 2): (2, 0) =
                                      // 0.9; the two highest with query 1: (1, 0) = 2, (1, 2) = 1.5.
    let sampled = [(2, w * w), (6, 0.0), (3, 0.0), (5, 0.0)];
    let want_rel = sampled.iter().map(|&(k, y)| bce(r[k], y)).sum::<f64>() / 4.0;
    let mut t = [0.0; 9];
    t[2] = 1.0;
    let want_conn = (0..9).map(|k| bce(c[k], t[k])).sum::<f64>() / 9.0;
    let got_rel = f64::from(out.term("loss_rel").unwrap());
    let got_conn = f64::from(out.term("loss_connectivity").unwrap());
    assert!((got_rel - want_rel).abs() < 1e-6, "{got_rel} vs {want_rel}");
    assert!(
        (got_conn - want_conn).abs() < 1e-6,
        "{got_conn} vs {want_conn}"
    );
    assert!(out.term("loss_bbox").unwrap() < 1e-6 && out.term("loss_giou").unwrap() < 1e-6);
    let term = |k: &str| f64::from(out.term(k).unwrap());
    let total = 2.0 * term("loss_ce")
        + 5.0 * term("loss_bbox")
        + 2.0 * term("loss_giou")
        + 15.0 * got_rel
        + 30.0 * got_conn;
    let got = out.total.to_scalar::<f64>().unwrap();
    assert!(
        (got - total).abs() < 1e-5 * total.max(1.0),
        "{got} vs {total}"
    );
    assert!(out.term("loss_ce_0").is_none(), "no auxiliary layers");
}

#[test]
fn an_image_without_edges_samples_nothing() {
    let (logits, boxes, _) = hand_case();
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(
        &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.6, 0.3, 0.2]],
        &[0, 1],
        &[vec![0, 0], vec![0, 0]],
        &dev,
    )
    .unwrap();
    let rel = Tensor::ones((1, 3, 3), DType::F64, &dev).unwrap();
    let conn = Tensor::zeros((1, 3, 3), DType::F64, &dev).unwrap();
    let crit = SetCriterion::new(2, LossConfig::egtr()).unwrap();
    let out = crit
        .egtr_loss(
            LayerPrediction::nodes(&logits, &boxes),
            RelationPrediction {
                relation: &rel,
                connectivity: &conn,
            },
            &[target],
        )
        .unwrap();
    assert_eq!(out.term("loss_rel"), Some(0.0));
    // Connectivity still supervises every pair: ln 2 at logit 0.
    let conn = f64::from(out.term("loss_connectivity").unwrap());
    assert!((conn - 2f64.ln()).abs() < 1e-6, "{conn}");
}

#[test]
fn the_egtr_and_dense_losses_are_not_mixed_up() {
    let (logits, boxes, targets) = hand_case();
    let g = Tensor::zeros((1, 3, 3), DType::F64, &Device::Cpu).unwrap();
    let dense = SetCriterion::new(2, LossConfig::d3g_deformable()).unwrap();
    let prediction = RelationPrediction {
        relation: &g,
        connectivity: &g,
    };
    let err = dense
        .egtr_loss(
            LayerPrediction::nodes(&logits, &boxes),
            prediction,
            &targets,
        )
        .unwrap_err();
    assert!(
        matches!(err, LossError::RelationLossUnsupported { .. }),
        "{err}"
    );
    let egtr = SetCriterion::new(2, LossConfig::egtr()).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: Some(&g),
    };
    let err = egtr.loss(&[layer], None, &targets).unwrap_err().to_string();
    assert!(err.contains("relation = egtr"), "{err}");
    // Without relation logits the EGTR criterion is a detection loss (phase 1).
    egtr.loss(&[LayerPrediction::nodes(&logits, &boxes)], None, &targets)
        .unwrap();
    let wrong = Tensor::zeros((1, 3, 2), DType::F64, &Device::Cpu).unwrap();
    let err = egtr
        .egtr_loss(
            LayerPrediction::nodes(&logits, &boxes),
            RelationPrediction {
                relation: &wrong,
                connectivity: &g,
            },
            &targets,
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("relation logits") && err.contains("[1, 3, 3]"),
        "{err}"
    );
}

#[test]
fn config_is_validated_and_reads_from_json() {
    LossConfig::egtr().validate().unwrap();
    for (edit, field) in [
        (
            EgtrLossConfig {
                smoothing: 0.0,
                ..EgtrLossConfig::OFFICIAL
            },
            "smoothing",
        ),
        (
            EgtrLossConfig {
                weight_connectivity: f32::NAN,
                ..EgtrLossConfig::OFFICIAL
            },
            "weight_connectivity",
        ),
    ] {
        let err = with_egtr(edit).validate().unwrap_err().to_string();
        assert!(err.contains(field), "{err}");
    }
    let text = serde_json::to_string(&LossConfig::egtr()).unwrap();
    assert!(
        text.contains(r#""relation":{"egtr":{"weight_connectivity":30.0"#),
        "{text}"
    );
    let back: LossConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(back, LossConfig::egtr());
    let d3g = serde_json::to_string(&LossConfig::d3g()).unwrap();
    assert!(!d3g.contains("\"relation\":"), "{d3g}");
    assert_eq!(
        serde_json::from_str::<LossConfig>(&d3g).unwrap().relation,
        RelationLoss::Dense
    );
}

const B: usize = 2;
const Q: usize = 5;
const C: usize = 3;

#[test]
fn relation_gradients_match_finite_differences() {
    let mut rng = common::rng(11);
    let (logits, boxes, _) = common::random_layer(&mut rng, B, Q, C);
    let targets = vec![
        common::random_target(&mut rng, 3, C),
        common::random_target(&mut rng, 4, C),
    ];
    let rel: Vec<f64> = common::random_layer(&mut rng, B, Q, 1).2;
    let conn: Vec<f64> = common::random_layer(&mut rng, B, Q, 1).2;
    // Few samples per positive, so that the sampling chooses.
    let cfg = EgtrLossConfig {
        smoothing: 0.3,
        negatives_per_positive: 1,
        nonmatching_per_positive: 2,
        ..EgtrLossConfig::OFFICIAL
    };
    let crit = SetCriterion::new(C, with_egtr(cfg)).unwrap();
    let (lt, bt) = (
        common::t64(&logits, &[B, Q, C]),
        common::t64(&boxes, &[B, Q, 4]),
    );
    let total = |r: &[f64], c: &[f64]| -> f64 {
        let (rt, ct) = (common::t64(r, &[B, Q, Q]), common::t64(c, &[B, Q, Q]));
        let pred = RelationPrediction {
            relation: &rt,
            connectivity: &ct,
        };
        crit.egtr_loss(LayerPrediction::nodes(&lt, &bt), pred, &targets)
            .unwrap()
            .total
            .to_scalar::<f64>()
            .unwrap()
    };
    let rv = Var::from_tensor(&common::t64(&rel, &[B, Q, Q])).unwrap();
    let cv = Var::from_tensor(&common::t64(&conn, &[B, Q, Q])).unwrap();
    let out = crit
        .egtr_loss(
            LayerPrediction::nodes(&lt, &bt),
            RelationPrediction {
                relation: rv.as_tensor(),
                connectivity: cv.as_tensor(),
            },
            &targets,
        )
        .unwrap();
    assert!(out.term("loss_rel").unwrap() > 0.0);
    let grads = out.total.backward().unwrap();
    let flat = |v: &Var| -> Vec<f64> {
        grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let (gr, gc) = (flat(&rv), flat(&cv));
    let eps = 1e-6;
    let mut nonzero = 0;
    for k in 0..B * Q * Q {
        for (which, analytic) in [(0, gr[k]), (1, gc[k])] {
            let (mut rp, mut rm, mut cp, mut cm) =
                (rel.clone(), rel.clone(), conn.clone(), conn.clone());
            if which == 0 {
                rp[k] += eps;
                rm[k] -= eps;
            } else {
                cp[k] += eps;
                cm[k] -= eps;
            }
            let numeric = (total(&rp, &cp) - total(&rm, &cm)) / (2.0 * eps);
            assert!(
                (numeric - analytic).abs() < 1e-6 * analytic.abs().max(1.0),
                "{} entry {k}: {numeric} vs {analytic}",
                ["relation", "connectivity"][which]
            );
            nonzero += usize::from(analytic != 0.0);
        }
    }
    // Every connectivity entry has a gradient; only the sampled relation entries do.
    assert!(nonzero > B * Q * Q && nonzero < 2 * B * Q * Q, "{nonzero}");
}
