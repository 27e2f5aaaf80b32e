//! `SetCriterion` against hand-computed small cases and an independent loop implementation.

use crate::common;

use candle_core::{DType, Device, Tensor};
use d3g_loss::{LayerPrediction, LossConfig, LossError, SetCriterion, Target};

fn t32(data: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
}

fn close(a: f32, b: f64, tol: f64, what: &str) {
    assert!((f64::from(a) - b).abs() < tol, "{what}: got {a}, want {b}");
}

#[test]
fn hand_computed_node_losses() {
    // One image, 2 queries, 1 class (+ no-object). Target: class 0, box (0.6, 0.5, 0.2, 0.4).
    // Query 0: logits [2, 0], box (0.5, 0.5, 0.2, 0.2); query 1: logits [0, 1], box far away.
    // Matching picks query 0 (cheaper on every term).
    let logits = t32(&[2.0, 0.0, 0.0, 1.0], &[1, 2, 2]);
    let boxes = t32(&[0.5, 0.5, 0.2, 0.2, 0.1, 0.1, 0.05, 0.05], &[1, 2, 4]);
    let target =
        Target::from_cxcywh(&[[0.6, 0.5, 0.2, 0.4]], &[0], &[vec![0]], &Device::Cpu).unwrap();
    let crit = SetCriterion::new(1, LossConfig::d3g()).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: None,
    };
    let out = crit.loss(&[layer], None, &[target]).unwrap();
    assert_eq!(out.indices, vec![vec![(0, 0)]]);
    // CE: query 0 → class 0, weight 1: −log(e²/(e²+1)) = ln(1 + e⁻²);
    //     query 1 → no-object, weight 0.1: −log(e/(1+e)) = ln(1 + e⁻¹);
    //     weighted mean = (ln(1+e⁻²) + 0.1·ln(1+e⁻¹)) / 1.1.
    let e = std::f64::consts::E;
    let ce = ((1.0 + e.powi(-2)).ln() + 0.1 * (1.0 + 1.0 / e).ln()) / 1.1;
    close(out.term("loss_ce").unwrap(), ce, 1e-6, "loss_ce");
    // L1: |0.5−0.6| + 0 + 0 + |0.2−0.4| = 0.3, num_boxes = 1.
    close(out.term("loss_bbox").unwrap(), 0.3, 1e-6, "loss_bbox");
    // GIoU of xyxy [0.4,0.4,0.6,0.6] and [0.5,0.3,0.7,0.7] is 1/30 (box_ops tests).
    close(
        out.term("loss_giou").unwrap(),
        1.0 - 1.0 / 30.0,
        1e-6,
        "loss_giou",
    );
    // No graph logits given: no relation term.
    assert!(out.term("loss_graph").is_none());
    // total = 1·ce + 5·0.3 + 2·(29/30).
    let total = out.total.to_scalar::<f32>().unwrap();
    close(total, ce + 1.5 + 2.0 * 29.0 / 30.0, 1e-5, "total");
    // The matched query predicts class 0: class_error 0; both queries predict a real
    // class? query 1 argmax is no-object, query 0 class 0 → 1 detection for 1 target.
    close(out.term("class_error").unwrap(), 0.0, 1e-9, "class_error");
    close(
        out.term("cardinality_error").unwrap(),
        0.0,
        1e-9,
        "cardinality_error",
    );
}

#[test]
fn hand_computed_relation_loss() {
    // One image, 3 queries, 2 objects; object 0 is blocked by object 1: G = [[0, 1], [0, 0]].
    // Query 2 matches object 0 and query 0 matches object 1 (by boxes); query 1 unmatched.
    // E (blocked-by logits) rows/cols are queries; Ĝ[j][k] = E[q(j)][q(k)]:
    //   Ĝ = [[E22, E20], [E02, E00]] = [[0, 2], [−1, 0]].
    // BCE(x, y) = ln(1 + eˣ) − x·y:
    //   (0,0): ln 2;  (0,1): ln(1 + e²) − 2;  (1,0): ln(1 + e⁻¹);  (1,1): ln 2.
    // loss = mean × P = (sum / 4) × 2, B = 1.
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(
        &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.7, 0.2, 0.2]],
        &[0, 0],
        &[vec![0, 1], vec![0, 0]],
        &dev,
    )
    .unwrap();
    let logits = Tensor::zeros((1, 3, 2), DType::F32, &dev).unwrap();
    let boxes = t32(
        &[0.7, 0.7, 0.2, 0.2, 0.5, 0.1, 0.05, 0.05, 0.3, 0.3, 0.2, 0.2],
        &[1, 3, 4],
    );
    let e = t32(&[0.0, 5.0, -1.0, 7.0, 9.0, 9.0, 2.0, 9.0, 0.0], &[1, 3, 3]);
    let crit = SetCriterion::new(1, LossConfig::d3g()).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: Some(&e),
    };
    let out = crit
        .loss(&[layer], None, std::slice::from_ref(&target))
        .unwrap();
    assert_eq!(out.indices, vec![vec![(0, 1), (2, 0)]]);
    let ln2 = 2f64.ln();
    let edge = (1.0 + 2f64.exp()).ln() - 2.0;
    let sum = ln2 + edge + (1.0 + (-1f64).exp()).ln() + ln2;
    close(
        out.term("loss_graph").unwrap(),
        sum / 4.0 * 2.0,
        1e-6,
        "loss_graph",
    );
    // With `relation_pos_weight` w the one edge's term, −log σ(2) = ln(1 + e²) − 2, counts
    // w times; the three non-edges are unchanged.
    let weighted = SetCriterion::new(
        1,
        LossConfig {
            relation_pos_weight: 3.0,
            ..LossConfig::d3g()
        },
    )
    .unwrap();
    let out = weighted.loss(&[layer], None, &[target]).unwrap();
    close(
        out.term("loss_graph").unwrap(),
        (sum + 2.0 * edge) / 4.0 * 2.0,
        1e-6,
        "loss_graph with pos_weight 3",
    );
}

/// Random batch with P = 3, 0, 1, 5 (the last with fewer queries than objects when Q = 4).
fn random_batch(seed: u64, num_classes: usize) -> Vec<Target> {
    let mut rng = common::rng(seed);
    [3, 0, 1, 5]
        .iter()
        .map(|&p| common::random_target(&mut rng, p, num_classes))
        .collect()
}

#[test]
fn every_layer_matches_a_loop_reference_on_ragged_batches() {
    let (b, q, num_classes) = (4, 4, 3);
    let c1 = num_classes + 1;
    let targets = random_batch(11, num_classes);
    let plain: Vec<_> = targets.iter().map(common::plain_target).collect();
    let mut rng = common::rng(12);
    let layers_data: Vec<_> = (0..3)
        .map(|_| common::random_layer(&mut rng, b, q, c1))
        .collect();
    let enc_data = common::random_layer(&mut rng, b, q, c1);
    let tensors: Vec<(Tensor, Tensor, Tensor)> = layers_data
        .iter()
        .map(|(l, bx, g)| {
            (
                common::t64(l, &[b, q, c1]),
                common::t64(bx, &[b, q, 4]),
                common::t64(g, &[b, q, q]),
            )
        })
        .collect();
    let (enc_l, enc_b) = (
        common::t64(&enc_data.0, &[b, q, c1]),
        common::t64(&enc_data.1, &[b, q, 4]),
    );
    let layers: Vec<LayerPrediction> = tensors
        .iter()
        .map(|(l, bx, g)| LayerPrediction {
            logits: l,
            boxes: bx,
            blocked_by_logits: Some(g),
        })
        .collect();
    let enc = LayerPrediction {
        logits: &enc_l,
        boxes: &enc_b,
        blocked_by_logits: None,
    };
    let cfg = LossConfig {
        weight_relation: 0.7,
        ..LossConfig::d3g()
    };
    let crit = SetCriterion::new(num_classes, cfg).unwrap();
    let out = crit.loss(&layers, Some(enc), &targets).unwrap();

    let mut want_total = 0.0;
    let names = [("_0", 0), ("_1", 1), ("", 2)];
    for (suffix, k) in names {
        let (l, bx, g) = &layers_data[k];
        // Every layer is matched on its own predictions.
        let indices = crit
            .matcher()
            .forward(&tensors[k].0, &tensors[k].1, &targets)
            .unwrap();
        if suffix.is_empty() {
            assert_eq!(out.indices, indices);
        }
        let (ce, l1, giou, graph) =
            common::reference_terms(l, bx, g, (b, q, c1), &plain, &indices, 0.1);
        close(
            out.term(&format!("loss_ce{suffix}")).unwrap(),
            ce,
            1e-5,
            "ce",
        );
        close(
            out.term(&format!("loss_bbox{suffix}")).unwrap(),
            l1,
            1e-5,
            "l1",
        );
        close(
            out.term(&format!("loss_giou{suffix}")).unwrap(),
            giou,
            1e-5,
            "giou",
        );
        close(
            out.term(&format!("loss_graph{suffix}")).unwrap(),
            graph,
            1e-5,
            "graph",
        );
        want_total += ce + 5.0 * l1 + 2.0 * giou + 0.7 * graph;
    }
    let indices = crit.matcher().forward(&enc_l, &enc_b, &targets).unwrap();
    let (ce, l1, giou, _) = common::reference_terms(
        &enc_data.0,
        &enc_data.1,
        &enc_data.2,
        (b, q, c1),
        &plain,
        &indices,
        0.1,
    );
    close(out.term("loss_ce_enc").unwrap(), ce, 1e-5, "ce_enc");
    close(out.term("loss_bbox_enc").unwrap(), l1, 1e-5, "l1_enc");
    close(out.term("loss_giou_enc").unwrap(), giou, 1e-5, "giou_enc");
    assert!(out.term("loss_graph_enc").is_none());
    want_total += ce + 5.0 * l1 + 2.0 * giou;
    close(
        out.total.to_scalar::<f64>().unwrap() as f32,
        want_total,
        1e-4,
        "total",
    );
    // num_boxes = 3 + 0 + 1 + 5 = 9 and image 3 has 5 objects for 4 queries: 4 pairs.
    assert_eq!(
        out.indices.iter().map(Vec::len).collect::<Vec<_>>(),
        vec![3, 0, 1, 4]
    );
}

#[test]
fn relation_loss_batch_is_the_mean_of_single_images() {
    // Image values are independent of the rest of the batch except for the 1/B factor,
    // and an image with P = 0 still counts in B.
    let (q, num_classes) = (6, 2);
    let mut rng = common::rng(21);
    let targets: Vec<Target> = [2, 0, 1]
        .iter()
        .map(|&p| common::random_target(&mut rng, p, num_classes))
        .collect();
    let (l, bx, g) = common::random_layer(&mut rng, 3, q, num_classes + 1);
    let crit = SetCriterion::new(num_classes, LossConfig::d3g()).unwrap();
    let batch = {
        let (lt, bt, gt) = (
            common::t64(&l, &[3, q, 3]),
            common::t64(&bx, &[3, q, 4]),
            common::t64(&g, &[3, q, q]),
        );
        let layer = LayerPrediction {
            logits: &lt,
            boxes: &bt,
            blocked_by_logits: Some(&gt),
        };
        crit.loss(&[layer], None, &targets)
            .unwrap()
            .term("loss_graph")
            .unwrap()
    };
    let mut sum = 0.0f64;
    for i in 0..3 {
        let lt = common::t64(&l[i * q * 3..(i + 1) * q * 3], &[1, q, 3]);
        let bt = common::t64(&bx[i * q * 4..(i + 1) * q * 4], &[1, q, 4]);
        let gt = common::t64(&g[i * q * q..(i + 1) * q * q], &[1, q, q]);
        let layer = LayerPrediction {
            logits: &lt,
            boxes: &bt,
            blocked_by_logits: Some(&gt),
        };
        let single = crit
            .loss(&[layer], None, &targets[i..=i])
            .unwrap()
            .term("loss_graph")
            .unwrap();
        if i == 1 {
            assert_eq!(single, 0.0, "P = 0 has no relation loss");
        }
        sum += f64::from(single);
    }
    close(batch, sum / 3.0, 1e-5, "batch relation loss");
}

#[test]
fn perfect_prediction_gives_near_zero_losses() {
    let dev = Device::Cpu;
    let (q, num_classes) = (5, 3);
    let mut rng = common::rng(31);
    let random = common::random_target(&mut rng, 3, num_classes);
    // An asymmetric chain 0 ← 1 ← 2 (0 blocked by 1, 1 blocked by 2): a transposed
    // orientation anywhere would show up as a large relation loss.
    let chain = [vec![0, 1, 0], vec![0, 0, 1], vec![0, 0, 0]];
    let host = common::plain_target(&random);
    let boxes: Vec<[f32; 4]> = host.boxes.iter().map(|b| b.map(|v| v as f32)).collect();
    let labels: Vec<u32> = random.labels.clone();
    let target = Target::from_cxcywh(&boxes, &labels, &chain, &dev).unwrap();
    let pt = common::plain_target(&target);
    // Queries 1, 3, 4 carry the objects exactly, with confident logits; 0 and 2 say no-object.
    let slots = [1usize, 3, 4];
    let mut logits = vec![0f32; q * (num_classes + 1)];
    let mut boxes = [0.5f32, 0.5, 0.01, 0.01].repeat(q);
    let mut graph = vec![-30f32; q * q];
    for query in 0..q {
        logits[query * (num_classes + 1) + num_classes] = 30.0;
    }
    for (j, &s) in slots.iter().enumerate() {
        logits[s * (num_classes + 1) + num_classes] = 0.0;
        logits[s * (num_classes + 1) + pt.labels[j]] = 30.0;
        for k in 0..4 {
            boxes[s * 4 + k] = pt.boxes[j][k] as f32;
        }
        for (kk, &s2) in slots.iter().enumerate() {
            graph[s * q + s2] = if pt.graph[j][kk] > 0.5 { 30.0 } else { -30.0 };
        }
    }
    let lt = Tensor::from_vec(logits, (1, q, num_classes + 1), &dev).unwrap();
    let bt = Tensor::from_vec(boxes, (1, q, 4), &dev).unwrap();
    let gt = Tensor::from_vec(graph, (1, q, q), &dev).unwrap();
    let crit = SetCriterion::new(num_classes, LossConfig::d3g()).unwrap();
    let layer = LayerPrediction {
        logits: &lt,
        boxes: &bt,
        blocked_by_logits: Some(&gt),
    };
    let out = crit.loss(&[layer], None, &[target]).unwrap();
    assert_eq!(out.indices[0], vec![(1, 0), (3, 1), (4, 2)]);
    for name in [
        "loss_ce",
        "loss_bbox",
        "loss_giou",
        "loss_graph",
        "class_error",
        "cardinality_error",
    ] {
        let v = out.term(name).unwrap();
        assert!(v.abs() < 1e-5, "{name} = {v}");
    }
}

#[test]
fn degenerate_boxes_and_empty_batches_do_not_panic() {
    let dev = Device::Cpu;
    // Zero-size predicted boxes and a zero-size target box: finite losses.
    let target = Target::from_cxcywh(
        &[[0.5, 0.5, 0.0, 0.0], [0.2, 0.2, 0.1, 0.0]],
        &[0, 1],
        &[vec![0, 0], vec![1, 0]],
        &dev,
    )
    .unwrap();
    let logits = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    let boxes = Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap();
    let graph = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    let crit = SetCriterion::new(2, LossConfig::d3g()).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: Some(&graph),
    };
    let out = crit.loss(&[layer], None, &[target]).unwrap();
    assert!(
        out.terms.iter().all(|(_, v)| v.is_finite()),
        "{:?}",
        out.terms
    );
    assert!(out.total.to_scalar::<f32>().unwrap().is_finite());
    // A batch without any object: only the no-object cross-entropy, log(3) per query.
    let empty = Target::from_cxcywh(&[], &[], &[], &dev).unwrap();
    let out = crit.loss(&[layer], None, &[empty]).unwrap();
    close(out.term("loss_ce").unwrap(), 3f64.ln(), 1e-6, "empty ce");
    assert_eq!(out.term("loss_bbox"), Some(0.0));
    assert_eq!(out.term("loss_graph"), Some(0.0));
    assert_eq!(out.term("class_error"), Some(100.0));
    out.total.backward().unwrap();
}

#[test]
fn bad_inputs_are_named_errors() {
    let dev = Device::Cpu;
    let crit = SetCriterion::new(2, LossConfig::d3g()).unwrap();
    let logits = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    let boxes = Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap();
    let ok = Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[0], &[vec![0]], &dev).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: None,
    };

    assert!(matches!(
        crit.loss(&[], None, std::slice::from_ref(&ok)),
        Err(LossError::NoLayers)
    ));
    let err = crit
        .loss(&[layer], None, &[ok.clone(), ok.clone()])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("final layer") && err.contains("logits"),
        "{err}"
    );
    let wrong_classes = Tensor::zeros((1, 3, 5), DType::F32, &dev).unwrap();
    let bad = LayerPrediction {
        logits: &wrong_classes,
        ..layer
    };
    assert!(crit
        .loss(&[bad], None, std::slice::from_ref(&ok))
        .unwrap_err()
        .to_string()
        .contains("[1, 3, 5]"));
    let g = Tensor::zeros((1, 3, 2), DType::F32, &dev).unwrap();
    let bad = LayerPrediction {
        blocked_by_logits: Some(&g),
        ..layer
    };
    let err = crit
        .loss(&[layer, bad], None, std::slice::from_ref(&ok))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("final layer") && err.contains("blocked_by_logits"),
        "{err}"
    );
    let err = crit
        .loss(&[bad, layer], None, std::slice::from_ref(&ok))
        .unwrap_err()
        .to_string();
    assert!(err.contains("aux layer 0"), "{err}");

    let label = Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[2], &[vec![0]], &dev).unwrap();
    let err = crit.loss(&[layer], None, &[label]).unwrap_err();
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
    let negative = Target::from_cxcywh(&[[0.5, 0.5, -0.1, 0.1]], &[0], &[vec![0]], &dev).unwrap();
    assert!(matches!(
        crit.loss(&[layer], None, &[negative]),
        Err(LossError::InvalidBox { .. })
    ));
    let nan = Target::from_cxcywh(&[[f32::NAN, 0.5, 0.1, 0.1]], &[0], &[vec![0]], &dev).unwrap();
    assert!(matches!(
        crit.loss(&[layer], None, &[nan]),
        Err(LossError::InvalidBox { .. })
    ));
    let graph2 = Target {
        graph: t32(&[2.0], &[1, 1]),
        ..ok.clone()
    };
    assert!(
        matches!(crit.loss(&[layer], None, &[graph2]), Err(LossError::InvalidGraph { value, .. }) if value == 2.0)
    );
    let err = Target::from_cxcywh(&[[0.5, 0.5, 0.1, 0.1]], &[0], &[vec![0, 1]], &dev).unwrap_err();
    assert!(err.to_string().contains("graph"), "{err}");

    let nan_logits = t32(
        &[f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        &[1, 3, 3],
    );
    let bad = LayerPrediction {
        logits: &nan_logits,
        ..layer
    };
    let err = crit.loss(&[bad], None, &[ok]).unwrap_err();
    assert!(
        matches!(
            err,
            LossError::NonFiniteCost {
                image: 0,
                query: 0,
                ..
            }
        ),
        "{err}"
    );
    assert!(SetCriterion::new(0, LossConfig::d3g()).is_err());
}

#[test]
fn pixel_targets_are_normalized_like_prepare_targets() {
    // GraphDetr.prepare_targets: boxes / [w, h, w, h] then xyxy → cxcywh.
    let t = Target::from_pixel_xyxy(
        &[[10.0, 20.0, 30.0, 60.0]],
        (100, 200),
        &[3],
        &[vec![0]],
        &Device::Cpu,
    )
    .unwrap();
    let v = t.boxes.to_vec2::<f32>().unwrap()[0].clone();
    let want = [0.2, 0.2, 0.2, 0.2];
    assert!((0..4).all(|k| (v[k] - want[k]).abs() < 1e-6), "{v:?}");
}

#[test]
fn hand_computed_denoising_loss() {
    // One image, 3 denoising queries of which query 2 is padding; 1 class (+ no-object).
    // Targets: class 0 at (0.6, 0.5, 0.2, 0.4) and (0.3, 0.3, 0.2, 0.2).
    // Query 0 → target 0: logits [2, 0], box (0.5, 0.5, 0.2, 0.2).
    // Query 1 → target 1: logits [0, 1], box exactly target 1.
    // Query 2 (padding): anything; it must not count.
    let logits = t32(&[2.0, 0.0, 0.0, 1.0, -50.0, 50.0], &[1, 3, 2]);
    let boxes = t32(
        &[0.5, 0.5, 0.2, 0.2, 0.3, 0.3, 0.2, 0.2, 0.9, 0.9, 0.1, 0.1],
        &[1, 3, 4],
    );
    let target = Target::from_cxcywh(
        &[[0.6, 0.5, 0.2, 0.4], [0.3, 0.3, 0.2, 0.2]],
        &[0, 0],
        &[vec![0, 0], vec![0, 0]],
        &Device::Cpu,
    )
    .unwrap();
    let crit = SetCriterion::new(1, LossConfig::d3g()).unwrap();
    let layer = LayerPrediction {
        logits: &logits,
        boxes: &boxes,
        blocked_by_logits: None,
    };
    let assignment = vec![vec![(0, 0), (1, 1)]];
    let out = crit
        .denoising_loss(&[layer, layer], &assignment, std::slice::from_ref(&target))
        .unwrap();
    // CE over the two assigned queries only: (ln(1 + e⁻²) + ln(1 + e)) / 2.
    let e = std::f64::consts::E;
    let ce = ((1.0 + e.powi(-2)).ln() + (1.0 + e).ln()) / 2.0;
    close(out.term("loss_ce_dn").unwrap(), ce, 1e-6, "loss_ce_dn");
    close(out.term("loss_ce_dn_0").unwrap(), ce, 1e-6, "loss_ce_dn_0");
    // L1 0.3 (query 0) + 0 (query 1), over 2 pairs; GIoU 1/30 and 1.
    close(
        out.term("loss_bbox_dn").unwrap(),
        0.15,
        1e-6,
        "loss_bbox_dn",
    );
    let giou = ((1.0 - 1.0 / 30.0) + 0.0) / 2.0;
    close(
        out.term("loss_giou_dn").unwrap(),
        giou,
        1e-6,
        "loss_giou_dn",
    );
    let layer_total = ce + 5.0 * 0.15 + 2.0 * giou;
    close(
        out.total.to_scalar::<f32>().unwrap(),
        2.0 * layer_total,
        1e-5,
        "total",
    );
    assert_eq!(out.indices, assignment);

    // An assignment that does not fit the batch is an error, never a panic.
    let bad_target = crit.denoising_loss(&[layer], &[vec![(0, 2)]], std::slice::from_ref(&target));
    assert!(matches!(bad_target, Err(LossError::Batch { .. })));
    let bad_query = crit.denoising_loss(&[layer], &[vec![(3, 0)]], std::slice::from_ref(&target));
    assert!(matches!(bad_query, Err(LossError::Batch { .. })));
    let bad_batch = crit.denoising_loss(&[layer], &[], &[target]);
    assert!(matches!(bad_batch, Err(LossError::Batch { .. })));
}

#[test]
fn encoder_loss_over_all_tokens_reaches_every_token() {
    use candle_core::Var;
    use d3g_loss::EncoderLoss;
    // One image, 6 tokens, 2 classes (+ no-object), 2 objects. Tokens 0–2 propose object
    // A's box exactly, tokens 3–5 object B's; every logit is 0 (softmax 1/3 each).
    let a = [0.3f32, 0.3, 0.2, 0.2];
    let b = [0.7f32, 0.6, 0.3, 0.2];
    let mut boxes = Vec::new();
    for k in 0..6 {
        boxes.extend_from_slice(if k < 3 { &a } else { &b });
    }
    let dev = Device::Cpu;
    let target = Target::from_cxcywh(
        &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.6, 0.3, 0.2]],
        &[0, 1],
        &[vec![0, 0], vec![0, 0]],
        &dev,
    )
    .unwrap();
    let targets = [target];
    // A decoder layer that predicts both objects exactly: its terms are the same in
    // every case, and it stays matched one-to-one.
    let decoder_logits = t32(&[0.0; 6], &[1, 2, 3]);
    let decoder_boxes = t32(&[a, b].concat(), &[1, 2, 4]);
    let decoder = LayerPrediction::nodes(&decoder_logits, &decoder_boxes);
    let criterion = |encoder| {
        let cfg = LossConfig {
            encoder,
            ..LossConfig::d3g()
        };
        SetCriterion::new(2, cfg).unwrap()
    };
    let row_grads = |encoder| {
        let logits = Var::zeros((1, 6, 3), DType::F32, &dev).unwrap();
        let boxes = Tensor::from_slice(&boxes, (1, 6, 4), &dev).unwrap();
        let enc = LayerPrediction::nodes(logits.as_tensor(), &boxes);
        let out = criterion(encoder)
            .loss(&[decoder], Some(enc), &targets)
            .unwrap();
        assert_eq!(out.indices, vec![vec![(0, 0), (1, 1)]], "the decoder layer");
        let grads = out.total.backward().unwrap();
        let g = grads
            .get(logits.as_tensor())
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        (out, g[0].clone())
    };
    let class_grads_are = |g: &[Vec<f32>], want: &dyn Fn(usize, usize) -> f64, what: &str| {
        for (k, row) in g.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                close(v, want(k, c), 1e-6, &format!("{what}: token {k} class {c}"));
            }
        }
    };
    let onehot = |c: usize, label: usize| f64::from(u8::from(c == label));

    // One-to-one (the selected proposals' loss, and `all(1)` over every
    // token): the two matched tokens learn their class, the four others no-object with
    // weight 0.1; CE denominator 2 + 4·0.1 = 2.4, so every token gets a gradient:
    // d CE / d logit = w·(softmax − onehot) / 2.4.
    for encoder in [EncoderLoss::SELECTED, EncoderLoss::all(1)] {
        let (out, g) = row_grads(encoder);
        close(out.term("loss_bbox_enc").unwrap(), 0.0, 1e-6, "exact boxes");
        close(
            out.term("loss_ce_enc").unwrap(),
            3f64.ln(),
            1e-6,
            "uniform logits",
        );
        let matched: Vec<usize> = (0..6).filter(|&k| g[k][2] > 0.0).collect();
        assert_eq!(matched.len(), 2, "two tokens take a real class: {g:?}");
        assert!(
            matched[0] < 3 && matched[1] >= 3,
            "one per object: {matched:?}"
        );
        let want = |k: usize, c: usize| match matched.iter().position(|&m| m == k) {
            Some(object) => (1.0 / 3.0 - onehot(c, object)) / 2.4,
            None => 0.1 * (1.0 / 3.0 - onehot(c, 2)) / 2.4,
        };
        class_grads_are(&g, &want, &format!("{encoder:?}"));
    }

    // One-to-many with three copies of each object: all six tokens are positives, each
    // on a copy of its own object, so boxes and GIoU are exact; num_boxes is 2·3.
    let (out, g) = row_grads(EncoderLoss::all(3));
    close(
        out.term("loss_bbox_enc").unwrap(),
        0.0,
        1e-6,
        "loss_bbox_enc",
    );
    close(
        out.term("loss_giou_enc").unwrap(),
        0.0,
        1e-6,
        "loss_giou_enc",
    );
    let want = |k: usize, c: usize| (1.0 / 3.0 - onehot(c, usize::from(k >= 3))) / 6.0;
    class_grads_are(&g, &want, "one-to-many");
    // More copies than tokens: every token is matched, to a copy of its own object.
    let (_, g) = row_grads(EncoderLoss::all(4));
    // (A token pushed to no-object has a negative gradient on its no-object logit.)
    let own_class = |k: usize| usize::from(k >= 3);
    assert!(
        (0..6).all(|k| g[k][2] > 0.0 && g[k][own_class(k)] < 0.0),
        "every token learns its own object's class: {g:?}"
    );

    // Out-of-range repeats are refused, naming the field.
    let selected_many = EncoderLoss {
        repeats: 2,
        ..EncoderLoss::SELECTED
    };
    for encoder in [
        EncoderLoss::all(0),
        EncoderLoss::all(EncoderLoss::MAX_REPEATS + 1),
        selected_many,
    ] {
        let cfg = LossConfig {
            encoder,
            ..LossConfig::d3g()
        };
        let err = SetCriterion::new(2, cfg).unwrap_err().to_string();
        assert!(err.contains("encoder.repeats"), "{err}");
    }
}
