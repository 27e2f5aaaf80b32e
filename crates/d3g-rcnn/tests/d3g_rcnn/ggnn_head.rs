//! GGNN's relation head against PyTorch (fixtures/rcnn/graph_heads.safetensors, made by
//! scripts/torch_reference_graph_heads.py: 3 images with 3, 1 and 4 objects, f64, eval and
//! train mode, with and without propagation, logits and input gradients), the position code
//! by hand, propagation staying within an image, and which parameters get a gradient.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::{position_code, GgnnHead, GgnnHeadConfig, RcnnError};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, fill_varmap, flat, max_abs_diff, tensor, with_prefix};

/// The fixture's widths.
fn config(use_propagation: bool) -> GgnnHeadConfig {
    GgnnHeadConfig {
        in_channels: 4,
        hidden: 6,
        cls_hidden: 5,
        steps: 3,
        use_propagation,
    }
}
const COUNTS: [usize; 3] = [3, 1, 4];

/// A head with the fixture's weights, built on a `VarMap` (so its variables can be tracked).
fn fixture_head(use_propagation: bool, map: &VarMap, dev: &Device) -> GgnnHead {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let vb = VarBuilder::from_varmap(map, DType::F64, dev);
    let head = GgnnHead::new(config(use_propagation), vb).unwrap();
    fill_varmap(map, &st, "ggnn.");
    head
}

/// Deterministic inputs: (rows, c, 2, 2) of smooth pseudo-random values.
fn maps(rows: usize, c: usize, phase: f64, dev: &Device) -> Tensor {
    let v: Vec<f64> = (0..rows * c * 4)
        .map(|i| ((i as f64 + phase) * 0.731).sin() + 0.3 * ((i as f64) * 1.37).cos())
        .collect();
    Tensor::from_vec(v, (rows, c, 2, 2), dev).unwrap()
}

#[test]
fn eval_and_train_match_pytorch_with_and_without_propagation() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let r = tensor(&st, "inputs.r", &dev);
    let mut noprop_logits = None;
    for prop in [false, true] {
        let map = with_prefix(&st, "ggnn.", &dev);
        assert_eq!(map.len(), 25);
        let head = GgnnHead::new(
            config(prop),
            VarBuilder::from_tensors(map, DType::F64, &dev),
        )?;
        let tag = if prop { "prop" } else { "noprop" };
        // Eval first: the train pass updates the running statistics.
        for mode in ["eval", "train"] {
            let objects = Var::from_tensor(&tensor(&st, "inputs.objects", &dev))?;
            let unions = Var::from_tensor(&tensor(&st, "inputs.unions", &dev))?;
            let logits = head.forward(&objects, &unions, &COUNTS, mode == "train")?;
            assert_eq!(logits.dims(), &[18, 3]);
            let grads = (&logits * &r)?.sum_all()?.backward()?;
            let want = flat(&tensor(&st, &format!("out.ggnn.{tag}.{mode}.logits"), &dev));
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(
                scale > 0.1,
                "{tag} {mode}: degenerate fixture logits ({scale})"
            );
            let err = max_abs_diff(&flat(&logits), &want);
            assert!(err <= 1e-9, "{tag} {mode}: max |logit diff| = {err:e}");
            for (name, var) in [("objects", &objects), ("unions", &unions)] {
                let want = flat(&tensor(
                    &st,
                    &format!("out.ggnn.{tag}.{mode}.grad_{name}"),
                    &dev,
                ));
                let got = flat(grads.get(var.as_tensor()).expect("input gradient"));
                let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert!(
                    scale > 1e-3,
                    "degenerate fixture gradient of {name} ({scale})"
                );
                let err = max_abs_diff(&got, &want);
                assert!(err <= 1e-9, "{tag} {mode}: max |d {name}| diff = {err:e}");
            }
            if mode == "eval" {
                match &noprop_logits {
                    None => noprop_logits = Some(flat(&logits)),
                    // The flag must matter, or the parity above tests one path twice.
                    Some(a) => assert!(max_abs_diff(a, &flat(&logits)) > 1e-3),
                }
            }
        }
    }
    Ok(())
}

#[test]
fn position_code_by_hand() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let code: Vec<Vec<f64>> = position_code(4, DType::F64, &dev)?.to_vec2()?;
    // Frequencies 10000^(-0/4) = 1 and 10000^(-2/4) = 0.01.
    let want = [
        [0.0, 1.0, 0.0, 1.0],
        [1f64.sin(), 1f64.cos(), 0.01f64.sin(), 0.01f64.cos()],
        [2f64.sin(), 2f64.cos(), 0.02f64.sin(), 0.02f64.cos()],
    ];
    for (row, w) in code.iter().zip(&want) {
        for (a, b) in row.iter().zip(w) {
            assert!((a - b).abs() < 1e-15, "{code:?}");
        }
    }
    assert!(matches!(
        position_code(5, DType::F64, &dev),
        Err(RcnnError::Param(_))
    ));
    Ok(())
}

#[test]
fn propagation_stays_within_an_image() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let head = fixture_head(true, &map, &dev);
    let c = head.config().in_channels;
    // Image 0: 3 objects (6 nodes, unions 0..3); image 1: 3 objects (unions 3..6).
    let objects = Var::from_tensor(&maps(6, c, 0.0, &dev))?;
    let unions = Var::from_tensor(&maps(6, c, 40.0, &dev))?;
    let logits = head.forward(&objects, &unions, &[3, 3], false)?;
    assert_eq!(logits.dims(), &[12, 3]);
    let row_norms =
        |g: &Tensor| -> Vec<f64> { g.abs().unwrap().sum((1, 2, 3)).unwrap().to_vec1().unwrap() };
    // Each live node of image 0 sees every object and union of its image (node (0, 1) sees
    // object 2 only through propagation), and nothing of image 1. A node whose ReLUs are all
    // off has no gradient at all and is skipped.
    let mut live = 0;
    for k in 0..6 {
        let grads = logits.get(k)?.sum_all()?.backward()?;
        let obj = row_norms(grads.get(objects.as_tensor()).unwrap());
        let uni = row_norms(grads.get(unions.as_tensor()).unwrap());
        if obj.iter().chain(&uni).all(|&g| g == 0.0) {
            continue;
        }
        live += 1;
        for i in 0..3 {
            assert!(obj[i] > 0.0 && uni[i] > 0.0, "node {k}: {obj:?} {uni:?}");
            assert_eq!(obj[3 + i], 0.0, "node {k}: {obj:?}");
            assert_eq!(uni[3 + i], 0.0, "node {k}: {uni:?}");
        }
    }
    assert!(live >= 2, "only {live} live nodes");
    Ok(())
}

#[test]
fn without_propagation_a_node_sees_only_its_own_pair() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let head = fixture_head(false, &map, &dev);
    let c = head.config().in_channels;
    let objects = Var::from_tensor(&maps(3, c, 0.0, &dev))?;
    let unions = Var::from_tensor(&maps(3, c, 40.0, &dev))?;
    let logits = head.forward(&objects, &unions, &[3], false)?;
    // Node 4 is (2, 0) (the reversed triu pair 1, (0, 2)): objects 2 and 0, union 1.
    let grads = logits.get(4)?.sum_all()?.backward()?;
    let g = |v: &Var| -> Vec<f64> {
        let t = grads.get(v.as_tensor()).unwrap();
        t.abs().unwrap().sum((1, 2, 3)).unwrap().to_vec1().unwrap()
    };
    let (obj, uni) = (g(&objects), g(&unions));
    assert!(obj[0] > 0.0 && obj[2] > 0.0 && obj[1] == 0.0, "{obj:?}");
    assert!(uni[1] > 0.0 && uni[0] == 0.0 && uni[2] == 0.0, "{uni:?}");
    Ok(())
}

fn check_gradients(use_propagation: bool) -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let head = fixture_head(use_propagation, &map, &dev);
    let c = head.config().in_channels;
    let logits = head.forward(
        &maps(5, c, 0.0, &dev),
        &maps(4, c, 9.0, &dev),
        &[3, 2],
        true,
    )?;
    assert_eq!(logits.dims(), &[8, 3]);
    let w = maps(2, 3, 7.0, &dev).reshape((8, 3))?;
    let grads = (logits * w)?.sum_all()?.backward()?;
    let data = map.data().lock().unwrap();
    let mut trainable = 0;
    for (name, var) in data.iter() {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue;
        }
        trainable += 1;
        let g = grads.get(var.as_tensor());
        if name.starts_with("gru_layer.") && !use_propagation {
            assert!(g.is_none(), "{name}: a gradient without propagation");
            continue;
        }
        let g = g.unwrap_or_else(|| panic!("{name}: no gradient"));
        let norm = g.abs()?.sum_all()?.to_scalar::<f64>()?;
        assert!(
            norm > 0.0 && norm.is_finite(),
            "{name}: gradient norm {norm}"
        );
    }
    assert_eq!(trainable, 2 + 2 + 5 + 3 * 2 + 2 * 2);
    Ok(())
}

#[test]
fn train_mode_gradients_without_propagation_skip_the_gated_graph_conv() -> Result<(), RcnnError> {
    check_gradients(false)
}

#[test]
fn train_mode_gradients_with_propagation_reach_every_parameter() -> Result<(), RcnnError> {
    check_gradients(true)
}

#[test]
fn bad_inputs_and_configs_are_errors() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let cfg = GgnnHeadConfig::small();
    let head = GgnnHead::new(cfg, VarBuilder::from_varmap(&map, DType::F64, &dev))?;
    let c = cfg.in_channels;
    let z = |r, c| Tensor::zeros((r, c, 7, 7), DType::F64, &dev).unwrap();
    let r = head.forward(&z(3, c), &z(2, c), &[3], false);
    assert!(matches!(r, Err(RcnnError::Shape(_))), "{r:?}");
    let r = head.forward(&z(3, c - 2), &z(3, c - 2), &[3], false);
    assert!(matches!(r, Err(RcnnError::Shape(_))), "{r:?}");
    let out = head.forward(&z(2, c), &z(0, c), &[1, 1], true)?;
    assert_eq!(out.dims(), &[0, 3]);
    for bad in [
        GgnnHeadConfig {
            in_channels: 7,
            ..cfg
        },
        GgnnHeadConfig { steps: 0, ..cfg },
        GgnnHeadConfig {
            cls_hidden: 0,
            ..cfg
        },
    ] {
        let r = GgnnHead::new(
            bad,
            VarBuilder::from_varmap(&VarMap::new(), DType::F64, &dev),
        );
        assert!(matches!(r, Err(RcnnError::Param(_))), "{bad:?}");
    }
    Ok(())
}

#[test]
fn f32_eval_logits_match_pytorch() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let objects = tensor(&st, "inputs.objects", &dev).to_dtype(DType::F32)?;
    let unions = tensor(&st, "inputs.unions", &dev).to_dtype(DType::F32)?;
    for (prop, tag) in [(false, "noprop"), (true, "prop")] {
        let map = with_prefix(&st, "ggnn.", &dev);
        let head = GgnnHead::new(
            config(prop),
            VarBuilder::from_tensors(map, DType::F32, &dev),
        )?;
        let logits = head.forward(&objects, &unions, &COUNTS, false)?;
        assert_eq!(logits.dtype(), DType::F32);
        let want = flat(&tensor(&st, &format!("out.ggnn.{tag}.eval.logits"), &dev));
        let err = max_abs_diff(&flat(&logits), &want);
        assert!(err <= 1e-4, "{tag}: max |logit diff| = {err:e}");
    }
    Ok(())
}
