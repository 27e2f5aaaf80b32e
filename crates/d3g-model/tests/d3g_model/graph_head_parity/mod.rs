//! Parity of the candle graph head with an independent plain-`ndarray` implementation.
//!
//! The reference below is written from the equations of `models/graph_transformer_dense.py`
//! and `models/detr_gheads.py` (paolotron/D3G) with explicit loops: per-head sums, softmax
//! over i, clamp to [-5, 5], residual + LayerNorm, FFN with ReLU, and the 3-layer edge MLP.
//! It shares no code with the candle implementation (only the parameter names).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use d3g_model::graph_head::parity::{self, ParityArgs};
use d3g_model::graph_head::{EdgeInit, GraphHead, GraphHeadConfig, GraphTransformerLayer};

mod reference;

use reference::*;

#[test]
fn layer_matches_ndarray_reference_f64_and_f32() {
    let c = cfg(EdgeInit::Concat, 1);
    // Large weights so that some summed scores leave [-5, 5] and the clamp matters.
    let w = random_weights(&c, 7, 3.0);
    let h = random_array(&[2, 4, 8], 1).into_dimensionality().unwrap();
    let e = random_array(&[2, 4, 4, 8], 2)
        .into_dimensionality()
        .unwrap();
    let (h_ref, e_ref) = ref_layer(&w, "graph_transformer_layers.0", &h, &e, 2, true);
    let (h_ref, e_ref) = (h_ref.into_dyn(), e_ref.into_dyn());
    for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-5)] {
        let vb = VarBuilder::from_tensors(to_tensors(&w, dtype, ""), dtype, &Device::Cpu);
        let layer =
            GraphTransformerLayer::new(&c, vb.pp("graph_transformer_layers").pp(0)).unwrap();
        let (ho, eo) = layer
            .forward(
                &tensor_of(&h.clone().into_dyn(), dtype),
                &tensor_of(&e.clone().into_dyn(), dtype),
                false,
            )
            .unwrap();
        let (dh, de) = (max_abs_diff(&ho, &h_ref), max_abs_diff(&eo, &e_ref));
        assert!(
            dh < tol && de < tol,
            "{dtype:?}: h diff {dh:e}, e diff {de:e}"
        );
    }
}

#[test]
fn clamp_is_active_in_the_parity_case() {
    // Guards the test above: with these weights some raw scores exceed the clamp, so a
    // missing or misplaced clamp would be caught.
    let c = cfg(EdgeInit::Concat, 1);
    let w = random_weights(&c, 7, 3.0);
    let h = random_array(&[2, 4, 8], 1);
    let e = random_array(&[2, 4, 4, 8], 2);
    let (hv, ev) = (
        h.iter().copied().collect::<Vec<_>>(),
        e.iter().copied().collect::<Vec<_>>(),
    );
    let p = "graph_transformer_layers.0.attention";
    let mut max_raw: f64 = 0.0;
    for b in 0..2 {
        for i in 0..4 {
            let q = lin(
                &hv[(b * 4 + i) * 8..(b * 4 + i + 1) * 8],
                &w,
                &format!("{p}.Q"),
                false,
            );
            for j in 0..4 {
                let k = lin(
                    &hv[(b * 4 + j) * 8..(b * 4 + j + 1) * 8],
                    &w,
                    &format!("{p}.K"),
                    false,
                );
                let at = ((b * 4 + i) * 4 + j) * 8;
                let pe = lin(&ev[at..at + 8], &w, &format!("{p}.proj_e"), false);
                let raw: f64 = (0..4).map(|c| q[c] * k[c] * pe[c] / 2f64.sqrt()).sum();
                max_raw = max_raw.max(raw.abs());
            }
        }
    }
    assert!(max_raw > 5.0, "max |score| {max_raw}");
}

#[test]
fn head_matches_ndarray_reference_for_every_edge_init() {
    let hs = random_array(&[2, 2, 3, 6], 3);
    for (mode, seed) in [
        (EdgeInit::Concat, 11),
        (EdgeInit::Sum, 12),
        (EdgeInit::Diff, 13),
        (EdgeInit::Mul, 14),
    ] {
        let c = cfg(mode, 2);
        let w = random_weights(&c, seed, 2.0);
        let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
        for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
            let vb = VarBuilder::from_tensors(to_tensors(&w, dtype, ""), dtype, &Device::Cpu);
            let head = GraphHead::new(&c, vb).unwrap();
            let out = head.forward(&tensor_of(&hs, dtype), false).unwrap();
            let d = max_abs_diff(&out, &expected);
            assert!(d < tol, "{mode:?} {dtype:?}: diff {d:e}");
        }
    }
}

#[test]
fn head_without_layer_norm_matches_reference() {
    let c = GraphHeadConfig {
        layer_norm: false,
        ..cfg(EdgeInit::Concat, 1)
    };
    let w = random_weights(&c, 21, 1.0);
    let hs = random_array(&[1, 2, 3, 6], 4);
    let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
    let head = GraphHead::new(
        &c,
        VarBuilder::from_tensors(to_tensors(&w, DType::F64, ""), DType::F64, &Device::Cpu),
    )
    .unwrap();
    let d = max_abs_diff(
        &head.forward(&tensor_of(&hs, DType::F64), false).unwrap(),
        &expected,
    );
    assert!(d < 1e-10, "diff {d:e}");
}

#[test]
fn parity_run_round_trips_through_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
        let c = cfg(EdgeInit::Concat, 2);
        let w = random_weights(&c, 31, 2.0);
        let hs = random_array(&[2, 1, 4, 6], 5);
        let (wp, ip, op) = (
            dir.path().join("w.safetensors"),
            dir.path().join("i.safetensors"),
            dir.path().join("o.safetensors"),
        );
        let mut tensors = to_tensors(&w, dtype, "graph_embed.");
        // Keys outside the head (a whole D3G state dict) are ignored.
        tensors.insert(
            "class_embed.weight".into(),
            Tensor::zeros((3, 2), dtype, &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &wp).unwrap();
        candle_core::safetensors::save(
            &HashMap::from([("hs".to_string(), tensor_of(&hs, dtype))]),
            &ip,
        )
        .unwrap();
        let report = parity::run(&ParityArgs {
            heads: 2,
            weights: wp,
            inputs: ip,
            out: op.clone(),
            edge_init: None,
        })
        .unwrap();
        assert_eq!(report.config, c);
        assert_eq!(report.output_shape, vec![2, 1, 4, 4]);
        let out = candle_core::safetensors::load(&op, &Device::Cpu).unwrap();
        let logits = &out["edge_logits"];
        assert_eq!(logits.dtype(), dtype);
        let expected = ref_head(&w, &c, &hs.clone().into_dimensionality().unwrap()).into_dyn();
        let d = max_abs_diff(logits, &expected);
        assert!(d < tol, "{dtype:?}: diff {d:e}");
    }
}

#[test]
fn parity_run_needs_the_edge_mode_when_it_cannot_be_inferred() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(EdgeInit::Mul, 1);
    let w = random_weights(&c, 41, 1.0);
    let hs = random_array(&[1, 1, 3, 6], 6);
    let (wp, ip, op) = (
        dir.path().join("w.safetensors"),
        dir.path().join("i.safetensors"),
        dir.path().join("o.safetensors"),
    );
    candle_core::safetensors::save(&to_tensors(&w, DType::F64, "graph_embed."), &wp).unwrap();
    candle_core::safetensors::save(
        &HashMap::from([("hs".to_string(), tensor_of(&hs, DType::F64))]),
        &ip,
    )
    .unwrap();
    let args = ParityArgs {
        heads: 2,
        weights: wp,
        inputs: ip,
        out: op.clone(),
        edge_init: None,
    };
    let err = parity::run(&args).unwrap_err().to_string();
    assert!(
        err.contains("proj_e1") && err.contains("w.safetensors"),
        "{err}"
    );
    parity::run(&ParityArgs {
        edge_init: Some(EdgeInit::Mul),
        ..args
    })
    .unwrap();
    let logits = &candle_core::safetensors::load(&op, &Device::Cpu).unwrap()["edge_logits"];
    let expected = ref_head(&w, &c, &hs.into_dimensionality().unwrap()).into_dyn();
    assert!(max_abs_diff(logits, &expected) < 1e-10);
}

#[test]
fn parity_run_reports_bad_files_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(EdgeInit::Concat, 1);
    let w = random_weights(&c, 51, 1.0);
    let wp = dir.path().join("w.safetensors");
    let ip = dir.path().join("i.safetensors");
    let op = dir.path().join("o.safetensors");
    let args = |wp: &std::path::Path, ip: &std::path::Path| ParityArgs {
        heads: 2,
        weights: wp.to_path_buf(),
        inputs: ip.to_path_buf(),
        out: op.clone(),
        edge_init: None,
    };
    let hs = HashMap::from([(
        "hs".to_string(),
        Tensor::zeros((1, 1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&hs, &ip).unwrap();

    // A missing parameter is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.remove("graph_embed.graph_transformer_layers.0.O_e.bias");
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("missing: graph_embed.graph_transformer_layers.0.O_e.bias"),
        "{err}"
    );

    // A mis-shaped and an unexpected parameter are named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.edge_cls.layers.1.weight".into(),
        Tensor::zeros((4, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert(
        "graph_embed.extra.weight".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("shape mismatch: graph_embed.edge_cls.layers.1.weight"),
        "{err}"
    );
    assert!(
        err.contains("unexpected: graph_embed.extra.weight"),
        "{err}"
    );

    // Wrong rank of a parameter used for inference is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.proj_node_input.weight".into(),
        Tensor::zeros(8, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("graph_embed.proj_node_input.weight") && err.contains("rank 2"),
        "{err}"
    );

    // A NaN in a weight is named.
    let mut t = to_tensors(&w, DType::F32, "graph_embed.");
    t.insert(
        "graph_embed.proj_e2.bias".into(),
        Tensor::new(&[f32::NAN, 0.0, 0.0, 0.0], &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&t, &wp).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("graph_embed.proj_e2.bias") && err.contains("NaN"),
        "{err}"
    );

    // Inputs: NaN, wrong rank of hs, missing hs, truncated file, absent file.
    candle_core::safetensors::save(&to_tensors(&w, DType::F32, "graph_embed."), &wp).unwrap();
    let nan = HashMap::from([(
        "hs".to_string(),
        Tensor::full(f32::NAN, (1, 1, 3, 6), &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&nan, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(err.contains("hs") && err.contains("NaN"), "{err}");
    candle_core::safetensors::save(&to_tensors(&w, DType::F32, "graph_embed."), &wp).unwrap();
    let bad = HashMap::from([(
        "hs".to_string(),
        Tensor::zeros((1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&bad, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("hs") && err.contains("rank 4") && err.contains("i.safetensors"),
        "{err}"
    );
    let other = HashMap::from([(
        "x".to_string(),
        Tensor::zeros((1, 1, 3, 6), DType::F32, &Device::Cpu).unwrap(),
    )]);
    candle_core::safetensors::save(&other, &ip).unwrap();
    let err = parity::run(&args(&wp, &ip)).unwrap_err().to_string();
    assert!(err.contains("no tensor named hs"), "{err}");
    let bytes = std::fs::read(&wp).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = parity::run(&args(&truncated, &ip)).unwrap_err().to_string();
    assert!(
        err.contains("truncated.safetensors") && err.contains("safetensors"),
        "{err}"
    );
    let err = parity::run(&args(&dir.path().join("absent.safetensors"), &ip))
        .unwrap_err()
        .to_string();
    assert!(err.contains("absent.safetensors"), "{err}");
    assert!(!op.exists(), "no output is written on error");
}
