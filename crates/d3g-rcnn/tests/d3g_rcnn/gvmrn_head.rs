//! GVMRN's relation head against PyTorch (fixtures/rcnn/graph_heads.safetensors, made by
//! scripts/torch_reference_graph_heads.py: a batch of 3 images with 3, 1 and 4 objects, f64,
//! eval and train mode, logits and input gradients), PyG's normalisation by hand, the
//! receptive field the edge directions imply, and the gradient reaching every parameter.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::{
    gcn_norm, ordered_pairs, triu_pairs, GvmrnGraph, GvmrnHead, GvmrnHeadConfig, RcnnError,
};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, fill_varmap, flat, max_abs_diff, tensor, with_prefix};

/// The fixture's widths.
const CONFIG: GvmrnHeadConfig = GvmrnHeadConfig {
    in_channels: 4,
    hidden: 6,
};
const COUNTS: [usize; 3] = [3, 1, 4];

fn fixture_head(st: &SafeTensors, dev: &Device) -> GvmrnHead {
    let map = with_prefix(st, "gvmrn.", dev);
    assert_eq!(map.len(), 16);
    GvmrnHead::new(CONFIG, VarBuilder::from_tensors(map, DType::F64, dev)).unwrap()
}

#[test]
fn eval_and_train_match_pytorch() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let head = fixture_head(&st, &dev);
    let r = tensor(&st, "inputs.r", &dev);
    // Eval first: the train pass updates the running statistics.
    for mode in ["eval", "train"] {
        let objects = Var::from_tensor(&tensor(&st, "inputs.objects", &dev))?;
        let unions = Var::from_tensor(&tensor(&st, "inputs.unions", &dev))?;
        let logits = head.forward(&objects, &unions, &COUNTS, mode == "train")?;
        assert_eq!(logits.dims(), &[18, 3]);
        let grads = (&logits * &r)?.sum_all()?.backward()?;
        let want = flat(&tensor(&st, &format!("out.gvmrn.{mode}.logits"), &dev));
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.1, "{mode}: degenerate fixture logits ({scale})");
        let err = max_abs_diff(&flat(&logits), &want);
        assert!(err <= 1e-9, "{mode}: max |logit diff| = {err:e}");
        for (name, var) in [("objects", &objects), ("unions", &unions)] {
            let want = flat(&tensor(&st, &format!("out.gvmrn.{mode}.grad_{name}"), &dev));
            let got = flat(grads.get(var.as_tensor()).expect("input gradient"));
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(
                scale > 1e-3,
                "degenerate fixture gradient of {name} ({scale})"
            );
            let err = max_abs_diff(&got, &want);
            assert!(err <= 1e-9, "{mode}: max |d {name}| diff = {err:e}");
        }
    }
    Ok(())
}

#[test]
fn gcn_norm_of_the_gvmrn_graph_by_hand() -> Result<(), RcnnError> {
    // Three objects: an object node has in-degree 3 (its self-loop and the two relation nodes
    // (x, i) pointing at it), a relation node 2 (its source object and the added self-loop).
    let g = GvmrnGraph::new(3)?;
    let norm = gcn_norm(g.nodes.len(), &g.edges)?;
    assert_eq!(norm.len(), 3 + 2 * 6 + 6);
    for &(s, t, w) in &norm {
        let want = match (s < 3, t < 3) {
            (true, true) => 1.0 / 3.0, // object self-loop
            (false, false) => 0.5,     // relation self-loop
            _ => 1.0 / 6.0f64.sqrt(),  // s → r or r → d
        };
        assert!((w - want).abs() < 1e-15, "edge ({s}, {t}): {w} vs {want}");
    }
    Ok(())
}

#[test]
fn gcn_norm_keeps_one_self_loop_per_node() -> Result<(), RcnnError> {
    // Doubled edge kept twice, doubled self-loop kept once, missing self-loops added.
    let norm = gcn_norm(3, &[(0, 1), (0, 1), (1, 1), (1, 1), (2, 0)])?;
    let want = [
        (0, 1, 1.0 / 6.0f64.sqrt()),
        (0, 1, 1.0 / 6.0f64.sqrt()),
        (2, 0, 1.0 / 2.0f64.sqrt()),
        (0, 0, 0.5),
        (1, 1, 1.0 / 3.0),
        (2, 2, 1.0),
    ];
    assert_eq!(norm.len(), want.len());
    for (&(s, t, w), &(ws, wt, ww)) in norm.iter().zip(&want) {
        assert_eq!((s, t), (ws, wt));
        assert!((w - ww).abs() < 1e-15, "edge ({s}, {t}): {w} vs {ww}");
    }
    assert!(matches!(gcn_norm(2, &[(0, 2)]), Err(RcnnError::Param(_))));
    Ok(())
}

/// Deterministic inputs: (rows, c, 2, 2) of smooth pseudo-random values.
fn maps(rows: usize, c: usize, phase: f64, dev: &Device) -> Tensor {
    let v: Vec<f64> = (0..rows * c * 4)
        .map(|i| ((i as f64 + phase) * 0.731).sin() + 0.3 * ((i as f64) * 1.37).cos())
        .collect();
    Tensor::from_vec(v, (rows, c, 2, 2), dev).unwrap()
}

#[test]
fn a_relation_node_never_sees_the_roi_of_its_destination() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let head = fixture_head(&st, &dev);
    let n = 4;
    let triu = triu_pairs(n)?;
    let objects = Var::from_tensor(&maps(n, 4, 0.0, &dev))?;
    let unions = Var::from_tensor(&maps(triu.len(), 4, 100.0, &dev))?;
    let logits = head.forward(&objects, &unions, &[n], false)?;
    for (k, &(s, d)) in ordered_pairs(n)?.iter().enumerate() {
        let grads = logits.get(k)?.sum_all()?.backward()?;
        let row_norms = |var: &Var| -> Vec<f64> {
            let g = grads.get(var.as_tensor()).unwrap();
            g.abs().unwrap().sum((1, 2, 3)).unwrap().to_vec1().unwrap()
        };
        let obj = row_norms(&objects);
        for (i, &g) in obj.iter().enumerate() {
            if i == s {
                assert!(g > 0.0, "node ({s}, {d}) does not see ROI({s})");
            } else {
                assert_eq!(g, 0.0, "node ({s}, {d}) sees ROI({i})");
            }
        }
        let uni = row_norms(&unions);
        for (u, (&g, &(a, b))) in uni.iter().zip(&triu).enumerate() {
            if a == s || b == s {
                assert!(g > 0.0, "node ({s}, {d}) does not see union {u} ({a}, {b})");
            } else {
                assert_eq!(g, 0.0, "node ({s}, {d}) sees union {u} ({a}, {b})");
            }
        }
    }
    Ok(())
}

#[test]
fn train_mode_reaches_every_parameter() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let map = VarMap::new();
    let cfg = CONFIG;
    let head = GvmrnHead::new(cfg, VarBuilder::from_varmap(&map, DType::F64, &dev))?;
    fill_varmap(&map, &st, "gvmrn.");
    let counts = [3, 2];
    let objects = maps(5, cfg.in_channels, 0.0, &dev);
    let unions = maps(4, cfg.in_channels, 50.0, &dev);
    let logits = head.forward(&objects, &unions, &counts, true)?;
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
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let norm = g.abs()?.sum_all()?.to_scalar::<f64>()?;
        if name.starts_with("conv_obj.1.") {
            // The object nodes' last-layer output is discarded, as in the reference.
            assert_eq!(norm, 0.0, "{name}: gradient norm {norm}");
        } else {
            assert!(
                norm > 0.0 && norm.is_finite(),
                "{name}: gradient norm {norm}"
            );
        }
    }
    assert_eq!(trainable, 2 * 6);
    Ok(())
}

#[test]
fn bad_inputs_are_errors_and_no_pairs_give_no_rows() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let cfg = GvmrnHeadConfig::small();
    let head = GvmrnHead::new(cfg, VarBuilder::from_varmap(&map, DType::F64, &dev))?;
    let c = cfg.in_channels;
    let z = |r, c, h| Tensor::zeros((r, c, h, h), DType::F64, &dev).unwrap();
    // Row counts must match the object counts.
    let r = head.forward(&z(4, c, 7), &z(3, c, 7), &[3], false);
    assert!(matches!(r, Err(RcnnError::Shape(_))), "{r:?}");
    let r = head.forward(&z(3, c, 7), &z(2, c, 7), &[3], false);
    assert!(matches!(r, Err(RcnnError::Shape(_))), "{r:?}");
    let r = head.forward(&z(3, c + 1, 7), &z(3, c + 1, 7), &[3], false);
    assert!(matches!(r, Err(RcnnError::Shape(_))), "{r:?}");
    let r = head.forward(&z(0, c, 7), &z(0, c, 7), &[1001], false);
    assert!(matches!(r, Err(RcnnError::TooManyObjects { .. })), "{r:?}");
    let out = head.forward(&z(1, c, 7), &z(0, c, 7), &[1, 0], true)?;
    assert_eq!(out.dims(), &[0, 3]);
    let bad = GvmrnHeadConfig {
        in_channels: 4,
        hidden: 0,
    };
    let r = GvmrnHead::new(bad, VarBuilder::from_varmap(&map, DType::F64, &dev));
    assert!(matches!(r, Err(RcnnError::Param(_))));
    Ok(())
}

#[test]
fn union_boxes_follow_triu_order() -> Result<(), RcnnError> {
    let boxes = [
        [0.0, 0.0, 2.0, 2.0],
        [1.0, 3.0, 4.0, 5.0],
        [-1.0, 1.0, 0.5, 6.0],
    ];
    let got = d3g_rcnn::triu_union_boxes(&boxes)?;
    assert_eq!(
        got,
        vec![
            [0.0, 0.0, 4.0, 5.0],  // (0, 1)
            [-1.0, 0.0, 2.0, 6.0], // (0, 2)
            [-1.0, 1.0, 4.0, 6.0], // (1, 2)
        ]
    );
    assert!(d3g_rcnn::triu_union_boxes(&[[0.0; 4]; 1])?.is_empty());
    Ok(())
}

#[test]
fn f32_eval_logits_match_pytorch() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let map = with_prefix(&st, "gvmrn.", &dev);
    let head = GvmrnHead::new(CONFIG, VarBuilder::from_tensors(map, DType::F32, &dev))?;
    let objects = tensor(&st, "inputs.objects", &dev).to_dtype(DType::F32)?;
    let unions = tensor(&st, "inputs.unions", &dev).to_dtype(DType::F32)?;
    let logits = head.forward(&objects, &unions, &COUNTS, false)?;
    assert_eq!(logits.dtype(), DType::F32);
    let want = flat(&tensor(&st, "out.gvmrn.eval.logits", &dev));
    let err = max_abs_diff(&flat(&logits), &want);
    assert!(err <= 1e-4, "max |logit diff| = {err:e}");
    Ok(())
}
