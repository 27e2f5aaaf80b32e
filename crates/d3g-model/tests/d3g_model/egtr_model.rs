//! The EGTR baseline as a whole model: its outputs and their orientation, what the
//! evaluation reads from them, gradients into the detector's self-attention, and model
//! cards with and without a relation head.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::{D3gConfig, RelationHead};
use d3g_model::d3g::{postprocess, D3g, ForwardOptions};
use d3g_model::egtr::{edge_logits, EdgeProbability, EgtrConfig, PARAMETER_PREFIXES};

fn build(cfg: &D3gConfig) -> (D3g, VarMap) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (D3g::new(cfg, vb).unwrap(), vm)
}

fn images(cfg: &D3gConfig, b: usize) -> Tensor {
    let s = cfg.detr.image_size;
    Tensor::randn(0f32, 1.0, (b, cfg.input_channels(), s, s), &Device::Cpu).unwrap()
}

fn vec3(t: &Tensor) -> Vec<Vec<Vec<f32>>> {
    t.to_vec3::<f32>().unwrap()
}

#[test]
fn the_graph_logits_are_the_final_layers_edge_logits() {
    let cfg = D3gConfig::tiny_egtr();
    let (model, vm) = build(&cfg);
    // The relation parameters start small; spread them so that the pairs differ.
    for (name, var) in vm.data().lock().unwrap().iter() {
        if PARAMETER_PREFIXES.iter().any(|p| name.starts_with(p)) {
            var.set(&Tensor::randn(0f32, 0.3, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let out = model
        .forward(&images(&cfg, 2), ForwardOptions::inference())
        .unwrap();
    let q = cfg.detr.num_queries;
    let rel = out.relation.as_ref().expect("EGTR logits");
    assert_eq!(rel.relation.dims(), [2, q, q]);
    assert_eq!(rel.connectivity.dims(), [2, q, q]);
    let graph = out.graph_logits.as_ref().unwrap();
    assert_eq!(graph.dims(), [1, 2, q, q], "the final layer only");
    let want = edge_logits(&rel.relation, &rel.connectivity).unwrap();
    assert_eq!(vec3(&graph.get(0).unwrap()), vec3(&want));
    // Evaluation reads σ(graph logit) = σ(rel)·σ(conn), transposed into blocked_by.
    let det = postprocess(&out, 1, 64.0, 64.0).unwrap();
    let (r, c) = (vec3(&rel.relation), vec3(&rel.connectivity));
    let s = |x: f32| 1.0 / (1.0 + (-f64::from(x)).exp());
    let (i, j) = (0, q - 1);
    assert!((det.blocked_by[j][i] - s(r[1][i][j]) * s(c[1][i][j])).abs() < 1e-5);
    assert_eq!(det.blocked_by[i][i], 0.0);
    assert_ne!(
        r[1][i][j], r[1][j][i],
        "subject and object are different roles"
    );
    // Without the graph head: neither output.
    let plain = model
        .forward(
            &images(&cfg, 1),
            ForwardOptions::inference().without_graph(),
        )
        .unwrap();
    assert!(plain.graph_logits.is_none() && plain.relation.is_none());
}

#[test]
fn the_relation_alone_can_be_the_edge() {
    let mut cfg = D3gConfig::tiny_egtr();
    cfg.relation_head = RelationHead::Egtr(EgtrConfig {
        edge_probability: EdgeProbability::Relation,
    });
    let (model, _) = build(&cfg);
    let out = model
        .forward(&images(&cfg, 1), ForwardOptions::inference())
        .unwrap();
    let rel = &out.relation.as_ref().unwrap().relation;
    let graph = out.graph_logits.as_ref().unwrap().get(0).unwrap();
    assert_eq!(vec3(&graph), vec3(rel));
}

#[test]
fn relation_gradients_reach_the_self_attention_and_the_queries() {
    let cfg = D3gConfig::tiny_egtr();
    let (model, vm) = build(&cfg);
    let out = model
        .forward(&images(&cfg, 2), ForwardOptions::training())
        .unwrap();
    let rel = out.relation.as_ref().unwrap();
    let loss = (rel.relation.sin().unwrap().mean_all().unwrap()
        + rel.connectivity.sqr().unwrap().mean_all().unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let norm = |key: &str| -> f32 {
        let var = data.get(key).unwrap_or_else(|| panic!("no {key}"));
        grads.get(var.as_tensor()).map_or(0.0, |g| {
            g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap()
        })
    };
    for key in [
        "transformer.decoder.layers.0.self_attn.in_proj_weight",
        "transformer.decoder.layers.1.self_attn.in_proj_bias",
        "query_embed.weight",
        "proj_q.0.weight",
        "proj_k.1.weight",
        "final_sub_proj.weight",
        "rel_predictor_gate.weight",
        "rel_predictor.layers.0.weight",
        "connectivity_layer.layers.2.bias",
        "backbone.0.body.stem.conv.weight",
    ] {
        let n = norm(key);
        assert!(n > 0.0 && n.is_finite(), "{key}: {n}");
    }
    // The dense head is not built.
    assert!(!data.keys().any(|k| k.starts_with("graph_embed.")));
}

#[test]
fn cards_without_a_relation_head_load_as_d3g_and_egtr_cards_round_trip() {
    for cfg in [D3gConfig::cpu_small_deformable(), D3gConfig::detr_r50()] {
        let text = serde_json::to_string(&cfg).unwrap();
        assert!(
            !text.contains("relation_head"),
            "a D3G card is written as before"
        );
        let back: D3gConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back.relation_head, RelationHead::Dense);
    }
    let egtr = D3gConfig::egtr_r50();
    let text = serde_json::to_string(&egtr).unwrap();
    assert!(
        text.contains(
            r#""relation_head":{"egtr":{"edge_probability":"relation_times_connectivity"}}"#
        ),
        "{text}"
    );
    let back: D3gConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(back.relation_head, egtr.relation_head);
    assert_eq!(back.detr.num_queries, 100);
    let prefixes = back.relation_head_prefixes();
    assert!(prefixes.contains(&"rel_predictor_gate.") && !prefixes.contains(&"graph_embed."));
    assert_eq!(
        D3gConfig::deformable_r50().relation_head_prefixes(),
        ["graph_embed."]
    );
}

#[test]
fn an_egtr_head_needs_a_deformable_detector() {
    let mut cfg = D3gConfig::tiny();
    cfg.relation_head = RelationHead::Egtr(EgtrConfig::default());
    let err = cfg.validate().unwrap_err().to_string();
    assert!(
        err.contains("relation_head") && err.contains("deformable"),
        "{err}"
    );
    let err = serde_json::from_str::<RelationHead>(r#"{"egtr":{"edge":1}}"#).unwrap_err();
    assert!(err.to_string().contains("edge"), "{err}");
}
