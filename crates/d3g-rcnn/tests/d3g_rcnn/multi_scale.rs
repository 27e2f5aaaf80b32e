//! Multi-scale ROIAlign: torchvision fixtures (output, feature gradients, level indices), the
//! level formula by hand, the scales, single-level agreement and errors.

use candle_core::{DType, Device, Tensor, Var};
use d3g_rcnn::{
    infer_scale, multi_scale_roi_align, roi_align, LevelMapper, MultiScaleRoiAlign, RcnnError,
    RoiAlignConfig,
};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, flat, get, has, max_abs_diff};

#[test]
fn matches_torchvision_forward_gradients_and_levels() {
    let raw = bytes("multi_scale.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let mut n = 0;
    while has(&st, &format!("ms.{n}.rois")) {
        let key = |k: &str| format!("ms.{n}.{k}");
        let mut feats = Vec::new();
        while has(&st, &key(&format!("feat.{}", feats.len()))) {
            let (shape, v) = get(&st, &key(&format!("feat.{}", feats.len())));
            feats.push(Var::from_tensor(&Tensor::from_vec(v, shape, &dev).unwrap()).unwrap());
        }
        let (rshape, rois) = get(&st, &key("rois"));
        let rows: Vec<[f64; 5]> = rois
            .chunks_exact(5)
            .map(|r| [r[0], r[1], r[2], r[3], r[4]])
            .collect();
        let (_, shapes) = get(&st, &key("image_shapes"));
        let shapes: Vec<(usize, usize)> = shapes
            .chunks_exact(2)
            .map(|s| (s[0] as usize, s[1] as usize))
            .collect();
        let p = get(&st, &key("params")).1;
        let sizes: Vec<(usize, usize)> = feats
            .iter()
            .map(|f| f.dims4().unwrap())
            .map(|d| (d.2, d.3))
            .collect();
        let pooler = MultiScaleRoiAlign::new(
            &sizes,
            &shapes,
            (p[0] as usize, p[1] as usize),
            p[2] as i64,
            p[3],
        )
        .unwrap();
        let levels: Vec<f64> = pooler
            .levels(&rows)
            .unwrap()
            .into_iter()
            .map(|l| l as f64)
            .collect();
        assert_eq!(levels, get(&st, &key("levels")).1, "case {n}: levels");
        let tensors: Vec<Tensor> = feats.iter().map(|f| f.as_tensor().clone()).collect();
        let r = Tensor::from_vec(rois, rshape, &dev).unwrap();
        let out = pooler.forward(&tensors, &r).unwrap();
        let (oshape, want) = get(&st, &key("out"));
        assert_eq!(out.dims(), &oshape[..], "case {n}");
        let d = max_abs_diff(&flat(&out), &want);
        assert!(d <= 1e-10, "case {n}: forward differs by {d}");
        let go = Tensor::from_vec(get(&st, &key("grad_out")).1, oshape, &dev).unwrap();
        let grads = (out * go).unwrap().sum_all().unwrap().backward().unwrap();
        for (l, f) in feats.iter().enumerate() {
            let g = grads.get(f.as_tensor()).expect("gradient of a level");
            let d = max_abs_diff(&flat(g), &get(&st, &key(&format!("grad_feat.{l}"))).1);
            assert!(d <= 1e-10, "case {n} level {l}: gradient differs by {d}");
        }
        n += 1;
    }
    assert_eq!(n, 2);
}

#[test]
fn level_formula_by_hand() {
    // p2-p5: k = clamp(floor(4 + log2(sqrt(area) / 224) + 1e-6), 2, 5), index k - 2.
    let m = LevelMapper::new(2, 5);
    let cases: [([f64; 4], usize); 9] = [
        ([0.0, 0.0, 10.0, 10.0], 0),     // 4 + log2(10/224) = -0.49: clamped to 2
        ([0.0, 0.0, 0.0, 50.0], 0),      // zero area: -inf, clamped to 2
        ([0.0, 0.0, 111.9, 112.0], 0),   // just under 112: 2.99…
        ([0.0, 0.0, 112.0, 112.0], 1),   // 112 = 224/2: exactly 3
        ([10.0, 10.0, 234.0, 234.0], 2), // 224: exactly 4
        ([0.0, 0.0, 447.0, 448.0], 2),   // 4.998…
        ([0.0, 0.0, 448.0, 448.0], 3),   // exactly 5
        ([0.0, 0.0, 2000.0, 2000.0], 3), // 7.16: clamped to 5
        ([0.0, 0.0, 56.0, 896.0], 2),    // sqrt(56·896) = 224: 4, not by the longer side
    ];
    for (b, want) in cases {
        assert_eq!(m.level_index(b).unwrap(), want, "{b:?}");
    }
    // The eps: sqrt(area) one part in 1e7 under 224 still maps to 4.
    let s = 224.0 * (1.0 - 1e-7);
    assert_eq!(m.raw_level([0.0, 0.0, s, s]).unwrap(), 4.0);
    let s = 224.0 * (1.0 - 1e-5);
    assert_eq!(m.raw_level([0.0, 0.0, s, s]).unwrap(), 3.0);
    assert!(m.level_index([5.0, 0.0, 4.0, 3.0]).is_err());
    assert!(m.level_index([0.0, f64::NAN, 4.0, 3.0]).is_err());
}

#[test]
fn scales_are_rounded_powers_of_two() {
    assert_eq!(infer_scale(128, 512).unwrap(), 0.25);
    assert_eq!(infer_scale(15, 64).unwrap(), 0.25); // 0.234
    assert_eq!(infer_scale(7, 32).unwrap(), 0.25);
    assert_eq!(infer_scale(3, 32).unwrap(), 0.125); // 0.094: log2 = -3.4
    assert_eq!(infer_scale(64, 32).unwrap(), 2.0);
    assert!(infer_scale(0, 32).is_err());
    // An R50-FPN on 512×512: p2-p5 have scales 1/4 … 1/32, levels 2-5.
    let p = MultiScaleRoiAlign::new(
        &[(128, 128), (64, 64), (32, 32), (16, 16)],
        &[(512, 512), (480, 512)],
        (7, 7),
        2,
        224.0,
    )
    .unwrap();
    assert_eq!(p.scales, vec![0.25, 0.125, 0.0625, 0.03125]);
    assert_eq!((p.mapper.k_min, p.mapper.k_max), (2, 5));
}

#[test]
fn one_level_is_plain_roi_align_and_errors_are_errors() {
    let dev = Device::Cpu;
    let x = Tensor::arange(0f64, 2.0 * 3.0 * 8.0 * 8.0, &dev)
        .unwrap()
        .reshape((2, 3, 8, 8))
        .unwrap()
        .sin()
        .unwrap();
    let rois = Tensor::new(
        &[
            [0f64, 1.0, 2.0, 20.0, 25.0],
            [1.0, 0.0, 0.0, 31.0, 31.0],
            [0.0, 5.0, 5.0, 300.0, 300.0],
        ],
        &dev,
    )
    .unwrap();
    let out =
        multi_scale_roi_align(std::slice::from_ref(&x), &rois, &[(32, 32)], (3, 3), 2).unwrap();
    let cfg = RoiAlignConfig {
        output_size: (3, 3),
        spatial_scale: 0.25,
        sampling_ratio: 2,
        aligned: false,
    };
    let want = roi_align(&x, &rois, &cfg).unwrap();
    assert_eq!(flat(&out), flat(&want));
    // No ROI: an empty output.
    let none = Tensor::zeros((0, 5), DType::F64, &dev).unwrap();
    let y = x.avg_pool2d(2).unwrap();
    let out =
        multi_scale_roi_align(&[x.clone(), y.clone()], &none, &[(32, 32)], (7, 7), 2).unwrap();
    assert_eq!(out.dims(), &[0, 3, 7, 7]);
    // Errors.
    let two = [x.clone(), y.clone()];
    assert!(matches!(
        multi_scale_roi_align(&two, &rois, &[], (7, 7), 2),
        Err(RcnnError::Param(_))
    ));
    assert!(matches!(
        multi_scale_roi_align(&[x.clone(), x.clone()], &rois, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::Param(_))
    )); // the same scale twice
    assert!(matches!(
        multi_scale_roi_align(&[], &rois, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::Param(_))
    ));
    let bad = Tensor::new(
        &[[0f64, 1.0, 2.0, 20.0, 25.0], [0.0, 9.0, 0.0, 3.0, 31.0]],
        &dev,
    )
    .unwrap();
    assert!(matches!(
        multi_scale_roi_align(&two, &bad, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::BadRoi { index: 1, .. })
    ));
    let bad = Tensor::new(
        &[[0f64, 1.0, 2.0, 20.0, 25.0], [2.0, 0.0, 0.0, 3.0, 3.0]],
        &dev,
    )
    .unwrap();
    assert!(matches!(
        multi_scale_roi_align(&two, &bad, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::BadRoi { index: 1, .. })
    )); // batch index 2 of 2 images, reported at its input row
    let c2 = y.narrow(1, 0, 2).unwrap();
    assert!(matches!(
        multi_scale_roi_align(&[x.clone(), c2], &rois, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::Shape(_))
    ));
    let f32y = y.to_dtype(DType::F32).unwrap();
    assert!(matches!(
        multi_scale_roi_align(&[x.clone(), f32y], &rois, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::Shape(_))
    ));
    assert!(matches!(
        multi_scale_roi_align(&two, &x, &[(32, 32)], (7, 7), 2),
        Err(RcnnError::Shape(_))
    ));
    let p = MultiScaleRoiAlign::new(&[(8, 8), (4, 4)], &[(32, 32)], (7, 7), 2, 224.0).unwrap();
    assert!(matches!(
        p.forward(std::slice::from_ref(&x), &rois),
        Err(RcnnError::LengthMismatch { .. })
    ));
    assert!(MultiScaleRoiAlign::new(&[(8, 8)], &[(32, 32)], (0, 7), 2, 224.0).is_err());
    assert!(MultiScaleRoiAlign::new(&[(8, 8)], &[(32, 32)], (7, 7), 2, 0.0).is_err());
}
