//! The detectron2 ResNet + FPN backbone: parity with an independent PyTorch implementation
//! (fixtures/rcnn/backbone_fpn*.safetensors, scripts/torch_reference_rcnn_backbone.py) in
//! f64, loaded by name; gradients (which tensors get one, finite differences); the pixel
//! input by hand values; the configuration; the R50-FPN's names and sizes.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use d3g_rcnn::backbone::{detectron2_pixel_affine, upsample_nearest_2x, STEM_WEIGHT_KEY};
use d3g_rcnn::weights::Detectron2LoadOptions;
use d3g_rcnn::{
    detectron2_pixels, load_detectron2, NormKind, RcnnBackbone, RcnnBackboneConfig, RcnnError,
};
use safetensors::SafeTensors;

use crate::fixtures::{self, flat, get, max_abs_diff};

pub fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/rcnn")
        .join(name)
}

/// A backbone of `cfg` in `dtype` on a fresh `VarMap` (candle's unseeded init).
pub fn build(cfg: &RcnnBackboneConfig, dtype: DType) -> (RcnnBackbone, VarMap) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, dtype, &Device::Cpu);
    (RcnnBackbone::new(cfg, vb).unwrap(), vm)
}

/// A fixture tensor as an f64 tensor.
fn tensor(st: &SafeTensors, name: &str) -> Tensor {
    let (shape, v) = get(st, name);
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Relative difference of `ours` against the fixture's `name`, after checking the shape.
fn rel_diff(st: &SafeTensors, name: &str, ours: &Tensor) -> f64 {
    let (shape, want) = get(st, name);
    assert_eq!(ours.dims(), &shape[..], "{name}: shape");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.1, "{name}: the reference is (nearly) zero");
    max_abs_diff(&flat(ours), &want) / scale
}

/// Builds `cfg` in f64, loads the fixture's weights by name (lenient: the file also holds
/// the input and the outputs) and checks that exactly those extra entries were unused.
fn load_fixture(cfg: &RcnnBackboneConfig, file: &str, outputs: &[&str]) -> RcnnBackbone {
    let (model, vm) = build(cfg, DType::F64);
    let opts = Detectron2LoadOptions {
        strict: false,
        ..Detectron2LoadOptions::detector(&[])
    };
    let report = load_detectron2(&vm, &fixture_path(file), &opts).unwrap();
    assert!(report.missing.is_empty(), "missing {:?}", report.missing);
    assert!(
        report.shape_mismatches.is_empty(),
        "{:?}",
        report.shape_mismatches
    );
    assert_eq!(report.loaded.len(), vm.data().lock().unwrap().len());
    let mut extra: Vec<String> = vec!["input".into()];
    extra.extend(outputs.iter().map(|s| s.to_string()));
    extra.sort();
    assert_eq!(report.unexpected, extra);
    model
}

fn levels(prefix: &str) -> Vec<String> {
    (2..=6).map(|l| format!("{prefix}p{l}")).collect()
}

#[test]
fn matches_pytorch_with_the_stride_in_the_1x1_conv_frozen_and_in_train_mode() {
    let bytes = fixtures::bytes("backbone_fpn.safetensors");
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut outputs = levels("");
    outputs.extend(levels("train."));
    let outputs: Vec<&str> = outputs.iter().map(String::as_str).collect();
    let x = tensor(&st, "input");
    assert_eq!(x.dims(), [1, 3, 64, 32]);

    let frozen = RcnnBackboneConfig {
        norm: NormKind::Frozen,
        ..RcnnBackboneConfig::tiny()
    };
    let model = load_fixture(&frozen, "backbone_fpn.safetensors", &outputs);
    let p = model.forward(&x, false).unwrap();
    assert_eq!(p.len(), 5);
    for (name, t) in levels("").iter().zip(&p) {
        let d = rel_diff(&st, name, t);
        assert!(d <= 1e-9, "{name}: relative difference {d:e}");
    }
    // Frozen norms ignore the train flag.
    let again = model.forward(&x, true).unwrap();
    assert_eq!(flat(&again[0]), flat(&p[0]));

    // The same tensors as trainable batch norm in train mode: batch statistics.
    let batch = RcnnBackboneConfig {
        norm: NormKind::Batch,
        freeze_at: 0,
        ..frozen.clone()
    };
    let model = load_fixture(&batch, "backbone_fpn.safetensors", &outputs);
    let p = model.forward(&x, true).unwrap();
    for (name, t) in levels("train.").iter().zip(&p) {
        let d = rel_diff(&st, name, t);
        assert!(d <= 1e-9, "{name}: relative difference {d:e}");
    }
}

#[test]
fn matches_pytorch_on_rgbd_with_the_stride_in_the_3x3_conv() {
    let bytes = fixtures::bytes("backbone_fpn_rgbd_3x3.safetensors");
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let names = levels("");
    let outputs: Vec<&str> = names.iter().map(String::as_str).collect();
    let cfg = RcnnBackboneConfig {
        input_channels: 4,
        stride_in_1x1: false,
        norm: NormKind::Frozen,
        ..RcnnBackboneConfig::tiny()
    };
    let model = load_fixture(&cfg, "backbone_fpn_rgbd_3x3.safetensors", &outputs);
    let x = tensor(&st, "input");
    let p = model.forward(&x, false).unwrap();
    for (name, t) in names.iter().zip(&p) {
        let d = rel_diff(&st, name, t);
        assert!(d <= 1e-9, "{name}: relative difference {d:e}");
    }
    // The other stride placement computes something else from the same weights.
    let other = load_fixture(
        &RcnnBackboneConfig {
            stride_in_1x1: true,
            ..cfg
        },
        "backbone_fpn_rgbd_3x3.safetensors",
        &outputs,
    );
    let q = other.forward(&x, false).unwrap();
    assert!(rel_diff(&st, "p2", &q[0]) > 1e-3);
}

#[test]
fn outputs_have_the_fpn_strides_and_channels() {
    let cfg = RcnnBackboneConfig::tiny();
    let (model, _vm) = build(&cfg, DType::F32);
    assert_eq!(model.strides(), [4, 8, 16, 32, 64]);
    assert_eq!(model.out_channels(), 4);
    let x = Tensor::randn(0f32, 1.0, (2, 3, 96, 64), &Device::Cpu).unwrap();
    let p = model.forward(&x, false).unwrap();
    let dims: Vec<Vec<usize>> = p.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(
        dims,
        [
            [2, 4, 24, 16],
            [2, 4, 12, 8],
            [2, 4, 6, 4],
            [2, 4, 3, 2],
            [2, 4, 2, 1]
        ]
    );
    // p6 is every other pixel of p5 (a 1×1 max pool with stride 2).
    let p5: Vec<f32> = p[3].flatten_all().unwrap().to_vec1().unwrap();
    let p6: Vec<f32> = p[4].flatten_all().unwrap().to_vec1().unwrap();
    for (i, v) in p6.iter().enumerate() {
        let (bc, y) = (i / 2, i % 2);
        assert_eq!(*v, p5[bc * 6 + 2 * y * 2]);
    }
    let c = model.bottom_up(&x, false).unwrap();
    let dims: Vec<Vec<usize>> = c.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(
        dims,
        [[2, 4, 24, 16], [2, 6, 12, 8], [2, 8, 6, 4], [2, 10, 3, 2]]
    );
}

#[test]
fn bad_inputs_are_errors() {
    let (model, _vm) = build(&RcnnBackboneConfig::tiny(), DType::F32);
    let dev = Device::Cpu;
    let odd = Tensor::zeros((1, 3, 48, 64), DType::F32, &dev).unwrap();
    let e = model.forward(&odd, false).unwrap_err();
    assert!(
        matches!(&e, RcnnError::Shape(m) if m.contains("multiples of 32") && m.contains("48×64")),
        "{e}"
    );
    let rgbd = Tensor::zeros((1, 4, 32, 32), DType::F32, &dev).unwrap();
    let e = model.forward(&rgbd, false).unwrap_err();
    assert!(
        matches!(&e, RcnnError::Shape(m) if m.contains("3 input planes")),
        "{e}"
    );
}

#[test]
fn pixel_input_is_detectron2s_bgr_mean_on_rgb_planes() {
    // ImageNet-normalised values of the pixels v = 1.0, 0.5, 0.0 (red, green, blue planes),
    // and a depth plane.
    let norm = |v: f64, c: usize| (v - [0.485, 0.456, 0.406][c]) / [0.229, 0.224, 0.225][c];
    let planes = [norm(1.0, 0), norm(0.5, 1), norm(0.0, 2), 0.7];
    let x = Tensor::from_vec(planes.to_vec(), (1, 4, 1, 1), &Device::Cpu).unwrap();
    let y = flat(&detectron2_pixels(&x).unwrap());
    let want = [255.0 - 103.53, 127.5 - 116.28, -123.675, 0.7];
    assert!(max_abs_diff(&y, &want) < 1e-12, "{y:?}");
    // In f32, over a batch of 3-plane images: one affine per plane.
    let x = Tensor::from_vec(
        [
            norm(0.2, 0) as f32,
            norm(0.2, 1) as f32,
            norm(0.2, 2) as f32,
        ]
        .repeat(2),
        (2, 3, 1, 1),
        &Device::Cpu,
    )
    .unwrap();
    let y = flat(&detectron2_pixels(&x).unwrap());
    let want = [51.0 - 103.53, 51.0 - 116.28, 51.0 - 123.675].repeat(2);
    assert!(max_abs_diff(&y, &want) < 1e-4, "{y:?}");
    let five = Tensor::zeros((1, 5, 2, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(detectron2_pixels(&five), Err(RcnnError::Shape(_))));
    assert_eq!(detectron2_pixel_affine(4).unwrap()[3], (1.0, 0.0));
}

#[test]
fn pixel_constants_are_the_loaders() {
    use d3g_data::preprocess::{IMAGENET_MEAN, IMAGENET_STD};
    use d3g_rcnn::backbone::pixels;
    for c in 0..3 {
        assert_eq!(pixels::IMAGENET_MEAN[c] as f32, IMAGENET_MEAN[c]);
        assert_eq!(pixels::IMAGENET_STD[c] as f32, IMAGENET_STD[c]);
    }
}

#[test]
fn nearest_upsampling_matches_candle_and_adds_its_gradient() {
    let dev = Device::Cpu;
    let x = Var::new(&[[[[1.0f64, 2.0, 3.0], [4.0, 5.0, 6.0]]]], &dev).unwrap();
    let up = upsample_nearest_2x(x.as_tensor()).unwrap();
    let candle = x.as_tensor().upsample_nearest2d(4, 6).unwrap();
    assert_eq!(flat(&up), flat(&candle));
    // x feeds the upsampling and a second term, as the FPN's `prev` feeds the next level and
    // its output convolution: both gradients must add up.
    let a = Tensor::arange(0.0f64, 24.0, &dev)
        .unwrap()
        .reshape((1, 1, 4, 6))
        .unwrap();
    let b = Tensor::new(&[[[[100.0f64, 200.0, 300.0], [400.0, 500.0, 600.0]]]], &dev).unwrap();
    let loss = ((up * &a).unwrap().sum_all().unwrap()
        + (x.as_tensor() * &b).unwrap().sum_all().unwrap())
    .unwrap();
    let g = loss.backward().unwrap();
    let gx = flat(g.get(x.as_tensor()).unwrap());
    let block = |i: usize, j: usize| {
        let at = |r: usize, c: usize| (r * 6 + c) as f64;
        at(2 * i, 2 * j) + at(2 * i, 2 * j + 1) + at(2 * i + 1, 2 * j) + at(2 * i + 1, 2 * j + 1)
    };
    let want: Vec<f64> = (0..2)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| block(i, j) + 100.0 * (3 * i + j + 1) as f64)
        .collect();
    assert_eq!(gx, want);
}

/// `Σ_l Σ p_l ⊙ r_l` with fixed random `r_l`.
fn weighted_sum(p: &[Tensor], r: &[Tensor]) -> Tensor {
    let mut loss = Tensor::zeros((), p[0].dtype(), p[0].device()).unwrap();
    for (a, b) in p.iter().zip(r) {
        loss = (loss + (a * b).unwrap().sum_all().unwrap()).unwrap();
    }
    loss
}

fn randn_like(p: &[Tensor]) -> Vec<Tensor> {
    p.iter().map(|t| t.randn_like(0.0, 1.0).unwrap()).collect()
}

fn is_running_stat(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// The variables of one train-mode step, by what they get: a non-zero gradient, a gradient
/// of zeros (a channel that the ReLUs happen to switch off everywhere), or no gradient.
#[derive(Debug, Default)]
struct Gradients {
    nonzero: Vec<String>,
    zero: Vec<String>,
    none: Vec<String>,
}

fn gradients(cfg: &RcnnBackboneConfig) -> Gradients {
    let (model, vm) = build(cfg, DType::F32);
    let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu).unwrap();
    let p = model.forward(&x, true).unwrap();
    let grads = weighted_sum(&p, &randn_like(&p)).backward().unwrap();
    let mut out = Gradients::default();
    for (name, var) in vm.data().lock().unwrap().iter() {
        let list = match grads.get(var.as_tensor()) {
            None => &mut out.none,
            Some(g)
                if g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0 =>
            {
                &mut out.nonzero
            }
            Some(_) => &mut out.zero,
        };
        list.push(name.clone());
    }
    out
}

#[test]
fn trainable_norm_with_nothing_frozen_trains_every_parameter() {
    // Train-mode batch norm centres every channel, so no channel is switched off everywhere.
    let g = gradients(&RcnnBackboneConfig::tiny());
    assert!(g.zero.is_empty(), "{:?}", g.zero);
    assert!(g.none.iter().all(|n| is_running_stat(n)), "{:?}", g.none);
    assert!(g.nonzero.iter().all(|n| !is_running_stat(n)));
    assert_eq!(g.nonzero.len() + g.none.len(), 5 + 15 + 3 * 20 + 16);
    for key in [
        STEM_WEIGHT_KEY,
        "backbone.bottom_up.stem.conv1.norm.weight",
        "backbone.bottom_up.res2.0.conv2.norm.bias",
        "backbone.bottom_up.res5.0.shortcut.weight",
        "backbone.fpn_output2.bias",
        "backbone.fpn_lateral5.weight",
    ] {
        assert!(g.nonzero.iter().any(|n| n == key), "{key}");
    }
}

#[test]
fn freeze_at_2_stops_the_stem_and_res2_and_freezes_their_norms() {
    let cfg = RcnnBackboneConfig {
        freeze_at: 2,
        ..RcnnBackboneConfig::tiny()
    };
    let g = gradients(&cfg);
    let frozen = |n: &String| {
        n.starts_with("backbone.bottom_up.stem.") || n.starts_with("backbone.bottom_up.res2.")
    };
    assert!(!g.nonzero.iter().chain(&g.zero).any(frozen), "{g:?}");
    assert_eq!(g.none.iter().filter(|n| frozen(n)).count(), 5 + 15);
    assert!(
        g.none.iter().all(|n| frozen(n) || is_running_stat(n)),
        "{g:?}"
    );
    assert!(g
        .nonzero
        .iter()
        .any(|n| n == "backbone.bottom_up.res3.0.conv1.weight"));
    assert!(g
        .nonzero
        .iter()
        .any(|n| n == "backbone.bottom_up.res3.0.conv1.norm.weight"));

    // detectron2 turns the frozen parts' norms into frozen ones: their statistics stay put
    // in train mode, while res3's move.
    let (model, vm) = build(&cfg, DType::F32);
    let value = |name: &str| flat(vm.data().lock().unwrap()[name].as_tensor());
    let stem = "backbone.bottom_up.stem.conv1.norm.running_mean";
    let res2 = "backbone.bottom_up.res2.0.conv3.norm.running_var";
    let res3 = "backbone.bottom_up.res3.0.conv1.norm.running_mean";
    let before = [value(stem), value(res2), value(res3)];
    let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu).unwrap();
    model.forward(&x, true).unwrap();
    assert_eq!(value(stem), before[0]);
    assert_eq!(value(res2), before[1]);
    assert_ne!(value(res3), before[2]);
}

#[test]
fn frozen_norm_tensors_never_get_a_gradient() {
    let cfg = RcnnBackboneConfig {
        norm: NormKind::Frozen,
        freeze_at: 0,
        ..RcnnBackboneConfig::tiny()
    };
    let g = gradients(&cfg);
    // Every norm tensor, none of the convolutions.
    assert!(g.none.iter().all(|n| n.contains(".norm.")), "{:?}", g.none);
    assert_eq!(g.none.len(), 4 * (1 + 4 * 3 + 3));
    for key in [STEM_WEIGHT_KEY, "backbone.bottom_up.res3.0.conv2.weight"] {
        assert!(g.nonzero.iter().chain(&g.zero).any(|n| n == key), "{key}");
    }
}

/// Sets every norm of `vm` to random statistics and affine parameters (bias 0 and inputs
/// that are exactly zero after a ReLU would put pre-activations exactly on ReLU's kink,
/// where finite differences see one side only).
fn randomise_norms(vm: &VarMap) {
    for (name, var) in vm.data().lock().unwrap().iter() {
        let t = var.as_tensor();
        let value = if name.ends_with("running_var") || name.ends_with("norm.weight") {
            (t.rand_like(0.0, 1.0).unwrap() + 0.5).unwrap()
        } else if name.ends_with("running_mean") || name.ends_with("norm.bias") {
            t.randn_like(0.0, 0.3).unwrap()
        } else {
            continue;
        };
        var.set(&value).unwrap();
    }
}

#[test]
fn gradients_match_finite_differences() {
    let cfg = RcnnBackboneConfig {
        freeze_at: 0,
        ..RcnnBackboneConfig::tiny()
    };
    let (model, vm) = build(&cfg, DType::F64);
    randomise_norms(&vm);
    let x = Tensor::randn(0f64, 1.0, (1, 3, 64, 32), &Device::Cpu).unwrap();
    let p = model.forward(&x, false).unwrap();
    let r = randn_like(&p);
    let loss = || {
        let p = model.forward(&x, false).unwrap();
        weighted_sum(&p, &r).to_scalar::<f64>().unwrap()
    };
    let grads = weighted_sum(&p, &r).backward().unwrap();
    let vars: Vec<(String, Var)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(n, _)| !is_running_stat(n))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    // The derivative along one random direction: over all parameters at once, then over
    // each tensor alone.
    let dirs: Vec<Tensor> = vars
        .iter()
        .map(|(_, v)| v.as_tensor().randn_like(0.0, 1.0).unwrap())
        .collect();
    let mut subsets: Vec<Vec<usize>> = vec![(0..vars.len()).collect()];
    subsets.extend((0..vars.len()).map(|i| vec![i]));
    let eps = 1e-6;
    let mut bad = Vec::new();
    for subset in &subsets {
        let analytic: f64 = subset
            .iter()
            .map(|&i| {
                let g = grads.get(vars[i].1.as_tensor()).unwrap();
                (g * &dirs[i])
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            })
            .sum();
        let originals: Vec<Tensor> = subset
            .iter()
            .map(|&i| vars[i].1.as_tensor().copy().unwrap())
            .collect();
        let at = |sign: f64| {
            for (&i, o) in subset.iter().zip(&originals) {
                let moved = (o + (&dirs[i] * (sign * eps)).unwrap()).unwrap();
                vars[i].1.set(&moved).unwrap();
            }
            loss()
        };
        let numeric = (at(1.0) - at(-1.0)) / (2.0 * eps);
        for (&i, o) in subset.iter().zip(&originals) {
            vars[i].1.set(o).unwrap();
        }
        if (numeric - analytic).abs() > 1e-5 * analytic.abs().max(1.0) {
            let names: Vec<&str> = subset.iter().map(|&i| vars[i].0.as_str()).collect();
            let names = if names.len() > 1 { vec!["all"] } else { names };
            bad.push(format!("{names:?}: analytic {analytic}, numeric {numeric}"));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

#[test]
fn presets_validate_and_round_trip_through_json() {
    for cfg in [
        RcnnBackboneConfig::r50_fpn(),
        RcnnBackboneConfig::small(),
        RcnnBackboneConfig::tiny(),
    ] {
        cfg.validate().unwrap();
        let text = serde_json::to_string(&cfg).unwrap();
        let back: RcnnBackboneConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }
    let r50 = RcnnBackboneConfig::r50_fpn();
    assert_eq!(
        (r50.norm, r50.freeze_at, r50.stride_in_1x1, r50.fpn_channels),
        (NormKind::Frozen, 2, true, 256)
    );
    let small = RcnnBackboneConfig::small();
    assert_eq!((small.norm, small.freeze_at), (NormKind::Batch, 0));
    let mut value = serde_json::to_value(RcnnBackboneConfig::tiny()).unwrap();
    value["dilation"] = 2.into();
    let e = serde_json::from_value::<RcnnBackboneConfig>(value)
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown field `dilation`"), "{e}");
}

#[test]
fn invalid_configs_name_the_field() {
    let cases: Vec<(RcnnBackboneConfig, &str)> = vec![
        (
            RcnnBackboneConfig {
                input_channels: 5,
                ..RcnnBackboneConfig::tiny()
            },
            "backbone.input_channels",
        ),
        (
            RcnnBackboneConfig {
                blocks: [1, 0, 1, 1],
                ..RcnnBackboneConfig::tiny()
            },
            "backbone.blocks[1]",
        ),
        (
            RcnnBackboneConfig {
                out_channels: [4, 6, 8, 0],
                ..RcnnBackboneConfig::tiny()
            },
            "backbone.out_channels[3]",
        ),
        (
            RcnnBackboneConfig {
                freeze_at: 6,
                ..RcnnBackboneConfig::tiny()
            },
            "backbone.freeze_at",
        ),
        (
            RcnnBackboneConfig {
                fpn_channels: 0,
                ..RcnnBackboneConfig::tiny()
            },
            "backbone.fpn_channels",
        ),
    ];
    for (cfg, field) in cases {
        match cfg.validate() {
            Err(RcnnError::Config { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        assert!(RcnnBackbone::new(&cfg, vb).is_err());
    }
}

/// A `VarBuilder` backend that records every requested name and shape and hands out
/// broadcast zeros (no memory per parameter).
struct Recorder(Arc<Mutex<BTreeMap<String, Vec<usize>>>>);

impl SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0
            .lock()
            .unwrap()
            .insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name}: no shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        false
    }
}

#[test]
fn r50_fpn_has_detectron2s_names_and_sizes() {
    let names = Arc::new(Mutex::new(BTreeMap::new()));
    let vb = VarBuilder::from_backend(Box::new(Recorder(names.clone())), DType::F32, Device::Cpu);
    RcnnBackbone::new(&RcnnBackboneConfig::r50_fpn(), vb).unwrap();
    let names = names.lock().unwrap();
    // 5 stem tensors, 15 per block (3 convs + norms) for 16 blocks, 5 per shortcut for 4
    // stages, 16 FPN tensors.
    assert_eq!(names.len(), 5 + 16 * 15 + 4 * 5 + 16);
    let shape = |k: &str| names.get(k).unwrap_or_else(|| panic!("{k}")).clone();
    assert_eq!(shape("backbone.bottom_up.stem.conv1.weight"), [64, 3, 7, 7]);
    assert_eq!(
        shape("backbone.bottom_up.res2.0.shortcut.weight"),
        [256, 64, 1, 1]
    );
    assert_eq!(
        shape("backbone.bottom_up.res3.0.conv1.weight"),
        [128, 256, 1, 1]
    );
    assert_eq!(
        shape("backbone.bottom_up.res4.5.conv2.weight"),
        [256, 256, 3, 3]
    );
    assert_eq!(
        shape("backbone.bottom_up.res5.2.conv3.norm.running_var"),
        [2048]
    );
    assert_eq!(shape("backbone.fpn_lateral5.weight"), [256, 2048, 1, 1]);
    assert_eq!(shape("backbone.fpn_output3.bias"), [256]);
    assert!(!names.contains_key("backbone.bottom_up.res3.1.shortcut.weight"));
    let count = |pred: &dyn Fn(&str) -> bool| -> usize {
        names
            .iter()
            .filter(|(k, _)| pred(k))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    };
    // torchvision's ResNet-50 without `fc` (25,557,032 − 2,049,000), the same layers; the
    // running statistics add as many values as the norms' weights and biases.
    let bottom_up = |k: &str| k.starts_with("backbone.bottom_up.");
    assert_eq!(count(&|k| bottom_up(k) && !is_running_stat(k)), 23_508_032);
    assert_eq!(count(&|k| bottom_up(k) && is_running_stat(k)), 53_120);
    // FPN: laterals 256·(256 + 512 + 1024 + 2048) + biases, outputs 4·(256·256·9 + 256).
    assert_eq!(count(&|k| !bottom_up(k)), 984_064 + 2_360_320);
}
