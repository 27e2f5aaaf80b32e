//! NaN and infinity never become a silent answer: a checkpoint holding them is refused by
//! key and file before any variable changes, and `postprocess` refuses non-finite model
//! outputs by name instead of returning "no objects".

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result as CResult, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{postprocess, D3g, D3gOutput};
use d3g_model::detr::DetrOutput;
use d3g_model::weights::{load_into, save_tensors, LoadOptions};
use d3g_model::ModelError;

fn build() -> VarMap {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    D3g::new(&D3gConfig::tiny(), vb).expect("model builds");
    vm
}

fn tensors(vm: &VarMap) -> BTreeMap<String, Tensor> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect()
}

/// `t` with the flat values at `at` replaced by `value`.
fn poisoned(t: &Tensor, at: &[usize], value: f32) -> Tensor {
    let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for &i in at {
        v[i] = value;
    }
    Tensor::from_vec(v, t.dims(), t.device()).unwrap()
}

#[test]
fn nan_and_infinite_weights_are_refused_by_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let vm = build();
    let good = tensors(&vm);
    let key = "class_embed.weight";
    for (value, opts) in [
        (f32::NAN, LoadOptions::strict()),
        (f32::INFINITY, LoadOptions::lenient()),
        (f32::NEG_INFINITY, LoadOptions::detector_from_coco()),
    ] {
        let mut bad = good.clone();
        bad.insert(key.to_string(), poisoned(&good[key], &[3, 5], value));
        let p = dir.path().join("nan.safetensors");
        save_tensors(&bad, &p).unwrap();
        let fresh = build();
        let before = tensors(&fresh);
        match load_into(&fresh, &p, &opts) {
            Err(e @ ModelError::NonFiniteWeights { .. }) => {
                let msg = e.to_string();
                assert!(
                    msg.contains("nan.safetensors")
                        && msg.contains(key)
                        && msg.contains("holds 2 non-finite values")
                        && msg.contains("flat index 3"),
                    "{msg}"
                );
            }
            other => panic!("expected a non-finite error, got {other:?}"),
        }
        // Nothing was loaded, not even the finite tensors.
        for (k, t) in tensors(&fresh) {
            let diff = (t - &before[&k]).unwrap().abs().unwrap();
            assert_eq!(
                diff.flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
                0.0,
                "{k} changed"
            );
        }
    }
    // An f64 file value beyond f32's range becomes infinite in the model: refused too.
    let mut wide: BTreeMap<String, Tensor> = good.clone();
    let big = good[key]
        .to_dtype(DType::F64)
        .unwrap()
        .affine(1e300, 0.0)
        .unwrap();
    wide.insert(key.to_string(), big);
    let p = dir.path().join("wide.safetensors");
    save_tensors(&wide, &p).unwrap();
    let err = load_into(&build(), &p, &LoadOptions::strict()).unwrap_err();
    assert!(matches!(err, ModelError::NonFiniteWeights { .. }), "{err}");
    // The finite file still loads.
    let p = dir.path().join("good.safetensors");
    save_tensors(&good, &p).unwrap();
    load_into(&build(), &p, &LoadOptions::strict()).unwrap();
}

fn outputs(logits: f32, boxes: f32, graph: f32) -> CResult<D3gOutput> {
    let dev = Device::Cpu;
    let logits = Tensor::new(&[[[0.0f32, 2.0, 1.0], [3.0, 0.0, logits]]], &dev)?;
    let boxes = Tensor::new(&[[[0.5f32, 0.5, 0.2, 0.4], [0.25, 0.75, 0.5, boxes]]], &dev)?;
    let raw = Tensor::new(&[[[[0.0f32, graph], [1.0, 0.0]]]], &dev)?;
    Ok(D3gOutput {
        detr: DetrOutput {
            pred_logits: logits,
            pred_boxes: boxes,
            aux_outputs: vec![],
            enc_outputs: None,
            enc_proposals: None,
            hs: Tensor::zeros((1, 1, 2, 4), DType::F32, &dev)?,
            denoising: Vec::new(),
            class_head: Default::default(),
        },
        graph_logits: Some(raw),
        relation: None,
    })
}

#[test]
fn non_finite_outputs_are_an_error_naming_the_output() -> CResult<()> {
    let ok = postprocess(&outputs(5.0, 0.5, 2.0)?, 0, 100.0, 100.0).unwrap();
    assert_eq!(ok.scores.len(), 2);
    for (out, name) in [
        (outputs(f32::NAN, 0.5, 2.0)?, "class logits"),
        (outputs(f32::INFINITY, 0.5, 2.0)?, "class logits"),
        (outputs(5.0, f32::NAN, 2.0)?, "boxes"),
        (outputs(5.0, 0.5, f32::NAN)?, "graph logits"),
        (outputs(5.0, 0.5, f32::NEG_INFINITY)?, "graph logits"),
    ] {
        match postprocess(&out, 0, 100.0, 100.0) {
            Err(e @ ModelError::NonFiniteOutput { .. }) => {
                let msg = e.to_string();
                assert!(
                    msg.contains(&format!("the model's {name} hold 1 non-finite value")),
                    "{msg}"
                );
            }
            other => panic!("{name}: expected a non-finite error, got {other:?}"),
        }
    }
    Ok(())
}
