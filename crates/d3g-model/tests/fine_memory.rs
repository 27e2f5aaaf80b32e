//! `fine_memory`: the encoder's token grid at twice the backbone's resolution, from the
//! coarse tokens upsampled ×2 plus a projection of the finer backbone stage.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::{D3gConfig, DetrConfig};
use d3g_model::d3g::D3g;

fn fine(mut cfg: D3gConfig) -> D3gConfig {
    cfg.detr.fine_memory = true;
    cfg
}

#[test]
fn the_token_grid_doubles_and_only_input_proj_fine_is_added() {
    let dev = Device::Cpu;
    let (coarse_cfg, fine_cfg) = (D3gConfig::tiny(), fine(D3gConfig::tiny()));
    assert_eq!(
        fine_cfg.detr.feature_size(),
        2 * coarse_cfg.detr.feature_size()
    );
    let (coarse_vm, fine_vm) = (VarMap::new(), VarMap::new());
    D3g::new(
        &coarse_cfg,
        VarBuilder::from_varmap(&coarse_vm, DType::F32, &dev),
    )
    .unwrap();
    let model = D3g::new(
        &fine_cfg,
        VarBuilder::from_varmap(&fine_vm, DType::F32, &dev),
    )
    .unwrap();
    let coarse_keys: Vec<String> = coarse_vm.data().lock().unwrap().keys().cloned().collect();
    let mut extra: Vec<(String, Vec<usize>)> = fine_vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(k, _)| !coarse_keys.contains(k))
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    extra.sort();
    // The tiny backbone (8, 8, 16, 16 channels, stride 8): its stride-4 stage has 8 channels.
    let d = fine_cfg.detr.hidden_dim;
    assert_eq!(
        extra,
        vec![
            ("input_proj_fine.bias".to_string(), vec![d]),
            ("input_proj_fine.weight".to_string(), vec![d, 8, 1, 1]),
        ]
    );
    let s = fine_cfg.detr.image_size;
    let images = Tensor::randn(0f32, 1.0, (2, 3, s, s), &dev).unwrap();
    let out = model.forward(&images, true, true).unwrap();
    let (enc_logits, _) = out.detr.enc_outputs.as_ref().unwrap();
    assert_eq!(enc_logits.dims()[1], fine_cfg.detr.num_queries);
    // Training reaches the new projection.
    let loss = (out.detr.pred_boxes.sum_all().unwrap()
        + out.graph_logits.unwrap().sum_all().unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();
    let w = fine_vm.data().lock().unwrap()["input_proj_fine.weight"].clone();
    let g = grads
        .get(w.as_tensor())
        .expect("input_proj_fine gets a gradient");
    assert!(
        g.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
}

#[test]
fn presets_keep_the_coarse_grid_and_old_configs_parse() {
    assert!(!DetrConfig::detr_r50().fine_memory);
    assert!(!DetrConfig::cpu_small().fine_memory);
    let json = serde_json::to_string(&DetrConfig::cpu_small()).unwrap();
    let old = json.replace(",\"fine_memory\":false", "");
    assert_ne!(old, json);
    let parsed: DetrConfig = serde_json::from_str(&old).unwrap();
    assert!(!parsed.fine_memory);
    // More two-stage queries than fine tokens is still refused.
    let mut cfg = fine(D3gConfig::tiny());
    cfg.detr.num_queries = 4 * cfg.detr.feature_size() * cfg.detr.feature_size();
    assert!(cfg.validate().is_err());
}
