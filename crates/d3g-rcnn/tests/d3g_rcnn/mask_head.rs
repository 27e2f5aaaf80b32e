//! The mask head: targets (crop-and-resize) and loss against the PyTorch fixture, the 2×2
//! transposed convolution against candle's `conv_transpose2d` (and both gradients against
//! finite differences), the layers against the fixture, and a stability case.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use d3g_rcnn::{
    conv_transpose_2x2, crop_and_resize, mask_rcnn_loss, mask_targets, Box4, InstanceMasks,
    MaskHead,
};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, flat, get, max_abs_diff};

fn fixture() -> Vec<u8> {
    bytes("roi_heads.safetensors")
}

#[test]
fn mask_targets_match_torchvision_roi_align() {
    let raw = fixture();
    let st = SafeTensors::deserialize(&raw).unwrap();
    let (shape, labels) = get(&st, "mask.labels");
    let masks = InstanceMasks::new(
        (shape[0], shape[1]),
        labels.iter().map(|&v| v as u16).collect(),
    )
    .unwrap();
    let boxes: Vec<Box4> = get(&st, "mask.boxes")
        .1
        .chunks_exact(4)
        .map(|b| [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32])
        .collect();
    let objects: Vec<usize> = get(&st, "mask.objects")
        .1
        .iter()
        .map(|&v| v as usize)
        .collect();
    let soft = crop_and_resize(&masks, &objects, &boxes, 28).unwrap();
    let want = get(&st, "mask.soft").1;
    let got: Vec<f64> = soft.iter().map(|&v| v as f64).collect();
    let d = max_abs_diff(&got, &want);
    assert!(d < 1e-6, "soft masks differ by {d}");
    let hard = mask_targets(&masks, &objects, &boxes, 28).unwrap();
    let mut decided = 0;
    for (i, (&h, &w)) in hard.iter().zip(&want).enumerate() {
        if (w - 0.5).abs() > 1e-6 {
            assert_eq!(h, if w >= 0.5 { 1.0 } else { 0.0 }, "entry {i}");
            decided += 1;
        }
    }
    assert!(decided > want.len() * 9 / 10);
    let ones = hard.iter().filter(|&&v| v == 1.0).count();
    assert!(
        ones > 500 && ones < hard.len() - 500,
        "{ones} foreground pixels"
    );
    assert!(crop_and_resize(&masks, &objects[..2], &boxes, 28).is_err());
    assert!(crop_and_resize(&masks, &[0], &[[f32::NAN, 0.0, 1.0, 1.0]], 28).is_err());
}

#[test]
fn crop_and_resize_by_hand() {
    // A 4×4 map: the left half is object 0, the bottom-right quarter object 1. The box
    // covering the map, resized to 2×2, takes 2×2 samples per bin (adaptive: 4 / 2) at pixel
    // coordinates 0, 1 (first bin) and 2, 3 (second bin) after the half-pixel shift: each bin
    // averages exactly its four pixels.
    let labels = vec![1u16, 1, 0, 0, 1, 1, 0, 0, 1, 1, 2, 2, 1, 1, 2, 2];
    let masks = InstanceMasks::new((4, 4), labels).unwrap();
    let full = [0.0f32, 0.0, 4.0, 4.0];
    let soft = crop_and_resize(&masks, &[0, 1], &[full, full], 2).unwrap();
    assert_eq!(&soft[..4], &[1.0, 0.0, 1.0, 0.0]);
    assert_eq!(&soft[4..], &[0.0, 0.0, 0.0, 1.0]);
}

#[test]
fn mask_loss_matches_the_torch_reference() {
    let raw = fixture();
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let (shape, v) = get(&st, "mloss.logits");
    let logits = Var::from_tensor(&Tensor::from_vec(v, shape, &dev).unwrap()).unwrap();
    let classes: Vec<usize> = get(&st, "mloss.classes")
        .1
        .iter()
        .map(|&c| c as usize)
        .collect();
    let (tshape, t) = get(&st, "mloss.targets");
    let targets = Tensor::from_vec(t, tshape, &dev).unwrap();
    let loss = mask_rcnn_loss(logits.as_tensor(), &classes, &targets).unwrap();
    let want = get(&st, "mloss.loss").1[0];
    assert!((loss.to_scalar::<f64>().unwrap() - want).abs() < 1e-12);
    let g = loss.backward().unwrap();
    let d = max_abs_diff(
        &flat(g.get(logits.as_tensor()).unwrap()),
        &get(&st, "mloss.grad").1,
    );
    assert!(d < 1e-12, "gradient differs by {d}");
    assert!(mask_rcnn_loss(logits.as_tensor(), &classes[..2], &targets).is_err());
    assert!(mask_rcnn_loss(logits.as_tensor(), &[0, 1, 2], &targets).is_err());
}

#[test]
fn mask_loss_is_stable_and_zero_without_rois() {
    let dev = Device::Cpu;
    let logits = Tensor::from_vec(vec![100f32, -100.0, 100.0, -100.0], (1, 1, 2, 2), &dev).unwrap();
    let targets = Tensor::from_vec(vec![1f32, 0.0, 0.0, 1.0], (1, 2, 2), &dev).unwrap();
    let loss = mask_rcnn_loss(&logits, &[0], &targets)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!((loss - 50.0).abs() < 1e-3, "{loss}");
    let empty = Tensor::zeros((0, 3, 28, 28), DType::F32, &dev).unwrap();
    let none = Tensor::zeros((0, 28, 28), DType::F32, &dev).unwrap();
    let loss = mask_rcnn_loss(&empty, &[], &none).unwrap();
    assert_eq!(loss.to_scalar::<f32>().unwrap(), 0.0);
}

/// Central differences of `f` w.r.t. every entry of `x`, against the autograd gradient.
fn check_gradient(x: &Var, f: &dyn Fn(&Tensor) -> Tensor) {
    let analytic = flat(
        f(x.as_tensor())
            .backward()
            .unwrap()
            .get(x.as_tensor())
            .unwrap(),
    );
    let base = flat(x.as_tensor());
    let shape = x.dims().to_vec();
    let eps = 1e-6;
    for i in 0..base.len() {
        let at = |d: f64| {
            let mut v = base.clone();
            v[i] += d;
            let t = Tensor::from_vec(v, shape.clone(), &Device::Cpu).unwrap();
            f(&t).to_scalar::<f64>().unwrap()
        };
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
        assert!(
            (numeric - analytic[i]).abs() < 1e-6 * (1.0 + numeric.abs()),
            "entry {i}: numeric {numeric}, analytic {}",
            analytic[i]
        );
    }
}

#[test]
fn transposed_convolution_matches_candle_and_both_gradients_are_right() {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 3, 4), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (3, 2, 2, 2), &dev).unwrap()).unwrap();
    let b = Tensor::randn(0f64, 1.0, 2, &dev).unwrap();
    let ours = conv_transpose_2x2(x.as_tensor(), w.as_tensor(), &b).unwrap();
    let candle = x
        .as_tensor()
        .conv_transpose2d(w.as_tensor(), 0, 0, 2, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
        .unwrap();
    assert_eq!(ours.dims(), &[2, 2, 6, 8]);
    assert!(max_abs_diff(&flat(&ours), &flat(&candle)) < 1e-12);
    let probe = Tensor::randn(0f64, 1.0, (2, 2, 6, 8), &dev).unwrap();
    let wt = w.as_tensor().clone();
    let bb = b.clone();
    let p = probe.clone();
    check_gradient(&x, &move |t| {
        (conv_transpose_2x2(t, &wt, &bb).unwrap() * &p)
            .unwrap()
            .sum_all()
            .unwrap()
    });
    let xt = x.as_tensor().clone();
    let p = probe.clone();
    check_gradient(&w, &move |t| {
        (conv_transpose_2x2(&xt, t, &b).unwrap() * &p)
            .unwrap()
            .sum_all()
            .unwrap()
    });
    // candle's own conv_transpose2d has a working CPU backward for both operands.
    let wt = w.as_tensor().clone();
    let p = probe.clone();
    check_gradient(&x, &move |t| {
        (t.conv_transpose2d(&wt, 0, 0, 2, 1).unwrap() * &p)
            .unwrap()
            .sum_all()
            .unwrap()
    });
    let xt = x.as_tensor().clone();
    check_gradient(&w, &move |t| {
        (xt.conv_transpose2d(t, 0, 0, 2, 1).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
    });
    assert!(conv_transpose_2x2(
        x.as_tensor(),
        &w.as_tensor().narrow(0, 0, 2).unwrap(),
        &Tensor::zeros(2, DType::F64, &dev).unwrap()
    )
    .is_err());
}

#[test]
fn mask_head_layers_match_the_torch_reference() {
    let raw = fixture();
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let mut map = HashMap::new();
    for name in st.names() {
        if name.starts_with("roi_heads.mask_head.") {
            let (shape, v) = get(&st, name);
            map.insert(name.to_string(), Tensor::from_vec(v, shape, &dev).unwrap());
        }
    }
    assert_eq!(map.len(), 12);
    let vb = VarBuilder::from_tensors(map, DType::F64, &dev);
    let head = MaskHead::new(4, 5, 4, 3, vb.pp("roi_heads").pp("mask_head")).unwrap();
    let (shape, v) = get(&st, "head.mask_in");
    let out = head
        .forward(&Tensor::from_vec(v, shape, &dev).unwrap())
        .unwrap();
    let (shape, want) = get(&st, "head.mask");
    assert_eq!(out.dims(), &shape[..]);
    let d = max_abs_diff(&flat(&out), &want);
    assert!(d < 1e-10, "mask logits differ by {d}");
    let bad = Tensor::zeros((1, 5, 14, 14), DType::F64, &dev).unwrap();
    assert!(head.forward(&bad).is_err());
}
