//! ROIAlign: torchvision fixtures (output and feature gradient), finite differences and
//! hand-computed cases.

use candle_core::{DType, Device, Tensor, Var};
use d3g_rcnn::{roi_align, roi_align_rows, RcnnError, RoiAlignConfig};
use safetensors::{Dtype, SafeTensors};

use crate::fixtures::{bytes, dtype, flat, get, has, max_abs_diff};

#[test]
fn matches_torchvision_forward_and_gradient() {
    let raw = bytes("roi_align.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let mut n = 0;
    while has(&st, &format!("ra.{n}.input")) {
        let key = |k: &str| format!("ra.{n}.{k}");
        let is_f64 = dtype(&st, &key("input")) == Dtype::F64;
        let (dt, tol) = if is_f64 {
            (DType::F64, 1e-10)
        } else {
            (DType::F32, 1e-5)
        };
        let (shape, x) = get(&st, &key("input"));
        let (rshape, rois) = get(&st, &key("rois"));
        let p = get(&st, &key("params")).1;
        let cfg = RoiAlignConfig {
            output_size: (p[0] as usize, p[1] as usize),
            spatial_scale: p[2],
            sampling_ratio: p[3] as i64,
            aligned: p[4] != 0.0,
        };
        let x = Var::from_tensor(
            &Tensor::from_vec(x, shape, &dev)
                .unwrap()
                .to_dtype(dt)
                .unwrap(),
        )
        .unwrap();
        let r = Tensor::from_vec(rois, rshape, &dev)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        let out = roi_align(x.as_tensor(), &r, &cfg).unwrap();
        let (oshape, want) = get(&st, &key("out"));
        assert_eq!(out.dims(), &oshape[..], "case {n}");
        let d = max_abs_diff(&flat(&out), &want);
        assert!(d <= tol, "case {n}: forward differs by {d}");
        let (_, go) = get(&st, &key("grad_out"));
        let go = Tensor::from_vec(go, oshape, &dev)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        let grads = (out * go).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = grads.get(x.as_tensor()).expect("gradient of the input");
        let d = max_abs_diff(&flat(gx), &get(&st, &key("grad_input")).1);
        assert!(d <= tol, "case {n}: input gradient differs by {d}");
        n += 1;
    }
    assert_eq!(n, 8);
}

/// A deterministic pseudo-random f64 in (-1, 1).
fn noise(i: usize) -> f64 {
    let v = (i as f64 * 12.9898 + 78.233).sin() * 43758.5453;
    2.0 * (v - v.floor()) - 1.0
}

#[test]
fn feature_gradient_matches_finite_differences() {
    let dev = Device::Cpu;
    let (n, c, h, w) = (2, 2, 5, 6);
    let x0: Vec<f64> = (0..n * c * h * w).map(noise).collect();
    let rois = [
        [0.0, 0.3, 0.2, 4.1, 3.7],
        [1.0, -1.5, 1.0, 7.0, 6.5],
        [1.0, 2.2, 2.9, 2.3, 3.0],
    ];
    for (aligned, sr) in [(true, 0), (false, 2)] {
        let cfg = RoiAlignConfig {
            output_size: (3, 4),
            spatial_scale: 0.9,
            sampling_ratio: sr,
            aligned,
        };
        let go: Vec<f64> = (0..rois.len() * c * 12).map(|i| noise(i + 1000)).collect();
        let go_t = Tensor::from_vec(go.clone(), (rois.len(), c, 3, 4), &dev).unwrap();
        let loss = |x: &[f64]| -> f64 {
            let t = Tensor::from_vec(x.to_vec(), (n, c, h, w), &dev).unwrap();
            let o = roi_align_rows(&t, &rois, &cfg).unwrap();
            flat(&o).iter().zip(&go).map(|(a, b)| a * b).sum()
        };
        let x =
            Var::from_tensor(&Tensor::from_vec(x0.clone(), (n, c, h, w), &dev).unwrap()).unwrap();
        let o = roi_align_rows(x.as_tensor(), &rois, &cfg).unwrap();
        let g = flat(
            (o * &go_t)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
                .get(x.as_tensor())
                .unwrap(),
        );
        let eps = 1e-6;
        for i in 0..x0.len() {
            let mut p = x0.clone();
            p[i] += eps;
            let mut m = x0.clone();
            m[i] -= eps;
            let fd = (loss(&p) - loss(&m)) / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() <= 1e-8,
                "aligned {aligned}, element {i}: {fd} vs {}",
                g[i]
            );
        }
    }
}

#[test]
fn hand_computed_bins() {
    let dev = Device::Cpu;
    // A 1×1×2×3 map [[0, 1, 2], [3, 4, 5]] (value = 3y + x at pixel (y, x)).
    let x = Tensor::from_vec(
        (0..6).map(|v| v as f64).collect::<Vec<_>>(),
        (1, 1, 2, 3),
        &dev,
    )
    .unwrap();
    // aligned, one bin, one sample at the ROI's centre: ROI [0.5, 0.5, 2.5, 1.5] becomes
    // [0, 0, 2, 1] in pixel centres, the sample at (x, y) = (1, 0.5): 3·0.5 + 1 = 2.5.
    let cfg = RoiAlignConfig {
        output_size: (1, 1),
        spatial_scale: 1.0,
        sampling_ratio: 1,
        aligned: true,
    };
    let o = roi_align_rows(&x, &[[0.0, 0.5, 0.5, 2.5, 1.5]], &cfg).unwrap();
    assert!((flat(&o)[0] - 2.5).abs() < 1e-12);
    // 2 samples per axis at x ∈ {0.5, 1.5}, y ∈ {0.25, 0.75}: the map is linear, so the mean
    // is the value at the centre, 2.5.
    let cfg2 = RoiAlignConfig {
        sampling_ratio: 2,
        ..cfg
    };
    let o = roi_align_rows(&x, &[[0.0, 0.5, 0.5, 2.5, 1.5]], &cfg2).unwrap();
    assert!((flat(&o)[0] - 2.5).abs() < 1e-12);
    // Past the last row and column (but within H, W): unaligned, [2, 1, 2.2, 1.2] is raised
    // to 1×1, its sample at (x, y) = (2.5, 1.5) is clamped to pixel (1, 2) = 5.
    let o = roi_align_rows(
        &x,
        &[[0.0, 2.0, 1.0, 2.2, 1.2]],
        &RoiAlignConfig {
            aligned: false,
            ..cfg
        },
    )
    .unwrap();
    assert!((flat(&o)[0] - 5.0).abs() < 1e-12, "{:?}", flat(&o));
    // Negative coordinates in [-1, 0) are clamped to 0: unaligned, [-0.9, -0.9, -0.7, -0.7]
    // is raised to 1×1, its sample at (-0.4, -0.4) reads pixel (0, 0) = 0; [0.5, 0.5, 0.6,
    // 0.6] samples (1.0, 1.0) = 4.
    let un = RoiAlignConfig {
        aligned: false,
        ..cfg
    };
    let o = roi_align_rows(
        &x,
        &[[0.0, -0.9, -0.9, -0.7, -0.7], [0.0, 0.5, 0.5, 0.6, 0.6]],
        &un,
    )
    .unwrap();
    assert!(
        (flat(&o)[0] - 0.0).abs() < 1e-12 && (flat(&o)[1] - 4.0).abs() < 1e-12,
        "{:?}",
        flat(&o)
    );
    // Out of range (y < -1): 0. And just past H (y = 2.4 > 2): 0.
    let o = roi_align_rows(&x, &[[0.0, 0.0, -3.0, 1.0, -2.0]], &un).unwrap();
    assert_eq!(flat(&o), vec![0.0]);
    let o = roi_align_rows(&x, &[[0.0, 0.5, 1.9, 0.6, 2.0]], &un).unwrap();
    assert_eq!(flat(&o), vec![0.0]);
    // No ROIs.
    let o = roi_align_rows(&x, &[], &un).unwrap();
    assert_eq!(o.dims(), &[0, 1, 1, 1]);
}

#[test]
fn f32_input_keeps_its_dtype_and_errors_are_errors() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 2, 4, 4), DType::F32, &dev).unwrap();
    let cfg = RoiAlignConfig::v2_7x7(0.25);
    let r = Tensor::new(&[[0f32, 1.0, 1.0, 9.0, 9.0]], &dev).unwrap();
    let o = roi_align(&x, &r, &cfg).unwrap();
    assert_eq!((o.dtype(), o.dims()), (DType::F32, &[1, 2, 7, 7][..]));
    let bad_batch = [[1.0, 0.0, 0.0, 1.0, 1.0]];
    assert!(matches!(
        roi_align_rows(&x, &bad_batch, &cfg),
        Err(RcnnError::BadRoi { index: 0, .. })
    ));
    let frac = [[0.5, 0.0, 0.0, 1.0, 1.0]];
    assert!(matches!(
        roi_align_rows(&x, &frac, &cfg),
        Err(RcnnError::BadRoi { .. })
    ));
    let nan = [[0.0, f64::NAN, 0.0, 1.0, 1.0]];
    assert!(matches!(
        roi_align_rows(&x, &nan, &cfg),
        Err(RcnnError::BadRoi { .. })
    ));
    let r4 = Tensor::zeros((1, 4), DType::F32, &dev).unwrap();
    assert!(matches!(roi_align(&x, &r4, &cfg), Err(RcnnError::Shape(_))));
    let x3 = Tensor::zeros((2, 4, 4), DType::F32, &dev).unwrap();
    assert!(matches!(
        roi_align_rows(&x3, &[], &cfg),
        Err(RcnnError::Shape(_))
    ));
    let zero = RoiAlignConfig {
        output_size: (0, 7),
        ..cfg
    };
    assert!(matches!(
        roi_align_rows(&x, &[], &zero),
        Err(RcnnError::Param(_))
    ));
}
