//! NMS: torchvision fixtures and hand-computed cases.

use d3g_rcnn::{batched_nms, nms, RcnnError};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, get, has};

fn boxes_of(v: &[f64]) -> Vec<[f32; 4]> {
    v.chunks_exact(4)
        .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32, c[3] as f32])
        .collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn usizes(v: &[f64]) -> Vec<usize> {
    v.iter().map(|&x| x as usize).collect()
}

#[test]
fn nms_matches_torchvision() {
    let raw = bytes("nms.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let mut n = 0;
    while has(&st, &format!("nms.{n}.boxes")) {
        let boxes = boxes_of(&get(&st, &format!("nms.{n}.boxes")).1);
        let scores = f32s(&get(&st, &format!("nms.{n}.scores")).1);
        let iou = get(&st, &format!("nms.{n}.iou")).1[0];
        let want = usizes(&get(&st, &format!("nms.{n}.keep")).1);
        assert_eq!(nms(&boxes, &scores, iou).unwrap(), want, "nms case {n}");
        n += 1;
    }
    assert_eq!(n, 6);
}

#[test]
fn batched_nms_matches_torchvision() {
    let raw = bytes("nms.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let mut n = 0;
    while has(&st, &format!("bnms.{n}.boxes")) {
        let boxes = boxes_of(&get(&st, &format!("bnms.{n}.boxes")).1);
        let scores = f32s(&get(&st, &format!("bnms.{n}.scores")).1);
        let ids: Vec<i64> = get(&st, &format!("bnms.{n}.idxs"))
            .1
            .iter()
            .map(|&x| x as i64)
            .collect();
        let iou = get(&st, &format!("bnms.{n}.iou")).1[0];
        let want = usizes(&get(&st, &format!("bnms.{n}.keep")).1);
        assert_eq!(
            batched_nms(&boxes, &scores, &ids, iou).unwrap(),
            want,
            "batched case {n}"
        );
        n += 1;
    }
    assert_eq!(n, 3);
}

#[test]
fn iou_at_threshold_is_kept() {
    // IoU exactly 0.5: kept at 0.5 (the rule is >), suppressed just below.
    let boxes = [[0.0, 0.0, 2.0, 1.0], [0.0, 0.0, 1.0, 1.0]];
    assert_eq!(nms(&boxes, &[1.0, 0.5], 0.5).unwrap(), vec![0, 1]);
    assert_eq!(nms(&boxes, &[1.0, 0.5], 0.4999).unwrap(), vec![0]);
    // Lower score first in input order: the result is by descending score.
    assert_eq!(nms(&boxes, &[0.5, 1.0], 0.4999).unwrap(), vec![1]);
}

#[test]
fn ties_keep_input_order() {
    let boxes = [[0.0, 0.0, 1.0, 1.0]; 4];
    // Identical boxes, equal scores: the first index survives.
    assert_eq!(nms(&boxes, &[0.3, 0.3, 0.3, 0.3], 0.5).unwrap(), vec![0]);
    // Disjoint boxes: equal scores in input order after the higher one.
    let far: Vec<[f32; 4]> = (0..4)
        .map(|i| [10.0 * i as f32, 0.0, 10.0 * i as f32 + 1.0, 1.0])
        .collect();
    assert_eq!(
        nms(&far, &[0.5, 0.7, 0.5, 0.7], 0.5).unwrap(),
        vec![1, 3, 0, 2]
    );
}

#[test]
fn zero_area_boxes_suppress_nothing() {
    // Two identical points: IoU 0/0 = NaN, which is not > the threshold.
    let boxes = [
        [2.0, 2.0, 2.0, 2.0],
        [2.0, 2.0, 2.0, 2.0],
        [0.0, 0.0, 4.0, 4.0],
    ];
    assert_eq!(nms(&boxes, &[0.9, 0.8, 0.7], 0.0).unwrap(), vec![0, 1, 2]);
    // A zero-width box inside a box: IoU 0.
    let boxes = [[0.0, 0.0, 4.0, 4.0], [1.0, 1.0, 1.0, 3.0]];
    assert_eq!(nms(&boxes, &[0.9, 0.8], 0.0).unwrap(), vec![0, 1]);
}

#[test]
fn hand_computed_chain() {
    // A = [0, 3], B = [1, 4], C = [3, 6] on a unit strip: IoU(A, B) = 2/4 = 0.5,
    // IoU(B, C) = 1/5 = 0.2, IoU(A, C) = 0.
    let a = [0.0, 0.0, 3.0, 1.0];
    let b = [1.0, 0.0, 4.0, 1.0];
    let c = [3.0, 0.0, 6.0, 1.0];
    // A first: B goes (0.5 > 0.4), C stays.
    assert_eq!(nms(&[a, b, c], &[0.9, 0.8, 0.7], 0.4).unwrap(), vec![0, 2]);
    // B first: A goes, C stays (0.2).
    assert_eq!(nms(&[a, b, c], &[0.8, 0.9, 0.7], 0.4).unwrap(), vec![1, 2]);
    // B first, threshold 0.1: both go.
    assert_eq!(nms(&[a, b, c], &[0.8, 0.9, 0.7], 0.1).unwrap(), vec![1]);
    // Threshold 0.5: nothing is above it.
    assert_eq!(
        nms(&[a, b, c], &[0.8, 0.9, 0.7], 0.5).unwrap(),
        vec![1, 0, 2]
    );
}

#[test]
fn batched_nms_separates_classes() {
    let boxes = [
        [0.0, 0.0, 2.0, 2.0],
        [0.0, 0.0, 2.0, 2.0],
        [0.0, 0.0, 2.0, 2.0],
    ];
    let scores = [0.5, 0.9, 0.7];
    assert_eq!(
        batched_nms(&boxes, &scores, &[0, 0, 1], 0.5).unwrap(),
        vec![1, 2]
    );
    assert_eq!(
        batched_nms(&boxes, &scores, &[0, 1, 2], 0.5).unwrap(),
        vec![1, 2, 0]
    );
    assert!(batched_nms(&[], &[], &[], 0.5).unwrap().is_empty());
    // The per-class path (> 1000 boxes) and the coordinate trick agree on a clean case.
    let many: Vec<[f32; 4]> = (0..1200)
        .map(|i| {
            let x = (i % 40) as f32 * 3.0;
            let y = (i / 40) as f32 * 3.0;
            [x, y, x + 4.0, y + 4.0]
        })
        .collect();
    let s: Vec<f32> = (0..1200)
        .map(|i| ((i * 7919) % 1201) as f32 / 1201.0)
        .collect();
    let ids: Vec<i64> = (0..1200).map(|i| (i % 3) as i64).collect();
    let big = batched_nms(&many, &s, &ids, 0.3).unwrap();
    let mut by_class = Vec::new();
    for c in 0..3 {
        let m: Vec<usize> = (0..1200).filter(|&i| ids[i] == c).collect();
        let b: Vec<[f32; 4]> = m.iter().map(|&i| many[i]).collect();
        let sc: Vec<f32> = m.iter().map(|&i| s[i]).collect();
        by_class.extend(nms(&b, &sc, 0.3).unwrap().into_iter().map(|k| m[k]));
    }
    by_class.sort_by(|&a, &b| s[b].partial_cmp(&s[a]).unwrap().then(a.cmp(&b)));
    assert_eq!(big, by_class);
}

#[test]
fn errors_not_panics() {
    let b = [[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]];
    assert!(matches!(
        nms(&b, &[0.1], 0.5),
        Err(RcnnError::LengthMismatch { .. })
    ));
    assert!(matches!(
        nms(&b, &[0.1, f32::NAN], 0.5),
        Err(RcnnError::NaN {
            what: "score",
            index: 1
        })
    ));
    let nan = [[0.0, f32::NAN, 1.0, 1.0]];
    assert!(matches!(
        nms(&nan, &[0.1], 0.5),
        Err(RcnnError::NaN {
            what: "box",
            index: 0
        })
    ));
    assert!(matches!(
        batched_nms(&b, &[0.1, 0.2], &[0], 0.5),
        Err(RcnnError::LengthMismatch { .. })
    ));
    assert!(nms(&[], &[], 0.5).unwrap().is_empty());
}
