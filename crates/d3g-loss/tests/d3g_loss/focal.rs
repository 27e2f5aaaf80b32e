//! The sigmoid focal class loss (Deformable DETR): configuration, matching cost, loss value
//! against hand-computed cases, an independent loop and PyTorch, and its errors.
//!
//! The PyTorch numbers come from `crates/d3g-loss/tests/torch_reference_focal.py` (torch
//! 2.15, the reference formulas written out); CI has no torch, so they are pasted here.

use crate::common;

use candle_core::{DType, Device, Tensor, Var};
use d3g_loss::losses::loss_labels_focal;
use d3g_loss::{
    ClassLoss, HostTarget, HungarianMatcher, LayerPrediction, LossConfig, LossError, MatcherConfig,
    SetCriterion, Target,
};

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() < tol, "{what}: got {got}, want {want}");
}

/// The focal loss of `(b, q, c)` logits with `indices`, by plain loops over the definition:
/// `Σ_{image, query, class} α_t·BCE(x, t)·(1 − p_t)^γ / num_boxes`, in f64.
fn focal_reference(
    logits: &[f64],
    (b, q, c): (usize, usize, usize),
    labels: &[Vec<usize>],
    indices: &[Vec<(usize, usize)>],
    alpha: f64,
    gamma: f64,
) -> f64 {
    let num_boxes = labels.iter().map(Vec::len).sum::<usize>().max(1) as f64;
    let mut sum = 0.0;
    for image in 0..b {
        for query in 0..q {
            let label = indices[image]
                .iter()
                .find(|&&(qq, _)| qq == query)
                .map(|&(_, t)| labels[image][t]);
            for class in 0..c {
                let x = logits[(image * q + query) * c + class];
                let p = 1.0 / (1.0 + (-x).exp());
                let positive = label == Some(class);
                let (p_t, alpha_t) = if positive {
                    (p, alpha)
                } else {
                    (1.0 - p, 1.0 - alpha)
                };
                sum += alpha_t * -p_t.ln() * (1.0 - p_t).powf(gamma);
            }
        }
    }
    sum / num_boxes
}

/// Deformable DETR's matching class cost in f64, written out.
fn focal_cost_reference(x: f64, alpha: f64, gamma: f64) -> f64 {
    let p = 1.0 / (1.0 + (-x).exp());
    alpha * (1.0 - p).powf(gamma) * -(p + 1e-8).ln()
        - (1.0 - alpha) * p.powf(gamma) * -(1.0 - p + 1e-8).ln()
}

fn host(targets: &[Target], num_classes: usize) -> Vec<HostTarget> {
    targets
        .iter()
        .enumerate()
        .map(|(i, t)| HostTarget::new(t, i, num_classes).unwrap())
        .collect()
}

#[test]
fn config_round_trips_and_defaults_to_softmax() {
    let cfg = LossConfig::d3g_deformable();
    let text = serde_json::to_string(&cfg).unwrap();
    assert!(
        text.contains(r#""class_loss":{"sigmoid_focal":{"alpha":0.25,"gamma":2.0}}"#),
        "{text}"
    );
    assert_eq!(serde_json::from_str::<LossConfig>(&text).unwrap(), cfg);
    let softmax = serde_json::to_string(&LossConfig::d3g()).unwrap();
    assert!(
        softmax.contains(r#""class_loss":"softmax_cross_entropy""#),
        "{softmax}"
    );
    assert_eq!(
        serde_json::from_str::<LossConfig>(&softmax).unwrap(),
        LossConfig::d3g()
    );
    // A configuration written before the field existed keeps meaning softmax CE.
    let mut old: serde_json::Value = serde_json::from_str(&softmax).unwrap();
    old.as_object_mut().unwrap().remove("class_loss");
    let back: LossConfig = serde_json::from_value(old).unwrap();
    assert_eq!(back.class_loss, ClassLoss::SoftmaxCrossEntropy);
    assert_eq!(back, LossConfig::d3g());
    // Unknown variants and unknown focal fields are refused.
    for bad in [
        r#""sigmoid""#,
        r#"{"sigmoid_focal":{"alpha":0.25,"gamma":2.0,"beta":1.0}}"#,
        r#"{"sigmoid_focal":{"alpha":0.25}}"#,
    ] {
        let text = text.replace(r#"{"sigmoid_focal":{"alpha":0.25,"gamma":2.0}}"#, bad);
        assert!(
            serde_json::from_str::<LossConfig>(&text).is_err(),
            "accepted {text}"
        );
    }
}

#[test]
fn deformable_preset_is_d3g_with_the_focal_loss() {
    let cfg = LossConfig::d3g_deformable();
    cfg.validate().unwrap();
    assert_eq!(
        cfg.class_loss,
        ClassLoss::SigmoidFocal {
            alpha: 0.25,
            gamma: 2.0
        }
    );
    assert_eq!(
        LossConfig {
            class_loss: ClassLoss::SoftmaxCrossEntropy,
            ..cfg
        },
        LossConfig::d3g()
    );
    assert_eq!(cfg.matcher, MatcherConfig::detr());
    assert_eq!(LossConfig::d3g().class_loss, ClassLoss::default());
    assert_eq!(
        LossConfig::detr().class_loss,
        ClassLoss::SoftmaxCrossEntropy
    );
    assert_eq!(ClassLoss::DEFORMABLE_DETR.logit_columns(98), 98);
    assert_eq!(ClassLoss::SoftmaxCrossEntropy.logit_columns(98), 99);
}

#[test]
fn bad_focal_parameters_are_named() {
    let cases = [
        (-0.1, 2.0, "class_loss.alpha"),
        (1.5, 2.0, "class_loss.alpha"),
        (f32::NAN, 2.0, "class_loss.alpha"),
        (0.25, -1.0, "class_loss.gamma"),
        (0.25, f32::INFINITY, "class_loss.gamma"),
        (0.25, f32::NAN, "class_loss.gamma"),
    ];
    for (alpha, gamma, field) in cases {
        let class_loss = ClassLoss::SigmoidFocal { alpha, gamma };
        let cfg = LossConfig {
            class_loss,
            ..LossConfig::d3g()
        };
        let err = cfg.validate().unwrap_err();
        assert!(
            matches!(err, LossError::Config { field: f, .. } if f == field),
            "α {alpha} γ {gamma}: {err}"
        );
        assert!(SetCriterion::new(2, cfg).is_err());
        assert!(HungarianMatcher::with_class_loss(MatcherConfig::detr(), class_loss).is_err());
    }
    // The edges of the ranges are valid.
    for (alpha, gamma) in [(0.0, 0.0), (1.0, 5.5)] {
        ClassLoss::SigmoidFocal { alpha, gamma }.validate().unwrap();
    }
}

#[test]
fn hand_computed_focal_matching_cost_and_assignment() {
    // Class cost only (L1 and GIoU weights 0), 2 queries, 2 classes, targets labelled
    // [1, 0]; logits q0 = [ln 3, −ln 3], q1 = [0, ln 3]. With α = 0.25, γ = 2:
    //   σ = 3/4: 0.25·(1/4)²·(−ln 3/4) − 0.75·(3/4)²·(−ln 1/4) = 0.0044950 − 0.5848429 = −0.5803479
    //   σ = 1/4: 0.25·(3/4)²·(−ln 1/4) − 0.75·(1/4)²·(−ln 3/4) = 0.1949476 − 0.0134851 =  0.1814625
    //   σ = 1/2: (0.25 − 0.75)·(1/2)²·ln 2 = −0.125·ln 2                               = −0.0866434
    // C[q][t] = cost(logits[q][label t]): q0 → [σ(−ln 3), σ(ln 3)], q1 → [σ(ln 3), σ(0)].
    let matcher = HungarianMatcher::with_class_loss(
        MatcherConfig {
            cost_class: 1.0,
            cost_bbox: 0.0,
            cost_giou: 0.0,
        },
        ClassLoss::DEFORMABLE_DETR,
    )
    .unwrap();
    let ln3 = 3f32.ln();
    let logits = [ln3, -ln3, 0.0, ln3];
    let boxes = [0.5, 0.5, 0.2, 0.2, 0.4, 0.4, 0.2, 0.2];
    let tgt_boxes = [[0.5, 0.5, 0.2, 0.2], [0.4, 0.4, 0.2, 0.2]];
    let cost = matcher.cost_matrix(&logits, 2, &boxes, &[1, 0], &tgt_boxes);
    let want = [0.1814625, -0.5803479, -0.5803479, -0.0866434];
    for (k, (&got, want)) in cost.iter().zip(want).enumerate() {
        close(f64::from(got), want, 1e-6, &format!("cost[{k}]"));
    }
    // The diagonal costs 0.1814625 − 0.0866434, the crossing −1.1606958: the crossing wins
    // although every box prefers the diagonal (which the weights 0 ignore).
    let dev = Device::Cpu;
    let logits = Tensor::from_slice(&logits, (1, 2, 2), &dev).unwrap();
    let boxes = Tensor::from_slice(&boxes, (1, 2, 4), &dev).unwrap();
    let target = Target::from_cxcywh(&tgt_boxes, &[1, 0], &[vec![0, 0], vec![0, 0]], &dev).unwrap();
    // Label 1 = C − 1 is a real class under the focal cost (no no-object column).
    assert_eq!(
        matcher.forward(&logits, &boxes, &[target]).unwrap(),
        vec![vec![(0, 1), (1, 0)]]
    );
}

#[test]
fn focal_matching_is_the_optimum_of_the_reference_cost() {
    // Random layers: the matcher's pairs minimise Σ (5·L1 + focal cost − 2·GIoU), with the
    // cost written out here in f64, over every injective assignment (brute force).
    let (q, c) = (5, 3);
    let matcher =
        HungarianMatcher::with_class_loss(MatcherConfig::detr(), ClassLoss::DEFORMABLE_DETR)
            .unwrap();
    for seed in 0..20 {
        let mut rng = common::rng(100 + seed);
        let p = 1 + seed as usize % 4;
        let (mut logits, boxes, _) = common::random_layer(&mut rng, 1, q, c);
        logits.iter_mut().for_each(|x| *x *= 3.0);
        let target = common::random_target(&mut rng, p, c);
        let plain = common::plain_target(&target);
        let lt = common::t64(&logits, &[1, q, c]);
        let bt = common::t64(&boxes, &[1, q, 4]);
        let pairs = matcher.forward(&lt, &bt, &[target]).unwrap().remove(0);
        let cost = |query: usize, t: usize| {
            let pb: [f64; 4] = std::array::from_fn(|k| boxes[query * 4 + k]);
            let tb = plain.boxes[t];
            let l1: f64 = (0..4).map(|k| (pb[k] - tb[k]).abs()).sum();
            let x = logits[query * c + plain.labels[t]];
            5.0 * l1 + focal_cost_reference(x, 0.25, 2.0) - 2.0 * common::giou_f64(pb, tb)
        };
        let got: f64 = pairs.iter().map(|&(query, t)| cost(query, t)).sum();
        // Brute force: every injective map of the p targets onto the q queries.
        let mut best = f64::INFINITY;
        let mut stack = vec![(0usize, 0u32, 0.0f64)];
        while let Some((t, used, acc)) = stack.pop() {
            if t == p {
                best = best.min(acc);
                continue;
            }
            for query in (0..q).filter(|&qq| used & (1 << qq) == 0) {
                stack.push((t + 1, used | (1 << query), acc + cost(query, t)));
            }
        }
        assert_eq!(pairs.len(), p);
        assert!(got - best < 1e-5, "seed {seed}: {got} vs optimum {best}");
    }
}

/// The case of `torch_reference_focal.py`: 2 images, 4 queries, 3 classes.
const LOGITS: [f64; 24] = [
    1.5, -0.5, 0.25, -2.0, 0.75, -1.0, 15.0, -20.0, 0.0, 0.1, -0.3, 2.2, //
    -1.2, 0.4, 0.9, 0.0, 0.0, 0.0, 3.0, -3.0, 0.5, -0.7, 1.8, -2.5,
];
const BOXES: [f64; 32] = [
    0.3, 0.3, 0.2, 0.2, 0.5, 0.5, 0.3, 0.1, 0.7, 0.6, 0.2, 0.3, 0.2, 0.8, 0.1, 0.1, //
    0.4, 0.4, 0.3, 0.3, 0.6, 0.3, 0.2, 0.2, 0.5, 0.7, 0.4, 0.2, 0.8, 0.8, 0.1, 0.2,
];

fn torch_targets() -> Vec<Target> {
    let dev = Device::Cpu;
    vec![
        Target::from_cxcywh(
            &[[0.65, 0.6, 0.25, 0.3], [0.3, 0.35, 0.2, 0.2]],
            &[2, 0],
            &[vec![0, 1], vec![0, 0]],
            &dev,
        )
        .unwrap(),
        Target::from_cxcywh(&[[0.75, 0.8, 0.1, 0.25]], &[1], &[vec![0]], &dev).unwrap(),
    ]
}

#[test]
fn torch_reference_focal_loss_and_gradient() {
    // Deformable DETR's loss_labels on a fixed matching, values printed by
    // tests/torch_reference_focal.py (f64 and f32 runs of torch 2.15).
    let indices = vec![vec![(0, 1), (2, 0)], vec![(3, 0)]];
    let targets = host(&torch_targets(), 3);
    let cases: [(f32, f32, f64, f64, [f64; 24]); 2] = [
        (
            0.25,
            2.0,
            5.697351895815558,
            5.697351455688477,
            [
                -0.001419258769,
                0.034484249338,
                0.101560853251,
                0.001217735049,
                0.162446081311,
                0.013145282494,
                0.250002064839,
                0.0,
                -0.024857232928,
                0.084898653818,
                0.048102109829,
                0.275576202179,
                0.008521398437,
                0.119311021725,
                0.180503715846,
                0.074571698785,
                0.074571698785,
                0.074571698785,
                0.281687470159,
                7.8717962e-05,
                0.131537955469,
                0.02396368061,
                -0.000678112536,
                0.000318896232,
            ],
        ),
        (
            0.375,
            1.5,
            5.007095524493907,
            5.0070953369140625,
            [
                -0.004182460668,
                0.039638220426,
                0.097000248268,
                0.002459909553,
                0.142995890023,
                0.017796037453,
                0.208334607925,
                0.0,
                -0.04507188715,
                0.083633992366,
                0.052238682107,
                0.221576924656,
                0.012412412436,
                0.110818521781,
                0.155994196926,
                0.075119811916,
                0.075119811916,
                0.075119811916,
                0.226510051933,
                0.000251427149,
                0.120123109873,
                0.029303999046,
                -0.002262353975,
                0.000806197052,
            ],
        ),
    ];
    for (alpha, gamma, want64, want32, want_grad) in cases {
        let x = Var::from_tensor(&common::t64(&LOGITS, &[2, 4, 3])).unwrap();
        let loss = loss_labels_focal(x.as_tensor(), &indices, &targets, 3.0, alpha, gamma).unwrap();
        let what = format!("α {alpha} γ {gamma}");
        close(loss.to_scalar::<f64>().unwrap(), want64, 1e-12, &what);
        // The loop reference agrees with torch too.
        let labels = vec![vec![2, 0], vec![1]];
        let reference = focal_reference(
            &LOGITS,
            (2, 4, 3),
            &labels,
            &indices,
            f64::from(alpha),
            f64::from(gamma),
        );
        // (The plain loop takes −ln p_t of saturated σ directly: 1e-11 off.)
        close(reference, want64, 1e-9, &format!("loop, {what}"));
        let grad = loss.backward().unwrap();
        let grad = grad.get(x.as_tensor()).unwrap();
        let grad = grad.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (k, (&g, w)) in grad.iter().zip(want_grad).enumerate() {
            close(g, w, 1e-11, &format!("grad[{k}], {what}"));
        }
        let x32 = x.as_tensor().to_dtype(DType::F32).unwrap();
        let loss32 = loss_labels_focal(&x32, &indices, &targets, 3.0, alpha, gamma).unwrap();
        let v = f64::from(loss32.to_scalar::<f32>().unwrap());
        close(v, want32, 2e-6, &format!("f32, {what}"));
    }
}

#[test]
fn torch_reference_matching_cost_and_assignment() {
    // Deformable DETR's HungarianMatcher (costs 1, 5, 2; α 0.25, γ 2) in f64 torch,
    // printed by tests/torch_reference_focal.py, with SciPy's assignment.
    let want: [&[f64]; 2] = [
        &[
            5.104553731,
            -1.801278498,
            2.937222866,
            4.12412982,
            -0.859370668,
            -6.142534608,
            4.919146792,
            4.965815974,
        ],
        &[6.155689938, 5.315655456, 4.899180408, -1.015983891],
    ];
    let matcher =
        HungarianMatcher::with_class_loss(MatcherConfig::detr(), ClassLoss::DEFORMABLE_DETR)
            .unwrap();
    let targets = torch_targets();
    let host = host(&targets, 3);
    for (image, want) in want.iter().enumerate() {
        let logits: Vec<f32> = LOGITS[image * 12..(image + 1) * 12]
            .iter()
            .map(|&v| v as f32)
            .collect();
        let boxes: Vec<f32> = BOXES[image * 16..(image + 1) * 16]
            .iter()
            .map(|&v| v as f32)
            .collect();
        let t = &host[image];
        let cost = matcher.cost_matrix(&logits, 3, &boxes, &t.labels, &t.boxes);
        assert_eq!(cost.len(), want.len());
        for (k, (&got, &w)) in cost.iter().zip(want.iter()).enumerate() {
            // f32 box terms; the class term (σ(15) included) is evaluated in f64.
            close(f64::from(got), w, 2e-6, &format!("image {image} cost[{k}]"));
        }
    }
    let lt = common::t64(&LOGITS, &[2, 4, 3])
        .to_dtype(DType::F32)
        .unwrap();
    let bt = common::t64(&BOXES, &[2, 4, 4])
        .to_dtype(DType::F32)
        .unwrap();
    assert_eq!(
        matcher.forward(&lt, &bt, &targets).unwrap(),
        vec![vec![(1, 0), (2, 1)], vec![(3, 0)]]
    );
}

#[test]
fn hand_computed_focal_criterion() {
    // 2 images, 3 queries, 2 classes (sigmoid: 2 columns). Image 0: targets t0 (label 1) at
    // (0.3, 0.3, 0.2, 0.2) and t1 (label 0) at (0.7, 0.7, 0.2, 0.2); image 1: t0 (label 1)
    // at (0.5, 0.5, 0.3, 0.3). Query boxes sit exactly on their targets, so the boxes decide
    // the matching: image 0 → [(0, 1), (1, 0)], image 1 → [(2, 0)].
    let logits = [
        0.5, -1.0, -0.3, 1.2, 2.0, 0.1, // image 0
        -0.2, -1.5, 0.8, 0.4, 0.0, -2.0, // image 1
    ];
    let boxes = [
        0.7, 0.7, 0.2, 0.2, 0.3, 0.3, 0.2, 0.2, 0.1, 0.9, 0.05, 0.05, // image 0
        0.1, 0.1, 0.05, 0.05, 0.9, 0.1, 0.05, 0.05, 0.5, 0.5, 0.3, 0.3, // image 1
    ];
    let dev = Device::Cpu;
    let targets = vec![
        Target::from_cxcywh(
            &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.7, 0.2, 0.2]],
            &[1, 0],
            &[vec![0, 1], vec![0, 0]],
            &dev,
        )
        .unwrap(),
        Target::from_cxcywh(&[[0.5, 0.5, 0.3, 0.3]], &[1], &[vec![0]], &dev).unwrap(),
    ];
    let crit = SetCriterion::new(2, LossConfig::d3g_deformable()).unwrap();
    let lt = common::t64(&logits, &[2, 3, 2]);
    let bt = common::t64(&boxes, &[2, 3, 4]);
    let aux_logits = lt.affine(0.5, 0.1).unwrap();
    let out = crit
        .loss(
            &[
                LayerPrediction::nodes(&aux_logits, &bt),
                LayerPrediction::nodes(&lt, &bt),
            ],
            None,
            &targets,
        )
        .unwrap();
    let indices = vec![vec![(0, 1), (1, 0)], vec![(2, 0)]];
    assert_eq!(out.indices, indices);
    let labels = vec![vec![1, 0], vec![1]];
    let want = focal_reference(&logits, (2, 3, 2), &labels, &indices, 0.25, 2.0);
    let got = f64::from(out.term("loss_ce").unwrap());
    close(got, want, 1e-6, "loss_ce");
    // The auxiliary layer uses the focal loss too (same boxes, so the same matching).
    let aux: Vec<f64> = logits.iter().map(|x| 0.5 * x + 0.1).collect();
    let want_aux = focal_reference(&aux, (2, 3, 2), &labels, &indices, 0.25, 2.0);
    close(
        f64::from(out.term("loss_ce_0").unwrap()),
        want_aux,
        1e-6,
        "loss_ce_0",
    );
    // Boxes are exact (the GIoU term is the EPS of its union only): the total is the two
    // focal terms at weight 1 plus those.
    let term = |k: &str| f64::from(out.term(k).unwrap());
    assert!(term("loss_bbox") < 1e-6 && term("loss_giou") < 1e-5);
    let boxes_total = 5.0 * (term("loss_bbox") + term("loss_bbox_0"))
        + 2.0 * (term("loss_giou") + term("loss_giou_0"));
    close(
        out.total.to_scalar::<f64>().unwrap(),
        want + want_aux + boxes_total,
        1e-9,
        "total",
    );
    // class_error: q0 → label 0 (argmax 0 ✓), q1 → label 1 (argmax 1 ✓), image 1 q2 →
    // label 1 (argmax 0 ✗): 100 − 100·2/3.
    close(
        f64::from(out.term("class_error").unwrap()),
        100.0 / 3.0,
        1e-4,
        "class_error",
    );
    // cardinality_error: queries whose highest logit is above 0 (σ > 0.5): image 0 all
    // three (|3 − 2| = 1), image 1 only q1 (|1 − 1| = 0): mean 0.5. (The reference's
    // "argmax is not the last column" would count 2 and 3: mean 1.)
    close(
        f64::from(out.term("cardinality_error").unwrap()),
        0.5,
        1e-6,
        "cardinality_error",
    );
    // The same value straight from loss_labels_focal, and a label beyond the columns is
    // refused there.
    let direct = loss_labels_focal(&lt, &indices, &host(&targets, 2), 3.0, 0.25, 2.0).unwrap();
    close(direct.to_scalar::<f64>().unwrap(), want, 1e-12, "direct");
    let wide = host(
        &[Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[2], &[vec![0]], &dev).unwrap()],
        3,
    );
    let err = loss_labels_focal(
        &lt.narrow(0, 0, 1).unwrap(),
        &[vec![(0, 0)]],
        &wide,
        1.0,
        0.25,
        2.0,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            LossError::LabelOutOfRange {
                label: 2,
                num_classes: 2,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn every_layer_matches_the_loop_reference() {
    // Three layers and the encoder proposals on a ragged batch (P = 3, 0, 1, 5 with Q = 4):
    // each is matched with the focal cost and supervised with the focal loss.
    let (b, q, c) = (4, 4, 3);
    let mut rng = common::rng(31);
    let targets: Vec<Target> = [3, 0, 1, 5]
        .iter()
        .map(|&p| common::random_target(&mut rng, p, c))
        .collect();
    let labels: Vec<Vec<usize>> = targets
        .iter()
        .map(|t| common::plain_target(t).labels)
        .collect();
    let data: Vec<_> = (0..4)
        .map(|_| common::random_layer(&mut rng, b, q, c))
        .collect();
    let tensors: Vec<(Tensor, Tensor)> = data
        .iter()
        .map(|(l, bx, _)| (common::t64(l, &[b, q, c]), common::t64(bx, &[b, q, 4])))
        .collect();
    let layers: Vec<LayerPrediction> = tensors[..3]
        .iter()
        .map(|(l, bx)| LayerPrediction::nodes(l, bx))
        .collect();
    let enc = LayerPrediction::nodes(&tensors[3].0, &tensors[3].1);
    let alpha_gamma = (0.3, 1.5);
    let cfg = LossConfig {
        class_loss: ClassLoss::SigmoidFocal {
            alpha: alpha_gamma.0,
            gamma: alpha_gamma.1,
        },
        ..LossConfig::d3g_deformable()
    };
    let crit = SetCriterion::new(c, cfg).unwrap();
    assert_eq!(crit.matcher().class_loss(), cfg.class_loss);
    let out = crit.loss(&layers, Some(enc), &targets).unwrap();
    for (k, suffix) in ["_0", "_1", "", "_enc"].iter().enumerate() {
        let indices = crit
            .matcher()
            .forward(&tensors[k].0, &tensors[k].1, &targets)
            .unwrap();
        if suffix.is_empty() {
            assert_eq!(out.indices, indices);
        }
        let want = focal_reference(
            &data[k].0,
            (b, q, c),
            &labels,
            &indices,
            f64::from(alpha_gamma.0),
            f64::from(alpha_gamma.1),
        );
        close(
            f64::from(out.term(&format!("loss_ce{suffix}")).unwrap()),
            want,
            1e-5,
            &format!("loss_ce{suffix}"),
        );
    }
}

#[test]
fn logit_width_must_fit_the_class_loss() {
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[0], &[vec![0]], &dev).unwrap();
    let boxes = Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap();
    let softmax_logits = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    let sigmoid_logits = Tensor::zeros((1, 3, 2), DType::F32, &dev).unwrap();
    let focal = SetCriterion::new(2, LossConfig::d3g_deformable()).unwrap();
    let softmax = SetCriterion::new(2, LossConfig::d3g()).unwrap();
    // Each criterion takes its own width.
    focal
        .loss(
            &[LayerPrediction::nodes(&sigmoid_logits, &boxes)],
            None,
            std::slice::from_ref(&target),
        )
        .unwrap();
    softmax
        .loss(
            &[LayerPrediction::nodes(&softmax_logits, &boxes)],
            None,
            std::slice::from_ref(&target),
        )
        .unwrap();
    // A softmax model's C + 1 logits handed to the focal criterion, as an auxiliary layer.
    let err = focal
        .loss(
            &[
                LayerPrediction::nodes(&softmax_logits, &boxes),
                LayerPrediction::nodes(&sigmoid_logits, &boxes),
            ],
            None,
            std::slice::from_ref(&target),
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            LossError::LogitColumns {
                got: 3,
                expected: 2,
                num_classes: 2,
                class_loss: "sigmoid_focal",
                ..
            }
        ),
        "{err}"
    );
    let text = err.to_string();
    assert!(
        text.contains("aux layer 0")
            && text.contains("3 class columns")
            && text.contains("needs 2"),
        "{text}"
    );
    // And the other way round.
    let err = softmax
        .loss(
            &[LayerPrediction::nodes(&sigmoid_logits, &boxes)],
            None,
            std::slice::from_ref(&target),
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            LossError::LogitColumns {
                got: 2,
                expected: 3,
                class_loss: "softmax_cross_entropy",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("final layer"), "{err}");
}

#[test]
fn denoising_loss_is_refused_under_the_focal_loss() {
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[0], &[vec![0]], &dev).unwrap();
    let logits = Tensor::zeros((1, 2, 2), DType::F32, &dev).unwrap();
    let boxes = Tensor::zeros((1, 2, 4), DType::F32, &dev).unwrap();
    let crit = SetCriterion::new(2, LossConfig::d3g_deformable()).unwrap();
    let err = crit
        .denoising_loss(
            &[LayerPrediction::nodes(&logits, &boxes)],
            &[vec![(0, 0)]],
            &[target],
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            LossError::ClassLossUnsupported {
                class_loss: "sigmoid_focal",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("denoising"), "{err}");
}
