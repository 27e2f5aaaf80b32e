//! RGB-D models: only the stem convolution takes a fourth plane; with its depth weights at
//! zero the model computes exactly what the RGB model with the same weights computes; an RGB
//! checkpoint widens into an RGB-D stem (depth weights zero) and is an error when strict.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::backbone::zero_extra_input_planes;
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::weights::{load_into, save, LoadOptions};
use d3g_testkit::tensor::max_abs_diff;

fn build(cfg: &D3gConfig) -> (VarMap, D3g) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (vm.clone(), D3g::new(cfg, vb).expect("model builds"))
}

fn var(vm: &VarMap, key: &str) -> candle_core::Var {
    vm.data().lock().unwrap()[key].clone()
}

#[test]
fn only_the_stem_changes_and_zero_depth_weights_reproduce_the_rgb_model() {
    let rgb_cfg = D3gConfig::tiny();
    let rgbd_cfg = D3gConfig::tiny().with_input_channels(4);
    assert_eq!(rgbd_cfg.input_channels(), 4);
    let (rgb_vm, rgb) = build(&rgb_cfg);
    let (rgbd_vm, rgbd) = build(&rgbd_cfg);
    let key = rgbd_cfg.stem_weight_key();
    assert_eq!(key, "backbone.0.body.stem.conv.weight");
    assert_eq!(
        D3gConfig::detr_r50_rgbd().stem_weight_key(),
        "backbone.0.body.conv1.weight"
    );
    // Same keys; only the stem's shape differs.
    let (a, b) = (
        rgb_vm.data().lock().unwrap(),
        rgbd_vm.data().lock().unwrap(),
    );
    assert_eq!(
        a.keys().collect::<std::collections::BTreeSet<_>>(),
        b.keys().collect()
    );
    for (k, v) in a.iter() {
        let w = &b[k];
        if k == &key {
            assert_eq!((v.dims()[1], w.dims()[1]), (3, 4));
        } else {
            assert_eq!(v.dims(), w.dims(), "{k}");
        }
    }
    drop((a, b));
    // RGB-D weights = RGB weights, depth plane zero.
    for (k, v) in rgb_vm.data().lock().unwrap().iter() {
        if k != &key {
            var(&rgbd_vm, k).set(v.as_tensor()).unwrap();
        }
    }
    let stem = var(&rgbd_vm, &key);
    let rgb_stem = var(&rgb_vm, &key);
    let noise = Tensor::randn(0f32, 1.0, stem.dims(), &Device::Cpu).unwrap();
    stem.set(&Tensor::cat(&[rgb_stem.as_tensor(), &noise.narrow(1, 3, 1).unwrap()], 1).unwrap())
        .unwrap();
    zero_extra_input_planes(&stem).unwrap();
    let planes = stem.as_tensor().narrow(1, 3, 1).unwrap();
    assert_eq!(
        planes
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );

    let image = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu).unwrap();
    let depth = Tensor::randn(0f32, 1.0, (2, 1, 64, 64), &Device::Cpu).unwrap();
    let with_depth = Tensor::cat(&[&image, &depth], 1).unwrap();
    let want = rgb.forward(&image, ForwardOptions::inference()).unwrap();
    let got = rgbd
        .forward(&with_depth, ForwardOptions::inference())
        .unwrap();
    assert_eq!(
        max_abs_diff(&want.detr.pred_logits, &got.detr.pred_logits),
        0.0
    );
    assert_eq!(
        max_abs_diff(&want.detr.pred_boxes, &got.detr.pred_boxes),
        0.0
    );
    // A 3-plane input is an error for the RGB-D model, not a silent misuse.
    assert!(rgbd.forward(&image, ForwardOptions::inference()).is_err());
}

#[test]
fn five_input_planes_are_refused() {
    let cfg = D3gConfig::tiny().with_input_channels(5);
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("input_channels") && err.contains('5'), "{err}");
}

#[test]
fn an_rgb_checkpoint_widens_into_an_rgbd_stem() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("rgb.safetensors");
    let (rgb_vm, _) = build(&D3gConfig::tiny());
    save(&rgb_vm, &path).unwrap();
    let cfg = D3gConfig::tiny().with_input_channels(4);
    let key = cfg.stem_weight_key();

    let (strict_vm, _) = build(&cfg);
    let err = load_into(&strict_vm, &path, &LoadOptions::strict())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&key) && err.contains("shape mismatch"),
        "{err}"
    );

    let (vm, _) = build(&cfg);
    let report = load_into(&vm, &path, &LoadOptions::detector_from_coco()).unwrap();
    assert_eq!(report.widened, vec![key.clone()]);
    let stem = var(&vm, &key);
    let rgb = var(&rgb_vm, &key);
    let first = stem.as_tensor().narrow(1, 0, 3).unwrap();
    assert_eq!(max_abs_diff(&first, rgb.as_tensor()), 0.0);
    let depth = stem
        .as_tensor()
        .narrow(1, 3, 1)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert_eq!(depth.to_scalar::<f32>().unwrap(), 0.0);
}
