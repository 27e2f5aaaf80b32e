//! The paper preset's parameter names are facebookresearch/detr's and paolotron/D3G's
//! state-dict keys, with DETR's shapes.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::D3g;

#[test]
fn detr_r50_keys_and_shapes_match_the_reference_state_dict() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let _model = D3g::new(&D3gConfig::detr_r50(), vb).expect("detr_r50 builds");
    let data = vm.data().lock().unwrap();
    let shape = |k: &str| -> Vec<usize> {
        data.get(k)
            .unwrap_or_else(|| panic!("missing key {k}"))
            .dims()
            .to_vec()
    };
    assert_eq!(
        shape("backbone.0.body.layer1.0.conv1.weight"),
        vec![64, 64, 1, 1]
    );
    assert_eq!(
        shape("backbone.0.body.layer4.2.bn3.running_var"),
        vec![2048]
    );
    assert_eq!(
        shape("transformer.encoder.layers.0.self_attn.in_proj_weight"),
        vec![768, 256]
    );
    assert_eq!(
        shape("transformer.encoder.layers.5.self_attn.out_proj.bias"),
        vec![256]
    );
    assert_eq!(
        shape("transformer.decoder.layers.5.multihead_attn.in_proj_bias"),
        vec![768]
    );
    assert_eq!(
        shape("transformer.decoder.layers.0.linear1.weight"),
        vec![2048, 256]
    );
    assert_eq!(
        shape("transformer.decoder.layers.3.norm3.weight"),
        vec![256]
    );
    assert_eq!(shape("transformer.decoder.norm.bias"), vec![256]);
    assert_eq!(shape("class_embed.weight"), vec![99, 256]);
    assert_eq!(shape("bbox_embed.layers.0.weight"), vec![256, 256]);
    assert_eq!(shape("bbox_embed.layers.2.weight"), vec![4, 256]);
    assert_eq!(shape("query_embed.weight"), vec![100, 256]);
    assert_eq!(shape("input_proj.weight"), vec![256, 2048, 1, 1]);
    assert_eq!(shape("input_proj.bias"), vec![256]);
    assert_eq!(shape("graph_embed.proj_e1.weight"), vec![128, 256]);
    assert_eq!(shape("graph_embed.proj_node_input.weight"), vec![256, 256]);
    assert!(data.contains_key("graph_embed.graph_transformer_layers.1.attention.Q.weight"));
    // post-norm DETR has no encoder norm, learned queries no two-stage parameters
    assert!(!data.contains_key("transformer.encoder.norm.weight"));
    assert!(data
        .keys()
        .all(|k| !k.contains("enc_output") && !k.contains("tgt_embed")));
    assert!(data.keys().all(|k| !k.contains("num_batches_tracked")));
    // Parameter count, as arithmetic: torchvision ResNet-50 without `fc` (25,557,032 - 2,049,000,
    // conv weights plus batch-norm weight/bias), DETR's transformer and heads (d = 256, FFN 2048).
    let d = 256usize;
    let attn = 4 * d * d + 4 * d;
    let ffn = (d * 2048 + 2048) + (2048 * d + d);
    let enc_layer = attn + ffn + 2 * 2 * d;
    let dec_layer = 2 * attn + ffn + 3 * 2 * d;
    let transformer = 6 * enc_layer + 6 * dec_layer + 2 * d;
    let heads = (99 * d + 99) + 2 * (d * d + d) + (4 * d + 4) + 100 * d + (2048 * d + d);
    let resnet50_body = 25_557_032 - 2_049_000;
    let detector: usize = data
        .iter()
        .filter(|(k, _)| !k.starts_with("graph_embed.") && !k.contains("running_"))
        .map(|(_, v)| v.elem_count())
        .sum();
    assert_eq!(detector, resnet50_body + transformer + heads);
}
