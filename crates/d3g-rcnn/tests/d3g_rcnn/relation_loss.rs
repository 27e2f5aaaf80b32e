//! The relation cross-entropy against `F.cross_entropy(weight=(0.1, 1, 1))` (value and gradient
//! in fixtures/rcnn/graph_heads.safetensors, made by scripts/torch_reference_graph_heads.py),
//! a hand-computed case, f64 finite differences, and its errors.

use candle_core::{DType, Device, Tensor, Var};
use d3g_rcnn::{relation_loss, RcnnError};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, flat, get, max_abs_diff, tensor};

#[test]
fn matches_pytorch_weighted_cross_entropy() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let logits = Var::from_tensor(&tensor(&st, "loss.logits", &dev))?;
    let labels: Vec<u8> = get(&st, "loss.labels").1.iter().map(|&v| v as u8).collect();
    let out = relation_loss(&logits, &labels)?;
    let value = out.loss.to_scalar::<f64>()?;
    let want = get(&st, "loss.value").1[0];
    assert!((value - want).abs() <= 1e-12, "{value} vs {want}");
    let grads = out.loss.backward()?;
    let got = flat(grads.get(logits.as_tensor()).unwrap());
    let err = max_abs_diff(&got, &flat(&tensor(&st, "loss.grad", &dev)));
    assert!(err <= 1e-12, "max |grad diff| = {err:e}");
    let acc = get(&st, "loss.rel_acc").1[0];
    let recall = get(&st, "loss.edge_recall").1[0];
    assert!(
        (out.rel_acc as f64 - acc).abs() < 1e-6,
        "{} vs {acc}",
        out.rel_acc
    );
    assert!(
        (out.edge_recall as f64 - recall).abs() < 1e-6,
        "{} vs {recall}",
        out.edge_recall
    );
    Ok(())
}

#[test]
fn hand_computed_case() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    // Row 0: uniform logits, label 0 (nll ln 3, weight 0.1; argmax ties go to class 0: a hit).
    // Row 1: p = (2, 1, 1)/4, label 1 (nll ln 4, weight 1; argmax 0: a miss).
    // Row 2: p(2) = e^3/(e^3 + 2), label 2 (weight 1; argmax 2: a hit).
    let logits = Tensor::new(
        &[[0.0f64, 0.0, 0.0], [2f64.ln(), 0.0, 0.0], [0.0, 0.0, 3.0]],
        &dev,
    )?;
    let out = relation_loss(&logits, &[0, 1, 2])?;
    let nll2 = -(3f64.exp() / (3f64.exp() + 2.0)).ln();
    let want = (0.1 * 3f64.ln() + 4f64.ln() + nll2) / 2.1;
    let got = out.loss.to_scalar::<f64>()?;
    assert!((got - want).abs() < 1e-14, "{got} vs {want}");
    assert!((out.rel_acc - 2.0 / 3.0).abs() < 1e-6);
    assert!((out.edge_recall - 0.5).abs() < 1e-6);
    // No pair with a relation: edge recall 0 (the reference's nan_to_num); argmaxes 0, 0, 2.
    let out = relation_loss(&logits, &[0, 0, 0])?;
    assert_eq!(out.edge_recall, 0.0);
    assert!((out.rel_acc - 2.0 / 3.0).abs() < 1e-6);
    Ok(())
}

#[test]
fn large_logits_stay_finite() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let logits = Tensor::new(&[[1000.0f64, 0.0, -1000.0], [0.0, 800.0, 0.0]], &dev)?;
    let got = relation_loss(&logits, &[2, 1])?.loss.to_scalar::<f64>()?;
    // Row 0: nll 2000, row 1: nll ~0; weights 1 and 1.
    assert!((got - 1000.0).abs() < 1e-9, "{got}");
    Ok(())
}

#[test]
fn gradient_matches_finite_differences() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let base: Vec<f64> = (0..15).map(|i| ((i as f64) * 1.91).sin() * 2.0).collect();
    let labels = [0u8, 2, 1, 0, 2];
    let x = Var::from_tensor(&Tensor::from_vec(base.clone(), (5, 3), &dev)?)?;
    let grads = relation_loss(&x, &labels)?.loss.backward()?;
    let g = flat(grads.get(x.as_tensor()).unwrap());
    let f = |v: &[f64]| -> f64 {
        let t = Tensor::from_vec(v.to_vec(), (5, 3), &dev).unwrap();
        relation_loss(&t, &labels)
            .unwrap()
            .loss
            .to_scalar()
            .unwrap()
    };
    let h = 1e-6;
    for i in 0..base.len() {
        let (mut p, mut m) = (base.clone(), base.clone());
        p[i] += h;
        m[i] -= h;
        let fd = (f(&p) - f(&m)) / (2.0 * h);
        assert!((fd - g[i]).abs() < 1e-8, "entry {i}: {} vs {fd}", g[i]);
    }
    Ok(())
}

#[test]
fn bad_inputs_are_errors() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let logits = Tensor::zeros((3, 3), DType::F64, &dev)?;
    assert!(matches!(
        relation_loss(&logits, &[0, 1]),
        Err(RcnnError::LengthMismatch { .. })
    ));
    assert!(matches!(
        relation_loss(&logits, &[0, 3, 1]),
        Err(RcnnError::BadLabel { index: 1, value: 3 })
    ));
    let nan = Tensor::new(&[[0.0f64, 0.0, 0.0], [0.0, f64::NAN, 0.0]], &dev)?;
    assert!(matches!(
        relation_loss(&nan, &[0, 1]),
        Err(RcnnError::NaN { index: 1, .. })
    ));
    let four = Tensor::zeros((2, 4), DType::F64, &dev)?;
    assert!(matches!(
        relation_loss(&four, &[0, 1]),
        Err(RcnnError::Shape(_))
    ));
    let empty = relation_loss(&Tensor::zeros((0, 3), DType::F32, &dev)?, &[])?;
    assert_eq!(empty.loss.to_scalar::<f32>()?, 0.0);
    assert_eq!((empty.rel_acc, empty.edge_recall), (0.0, 0.0));
    Ok(())
}

#[test]
fn f32_matches_pytorch() -> Result<(), RcnnError> {
    let raw = bytes("graph_heads.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let logits = tensor(&st, "loss.logits", &dev).to_dtype(DType::F32)?;
    let labels: Vec<u8> = get(&st, "loss.labels").1.iter().map(|&v| v as u8).collect();
    let out = relation_loss(&logits, &labels)?;
    let value = out.loss.to_scalar::<f32>()? as f64;
    let want = get(&st, "loss.value").1[0];
    assert!((value - want).abs() <= 1e-5, "{value} vs {want}");
    Ok(())
}
