//! Backbones: torchvision key names and parameter counts, output shapes and strides of every
//! kind, gradient flow and batch-norm modes.

use d3g_model::isa;
use std::collections::{BTreeMap, BTreeSet};

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::backbone::{Backbone, BackboneConfig, BackboneKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn build(kind: BackboneKind, stride16: bool, frozen_bn: bool) -> Result<(VarMap, Backbone)> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let cfg = BackboneConfig {
        kind,
        stride16,
        frozen_bn,
        input_channels: 3,
        small_stride: None,
    };
    let bb = Backbone::new(&cfg, vb.pp("backbone").pp(0).pp("body"))?;
    Ok((map, bb))
}

fn keys(map: &VarMap) -> BTreeSet<String> {
    map.data().lock().unwrap().keys().cloned().collect()
}

/// Parameters in the PyTorch sense: everything but the batch-norm running statistics.
fn param_count(map: &VarMap) -> usize {
    let data = map.data().lock().unwrap();
    data.iter()
        .filter(|(k, _)| !k.contains("running_"))
        .map(|(_, v)| v.elem_count())
        .sum()
}

/// torchvision's ResNet-50 `state_dict()` keys minus `fc.*` and the `num_batches_tracked`
/// buffers (DETR's FrozenBatchNorm2d has none), written out from the torchvision layout.
fn torchvision_resnet50_keys(prefix: &str, layers: usize) -> BTreeSet<String> {
    let bn = |p: &str| {
        ["weight", "bias", "running_mean", "running_var"].map(|s| format!("{prefix}.{p}.{s}"))
    };
    let mut k = BTreeSet::new();
    k.insert(format!("{prefix}.conv1.weight"));
    k.extend(bn("bn1"));
    for (l, blocks) in [3, 4, 6, 3].into_iter().enumerate().take(layers) {
        for b in 0..blocks {
            let p = format!("layer{}.{b}", l + 1);
            for i in 1..=3 {
                k.insert(format!("{prefix}.{p}.conv{i}.weight"));
                k.extend(bn(&format!("{p}.bn{i}")));
            }
            if b == 0 {
                k.insert(format!("{prefix}.{p}.downsample.0.weight"));
                k.extend(bn(&format!("{p}.downsample.1")));
            }
        }
    }
    k
}

#[test]
fn resnet50_has_exactly_torchvisions_keys_and_shapes() -> Result<()> {
    let (map, bb) = build(BackboneKind::ResNet50, false, true)?;
    let want = torchvision_resnet50_keys("backbone.0.body", 4);
    // torchvision: 320 state-dict entries = 265 + 2 (fc) + 53 (num_batches_tracked).
    assert_eq!(want.len(), 265);
    assert_eq!(keys(&map), want);
    let data = map.data().lock().unwrap();
    let shape = |k: &str| data[&format!("backbone.0.body.{k}")].dims().to_vec();
    assert_eq!(shape("conv1.weight"), [64, 3, 7, 7]);
    assert_eq!(shape("layer1.0.conv1.weight"), [64, 64, 1, 1]);
    assert_eq!(shape("layer1.0.downsample.0.weight"), [256, 64, 1, 1]);
    assert_eq!(shape("layer2.0.conv2.weight"), [128, 128, 3, 3]);
    assert_eq!(shape("layer3.5.bn3.running_var"), [1024]);
    assert_eq!(shape("layer4.2.conv3.weight"), [2048, 512, 1, 1]);
    drop(data);
    // torchvision's resnet50 has 25,557,032 parameters, 2,049,000 of them in fc.
    assert_eq!(param_count(&map), 25_557_032 - 2_049_000);
    assert_eq!((bb.out_channels(), bb.stride()), (2048, 32));
    Ok(())
}

#[test]
fn stride16_resnet50_stops_after_layer3() -> Result<()> {
    let (map, bb) = build(BackboneKind::ResNet50, true, true)?;
    assert_eq!(keys(&map), torchvision_resnet50_keys("backbone.0.body", 3));
    assert_eq!((bb.out_channels(), bb.stride()), (1024, 16));
    Ok(())
}

#[test]
fn resnet18_and_34_parameter_counts_match_torchvision() -> Result<()> {
    // torchvision: resnet18 11,689,512 and resnet34 21,797,672 parameters, fc 513,000.
    let (map, bb) = build(BackboneKind::ResNet18, false, false)?;
    assert_eq!(param_count(&map), 11_689_512 - 513_000);
    assert!(keys(&map).contains("backbone.0.body.layer2.0.downsample.1.running_mean"));
    assert!(!keys(&map).contains("backbone.0.body.layer1.0.downsample.0.weight"));
    assert_eq!((bb.out_channels(), bb.stride()), (512, 32));
    let (map, _) = build(BackboneKind::ResNet34, false, false)?;
    assert_eq!(param_count(&map), 21_797_672 - 513_000);
    Ok(())
}

fn small() -> BackboneKind {
    BackboneKind::Small {
        channels: vec![32, 48, 96, 160],
    }
}

#[test]
fn every_kind_has_the_announced_shape_and_stride() -> Result<()> {
    let x = Tensor::randn(0f32, 1.0, (2, 3, 65, 50), &Device::Cpu)?;
    let cases = [
        (BackboneKind::ResNet18, false, 512, 32),
        (BackboneKind::ResNet18, true, 256, 16),
        (BackboneKind::ResNet34, true, 256, 16),
        (BackboneKind::ResNet50, false, 2048, 32),
        (BackboneKind::ResNet50, true, 1024, 16),
        (small(), true, 160, 16),
        (small(), false, 160, 8),
        (BackboneKind::Small { channels: vec![16] }, true, 16, 4),
    ];
    for (kind, stride16, c, s) in cases {
        for frozen in [false, true] {
            let (_, bb) = build(kind.clone(), stride16, frozen)?;
            assert_eq!(
                (bb.out_channels(), bb.stride()),
                (c, s),
                "{kind:?} stride16 {stride16}"
            );
            for train in [false, true] {
                let y = bb.forward(&x, train)?;
                assert_eq!(
                    y.dims(),
                    [2, c, 65usize.div_ceil(s), 50usize.div_ceil(s)],
                    "{kind:?} {stride16}"
                );
            }
        }
    }
    Ok(())
}

#[test]
fn small_backbone_names_and_size() -> Result<()> {
    let (map, _) = build(small(), true, false)?;
    let k = keys(&map);
    for name in [
        "stem.conv.weight",
        "stem.bn.running_var",
        "stages.0.0.conv1.weight",
        "stages.1.0.downsample.0.weight",
        "stages.3.1.bn2.bias",
        "stages.3.0.downsample.1.weight",
    ] {
        assert!(k.contains(&format!("backbone.0.body.{name}")), "{name}");
    }
    // Hand count: stem conv + bn, then per stage two basic blocks. Every block 0 has a
    // downsample: stages 0–2 halve the resolution, stage 3 widens 96 → 160.
    let mut want = 27 * 32 + 2 * 32;
    let mut c_in = 32;
    for c in [32, 48, 96, 160] {
        want += 9 * c_in * c + 9 * c * c + 4 * c; // block 0 convs + bns
        want += c_in * c + 2 * c; // block 0 downsample
        want += 2 * 9 * c * c + 4 * c; // block 1
        c_in = c;
    }
    assert_eq!(param_count(&map), want);
    assert!((1_200_000..1_300_000).contains(&want), "{want}");
    Ok(())
}

#[test]
fn train_mode_gradients_reach_every_parameter_and_update_running_stats() -> Result<()> {
    let (map, bb) = build(
        BackboneKind::Small {
            channels: vec![8, 12],
        },
        true,
        false,
    )?;
    let x = Tensor::randn(0f32, 1.0, (2, 3, 32, 24), &Device::Cpu)?;
    let y = bb.forward(&x, true)?;
    let r = Tensor::randn(0f32, 1.0, y.dims(), &Device::Cpu)?;
    let grads = (y * r)?.sum_all()?.backward()?;
    let data = map.data().lock().unwrap();
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor());
        if name.contains("running_") {
            assert!(g.is_none(), "{name} must get no gradient");
            if name.ends_with("running_mean") {
                let moved = var.as_tensor().abs()?.sum_all()?.to_scalar::<f32>()?;
                assert!(moved > 0.0, "{name} was not updated");
            }
        } else {
            let g = g.unwrap_or_else(|| panic!("{name} has no gradient"));
            assert!(
                g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0,
                "{name}: zero gradient"
            );
        }
    }
    Ok(())
}

#[test]
fn frozen_resnet_trains_convs_only_and_leaves_stats_alone() -> Result<()> {
    let (map, bb) = build(BackboneKind::ResNet18, true, true)?;
    let x = Tensor::randn(0f32, 1.0, (1, 3, 32, 32), &Device::Cpu)?;
    let grads = bb.forward(&x, true)?.sqr()?.sum_all()?.backward()?;
    let data = map.data().lock().unwrap();
    for (name, var) in data.iter() {
        let is_conv =
            name.ends_with(".weight") && (name.contains("conv") || name.contains("downsample.0"));
        assert_eq!(grads.get(var.as_tensor()).is_some(), is_conv, "{name}");
        if name.ends_with("running_var") {
            assert_eq!(
                var.as_tensor().min(0)?.to_scalar::<f32>()?,
                1.0,
                "{name} changed"
            );
        }
    }
    Ok(())
}

#[test]
fn eval_mode_is_deterministic_and_does_not_touch_running_stats() -> Result<()> {
    let (map, bb) = build(
        BackboneKind::Small {
            channels: vec![8, 12],
        },
        false,
        false,
    )?;
    let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 16), &Device::Cpu)?;
    let a = bb.forward(&x, false)?;
    let b = bb.forward(&x, false)?;
    assert_eq!(
        a.flatten_all()?.to_vec1::<f32>()?,
        b.flatten_all()?.to_vec1::<f32>()?
    );
    let data = map.data().lock().unwrap();
    let rm = &data["backbone.0.body.stem.bn.running_mean"];
    assert_eq!(rm.as_tensor().abs()?.sum_all()?.to_scalar::<f32>()?, 0.0);
    Ok(())
}

#[test]
fn invalid_small_configs_are_config_errors() {
    for channels in [vec![], vec![16, 0]] {
        let cfg = BackboneConfig {
            kind: BackboneKind::Small { channels },
            stride16: true,
            frozen_bn: false,
            input_channels: 3,
            small_stride: None,
        };
        let err = cfg.validate().expect_err("invalid config");
        assert!(
            err.to_string().contains("backbone.kind.Small.channels"),
            "{err}"
        );
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        assert!(Backbone::new(&cfg, vb).is_err());
    }
}

#[test]
fn config_round_trips_through_json() {
    for input_channels in [3, 4] {
        let cfg = BackboneConfig {
            kind: small(),
            stride16: false,
            frozen_bn: false,
            input_channels,
            small_stride: None,
        };
        let json = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<BackboneConfig>(&json).unwrap(), cfg);
    }
    // Configurations written before `input_channels` existed are RGB.
    let r50: BackboneConfig =
        serde_json::from_str(r#"{"kind":"ResNet50","stride16":false,"frozen_bn":true}"#).unwrap();
    assert_eq!(r50.kind, BackboneKind::ResNet50);
    assert_eq!(r50.input_channels, 3);
}

/// A value of mean 0 and variance 1 (uniform in ±√3) from `rng`.
fn unit(rng: &mut ChaCha8Rng) -> f64 {
    rng.random_range(-3f64.sqrt()..3f64.sqrt())
}

/// Values of mean 0 and variance 1 of `shape` from `rng`.
fn seeded_unit(rng: &mut ChaCha8Rng, shape: impl Into<Shape>) -> Result<Tensor> {
    let shape = shape.into();
    let v: Vec<f64> = (0..shape.elem_count()).map(|_| unit(rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Central differences through a whole backbone (f64, train-mode batch norm, odd/even input
/// sides): the input gradient and a few stem weights.
fn check_backbone_fd(
    kind: BackboneKind,
    stem: &str,
    shape: (usize, usize, usize, usize),
) -> Result<()> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
    let bb = Backbone::new(
        &BackboneConfig {
            kind,
            stride16: true,
            frozen_bn: false,
            input_channels: 3,
            small_stride: None,
        },
        vb,
    )?;
    // Seeded weights, input and loss weights: with candle's unseeded `randn` (and its
    // random initialisation) a ReLU or max-pool kink inside ±eps failed the comparison now
    // and then. Convolution
    // weights are redrawn at torchvision's scale (kaiming, fan-out); the batch norms keep
    // their constant initialisation.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let vars: BTreeMap<String, candle_core::Var> =
        map.data().lock().unwrap().clone().into_iter().collect();
    for var in vars.values().filter(|v| v.rank() >= 2) {
        let t = var.as_tensor();
        let fan_out = t.elem_count() / t.dim(1)?;
        let std = (2.0 / fan_out as f64).sqrt();
        let v: Vec<f64> = (0..t.elem_count()).map(|_| std * unit(&mut rng)).collect();
        var.set(&Tensor::from_vec(v, t.shape(), &Device::Cpu)?)?;
    }
    let x0 = seeded_unit(&mut rng, shape)?;
    let y0 = bb.forward(&x0, true)?;
    let r = seeded_unit(&mut rng, y0.dims())?;
    let xv = candle_core::Var::from_tensor(&x0)?;
    let grads = (bb.forward(xv.as_tensor(), true)? * &r)?
        .sum_all()?
        .backward()?;
    let w = map.data().lock().unwrap()[stem].clone();
    let gx = grads
        .get(xv.as_tensor())
        .expect("input gradient")
        .flatten_all()?
        .to_vec1::<f64>()?;
    let gw = grads
        .get(w.as_tensor())
        .expect("stem gradient")
        .flatten_all()?
        .to_vec1::<f64>()?;
    let loss =
        |x: &Tensor| -> Result<f64> { (bb.forward(x, true)? * &r)?.sum_all()?.to_scalar::<f64>() };
    // Small steps: a ReLU or max-pool argmax crossing inside ±eps would spoil the difference.
    let eps = 1e-7;
    let xs = x0.flatten_all()?.to_vec1::<f64>()?;
    for j in (0..xs.len()).step_by(xs.len() / 9) {
        let mut p = xs.clone();
        p[j] += eps;
        let lp = loss(&Tensor::from_vec(p.clone(), shape, &Device::Cpu)?)?;
        p[j] -= 2.0 * eps;
        let fd = (lp - loss(&Tensor::from_vec(p, shape, &Device::Cpu)?)?) / (2.0 * eps);
        assert!(
            (fd - gx[j]).abs() < 1e-5 * (1.0 + fd.abs()),
            "dx[{j}]: fd {fd} vs {}",
            gx[j]
        );
    }
    let ws = w.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    for j in (0..ws.len()).step_by(ws.len() / 7) {
        let mut p = ws.clone();
        let mut at = |v: f64| -> Result<f64> {
            p[j] = v;
            w.set(&Tensor::from_vec(p.clone(), w.shape(), &Device::Cpu)?)?;
            loss(&x0)
        };
        let (lp, lm) = (at(ws[j] + eps)?, at(ws[j] - eps)?);
        at(ws[j])?;
        let fd = (lp - lm) / (2.0 * eps);
        assert!(
            (fd - gw[j]).abs() < 1e-5 * (1.0 + fd.abs()),
            "dw[{j}]: fd {fd} vs {}",
            gw[j]
        );
    }
    Ok(())
}

#[test]
fn whole_backbones_match_finite_differences() -> Result<()> {
    isa::for_each_available(|isa| {
        eprintln!("kernels: {isa}");
        check_backbone_fd(
            BackboneKind::Small {
                channels: vec![3, 4],
            },
            "stem.conv.weight",
            (2, 3, 9, 8),
        )?;
        check_backbone_fd(BackboneKind::ResNet18, "conv1.weight", (2, 3, 33, 30))
    })
}
