//! VMRN's relation head against PyTorch (fixtures/rcnn/vmrn_head.safetensors, made by
//! scripts/torch_reference_vmrn_head.py: eval mode, random running statistics, f64), and a
//! train-mode gradient check.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::{RcnnError, VmrnHead, VmrnHeadConfig};
use safetensors::SafeTensors;

use crate::fixtures::{bytes, get};

/// The fixture's widths.
const CONFIG: VmrnHeadConfig = VmrnHeadConfig {
    in_channels: 4,
    widths: [4, 3, 6, 2],
    fc: [16, 8],
};

#[test]
fn eval_logits_match_pytorch() -> Result<(), RcnnError> {
    let raw = bytes("vmrn_head.safetensors");
    let st = SafeTensors::deserialize(&raw).unwrap();
    let dev = Device::Cpu;
    let mut map = HashMap::new();
    for name in st.names() {
        let (shape, v) = get(&st, name);
        map.insert(name.to_string(), Tensor::from_vec(v, shape, &dev)?);
    }
    let x = map.remove("input").unwrap();
    let want = map.remove("logits").unwrap();
    let n_params = map.len();
    assert_eq!(n_params, 4 * 2 + 4 * 4 + 3 * 2 + 2 * 4);
    let head = VmrnHead::new(CONFIG, VarBuilder::from_tensors(map, DType::F64, &dev))?;
    let got = head.forward(&x, false)?;
    assert_eq!(got.dims(), &[5, 3]);
    let err = (got - &want)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f64>()?;
    let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
    assert!(scale > 0.1, "degenerate fixture logits ({scale})");
    assert!(err <= 1e-10, "max |logit diff| = {err:e}");
    Ok(())
}

#[test]
fn train_mode_reaches_every_parameter() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F64, &dev);
    let cfg = VmrnHeadConfig::small();
    let head = VmrnHead::new(cfg, vb)?;
    let x = Tensor::randn(0.0f64, 1.0, (6, 3 * cfg.in_channels, 7, 7), &dev)?;
    let logits = head.forward(&x, true)?;
    assert_eq!(logits.dims(), &[6, 3]);
    let w = Tensor::randn(0.0f64, 1.0, (6, 3), &dev)?;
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
        assert!(
            norm > 0.0 && norm.is_finite(),
            "{name}: gradient norm {norm}"
        );
    }
    assert_eq!(trainable, 4 * 2 + 4 * 2 + 3 * 2 + 2 * 2);
    Ok(())
}

#[test]
fn wrong_input_shape_is_an_error() -> Result<(), RcnnError> {
    let dev = Device::Cpu;
    let map = VarMap::new();
    let head = VmrnHead::new(
        VmrnHeadConfig::small(),
        VarBuilder::from_varmap(&map, DType::F64, &dev),
    )?;
    let x = Tensor::zeros((2, 23, 7, 7), DType::F64, &dev)?;
    assert!(matches!(head.forward(&x, false), Err(RcnnError::Shape(_))));
    Ok(())
}
