//! Matcher tests in the style of DETR's `test_all.py::test_hungarian`, plus a hand-checked
//! assignment and a brute-force comparison on random small cost matrices.

use crate::common;

use candle_core::{Device, Tensor};
use d3g_loss::{linear_sum_assignment, HungarianMatcher, LossError, MatcherConfig, Target};
use rand::Rng;

fn matcher() -> HungarianMatcher {
    HungarianMatcher::new(MatcherConfig::detr()).unwrap()
}

fn random_preds(seed: u64, q: usize, c1: usize) -> (Tensor, Tensor) {
    let mut rng = common::rng(seed);
    let (logits, boxes, _) = common::random_layer(&mut rng, 1, q, c1);
    let logits: Vec<f32> = logits.iter().map(|&v| v as f32).collect();
    let boxes: Vec<f32> = boxes.iter().map(|&v| v as f32).collect();
    let dev = Device::Cpu;
    (
        Tensor::from_vec(logits, (1, q, c1), &dev).unwrap(),
        Tensor::from_vec(boxes, (1, q, 4), &dev).unwrap(),
    )
}

fn empty_target() -> Target {
    Target::from_cxcywh(&[], &[], &[], &Device::Cpu).unwrap()
}

#[test]
fn batched_equals_single_and_matches_every_target() {
    let (q, p, classes) = (100, 15, 91);
    let (logits, boxes) = random_preds(3, q, classes + 1);
    let target = common::random_target(&mut common::rng(4), p, classes);
    let m = matcher();
    let single = m
        .forward(&logits, &boxes, std::slice::from_ref(&target))
        .unwrap();
    assert_eq!(single[0].len(), p);
    let logits2 = Tensor::cat(&[&logits, &logits], 0).unwrap();
    let boxes2 = Tensor::cat(&[&boxes, &boxes], 0).unwrap();
    let batched = m
        .forward(&logits2, &boxes2, &[target.clone(), target])
        .unwrap();
    assert_eq!(batched[0], single[0]);
    assert_eq!(batched[1], single[0]);
    // Sorted by query, every target exactly once.
    assert!(single[0].windows(2).all(|w| w[0].0 < w[1].0));
    let mut targets: Vec<usize> = single[0].iter().map(|&(_, t)| t).collect();
    targets.sort_unstable();
    assert_eq!(targets, (0..p).collect::<Vec<_>>());
}

#[test]
fn empty_targets_give_no_pairs() {
    let (logits, boxes) = random_preds(5, 100, 92);
    let logits2 = Tensor::cat(&[&logits, &logits], 0).unwrap();
    let boxes2 = Tensor::cat(&[&boxes, &boxes], 0).unwrap();
    let target = common::random_target(&mut common::rng(6), 15, 91);
    let m = matcher();
    let out = m
        .forward(&logits2, &boxes2, &[target, empty_target()])
        .unwrap();
    assert_eq!((out[0].len(), out[1].len()), (15, 0));
    let out = m
        .forward(&logits2, &boxes2, &[empty_target(), empty_target()])
        .unwrap();
    assert!(out.iter().all(Vec::is_empty));
}

#[test]
fn min_of_queries_and_targets_pairs() {
    let m = matcher();
    for (q, p) in [(5, 8), (8, 5), (1, 1), (1, 4), (6, 6)] {
        let (logits, boxes) = random_preds(q as u64 * 31 + p as u64, q, 4);
        let target = common::random_target(&mut common::rng(p as u64), p, 3);
        let out = m.forward(&logits, &boxes, &[target]).unwrap();
        assert_eq!(out[0].len(), q.min(p), "Q = {q}, P = {p}");
        let mut qs: Vec<usize> = out[0].iter().map(|x| x.0).collect();
        let mut ts: Vec<usize> = out[0].iter().map(|x| x.1).collect();
        qs.dedup();
        ts.sort_unstable();
        ts.dedup();
        assert_eq!(
            (qs.len(), ts.len()),
            (q.min(p), q.min(p)),
            "pairs must be one-to-one"
        );
        assert!(qs.iter().all(|&x| x < q) && ts.iter().all(|&x| x < p));
    }
}

#[test]
fn hand_checked_assignment() {
    // 3 × 3, every permutation's cost written out:
    //   (0,1,2)=4+0+2=6  (0,2,1)=4+5+2=11 (1,0,2)=1+2+2=5
    //   (1,2,0)=1+5+3=9  (2,0,1)=3+2+2=7  (2,1,0)=3+0+3=6   → best (1,0,2), cost 5.
    let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
    assert_eq!(
        linear_sum_assignment(&cost, 3, 3).unwrap(),
        vec![(0, 1), (1, 0), (2, 2)]
    );
    // Greedy fails here: row 0 taking its cheapest column 0 (1) forces row 1 onto 100;
    // the optimum crosses over, 2 + 2 = 4.
    assert_eq!(
        linear_sum_assignment(&[1.0, 2.0, 2.0, 100.0], 2, 2).unwrap(),
        vec![(0, 1), (1, 0)]
    );
    // Rectangular, more rows than columns: 3 rows, 2 columns; best is row 2 → col 0 (0.5),
    // row 0 → col 1 (1.0): 1.5 (row 1 alone on either column costs ≥ 2).
    let cost = [3.0, 1.0, 2.0, 2.5, 0.5, 4.0];
    assert_eq!(
        linear_sum_assignment(&cost, 3, 2).unwrap(),
        vec![(0, 1), (2, 0)]
    );
}

#[test]
fn hand_checked_matcher_cost() {
    // One query with logits [0, ln 3] (2 classes with no-object: p = [1/4, 3/4]) and box
    // (0.5, 0.5, 0.2, 0.2); one target of class 0 with box (0.6, 0.5, 0.2, 0.4).
    // L1 = 0.1 + 0 + 0 + 0.2 = 0.3; GIoU = 1/30 (see box_ops tests);
    // cost = 5·0.3 − 1·0.25 − 2/30 = 1.18333….
    let m = matcher();
    let c = m.cost_matrix(
        &[0.0, 3f32.ln()],
        2,
        &[0.5, 0.5, 0.2, 0.2],
        &[0],
        &[[0.6, 0.5, 0.2, 0.4]],
    );
    assert!((c[0] - (1.5 - 0.25 - 2.0 / 30.0)).abs() < 1e-5, "{c:?}");
    // Two queries swapped relative to two targets: the matcher undoes the swap.
    let dev = Device::Cpu;
    let logits = Tensor::from_slice(&[5.0f32, 0.0, 0.0, 0.0, 5.0, 0.0], (1, 2, 3), &dev).unwrap();
    let boxes = Tensor::from_slice(
        &[0.7f32, 0.7, 0.2, 0.2, 0.3, 0.3, 0.2, 0.2],
        (1, 2, 4),
        &dev,
    )
    .unwrap();
    let target = Target::from_cxcywh(
        &[[0.3, 0.3, 0.2, 0.2], [0.7, 0.7, 0.2, 0.2]],
        &[1, 0],
        &[vec![0, 0], vec![0, 0]],
        &dev,
    )
    .unwrap();
    assert_eq!(
        m.forward(&logits, &boxes, &[target]).unwrap()[0],
        vec![(0, 1), (1, 0)]
    );
}

fn brute_force(cost: &[f32], rows: usize, cols: usize) -> f64 {
    // Minimum over injective maps from the smaller side into the larger one.
    fn go(
        cost: &[f32],
        rows: usize,
        cols: usize,
        r: usize,
        used: &mut Vec<bool>,
        transposed: bool,
    ) -> f64 {
        let (n_small, n_large) = if transposed {
            (cols, rows)
        } else {
            (rows, cols)
        };
        if r == n_small {
            return 0.0;
        }
        let mut best = f64::INFINITY;
        for c in 0..n_large {
            if !used[c] {
                used[c] = true;
                let v = if transposed {
                    cost[c * cols + r]
                } else {
                    cost[r * cols + c]
                };
                best = best.min(f64::from(v) + go(cost, rows, cols, r + 1, used, transposed));
                used[c] = false;
            }
        }
        best
    }
    let transposed = rows > cols;
    go(
        cost,
        rows,
        cols,
        0,
        &mut vec![false; rows.max(cols)],
        transposed,
    )
}

#[test]
fn agrees_with_brute_force_on_random_small_matrices() {
    let mut rng = common::rng(7);
    for trial in 0..300 {
        let rows = rng.random_range(1..=6);
        let cols = rng.random_range(1..=6);
        // Every third trial uses small integers, so ties are common.
        let cost: Vec<f32> = (0..rows * cols)
            .map(|_| {
                if trial % 3 == 0 {
                    rng.random_range(0..4) as f32
                } else {
                    rng.random_range(-5.0..5.0f32)
                }
            })
            .collect();
        let pairs = linear_sum_assignment(&cost, rows, cols).unwrap();
        assert_eq!(pairs.len(), rows.min(cols));
        let ours: f64 = pairs
            .iter()
            .map(|&(r, c)| f64::from(cost[r * cols + c]))
            .sum();
        let best = brute_force(&cost, rows, cols);
        assert!(
            (ours - best).abs() < 1e-4,
            "trial {trial}: {rows}×{cols} ours {ours} best {best}"
        );
    }
}

#[test]
fn non_finite_costs_and_bad_shapes_are_errors() {
    let err = linear_sum_assignment(&[1.0, f32::NAN], 1, 2).unwrap_err();
    assert!(matches!(err, LossError::CostMatrix { .. }), "{err}");
    assert!(err.to_string().contains("[0][1]"), "{err}");
    let err = linear_sum_assignment(&[1.0, 2.0, 3.0], 2, 2).unwrap_err();
    assert!(err.to_string().contains("rows × cols"), "{err}");
    assert!(linear_sum_assignment(&[], 0, 5).unwrap().is_empty());

    let dev = Device::Cpu;
    let logits =
        Tensor::from_slice(&[0.0f32, f32::NAN, 0.0, 0.0, 1.0, 0.0], (2, 1, 3), &dev).unwrap();
    let boxes = Tensor::from_slice(
        &[0.5f32, 0.5, 0.1, 0.1, 0.5, 0.5, 0.1, 0.1],
        (2, 1, 4),
        &dev,
    )
    .unwrap();
    let t = common::random_target(&mut common::rng(1), 2, 2);
    let err = matcher()
        .forward(&logits, &boxes, &[t.clone(), t])
        .unwrap_err();
    match err {
        LossError::NonFiniteCost { image, query, .. } => assert_eq!((image, query), (0, 0)),
        other => panic!("unexpected {other}"),
    }
}
