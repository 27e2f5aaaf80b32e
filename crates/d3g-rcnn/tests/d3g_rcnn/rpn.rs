//! The RPN: the head's flatten order against the anchors, anchor labels and sampling, the
//! losses by hand and by finite differences, proposals on hand cases, and the checks of
//! `Rpn::forward`.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::anchors::Anchors;
use d3g_rcnn::rpn::{
    flatten_deltas, flatten_objectness, image_proposals, label_and_sample_anchors, rpn_losses,
    stable_topk, AnchorTargets, ProposalParams,
};
use d3g_rcnn::{AnchorConfig, BoxCoder, ImageTargets, Matcher, Rpn, RpnConfig};

fn tiny_config(in_channels: usize) -> RpnConfig {
    RpnConfig {
        in_channels,
        anchors: AnchorConfig::fpn_with_sizes(&[8.0, 16.0]),
        pre_nms_topk_train: 50,
        pre_nms_topk_test: 20,
        post_nms_topk_train: 30,
        post_nms_topk_test: 10,
        ..RpnConfig::paper()
    }
}

#[test]
fn flatten_order_matches_anchor_order() {
    // One level, A = 3, H = 2, W = 3: objectness channel a at (y, x) is anchor
    // (y·W + x)·A + a; the deltas of anchor a are channels 4a … 4a + 3.
    let (a, h, w) = (3, 2, 3);
    let obj: Vec<f32> = (0..a * h * w).map(|v| v as f32).collect();
    let obj = Tensor::from_vec(obj, (1, a, h, w), &Device::Cpu).unwrap();
    let flat = flatten_objectness(&obj).unwrap().to_vec2::<f32>().unwrap();
    for y in 0..h {
        for x in 0..w {
            for k in 0..a {
                assert_eq!(flat[0][(y * w + x) * a + k], (k * h * w + y * w + x) as f32);
            }
        }
    }
    let del: Vec<f32> = (0..4 * a * h * w).map(|v| v as f32).collect();
    let del = Tensor::from_vec(del, (1, 4 * a, h, w), &Device::Cpu).unwrap();
    let flat = flatten_deltas(&del).unwrap();
    assert_eq!(flat.dims(), &[1, h * w * a, 4]);
    let flat = flat.to_vec3::<f32>().unwrap();
    for y in 0..h {
        for x in 0..w {
            for k in 0..a {
                for (c, &v) in flat[0][(y * w + x) * a + k].iter().enumerate() {
                    let channel = 4 * k + c;
                    assert_eq!(v, (channel * h * w + y * w + x) as f32);
                }
            }
        }
    }
}

/// An RPN whose head passes channel `a` of the input to anchor `a`'s objectness (3×3 conv
/// = identity at its centre tap, objectness 1×1 = identity) and, through channel 0, a
/// delta dx of 0.25 to anchor 0.
fn identity_rpn() -> Rpn {
    let dev = Device::Cpu;
    let c = 3;
    let mut conv = vec![0f32; c * c * 9];
    for k in 0..c {
        conv[(k * c + k) * 9 + 4] = 1.0;
    }
    let mut obj = vec![0f32; c * c];
    for k in 0..c {
        obj[k * c + k] = 1.0;
    }
    let mut del = vec![0f32; 4 * c * c];
    del[0] = 0.025; // output channel 0 (anchor 0's dx) reads input channel 0
    let p = "proposal_generator.rpn_head";
    let mut m = HashMap::new();
    m.insert(
        format!("{p}.conv.weight"),
        Tensor::from_vec(conv, (c, c, 3, 3), &dev).unwrap(),
    );
    m.insert(
        format!("{p}.conv.bias"),
        Tensor::zeros(c, DType::F32, &dev).unwrap(),
    );
    m.insert(
        format!("{p}.objectness_logits.weight"),
        Tensor::from_vec(obj, (c, c, 1, 1), &dev).unwrap(),
    );
    m.insert(
        format!("{p}.objectness_logits.bias"),
        Tensor::zeros(c, DType::F32, &dev).unwrap(),
    );
    m.insert(
        format!("{p}.anchor_deltas.weight"),
        Tensor::from_vec(del, (4 * c, c, 1, 1), &dev).unwrap(),
    );
    m.insert(
        format!("{p}.anchor_deltas.bias"),
        Tensor::zeros(4 * c, DType::F32, &dev).unwrap(),
    );
    let vb = VarBuilder::from_tensors(m, DType::F32, &dev);
    Rpn::new(tiny_config(c), vb).unwrap()
}

#[test]
fn high_objectness_decodes_at_its_anchor() {
    let rpn = identity_rpn();
    let dev = Device::Cpu;
    // Image 32 × 32: p2 (stride 4) 8 × 8, p3 (stride 8) 4 × 4. A spike of 10 in channel 2
    // (ratio 2) at p3 row 1, column 3, and of 10 in channel 0 at p2 row 2, column 5.
    let mut p2 = vec![0f32; 3 * 8 * 8];
    p2[(2 * 8) + 5] = 10.0;
    let mut p3 = vec![0f32; 3 * 4 * 4];
    p3[2 * 16 + 4 + 3] = 10.0;
    let feats = [
        Tensor::from_vec(p2, (1, 3, 8, 8), &dev).unwrap(),
        Tensor::from_vec(p3, (1, 3, 4, 4), &dev).unwrap(),
    ];
    let out = rpn.forward(&feats, (32, 32), None, false, 0).unwrap();
    assert!(out.losses.is_none());
    let a = &out.anchors;
    let logits = out.objectness.to_vec2::<f32>().unwrap();
    let p3_index = a.levels[1].start + (4 + 3) * 3 + 2;
    let p2_index = (2 * 8 + 5) * 3;
    assert_eq!(logits[0][p3_index], 10.0);
    assert_eq!(logits[0][p2_index], 10.0);
    // The p3 anchor: size 16, ratio 2 (w = √128, h = 2w) centred at (24, 8).
    let w = 128f32.sqrt();
    let want_p3 = [24.0 - w / 2.0, 8.0 - w, 24.0 + w / 2.0, 8.0 + w];
    for (g, t) in a.boxes[p3_index].iter().zip(want_p3) {
        assert!((g - t).abs() < 1e-4);
    }
    // Both are proposals with logit 10 (levels in order, so p2 first on the tie); the p2
    // one is its anchor (size 8, ratio 0.5, centred at (20, 8)) moved by dx = 0.25 of its
    // width, the p3 one its anchor clipped to the image.
    let props = &out.proposals[0];
    assert_eq!(&props.objectness[..2], &[10.0, 10.0]);
    let w = 128f32.sqrt();
    let want_p2 = [
        20.0 + 0.25 * w - w / 2.0,
        8.0 - w / 4.0,
        20.0 + 0.25 * w + w / 2.0,
        8.0 + w / 4.0,
    ];
    for (g, t) in props.boxes[0].iter().zip(want_p2) {
        assert!((g - t).abs() < 1e-4, "{:?} vs {want_p2:?}", props.boxes[0]);
    }
    let clipped = [want_p3[0], 0.0, want_p3[2], want_p3[3]];
    for (g, t) in props.boxes[1].iter().zip(clipped) {
        assert!((g - t).abs() < 1e-4, "{:?} vs {clipped:?}", props.boxes[1]);
    }
    assert!(props.objectness[2..].iter().all(|&s| s == 0.0));
    assert!(props.boxes.len() <= 10);
}

#[test]
fn head_init_and_names() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let rpn = Rpn::new(RpnConfig::small(), vb).unwrap();
    assert_eq!(rpn.head().num_anchors(), 3);
    let data = vm.data().lock().unwrap();
    let p = "proposal_generator.rpn_head";
    let shapes = [
        ("conv.weight", vec![64, 64, 3, 3]),
        ("conv.bias", vec![64]),
        ("objectness_logits.weight", vec![3, 64, 1, 1]),
        ("objectness_logits.bias", vec![3]),
        ("anchor_deltas.weight", vec![12, 64, 1, 1]),
        ("anchor_deltas.bias", vec![12]),
    ];
    assert_eq!(data.len(), shapes.len());
    for (name, shape) in shapes {
        let t = data[&format!("{p}.{name}")].as_tensor();
        assert_eq!(t.dims(), shape.as_slice(), "{name}");
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        if name.ends_with("bias") {
            assert!(v.iter().all(|&x| x == 0.0), "{name}");
        } else {
            let std = (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt();
            assert!((0.007..0.013).contains(&std), "{name}: std {std}");
        }
    }
}

#[test]
fn labels_thresholds_low_quality_and_ignored() {
    let gt = [[0.0, 0.0, 10.0, 10.0], [40.0, 40.0, 50.0, 50.0]];
    let anchors = [
        [0.0, 0.0, 10.0, 10.0],   // IoU 1 with gt 0: foreground
        [0.0, 0.0, 10.0, 5.0],    // IoU 0.5: ignored
        [20.0, 20.0, 30.0, 30.0], // IoU 0: background
        [0.0, 0.0, 10.0, 4.0],    // IoU 0.4: ignored
        [40.0, 40.0, 60.0, 60.0], // IoU 0.25 with gt 1, its best: promoted
        [0.0, 0.0, 10.0, 2.0],    // IoU 0.2: background
    ];
    let t = label_and_sample_anchors(&anchors, &gt, &Matcher::rpn(), 256, 0.5, 3).unwrap();
    assert_eq!(t.labels, vec![1, -1, 0, -1, 1, 0]);
    assert_eq!(t.matched_boxes[0], gt[0]);
    assert_eq!(t.matched_boxes[4], gt[1]);
    // No ground truth: background everywhere, zero boxes.
    let t = label_and_sample_anchors(&anchors, &[], &Matcher::rpn(), 256, 0.5, 3).unwrap();
    assert_eq!(t.labels, vec![0; 6]);
    assert!(t.matched_boxes.iter().all(|b| *b == [0.0; 4]));
    assert!(label_and_sample_anchors(
        &anchors,
        &[[0.0, f32::NAN, 1.0, 1.0]],
        &Matcher::rpn(),
        256,
        0.5,
        3
    )
    .is_err());
}

#[test]
fn sampling_caps_at_the_batch_size() {
    let gt = [[0.0, 0.0, 10.0, 10.0]];
    // 300 anchors on the gt (foreground), 20 half-overlapping (ignored), 1000 far away.
    let mut anchors = vec![[0.0, 0.0, 10.0, 10.0]; 300];
    anchors.extend(vec![[0.0, 0.0, 10.0, 5.0]; 20]);
    anchors.extend((0..1000).map(|i| {
        let x = 100.0 + i as f32;
        [x, 0.0, x + 5.0, 5.0]
    }));
    let t = label_and_sample_anchors(&anchors, &gt, &Matcher::rpn(), 256, 0.5, 11).unwrap();
    let count = |v: i8, r: std::ops::Range<usize>| t.labels[r].iter().filter(|&&l| l == v).count();
    assert_eq!(count(1, 0..300), 128);
    assert_eq!(count(0, 0..300), 0);
    assert_eq!(count(0, 320..1320), 128);
    assert_eq!(count(-1, 300..320), 20);
    // Few foreground: all of them, background fills up to 256; other seed, other subset.
    let few = &anchors[290..];
    let t2 = label_and_sample_anchors(few, &gt, &Matcher::rpn(), 256, 0.5, 11).unwrap();
    assert_eq!(t2.labels.iter().filter(|&&l| l == 1).count(), 10);
    assert_eq!(t2.labels.iter().filter(|&&l| l == 0).count(), 246);
    let t3 = label_and_sample_anchors(few, &gt, &Matcher::rpn(), 256, 0.5, 12).unwrap();
    assert_ne!(t2.labels, t3.labels);
    // Without ground truth, 256 background.
    let t = label_and_sample_anchors(&anchors, &[], &Matcher::rpn(), 256, 0.5, 1).unwrap();
    assert_eq!(t.labels.iter().filter(|&&l| l == 0).count(), 256);
    assert_eq!(t.labels.iter().filter(|&&l| l == 1).count(), 0);
}

fn bce(x: f64, t: f64) -> f64 {
    // -t ln σ(x) - (1 - t) ln(1 - σ(x)), written naively (fine for the small x used here).
    let s = 1.0 / (1.0 + (-x).exp());
    -t * s.ln() - (1.0 - t) * (1.0 - s).ln()
}

#[test]
fn losses_by_hand() {
    let dev = Device::Cpu;
    let anchors = [
        [0.0, 0.0, 10.0, 10.0],
        [5.0, 5.0, 15.0, 25.0],
        [0.0, 0.0, 4.0, 4.0],
    ];
    let gt = [2.0, -1.0, 14.0, 9.0]; // centre (8, 4), 12 × 10
                                     // Image 0: anchor 0 foreground (matched to gt), 1 background, 2 ignored; image 1:
                                     // anchor 2 background only.
    let targets = [
        AnchorTargets {
            labels: vec![1, 0, -1],
            matched_boxes: vec![gt; 3],
        },
        AnchorTargets {
            labels: vec![-1, -1, 0],
            matched_boxes: vec![[0.0; 4]; 3],
        },
    ];
    let obj = Tensor::new(&[[0.5f64, -1.0, 3.0], [2.0, 7.0, -0.25]], &dev).unwrap();
    let del = Tensor::new(
        &[
            [
                [0.1f64, 0.2, 0.3, -0.1],
                [1.0, 1.0, 1.0, 1.0],
                [5.0, 5.0, 5.0, 5.0],
            ],
            [
                [9.0, 9.0, 9.0, 9.0],
                [9.0, 9.0, 9.0, 9.0],
                [9.0, 9.0, 9.0, 9.0],
            ],
        ],
        &dev,
    )
    .unwrap();
    let l = rpn_losses(&obj, &del, &anchors, &targets, 4).unwrap();
    let norm = 4.0 * 2.0;
    let cls = (bce(0.5, 1.0) + bce(-1.0, 0.0) + bce(-0.25, 0.0)) / norm;
    // gt deltas of anchor 0 (centre (5, 5), 10 × 10): (0.3, -0.1, ln 1.2, ln 1.0).
    let g = [0.3, -0.1, 1.2f64.ln(), 0.0];
    let p = [0.1, 0.2, 0.3, -0.1];
    let loc: f64 = p.iter().zip(g).map(|(a, b)| (a - b).abs()).sum::<f64>() / norm;
    let got_cls = l.loss_rpn_cls.to_scalar::<f64>().unwrap();
    let got_loc = l.loss_rpn_loc.to_scalar::<f64>().unwrap();
    assert!((got_cls - cls).abs() < 1e-9, "{got_cls} vs {cls}");
    assert!((got_loc - loc).abs() < 1e-6, "{got_loc} vs {loc}");
    // Large logits stay finite and exact: BCE(100, 0) = 100, BCE(-100, 0) ≈ 0.
    let big = Tensor::new(&[[100.0f32, -100.0, 0.0]], &dev).unwrap();
    let d = Tensor::zeros((1, 3, 4), DType::F32, &dev).unwrap();
    let t = [AnchorTargets {
        labels: vec![0, 0, -1],
        matched_boxes: vec![[0.0; 4]; 3],
    }];
    let l = rpn_losses(&big, &d, &anchors, &t, 1).unwrap();
    assert!((l.loss_rpn_cls.to_scalar::<f32>().unwrap() - 100.0).abs() < 1e-4);
    assert_eq!(l.loss_rpn_loc.to_scalar::<f32>().unwrap(), 0.0);
    // Shape and count checks.
    assert!(rpn_losses(&big, &d, &anchors[..2], &t, 1).is_err());
    assert!(rpn_losses(&obj, &del, &anchors, &t, 1).is_err());
    assert!(rpn_losses(&big, &d, &anchors, &t, 0).is_err());
}

#[test]
fn loss_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let anchors = [
        [0.0, 0.0, 10.0, 10.0],
        [5.0, 5.0, 15.0, 25.0],
        [0.0, 0.0, 4.0, 4.0],
        [3.0, 1.0, 9.0, 7.0],
    ];
    let gts = [
        [2.0, -1.0, 14.0, 9.0],
        [4.0, 6.0, 18.0, 20.0],
        [1.0, 1.0, 3.0, 4.0],
        [2.0, 2.0, 9.0, 9.0],
    ];
    let targets = [
        AnchorTargets {
            labels: vec![1, 0, -1, 1],
            matched_boxes: gts.to_vec(),
        },
        AnchorTargets {
            labels: vec![0, 1, 1, -1],
            matched_boxes: gts.to_vec(),
        },
    ];
    let obj0: Vec<f64> = (0..8).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.4).collect();
    let del0: Vec<f64> = (0..32)
        .map(|i| ((i * 53 % 17) as f64 - 8.0) * 0.07)
        .collect();
    let loss = |o: &[f64], d: &[f64]| -> f64 {
        let o = Tensor::from_slice(o, (2, 4), &dev).unwrap();
        let d = Tensor::from_slice(d, (2, 4, 4), &dev).unwrap();
        let l = rpn_losses(&o, &d, &anchors, &targets, 3).unwrap();
        (l.loss_rpn_cls + l.loss_rpn_loc)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let ov = Var::from_slice(&obj0, (2, 4), &dev).unwrap();
    let dv = Var::from_slice(&del0, (2, 4, 4), &dev).unwrap();
    let l = rpn_losses(ov.as_tensor(), dv.as_tensor(), &anchors, &targets, 3).unwrap();
    let grads = (l.loss_rpn_cls + l.loss_rpn_loc)
        .unwrap()
        .backward()
        .unwrap();
    let go: Vec<f64> = grads
        .get(&ov)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let gd: Vec<f64> = grads
        .get(&dv)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let eps = 1e-6;
    for i in 0..8 {
        let (mut p, mut m) = (obj0.clone(), obj0.clone());
        p[i] += eps;
        m[i] -= eps;
        let fd = (loss(&p, &del0) - loss(&m, &del0)) / (2.0 * eps);
        assert!(
            (fd - go[i]).abs() < 1e-7,
            "objectness {i}: {} vs {fd}",
            go[i]
        );
    }
    for i in 0..32 {
        let (mut p, mut m) = (del0.clone(), del0.clone());
        p[i] += eps;
        m[i] -= eps;
        let fd = (loss(&obj0, &p) - loss(&obj0, &m)) / (2.0 * eps);
        assert!((fd - gd[i]).abs() < 1e-7, "delta {i}: {} vs {fd}", gd[i]);
    }
    // Ignored anchors (image 0 anchor 2, image 1 anchor 3) and background deltas get none.
    assert_eq!(go[2], 0.0);
    assert_eq!(go[7], 0.0);
    assert!(gd[4..8].iter().all(|&g| g == 0.0));
    assert!(gd[16..20].iter().all(|&g| g == 0.0));
    assert!(gd[0..4].iter().all(|&g| g.abs() > 0.0));
}

fn two_levels(l0: Vec<[f32; 4]>, l1: Vec<[f32; 4]>) -> Anchors {
    let n0 = l0.len();
    let n1 = l1.len();
    let mut boxes = l0;
    boxes.extend(l1);
    Anchors {
        boxes,
        levels: vec![0..n0, n0..n0 + n1],
        feature_sizes: vec![(1, n0), (1, n1)],
    }
}

#[test]
fn proposals_by_hand() {
    let a = two_levels(
        vec![
            [0.0, 0.0, 10.0, 10.0],   // 0
            [1.0, 0.0, 11.0, 10.0],   // 1: IoU 0.82 with 0, suppressed by it
            [-5.0, -5.0, 5.0, 5.0],   // 2: clipped to (0, 0, 5, 5)
            [50.0, 50.0, 60.0, 60.0], // 3: outside the 40 × 40 image: empty, dropped
            [20.0, 20.0, 30.0, 30.0], // 4: fifth of its level, beyond the pre-NMS top 4
        ],
        vec![
            [0.0, 0.0, 10.0, 10.0],   // 5: same box as 0, other level: survives
            [20.0, 0.0, 30.0, 10.0],  // 6
            [20.0, 20.0, 30.0, 30.0], // 7: lower than anchor 4 but within its level's top 4
        ],
    );
    let logits = [5.0, 4.0, 3.0, 6.0, 1.5, 4.5, 2.0, 1.0];
    let deltas = vec![[0.0f32; 4]; 8];
    let params = ProposalParams {
        pre_nms_topk: 4,
        post_nms_topk: 10,
        nms_thresh: 0.7,
        min_box_size: 0.0,
    };
    let p = image_proposals(&a, &logits, &deltas, (40, 40), &params, false).unwrap();
    assert_eq!(p.objectness, vec![5.0, 4.5, 3.0, 2.0, 1.0]);
    assert_eq!(
        p.boxes,
        vec![
            [0.0, 0.0, 10.0, 10.0],
            [0.0, 0.0, 10.0, 10.0],
            [0.0, 0.0, 5.0, 5.0],
            [20.0, 0.0, 30.0, 10.0],
            [20.0, 20.0, 30.0, 30.0]
        ]
    );
    // Post-NMS cap.
    let capped = ProposalParams {
        post_nms_topk: 2,
        ..params
    };
    let p = image_proposals(&a, &logits, &deltas, (40, 40), &capped, false).unwrap();
    assert_eq!(p.objectness, vec![5.0, 4.5]);
    // A larger pre-NMS top-k lets anchor 4 in; it and anchor 7 are the same box on two
    // levels, and both survive.
    let wide = ProposalParams {
        pre_nms_topk: 8,
        ..params
    };
    let p = image_proposals(&a, &logits, &deltas, (40, 40), &wide, false).unwrap();
    assert_eq!(p.objectness, vec![5.0, 4.5, 3.0, 2.0, 1.5, 1.0]);
    assert_eq!(p.boxes[4], p.boxes[5]);
    // The deltas are decoded: dx = 1 moves anchor 6 by its width (10 px), clipped at 40.
    let mut d = deltas.clone();
    d[6] = [1.0, 0.0, 0.0, 0.0];
    d[0] = [0.0, 0.0, 2f32.ln(), 0.0]; // twice as wide: (-5, 0, 15, 10), clipped to x ≥ 0
    let p = image_proposals(&a, &logits, &d, (40, 40), &params, false).unwrap();
    assert_eq!(p.boxes[0], [0.0, 0.0, 15.0, 10.0]);
    // The wider box overlaps anchor 1 by IoU 2/3 < 0.7 only, so anchor 1 now survives.
    assert_eq!(p.objectness, vec![5.0, 4.5, 4.0, 3.0, 2.0, 1.0]);
    assert_eq!(p.boxes[4], [30.0, 0.0, 40.0, 10.0]);
    // min_box_size drops the 5 × 5 clipped box.
    let big_only = ProposalParams {
        min_box_size: 5.0,
        ..params
    };
    let p = image_proposals(&a, &logits, &deltas, (40, 40), &big_only, false).unwrap();
    assert_eq!(p.objectness, vec![5.0, 4.5, 2.0, 1.0]);
    assert_eq!(BoxCoder::rpn().decode(&a.boxes[1], &[0.0; 4]), a.boxes[1]);
}

#[test]
fn non_finite_and_ties() {
    let a = two_levels(
        vec![[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]],
        vec![[0.0, 20.0, 8.0, 30.0]],
    );
    let logits = [f32::NAN, 1.0, 2.0];
    let deltas = vec![[0.0f32; 4]; 3];
    let params = ProposalParams {
        pre_nms_topk: 5,
        post_nms_topk: 5,
        nms_thresh: 0.7,
        min_box_size: 0.0,
    };
    // At test time the NaN logit is dropped; in training it is an error.
    let p = image_proposals(&a, &logits, &deltas, (40, 40), &params, false).unwrap();
    assert_eq!(p.objectness, vec![2.0, 1.0]);
    assert!(image_proposals(&a, &logits, &deltas, (40, 40), &params, true).is_err());
    let mut d = deltas.clone();
    d[1] = [f32::INFINITY, 0.0, 0.0, 0.0];
    let p = image_proposals(&a, &[0.0, 1.0, 2.0], &d, (40, 40), &params, false).unwrap();
    assert_eq!(p.objectness, vec![2.0, 0.0]);
    assert!(image_proposals(&a, &[0.0, 1.0], &deltas, (40, 40), &params, false).is_err());
    // Stable top-k: ties by index, NaN first.
    assert_eq!(stable_topk(&[1.0, 3.0, 3.0, 0.0, 3.0], 3), vec![1, 2, 4]);
    assert_eq!(stable_topk(&[1.0, f32::NAN, 3.0], 2), vec![1, 2]);
    assert_eq!(stable_topk(&[1.0, 2.0], 5), vec![1, 0]);
    assert!(stable_topk(&[1.0], 0).is_empty());
}

#[test]
fn forward_checks_and_trains() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cfg = tiny_config(4);
    let rpn = Rpn::new(cfg.clone(), vb).unwrap();
    let f = |c: usize, h: usize, n: usize| Tensor::randn(0f32, 1.0, (n, c, h, h), &dev).unwrap();
    let feats = [f(4, 8, 2), f(4, 4, 2)];
    let t = ImageTargets {
        boxes: vec![[2.0, 3.0, 20.0, 18.0]],
        classes: vec![0],
        masks: None,
    };
    let empty = ImageTargets {
        boxes: vec![],
        classes: vec![],
        masks: None,
    };
    let targets = [t.clone(), empty];
    let out = rpn
        .forward(&feats, (32, 32), Some(&targets), true, 5)
        .unwrap();
    let l = out.losses.as_ref().unwrap();
    let cls = l.loss_rpn_cls.to_scalar::<f32>().unwrap();
    let loc = l.loss_rpn_loc.to_scalar::<f32>().unwrap();
    // At init the logits are ≈ 0: every sampled anchor costs ≈ ln 2. Image 0 has 8 × 8 × 3 +
    // 4 × 4 × 3 = 240 anchors, fewer than 256, so all non-ignored ones are sampled.
    let labels0 = rpn
        .anchor_targets(&out.anchors, &t.boxes, d3g_rcnn::rpn::image_seed(5, 0))
        .unwrap();
    let sampled = labels0.labels.iter().filter(|&&v| v >= 0).count() + 240;
    let want = sampled as f32 * 2f32.ln() / 512.0;
    assert!((cls - want).abs() < 0.02 * want, "{cls} vs {want}");
    assert!(loc > 0.0 && loc.is_finite());
    let grads = (&l.loss_rpn_cls + &l.loss_rpn_loc)
        .unwrap()
        .backward()
        .unwrap();
    for (name, var) in vm.data().lock().unwrap().iter() {
        assert!(
            grads.get(var.as_tensor()).is_some(),
            "no gradient for {name}"
        );
    }
    assert_eq!(out.proposals.len(), 2);
    assert!(out
        .proposals
        .iter()
        .all(|p| p.boxes.len() <= 30 && !p.boxes.is_empty()));
    for p in &out.proposals {
        assert!(p.objectness.windows(2).all(|w| w[0] >= w[1]));
        assert!(p
            .boxes
            .iter()
            .all(|b| b[0] >= 0.0 && b[2] <= 32.0 && b[1] >= 0.0 && b[3] <= 32.0));
    }
    // Test-time top-k.
    let out = rpn.forward(&feats, (32, 32), None, false, 5).unwrap();
    assert!(out.proposals.iter().all(|p| p.boxes.len() <= 10));
    // Checks.
    assert!(rpn.forward(&feats[..1], (32, 32), None, false, 0).is_err());
    assert!(rpn
        .forward(&[f(4, 8, 2), f(3, 4, 2)], (32, 32), None, false, 0)
        .is_err());
    assert!(rpn
        .forward(&[f(4, 8, 2), f(4, 4, 1)], (32, 32), None, false, 0)
        .is_err());
    assert!(rpn
        .forward(&feats, (32, 32), Some(&targets[..1]), true, 0)
        .is_err());
    assert!(rpn.forward(&feats, (0, 32), None, false, 0).is_err());
    let mut bad = cfg;
    bad.nms_thresh = 1.5;
    assert!(Rpn::new(
        bad,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev)
    )
    .is_err());
}

#[test]
fn config_round_trips() {
    for cfg in [RpnConfig::paper(), RpnConfig::small()] {
        cfg.validate().unwrap();
        let s = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<RpnConfig>(&s).unwrap(), cfg);
    }
    let mut v = serde_json::to_value(RpnConfig::paper()).unwrap();
    v["extra"] = serde_json::json!(1);
    assert!(serde_json::from_value::<RpnConfig>(v).is_err());
    let p = RpnConfig::paper();
    assert_eq!(
        (
            p.pre_nms_topk(true),
            p.pre_nms_topk(false),
            p.post_nms_topk(true)
        ),
        (2000, 1000, 1000)
    );
    assert_eq!(p.anchors.num_cell_anchors(), 3);
}

/// The RPN against an independent PyTorch re-write of detectron2's steps
/// (scripts/torch_reference_rpn.py): anchors, head outputs, matcher labels, losses and their
/// gradients with a fixed sample, and test-time proposals.
#[test]
fn matches_the_pytorch_reference() {
    use crate::fixtures::{bytes, flat, get, max_abs_diff};
    use d3g_rcnn::rpn::match_anchors;
    use safetensors::SafeTensors;

    let raw = bytes("rpn.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let tensor = |name: &str, dtype: DType| {
        let (shape, v) = get(&st, name);
        Tensor::from_vec(v, shape, &dev)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    };
    let boxes = |name: &str| -> Vec<[f32; 4]> {
        let (_, v) = get(&st, name);
        v.chunks_exact(4)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32, c[3] as f32])
            .collect()
    };
    let (_, params) = get(&st, "params");
    let p = "proposal_generator.rpn_head";
    let mut m = HashMap::new();
    for name in ["conv", "objectness_logits", "anchor_deltas"] {
        for k in ["weight", "bias"] {
            let key = format!("{p}.{name}.{k}");
            m.insert(key.clone(), tensor(&key, DType::F64));
        }
    }
    let cfg = RpnConfig {
        in_channels: 4,
        anchors: AnchorConfig::fpn_with_sizes(&[8.0, 16.0]),
        batch_size_per_image: params[0] as usize,
        pre_nms_topk_test: params[1] as usize,
        post_nms_topk_test: params[2] as usize,
        nms_thresh: params[3] as f32,
        min_box_size: params[4] as f32,
        ..RpnConfig::paper()
    };
    let rpn = Rpn::new(cfg.clone(), VarBuilder::from_tensors(m, DType::F64, &dev)).unwrap();
    let feats: Vec<Var> = (0..2)
        .map(|l| Var::from_tensor(&tensor(&format!("feat.{l}"), DType::F64)).unwrap())
        .collect();
    let inputs: Vec<Tensor> = feats.iter().map(|v| v.as_tensor().clone()).collect();
    let out = rpn.forward(&inputs, (24, 20), None, false, 0).unwrap();

    let want_anchors = boxes("anchors");
    assert_eq!(out.anchors.boxes.len(), want_anchors.len());
    for (g, w) in out.anchors.boxes.iter().zip(&want_anchors) {
        assert!(
            g.iter().zip(w).all(|(a, b)| (a - b).abs() < 1e-5),
            "{g:?} vs {w:?}"
        );
    }
    let (_, obj_want) = get(&st, "objectness");
    let (_, del_want) = get(&st, "deltas");
    assert!(max_abs_diff(&flat(&out.objectness), &obj_want) < 1e-10);
    assert!(max_abs_diff(&flat(&out.deltas), &del_want) < 1e-10);

    // Matcher labels before sampling.
    let (_, match_want) = get(&st, "match_labels");
    let r = want_anchors.len();
    for n in 0..3 {
        let gt = boxes(&format!("gt.{n}"));
        let got = match_anchors(&out.anchors.boxes, &gt, &Matcher::rpn()).unwrap();
        let got: Vec<f64> = got.labels.iter().map(|&l| f64::from(l)).collect();
        assert_eq!(got, match_want[n * r..(n + 1) * r], "image {n}");
    }

    // Losses with the fixture's sample, and their gradients down to the features.
    let (_, labels) = get(&st, "labels");
    let matched = boxes("matched");
    let targets: Vec<AnchorTargets> = (0..3)
        .map(|n| AnchorTargets {
            labels: labels[n * r..(n + 1) * r]
                .iter()
                .map(|&l| l as i8)
                .collect(),
            matched_boxes: matched[n * r..(n + 1) * r].to_vec(),
        })
        .collect();
    let l = rpn_losses(
        &out.objectness,
        &out.deltas,
        &out.anchors.boxes,
        &targets,
        cfg.batch_size_per_image,
    )
    .unwrap();
    let (_, cls) = get(&st, "loss_cls");
    let (_, loc) = get(&st, "loss_loc");
    assert!((l.loss_rpn_cls.to_scalar::<f64>().unwrap() - cls[0]).abs() < 1e-9);
    assert!((l.loss_rpn_loc.to_scalar::<f64>().unwrap() - loc[0]).abs() < 1e-6);
    let grads = (&l.loss_rpn_cls + &l.loss_rpn_loc)
        .unwrap()
        .backward()
        .unwrap();
    for (lvl, v) in feats.iter().enumerate() {
        let (_, want) = get(&st, &format!("grad_feat.{lvl}"));
        let d = max_abs_diff(&flat(grads.get(v.as_tensor()).unwrap()), &want);
        assert!(d < 1e-9, "level {lvl}: {d}");
    }
    let ov = Var::from_tensor(&out.objectness.detach()).unwrap();
    let dv = Var::from_tensor(&out.deltas.detach()).unwrap();
    let l = rpn_losses(
        ov.as_tensor(),
        dv.as_tensor(),
        &out.anchors.boxes,
        &targets,
        cfg.batch_size_per_image,
    )
    .unwrap();
    let grads = (l.loss_rpn_cls + l.loss_rpn_loc)
        .unwrap()
        .backward()
        .unwrap();
    let (_, go) = get(&st, "grad_objectness");
    let (_, gd) = get(&st, "grad_deltas");
    assert!(max_abs_diff(&flat(grads.get(&ov).unwrap()), &go) < 1e-12);
    assert!(max_abs_diff(&flat(grads.get(&dv).unwrap()), &gd) < 1e-12);

    // Test-time proposals.
    for (n, props) in out.proposals.iter().enumerate() {
        let want_boxes = boxes(&format!("prop_boxes.{n}"));
        let (_, want_scores) = get(&st, &format!("prop_scores.{n}"));
        assert_eq!(props.boxes.len(), want_boxes.len(), "image {n}");
        for (g, w) in props.boxes.iter().zip(&want_boxes) {
            assert!(
                g.iter().zip(w).all(|(a, b)| (a - b).abs() < 1e-4),
                "image {n}: {g:?} vs {w:?}"
            );
        }
        let got: Vec<f64> = props.objectness.iter().map(|&s| f64::from(s)).collect();
        assert!(max_abs_diff(&got, &want_scores) < 1e-6, "image {n}");
    }
}
