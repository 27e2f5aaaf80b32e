//! Every loss term's gradient against central finite differences, in f64.
//!
//! The matching is piecewise constant in the predictions, so for a small step it does not
//! change and the finite difference of the whole criterion is the gradient of the term.

use crate::common;

use candle_core::{Tensor, Var};
use d3g_loss::{ClassLoss, LayerPrediction, LossConfig, MatcherConfig, SetCriterion, Target};

const B: usize = 2;
const Q: usize = 4;
const C: usize = 3;

fn only(ce: f32, bbox: f32, giou: f32, relation: f32) -> SetCriterion {
    let cfg = LossConfig {
        matcher: MatcherConfig::detr(),
        eos_coef: 0.1,
        weight_ce: ce,
        weight_bbox: bbox,
        weight_giou: giou,
        weight_relation: relation,
        relation_pos_weight: 1.0,
        encoder: d3g_loss::EncoderLoss::SELECTED,
        class_loss: ClassLoss::SoftmaxCrossEntropy,
        relation: d3g_loss::RelationLoss::Dense,
    };
    SetCriterion::new(C, cfg).unwrap()
}

struct Case {
    /// Class logit columns: C + 1 (softmax) or C (focal).
    cols: usize,
    logits: Vec<f64>,
    boxes: Vec<f64>,
    graph: Vec<f64>,
    targets: Vec<Target>,
}

fn case(seed: u64) -> Case {
    case_with_columns(seed, C + 1)
}

fn case_with_columns(seed: u64, cols: usize) -> Case {
    let mut rng = common::rng(seed);
    let (logits, boxes, graph) = common::random_layer(&mut rng, B, Q, cols);
    let targets = vec![
        common::random_target(&mut rng, 3, C),
        common::random_target(&mut rng, 2, C),
    ];
    Case {
        cols,
        logits,
        boxes,
        graph,
        targets,
    }
}

fn total(crit: &SetCriterion, case: &Case, l: &[f64], b: &[f64], g: &[f64]) -> f64 {
    let (lt, bt, gt) = (
        common::t64(l, &[B, Q, case.cols]),
        common::t64(b, &[B, Q, 4]),
        common::t64(g, &[B, Q, Q]),
    );
    let layer = LayerPrediction {
        logits: &lt,
        boxes: &bt,
        blocked_by_logits: Some(&gt),
    };
    crit.loss(&[layer], None, &case.targets)
        .unwrap()
        .total
        .to_scalar::<f64>()
        .unwrap()
}

/// Which input to differentiate.
#[derive(Clone, Copy, Debug)]
enum Input {
    Logits,
    Boxes,
    Graph,
}

fn check(crit: &SetCriterion, case: &Case, input: Input) {
    let lv = Var::from_tensor(&common::t64(&case.logits, &[B, Q, case.cols])).unwrap();
    let bv = Var::from_tensor(&common::t64(&case.boxes, &[B, Q, 4])).unwrap();
    let gv = Var::from_tensor(&common::t64(&case.graph, &[B, Q, Q])).unwrap();
    let layer = LayerPrediction {
        logits: lv.as_tensor(),
        boxes: bv.as_tensor(),
        blocked_by_logits: Some(gv.as_tensor()),
    };
    let out = crit.loss(&[layer], None, &case.targets).unwrap();
    let grads = out.total.backward().unwrap();
    let var: &Tensor = match input {
        Input::Logits => lv.as_tensor(),
        Input::Boxes => bv.as_tensor(),
        Input::Graph => gv.as_tensor(),
    };
    let analytic = grads
        .get(var)
        .expect("no gradient reached the input")
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let h = 1e-6;
    let mut nonzero = 0;
    for k in 0..analytic.len() {
        let (mut l, mut b, mut g) = (case.logits.clone(), case.boxes.clone(), case.graph.clone());
        let x = match input {
            Input::Logits => &mut l,
            Input::Boxes => &mut b,
            Input::Graph => &mut g,
        };
        x[k] += h;
        let plus = total(crit, case, &l, &b, &g);
        let x = match input {
            Input::Logits => &mut l,
            Input::Boxes => &mut b,
            Input::Graph => &mut g,
        };
        x[k] -= 2.0 * h;
        let minus = total(crit, case, &l, &b, &g);
        let numeric = (plus - minus) / (2.0 * h);
        assert!(
            (numeric - analytic[k]).abs() < 1e-6 + 1e-4 * numeric.abs(),
            "{input:?}[{k}]: analytic {} numeric {numeric}",
            analytic[k]
        );
        nonzero += usize::from(analytic[k].abs() > 1e-9);
    }
    assert!(nonzero > 0, "{input:?}: all gradients are zero");
}

#[test]
fn cross_entropy_gradient_matches_finite_differences() {
    check(&only(1.0, 0.0, 0.0, 0.0), &case(1), Input::Logits);
}

#[test]
fn l1_gradient_matches_finite_differences() {
    check(&only(0.0, 1.0, 0.0, 0.0), &case(2), Input::Boxes);
}

#[test]
fn giou_gradient_matches_finite_differences() {
    check(&only(0.0, 0.0, 1.0, 0.0), &case(3), Input::Boxes);
}

#[test]
fn relation_gradient_matches_finite_differences() {
    check(&only(0.0, 0.0, 0.0, 1.0), &case(4), Input::Graph);
}

#[test]
fn weighted_total_gradient_matches_finite_differences() {
    let crit = SetCriterion::new(C, LossConfig::d3g()).unwrap();
    let c = case(5);
    check(&crit, &c, Input::Logits);
    check(&crit, &c, Input::Boxes);
    check(&crit, &c, Input::Graph);
}

#[test]
fn focal_gradient_matches_finite_differences() {
    // Every (α, γ) path of the modulating factor: the squared product, γ = 0, and powf.
    for (k, (alpha, gamma)) in [(0.25, 2.0), (0.4, 0.0), (0.25, 1.5)]
        .into_iter()
        .enumerate()
    {
        let cfg = LossConfig {
            weight_bbox: 0.0,
            weight_giou: 0.0,
            weight_relation: 0.0,
            class_loss: ClassLoss::SigmoidFocal { alpha, gamma },
            ..LossConfig::d3g_deformable()
        };
        let crit = SetCriterion::new(C, cfg).unwrap();
        check(&crit, &case_with_columns(6 + k as u64, C), Input::Logits);
    }
}

#[test]
fn focal_weighted_total_gradient_matches_finite_differences() {
    let crit = SetCriterion::new(C, LossConfig::d3g_deformable()).unwrap();
    let c = case_with_columns(9, C);
    check(&crit, &c, Input::Logits);
    check(&crit, &c, Input::Boxes);
    check(&crit, &c, Input::Graph);
}
