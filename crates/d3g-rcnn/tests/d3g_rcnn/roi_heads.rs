//! The ROI heads: ROI labelling and sampling by hand, the box losses and inference against the
//! PyTorch fixture and by hand, gradients by finite differences, the box head's layers against
//! the fixture, the configuration, and whole training and inference steps.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::{
    fast_rcnn_inference, fast_rcnn_losses, image_seed, Box4, BoxCoder, BoxHead, ImageTargets,
    InferenceParams, InstanceMasks, Proposals, RoiHeads, RoiHeadsConfig, RoiHeadsOutput,
    RoiSampling, SampledRois,
};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, flat, get, max_abs_diff};

fn boxes_of(v: &[f64]) -> Vec<Box4> {
    v.chunks_exact(4)
        .map(|b| [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32])
        .collect()
}

fn sampling(batch: usize, append: bool) -> RoiSampling {
    RoiSampling {
        batch_size_per_image: batch,
        positive_fraction: 0.25,
        proposal_append_gt: append,
    }
}

fn two_objects() -> ImageTargets {
    ImageTargets {
        boxes: vec![[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]],
        classes: vec![2, 0],
        masks: None,
    }
}

#[test]
fn labels_and_samples_by_hand() {
    let t = two_objects();
    let proposals = [
        [0.0, 0.0, 10.0, 5.0],    // IoU 0.5 with object 0: foreground
        [0.0, 0.0, 10.0, 4.9],    // IoU 0.49: background
        [20.0, 20.0, 30.0, 30.0], // object 1
        [50.0, 50.0, 60.0, 60.0], // background
    ];
    let s = sampling(512, true).sample(&proposals, &t, 3, 1).unwrap();
    s.validate(3).unwrap();
    // Foreground first: proposals 0, 2 and the two appended objects, ascending; then background.
    assert_eq!(
        s.boxes,
        vec![
            proposals[0],
            proposals[2],
            t.boxes[0],
            t.boxes[1],
            proposals[1],
            proposals[3]
        ]
    );
    assert_eq!(s.classes, vec![2, 0, 2, 0, 3, 3]);
    assert_eq!(
        s.gt_index,
        vec![Some(0), Some(1), Some(0), Some(1), None, None]
    );
    assert_eq!(s.gt_boxes[2], Some(t.boxes[0]));
    let s = sampling(512, false).sample(&proposals, &t, 3, 1).unwrap();
    assert_eq!(s.classes, vec![2, 0, 3, 3]);
    // Without proposals the ground truth alone is sampled; without ground truth all is
    // background.
    let s = sampling(512, true).sample(&[], &t, 3, 1).unwrap();
    assert_eq!(
        (s.boxes.clone(), s.classes.clone()),
        (t.boxes.clone(), vec![2, 0])
    );
    let empty = ImageTargets {
        boxes: vec![],
        classes: vec![],
        masks: None,
    };
    let s = sampling(512, true)
        .sample(&proposals, &empty, 3, 1)
        .unwrap();
    assert_eq!(s.classes, vec![3; 4]);
    assert!(s.gt_index.iter().all(Option::is_none));
    assert!(sampling(512, true)
        .sample(&[[f32::NAN, 0.0, 1.0, 1.0]], &t, 3, 1)
        .is_err());
    assert!(
        sampling(512, true).sample(&proposals, &t, 2, 1).is_err(),
        "class 2 of 2"
    );
}

#[test]
fn sampling_caps_at_the_batch_size_and_fraction() {
    let t = two_objects();
    let mut proposals: Vec<Box4> = (0..1000)
        .map(|i| {
            let x = 40.0 + (i % 40) as f32;
            let y = 40.0 + (i / 40) as f32;
            [x, y, x + 3.0, y + 3.0]
        })
        .collect();
    proposals.extend((0..200).map(|i| {
        let d = (i as f32) * 0.005;
        [d, d, 10.0 + d, 10.0]
    }));
    let s = sampling(512, true).sample(&proposals, &t, 3, 9).unwrap();
    assert_eq!(s.len(), 512);
    let fg = s.classes.iter().filter(|&&c| c < 3).count();
    assert_eq!(fg, 128);
    assert!(s.classes[..128].iter().all(|&c| c < 3) && s.classes[128..].iter().all(|&c| c == 3));
    assert_eq!(s, sampling(512, true).sample(&proposals, &t, 3, 9).unwrap());
    assert_ne!(
        s,
        sampling(512, true).sample(&proposals, &t, 3, 10).unwrap()
    );
    assert_ne!(image_seed(5, 0), image_seed(5, 1));
    assert_ne!(image_seed(5, 1), image_seed(6, 0));
}

fn fixture_rois(st: &SafeTensors, k: usize) -> Vec<SampledRois> {
    let boxes = boxes_of(&get(st, "loss.boxes").1);
    let gt = boxes_of(&get(st, "loss.gt_boxes").1);
    let classes: Vec<usize> = get(st, "loss.classes")
        .1
        .iter()
        .map(|&c| c as usize)
        .collect();
    let split: Vec<usize> = get(st, "loss.split")
        .1
        .iter()
        .map(|&v| v as usize)
        .collect();
    let mut out = Vec::new();
    let mut at = 0;
    for n in split {
        let r = at..at + n;
        out.push(SampledRois {
            boxes: boxes[r.clone()].to_vec(),
            classes: classes[r.clone()].to_vec(),
            gt_index: classes[r.clone()]
                .iter()
                .map(|&c| (c < k).then_some(0))
                .collect(),
            gt_boxes: r
                .clone()
                .map(|i| (classes[i] < k).then_some(gt[i]))
                .collect(),
        });
        at += n;
    }
    out
}

#[test]
fn box_losses_match_the_torch_reference() {
    let raw = bytes("roi_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let var = |name: &str| {
        let (shape, v) = get(&st, name);
        Var::from_tensor(&Tensor::from_vec(v, shape, &dev).unwrap()).unwrap()
    };
    let logits = var("loss.logits");
    let deltas = var("loss.deltas");
    let rois = fixture_rois(&st, 3);
    let (cls, reg) = fast_rcnn_losses(
        logits.as_tensor(),
        deltas.as_tensor(),
        &rois,
        &BoxCoder::roi_heads(),
    )
    .unwrap();
    let c = cls.to_scalar::<f64>().unwrap();
    let r = reg.to_scalar::<f64>().unwrap();
    assert!(
        (c - get(&st, "loss.cls").1[0]).abs() < 1e-12,
        "loss_cls {c}"
    );
    assert!(
        (r - get(&st, "loss.box_reg").1[0]).abs() < 1e-5,
        "loss_box_reg {r}"
    );
    let g = cls.backward().unwrap();
    let d = max_abs_diff(
        &flat(g.get(logits.as_tensor()).unwrap()),
        &get(&st, "loss.grad_cls_logits").1,
    );
    assert!(d < 1e-12, "loss_cls gradient differs by {d}");
    let g = reg.backward().unwrap();
    let d = max_abs_diff(
        &flat(g.get(deltas.as_tensor()).unwrap()),
        &get(&st, "loss.grad_box_deltas").1,
    );
    assert!(d < 1e-12, "loss_box_reg gradient differs by {d}");
}

#[test]
fn box_losses_by_hand_and_by_finite_differences() {
    let dev = Device::Cpu;
    // One foreground ROI (class 0 of K = 1) whose box is its object's: targets 0, so the L1
    // loss is the sum of the predicted deltas' magnitudes; one background ROI.
    let rois = [SampledRois {
        boxes: vec![[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 9.0, 9.0]],
        classes: vec![0, 1],
        gt_index: vec![Some(0), None],
        gt_boxes: vec![Some([0.0, 0.0, 10.0, 10.0]), None],
    }];
    let logits = Tensor::from_vec(vec![0.0f64, 0.0, 0.0, 3f64.ln()], (2, 2), &dev).unwrap();
    let deltas = Tensor::from_vec(
        vec![1.0f64, -2.0, 3.0, 4.0, 9.0, 9.0, 9.0, 9.0],
        (2, 4),
        &dev,
    )
    .unwrap();
    let coder = BoxCoder::roi_heads();
    let (cls, reg) = fast_rcnn_losses(&logits, &deltas, &rois, &coder).unwrap();
    let want = (2f64.ln() + (4.0f64 / 3.0).ln()) / 2.0;
    assert!((cls.to_scalar::<f64>().unwrap() - want).abs() < 1e-12);
    assert!((reg.to_scalar::<f64>().unwrap() - 10.0 / 2.0).abs() < 1e-12);

    // Finite differences of loss_cls + loss_box_reg w.r.t. random logits and deltas (a
    // shifted object, so that the targets are not 0).
    let rois = [
        SampledRois {
            boxes: vec![
                [0.0, 0.0, 10.0, 10.0],
                [5.0, 5.0, 9.0, 9.0],
                [1.0, 2.0, 7.0, 9.0],
            ],
            classes: vec![1, 2, 0],
            gt_index: vec![Some(0), None, Some(1)],
            gt_boxes: vec![
                Some([1.0, -1.0, 12.0, 9.0]),
                None,
                Some([2.0, 2.0, 8.0, 10.0]),
            ],
        },
        SampledRois {
            boxes: vec![[3.0, 3.0, 6.0, 8.0]],
            classes: vec![1],
            gt_index: vec![Some(0)],
            gt_boxes: vec![Some([3.0, 2.0, 6.0, 9.0])],
        },
    ];
    let l = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 3), &dev).unwrap()).unwrap();
    let d = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 8), &dev).unwrap()).unwrap();
    let total = |l: &Tensor, d: &Tensor| {
        let (a, b) = fast_rcnn_losses(l, d, &rois, &coder).unwrap();
        (a + b).unwrap()
    };
    let g = total(l.as_tensor(), d.as_tensor()).backward().unwrap();
    for (var, other, is_logits) in [(&l, &d, true), (&d, &l, false)] {
        let analytic = flat(g.get(var.as_tensor()).unwrap());
        let base = flat(var.as_tensor());
        for i in 0..base.len() {
            let at = |e: f64| {
                let mut v = base.clone();
                v[i] += e;
                let t = Tensor::from_vec(v, var.dims(), &dev).unwrap();
                let (a, b) = if is_logits {
                    (t, other.as_tensor().clone())
                } else {
                    (other.as_tensor().clone(), t)
                };
                total(&a, &b).to_scalar::<f64>().unwrap()
            };
            let numeric = (at(1e-6) - at(-1e-6)) / 2e-6;
            assert!(
                (numeric - analytic[i]).abs() < 1e-6,
                "entry {i}: numeric {numeric}, analytic {}",
                analytic[i]
            );
        }
    }
    // Rows that do not match the ROIs, or a foreground ROI without a matched box, are errors.
    assert!(fast_rcnn_losses(
        &l.narrow(0, 0, 3).unwrap(),
        &d.narrow(0, 0, 3).unwrap(),
        &rois,
        &coder
    )
    .is_err());
    let mut bad = rois.clone();
    bad[1].gt_boxes[0] = None;
    assert!(fast_rcnn_losses(l.as_tensor(), d.as_tensor(), &bad, &coder).is_err());
}

#[test]
fn inference_matches_the_torch_reference() {
    let raw = bytes("roi_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let t = |name: &str| {
        let (shape, v) = get(&st, name);
        Tensor::from_vec(v, shape, &dev)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    };
    let logits = t("inf.logits");
    let deltas = t("inf.deltas");
    let proposals = boxes_of(&get(&st, "inf.proposals").1);
    let hw = get(&st, "inf.image_size").1;
    let p = get(&st, "inf.params").1;
    let rows = logits
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec2::<f64>()
        .unwrap();
    for (variant, topk) in [(0, 50usize), (1, 4)] {
        let params = InferenceParams {
            score_thresh: p[0] as f32,
            nms_thresh: p[1],
            detections_per_image: topk,
        };
        let det = fast_rcnn_inference(
            &logits,
            &deltas,
            &proposals,
            (hw[0] as usize, hw[1] as usize),
            &params,
            &BoxCoder::roi_heads(),
        )
        .unwrap();
        let key = |k: &str| format!("inf.{variant}.{k}");
        let roi: Vec<usize> = get(&st, &key("roi"))
            .1
            .iter()
            .map(|&v| v as usize)
            .collect();
        let classes: Vec<usize> = get(&st, &key("classes"))
            .1
            .iter()
            .map(|&v| v as usize)
            .collect();
        assert_eq!(det.roi_index, roi, "variant {variant}");
        assert_eq!(det.classes, classes, "variant {variant}");
        let got: Vec<f64> = det.boxes.iter().flatten().map(|&v| v as f64).collect();
        let d = max_abs_diff(&got, &get(&st, &key("boxes")).1);
        assert!(d < 1e-4, "boxes differ by {d}");
        let got: Vec<f64> = det.scores.iter().map(|&v| v as f64).collect();
        assert!(max_abs_diff(&got, &get(&st, &key("scores")).1) < 1e-6);
        for (probs, &r) in det.probs.iter().zip(&det.roi_index) {
            let max = rows[r].iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = rows[r].iter().map(|v| (v - max).exp()).sum();
            for (p, v) in probs.iter().zip(&rows[r]) {
                assert!((*p as f64 - (v - max).exp() / sum).abs() < 1e-6);
            }
        }
    }
}

#[test]
fn inference_by_hand() {
    let dev = Device::Cpu;
    let ln = |p: f32| p.ln();
    // K = 2 (columns: class 0, class 1, background).
    let logits = Tensor::from_vec(
        vec![
            ln(0.6),
            ln(0.3),
            ln(0.1), // ROI 0: both classes pass the score threshold
            ln(0.5),
            ln(0.04),
            ln(0.46), // ROI 1: class 0 overlaps ROI 0's; class 1 too low
            ln(0.05),
            ln(0.9),
            ln(0.05), // ROI 2: out of the image on the right and bottom
        ],
        (3, 3),
        &dev,
    )
    .unwrap();
    let deltas = Tensor::zeros((3, 8), DType::F32, &dev).unwrap();
    let proposals = [
        [0.0, 0.0, 10.0, 10.0],
        [1.0, 0.0, 11.0, 10.0],
        [25.0, 15.0, 40.0, 30.0],
    ];
    let params = InferenceParams {
        score_thresh: 0.05,
        nms_thresh: 0.5,
        detections_per_image: 50,
    };
    let coder = BoxCoder::roi_heads();
    let det = fast_rcnn_inference(&logits, &deltas, &proposals, (20, 30), &params, &coder).unwrap();
    assert_eq!(det.roi_index, vec![2, 0, 0]);
    assert_eq!(det.classes, vec![1, 0, 1]);
    assert_eq!(
        det.boxes[0],
        [25.0, 15.0, 30.0, 20.0],
        "clipped to 30 wide, 20 high"
    );
    assert_eq!(det.boxes[1], proposals[0]);
    assert_eq!(det.boxes[2], proposals[0]);
    for (s, w) in det.scores.iter().zip([0.9f32, 0.6, 0.3]) {
        assert!((s - w).abs() < 1e-6);
    }
    assert_eq!(det.probs[1].len(), 3);
    assert!((det.probs[1].iter().sum::<f32>() - 1.0).abs() < 1e-6);
    // Score exactly at the threshold is not a candidate (strict), and the cap keeps the best.
    let capped = InferenceParams {
        detections_per_image: 2,
        ..params
    };
    let det = fast_rcnn_inference(&logits, &deltas, &proposals, (20, 30), &capped, &coder).unwrap();
    assert_eq!((det.roi_index, det.classes), (vec![2, 0], vec![1, 0]));
    let strict = InferenceParams {
        score_thresh: 0.6,
        ..params
    };
    let det = fast_rcnn_inference(&logits, &deltas, &proposals, (20, 30), &strict, &coder).unwrap();
    assert_eq!(det.roi_index, vec![2]);
    assert!(
        fast_rcnn_inference(&logits, &deltas, &proposals[..2], (20, 30), &params, &coder).is_err()
    );
}

#[test]
fn box_head_layers_match_the_torch_reference() {
    let raw = bytes("roi_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let mut map = HashMap::new();
    for name in st.names() {
        if name.starts_with("roi_heads.box_") {
            let (shape, v) = get(&st, name);
            map.insert(name.to_string(), Tensor::from_vec(v, shape, &dev).unwrap());
        }
    }
    assert_eq!(map.len(), 8);
    let vb = VarBuilder::from_tensors(map, DType::F64, &dev);
    let head = BoxHead::new(4, 7, 8, 3, vb.pp("roi_heads")).unwrap();
    let (shape, v) = get(&st, "head.box_in");
    let (cls, bbox) = head
        .forward(&Tensor::from_vec(v, shape, &dev).unwrap())
        .unwrap();
    assert!(max_abs_diff(&flat(&cls), &get(&st, "head.cls").1) < 1e-12);
    assert!(max_abs_diff(&flat(&bbox), &get(&st, "head.bbox").1) < 1e-12);
    assert!(head
        .forward(&Tensor::zeros((2, 4, 6, 6), DType::F64, &dev).unwrap())
        .is_err());
}

#[test]
fn config_presets_serde_and_validation() {
    let p = RoiHeadsConfig::paper(97);
    assert_eq!(
        (
            p.in_channels,
            p.fc_dim,
            p.batch_size_per_image,
            p.detections_per_image
        ),
        (256, 1024, 512, 50)
    );
    assert_eq!(
        (p.positive_fraction, p.score_thresh, p.nms_thresh),
        (0.25, 0.05, 0.5)
    );
    assert!(p.mask_on && p.mask_conv_dim == 256 && p.strides == vec![4, 8, 16, 32]);
    p.validate().unwrap();
    let s = RoiHeadsConfig::small(5);
    s.validate().unwrap();
    assert_eq!(
        (
            s.in_channels,
            s.fc_dim,
            s.batch_size_per_image,
            s.canonical_box_size
        ),
        (64, 256, 128, 56.0)
    );
    let json = serde_json::to_string(&s).unwrap();
    assert_eq!(serde_json::from_str::<RoiHeadsConfig>(&json).unwrap(), s);
    let extra = json.replacen('{', "{\"surprise\":1,", 1);
    assert!(serde_json::from_str::<RoiHeadsConfig>(&extra).is_err());
    for bad in [
        RoiHeadsConfig {
            num_classes: 0,
            ..s.clone()
        },
        RoiHeadsConfig {
            positive_fraction: 1.5,
            ..s.clone()
        },
        RoiHeadsConfig {
            strides: vec![4, 16],
            ..s.clone()
        },
        RoiHeadsConfig {
            nms_thresh: 2.0,
            ..s.clone()
        },
        RoiHeadsConfig {
            batch_size_per_image: 0,
            ..s.clone()
        },
    ] {
        assert!(bad.validate().is_err(), "{bad:?}");
    }
}

fn tiny_config() -> RoiHeadsConfig {
    RoiHeadsConfig {
        in_channels: 8,
        fc_dim: 16,
        batch_size_per_image: 32,
        mask_conv_dim: 8,
        ..RoiHeadsConfig::small(3)
    }
}

fn features(dev: &Device, n: usize) -> Vec<Var> {
    [4usize, 8, 16, 32]
        .iter()
        .map(|s| {
            Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, 8, 64 / s, 64 / s), dev).unwrap())
                .unwrap()
        })
        .collect()
}

fn scene() -> (Vec<Proposals>, Vec<ImageTargets>) {
    let mut labels = vec![0u16; 64 * 64];
    for y in 10..30 {
        for x in 8..28 {
            labels[y * 64 + x] = 1;
        }
    }
    for y in 35..60 {
        for x in 30..50 {
            labels[y * 64 + x] = 2;
        }
    }
    let t0 = ImageTargets {
        boxes: vec![[8.0, 10.0, 28.0, 30.0], [30.0, 35.0, 50.0, 60.0]],
        classes: vec![1, 2],
        masks: Some(InstanceMasks::new((64, 64), labels).unwrap()),
    };
    let t1 = ImageTargets {
        boxes: vec![[2.0, 2.0, 40.0, 20.0]],
        classes: vec![0],
        masks: None,
    };
    let jitter = |b: Box4, i: usize| {
        let d = (i as f32 * 0.77).sin() * 3.0;
        [b[0] + d, b[1] - d, b[2] + d, b[3] + 0.5 * d]
    };
    let props = |t: &ImageTargets| Proposals {
        boxes: (0..12)
            .map(|i| jitter(t.boxes[i % t.boxes.len()], i))
            .chain([[40.0, 2.0, 60.0, 12.0], [0.0, 40.0, 20.0, 63.0]])
            .collect(),
        objectness: vec![0.0; 14],
    };
    (vec![props(&t0), props(&t1)], vec![t0, t1])
}

#[test]
fn training_step_losses_and_gradients() {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let heads = RoiHeads::new(
        tiny_config(),
        VarBuilder::from_varmap(&map, DType::F32, &dev),
    )
    .unwrap();
    let feats = features(&dev, 2);
    let ft: Vec<Tensor> = feats.iter().map(|f| f.as_tensor().clone()).collect();
    let (props, targets) = scene();
    let out = heads
        .forward(&ft, &props, (64, 64), Some(&targets), true, 3)
        .unwrap();
    let RoiHeadsOutput::Losses(l) = out else {
        panic!("training returns losses")
    };
    let cls = l.loss_cls.to_scalar::<f32>().unwrap();
    assert!(
        (cls - 4f32.ln()).abs() < 0.05,
        "near-uniform scores at init: {cls}"
    );
    let reg = l.loss_box_reg.to_scalar::<f32>().unwrap();
    assert!(reg > 0.0 && reg.is_finite());
    let mask = l.loss_mask.clone().expect("image 0 has masks");
    let m = mask.to_scalar::<f32>().unwrap();
    assert!((m - 2f32.ln()).abs() < 0.01, "logits near 0 at init: {m}");
    let total = ((l.loss_cls + l.loss_box_reg).unwrap() + mask).unwrap();
    let grads = total.backward().unwrap();
    let data = map.data().lock().unwrap();
    for name in [
        "roi_heads.box_head.fc1.weight",
        "roi_heads.box_predictor.cls_score.weight",
        "roi_heads.box_predictor.bbox_pred.weight",
        "roi_heads.mask_head.mask_fcn1.weight",
        "roi_heads.mask_head.deconv.weight",
        "roi_heads.mask_head.predictor.weight",
    ] {
        let g = grads
            .get(data[name].as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let n = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(n > 0.0, "{name}: zero gradient");
    }
    // The boxes of the scene (at most ~40 px, canonical size 56) lie on p2 and p3.
    for f in &feats[..2] {
        let g = grads.get(f.as_tensor()).expect("a feature gradient");
        assert!(
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        );
    }
    drop(data);
    // Same seed, same losses; no masks anywhere, no mask loss.
    let again = heads.losses(&ft, &props, (64, 64), &targets, 3).unwrap();
    assert_eq!(again.loss_cls.to_scalar::<f32>().unwrap(), cls);
    let plain: Vec<ImageTargets> = targets
        .iter()
        .map(|t| ImageTargets {
            masks: None,
            ..t.clone()
        })
        .collect();
    assert!(heads
        .losses(&ft, &props, (64, 64), &plain, 3)
        .unwrap()
        .loss_mask
        .is_none());
    // Errors.
    assert!(heads.forward(&ft, &props, (64, 64), None, true, 3).is_err());
    assert!(heads
        .forward(&ft[..3], &props, (64, 64), Some(&targets), true, 3)
        .is_err());
    assert!(heads
        .forward(&ft, &props[..1], (64, 64), Some(&targets), true, 3)
        .is_err());
    assert!(
        heads.losses(&ft, &props, (32, 64), &targets, 3).is_err(),
        "mask size"
    );
}

#[test]
fn a_few_sgd_steps_lower_the_losses() {
    use candle_nn::{Optimizer, SGD};
    let dev = Device::Cpu;
    let map = VarMap::new();
    let heads = RoiHeads::new(
        tiny_config(),
        VarBuilder::from_varmap(&map, DType::F32, &dev),
    )
    .unwrap();
    let ft: Vec<Tensor> = features(&dev, 2)
        .iter()
        .map(|f| f.as_tensor().clone())
        .collect();
    let (props, targets) = scene();
    let mut opt = SGD::new(map.all_vars(), 0.05).unwrap();
    let total = |seed| {
        let l = heads.losses(&ft, &props, (64, 64), &targets, seed).unwrap();
        ((l.loss_cls + l.loss_box_reg).unwrap() + l.loss_mask.unwrap()).unwrap()
    };
    let first = total(0).to_scalar::<f32>().unwrap();
    for _ in 0..15 {
        opt.backward_step(&total(0)).unwrap();
    }
    let last = total(0).to_scalar::<f32>().unwrap();
    assert!(last < 0.8 * first, "{first} -> {last}");
}

#[test]
fn inference_step() {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let cfg = RoiHeadsConfig {
        score_thresh: 0.0,
        detections_per_image: 5,
        ..tiny_config()
    };
    let heads = RoiHeads::new(cfg, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
    let ft: Vec<Tensor> = features(&dev, 2)
        .iter()
        .map(|f| f.as_tensor().clone())
        .collect();
    let (mut props, _) = scene();
    props[1].boxes.clear();
    let RoiHeadsOutput::Detections(det) = heads
        .forward(&ft, &props, (64, 64), None, false, 0)
        .unwrap()
    else {
        panic!("inference returns detections")
    };
    assert_eq!(det.len(), 2);
    assert!(det[1].boxes.is_empty());
    let d = &det[0];
    assert_eq!(d.boxes.len(), 5);
    assert!(d.scores.windows(2).all(|w| w[0] >= w[1]));
    for ((b, p), (&c, &s)) in d
        .boxes
        .iter()
        .zip(&d.probs)
        .zip(d.classes.iter().zip(&d.scores))
    {
        assert!(b[0] >= 0.0 && b[2] <= 64.0 && b[1] >= 0.0 && b[3] <= 64.0);
        assert_eq!(p.len(), 4);
        assert!(c < 3 && (p[c] - s).abs() < 1e-6);
    }
}
