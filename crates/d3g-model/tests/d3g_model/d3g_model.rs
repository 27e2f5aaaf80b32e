//! The whole model on the test-only `tiny` preset: presets and validation, output shapes in
//! both query modes, end-to-end gradients, and the inference post-processing on a
//! hand-computed case.

use candle_core::{DType, Device, Result as CResult, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::backbone::Backbone;
use d3g_model::config::{backbone_stride, D3gConfig, QuerySelection};
use d3g_model::d3g::{postprocess, D3g, D3gOutput, ForwardOptions};
use d3g_model::detr::DetrOutput;
use d3g_model::ModelError;
use d3g_testkit::tensor::max_abs_diff;

fn build(cfg: &D3gConfig) -> (VarMap, D3g) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = D3g::new(cfg, vb).expect("model builds");
    (vm, model)
}

fn images(b: usize, s: usize) -> Tensor {
    Tensor::randn(0f32, 1.0, (b, 3, s, s), &Device::Cpu).unwrap()
}

#[test]
fn presets_validate_and_match_the_paper() {
    for cfg in [
        D3gConfig::detr_r50(),
        D3gConfig::cpu_small(),
        D3gConfig::tiny(),
    ] {
        cfg.validate().expect("preset is valid");
    }
    let p = D3gConfig::detr_r50();
    let d = &p.detr;
    assert_eq!(
        (
            d.hidden_dim,
            d.nheads,
            d.enc_layers,
            d.dec_layers,
            d.dim_feedforward,
            d.num_queries,
            d.num_classes,
            d.image_size
        ),
        (256, 8, 6, 6, 2048, 100, 98, 512)
    );
    assert_eq!(d.query_selection, QuerySelection::Learned);
    assert!((d.dropout - 0.1).abs() < 1e-9 && !d.pre_norm && d.backbone.frozen_bn);
    assert_eq!(
        (
            p.graph.in_dim,
            p.graph.hidden_dim,
            p.graph.num_heads,
            p.graph.num_layers
        ),
        (256, 256, 2, 2)
    );
    let s = D3gConfig::cpu_small();
    assert_eq!(s.detr.query_selection, QuerySelection::TwoStageMemory);
    assert_eq!(
        (
            s.detr.hidden_dim,
            s.detr.num_queries,
            s.detr.image_size,
            s.detr.dropout
        ),
        (128, 20, 128, 0.0)
    );
    assert_eq!(
        (s.graph.hidden_dim, s.graph.num_heads, s.graph.num_layers),
        (128, 2, 2)
    );
}

#[test]
fn config_stride_agrees_with_the_built_backbone() -> CResult<()> {
    for cfg in [D3gConfig::cpu_small(), D3gConfig::tiny()] {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let bb = Backbone::new(&cfg.detr.backbone, vb)?;
        assert_eq!(bb.stride(), backbone_stride(&cfg.detr.backbone));
    }
    let mut r50 = D3gConfig::detr_r50().detr.backbone;
    assert_eq!(backbone_stride(&r50), 32);
    r50.stride16 = true;
    assert_eq!(backbone_stride(&r50), 16);
    Ok(())
}

#[test]
fn validate_names_the_broken_rule() {
    type Edit = fn(&mut D3gConfig);
    let cases: Vec<(Edit, &str)> = vec![
        (|c| c.detr.hidden_dim = 31, "detr.hidden_dim"),
        (|c| c.detr.nheads = 5, "detr.nheads"),
        (|c| c.detr.dec_layers = 0, "detr.dec_layers"),
        (|c| c.detr.dim_feedforward = 0, "detr.dim_feedforward"),
        (|c| c.detr.dropout = 1.0, "detr.dropout"),
        (|c| c.detr.dropout = f32::NAN, "detr.dropout"),
        (|c| c.detr.num_queries = 0, "detr.num_queries"),
        (|c| c.detr.num_classes = 0, "detr.num_classes"),
        (|c| c.detr.image_size = 60, "detr.image_size"),
        (|c| c.detr.num_queries = 65, "detr.num_queries"),
        (|c| c.graph.in_dim = 16, "graph.in_dim"),
    ];
    for (edit, field) in cases {
        let mut cfg = D3gConfig::tiny();
        edit(&mut cfg);
        match cfg.validate() {
            Err(ModelError::Config { field: f, reason }) => {
                assert_eq!(f, field, "{reason}");
                assert!(!reason.is_empty() && !reason.ends_with('.'));
            }
            other => panic!("{field}: expected a config error, got {other:?}"),
        }
    }
    // learned queries are not limited by the token count
    let mut cfg = D3gConfig::tiny();
    cfg.detr.query_selection = QuerySelection::Learned;
    cfg.detr.num_queries = 65;
    cfg.validate()
        .expect("learned queries may outnumber tokens");
}

#[test]
fn config_round_trips_through_json() {
    let cfg = D3gConfig::cpu_small();
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(
        json.contains("\"query_selection\":\"two_stage_memory\""),
        "{json}"
    );
    let back: D3gConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), json);
}

fn check_shapes(out: &D3gOutput, cfg: &D3gConfig, b: usize) -> CResult<()> {
    let d = &cfg.detr;
    let (q, c1, l) = (d.num_queries, d.num_classes + 1, d.dec_layers);
    assert_eq!(out.detr.pred_logits.dims(), &[b, q, c1]);
    assert_eq!(out.detr.pred_boxes.dims(), &[b, q, 4]);
    assert_eq!(out.detr.hs.dims(), &[l, b, q, d.hidden_dim]);
    assert_eq!(out.detr.aux_outputs.len(), l - 1);
    for (lg, bx) in &out.detr.aux_outputs {
        assert_eq!(lg.dims(), &[b, q, c1]);
        assert_eq!(bx.dims(), &[b, q, 4]);
    }
    let boxes = out.detr.pred_boxes.flatten_all()?.to_vec1::<f32>()?;
    assert!(boxes.iter().all(|v| *v > 0.0 && *v < 1.0));
    let g = out.graph_logits.as_ref().expect("graph logits");
    assert_eq!(g.dims(), &[l, b, q, q]);
    Ok(())
}

#[test]
fn two_stage_forward_shapes() -> CResult<()> {
    let cfg = D3gConfig::tiny();
    let (_vm, model) = build(&cfg);
    let out = model
        .forward(&images(2, 64), ForwardOptions::inference())
        .unwrap();
    check_shapes(&out, &cfg, 2)?;
    let (el, eb) = out.detr.enc_outputs.as_ref().expect("two-stage proposals");
    assert_eq!(el.dims(), &[2, 8, 99]);
    assert_eq!(eb.dims(), &[2, 8, 4]);
    // Every token's proposal (64² input at stride 8: 8 × 8 tokens); the selected ones are
    // rows of it, found by their logits.
    let (al, ab) = out
        .detr
        .enc_proposals
        .as_ref()
        .expect("every token's proposal");
    assert_eq!(al.dims(), &[2, 64, 99]);
    assert_eq!(ab.dims(), &[2, 64, 4]);
    for image in 0..2 {
        let all_l = al.get(image)?.to_vec2::<f32>()?;
        let all_b = ab.get(image)?.to_vec2::<f32>()?;
        let sel_l = el.get(image)?.to_vec2::<f32>()?;
        let sel_b = eb.get(image)?.to_vec2::<f32>()?;
        for (row_l, row_b) in sel_l.iter().zip(&sel_b) {
            let token = all_l
                .iter()
                .position(|r| r == row_l)
                .expect("a selected proposal is a token's proposal");
            assert_eq!(&all_b[token], row_b);
        }
    }
    let no_graph = model
        .forward(&images(1, 64), ForwardOptions::inference().without_graph())
        .unwrap();
    assert!(no_graph.graph_logits.is_none());
    Ok(())
}

#[test]
fn learned_query_forward_shapes_and_eval_is_deterministic() -> CResult<()> {
    let mut cfg = D3gConfig::tiny();
    cfg.detr.query_selection = QuerySelection::Learned;
    cfg.detr.dropout = 0.1;
    let (vm, model) = build(&cfg);
    assert!(vm.data().lock().unwrap().contains_key("query_embed.weight"));
    let x = images(2, 64);
    let a = model.forward(&x, ForwardOptions::inference()).unwrap();
    check_shapes(&a, &cfg, 2)?;
    assert!(a.detr.enc_outputs.is_none());
    assert!(a.detr.enc_proposals.is_none());
    let b = model.forward(&x, ForwardOptions::inference()).unwrap();
    let diff = (a.detr.pred_logits - b.detr.pred_logits)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?;
    assert_eq!(diff, 0.0, "eval mode has no dropout");
    Ok(())
}

/// Sum of every output head, so that backward reaches every parameter.
fn surrogate_loss(out: &D3gOutput) -> CResult<Tensor> {
    let mut terms = vec![
        out.detr.pred_logits.sqr()?.mean_all()?,
        out.detr.pred_boxes.mean_all()?,
        out.graph_logits.as_ref().unwrap().sqr()?.mean_all()?,
    ];
    for (l, b) in &out.detr.aux_outputs {
        terms.push(l.sqr()?.mean_all()?);
        terms.push(b.mean_all()?);
    }
    if let Some((l, b)) = &out.detr.enc_outputs {
        terms.push(l.sqr()?.mean_all()?);
        terms.push(b.mean_all()?);
    }
    Tensor::stack(&terms, 0)?.sum_all()
}

#[test]
fn every_trainable_parameter_gets_a_gradient() -> CResult<()> {
    for qs in [
        QuerySelection::TwoStage,
        QuerySelection::TwoStageMemory,
        QuerySelection::Learned,
    ] {
        let mut cfg = D3gConfig::tiny();
        cfg.detr.query_selection = qs;
        let (vm, model) = build(&cfg);
        // Move the zero-initialised attention biases off zero (as one optimiser step would):
        // with learned queries the first decoder layer sees zero content, and at exactly zero
        // biases its self-attention output is the constant 0, hiding its weights' gradients.
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.ends_with("in_proj_bias") || name.ends_with("out_proj.bias") {
                var.set(&Tensor::randn(0f32, 0.1, var.shape(), &Device::Cpu)?)?;
            }
        }
        let out = model
            .forward(&images(2, 64), ForwardOptions::training())
            .unwrap();
        let grads = surrogate_loss(&out)?.backward()?;
        let data = vm.data().lock().unwrap();
        let mut checked = 0;
        for (name, var) in data.iter() {
            if name.contains("running_") || name.contains("num_batches") {
                continue;
            }
            // The last graph layer's node stream feeds nothing (only edges reach `edge_cls`),
            // as in the reference: its V / O_h / norm*_h / FFN_h get no gradient.
            let last = format!(
                "graph_embed.graph_transformer_layers.{}.",
                cfg.graph.num_layers - 1
            );
            let node_path = ["attention.V.", "O_h.", "norm1_h.", "norm2_h.", "FFN_h_"];
            if name.starts_with(&last) && node_path.iter().any(|p| name.contains(p)) {
                continue;
            }
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{qs:?}: no gradient for {name}"));
            let n = g.abs()?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                n > 0.0 && n.is_finite(),
                "{qs:?}: gradient of {name} is {n}"
            );
            checked += 1;
        }
        assert!(checked > 40, "{checked}");
    }
    Ok(())
}

#[test]
fn postprocess_matches_hand_computed_values() -> CResult<()> {
    let dev = Device::Cpu;
    // 1 image, 2 queries, 2 real classes + no-object
    let logits = Tensor::new(&[[[0.0f32, 2.0, 1.0], [3.0, 0.0, 5.0]]], &dev)?;
    let boxes = Tensor::new(&[[[0.5f32, 0.5, 0.2, 0.4], [0.25, 0.75, 0.5, 0.5]]], &dev)?;
    // raw reference-orientation logits of the final layer: raw[0][1] = 2 (query 0 lies on 1)
    let raw_last = Tensor::new(&[[[7.0f32, 2.0], [-1.0, 9.0]]], &dev)?;
    let raw_first = Tensor::zeros((1, 2, 2), DType::F32, &dev)?;
    let graph = Tensor::stack(&[raw_first, raw_last], 0)?;
    let hs = Tensor::zeros((2, 1, 2, 4), DType::F32, &dev)?;
    let out = D3gOutput {
        detr: DetrOutput {
            pred_logits: logits,
            pred_boxes: boxes,
            aux_outputs: vec![],
            enc_outputs: None,
            enc_proposals: None,
            hs,
            denoising: Vec::new(),
            class_head: Default::default(),
        },
        graph_logits: Some(graph),
        relation: None,
    };
    let det = postprocess(&out, 0, 200.0, 100.0).unwrap();
    assert_eq!(det.labels, vec![1, 0]);
    let z0 = 1.0 + 2f64.exp() + 1f64.exp();
    let z1 = 3f64.exp() + 1.0 + 5f64.exp();
    assert!((det.scores[0] - 2f64.exp() / z0).abs() < 1e-6);
    assert!((det.scores[1] - 3f64.exp() / z1).abs() < 1e-6);
    let want = [[80.0, 30.0, 120.0, 70.0], [0.0, 50.0, 100.0, 100.0]];
    for (g, w) in det.boxes.iter().zip(want) {
        for k in 0..4 {
            assert!((g[k] - w[k]).abs() < 1e-4, "{:?}", det.boxes);
        }
    }
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    // blocked_by[i][j] = sigmoid(raw[j][i]): query 1 is blocked by query 0 with sigmoid(2)
    assert_eq!(det.blocked_by[0][0], 0.0);
    assert_eq!(det.blocked_by[1][1], 0.0);
    assert!((det.blocked_by[1][0] - sig(2.0)).abs() < 1e-6);
    assert!((det.blocked_by[0][1] - sig(-1.0)).abs() < 1e-6);
    assert!(postprocess(&out, 1, 200.0, 100.0).is_err());
    Ok(())
}

/// Denoising queries: the matching queries' outputs are those of a plain training forward
/// pass (the attention mask hides the denoising queries from them), and the denoising
/// outputs train the label embedding.
#[test]
fn denoising_queries_leave_the_matching_outputs_unchanged() -> CResult<()> {
    use d3g_model::config::DenoisingConfig;
    use d3g_model::denoising::{DenoisingQueries, DenoisingTarget};
    let mut cfg = D3gConfig::tiny();
    cfg.detr.denoising = Some(DenoisingConfig::dn_detr(2));
    let (vm, model) = build(&cfg);
    assert!(vm.data().lock().unwrap().contains_key("label_enc.weight"));
    let boxes = [
        [0.3f32, 0.3, 0.2, 0.2],
        [0.6, 0.7, 0.3, 0.2],
        [0.5, 0.5, 0.4, 0.4],
    ];
    let targets = [
        DenoisingTarget {
            labels: &[3, 60],
            boxes: &boxes[..2],
            seed: 1,
        },
        DenoisingTarget {
            labels: &[7],
            boxes: &boxes[2..],
            seed: 2,
        },
    ];
    let dn = DenoisingQueries::new(
        cfg.detr.denoising.as_ref().unwrap(),
        &targets,
        cfg.detr.num_classes,
        cfg.detr.num_queries,
        &Device::Cpu,
    )
    .unwrap();
    let x = images(2, 64);
    let plain = model.forward(&x, ForwardOptions::training()).unwrap();
    let with_dn = model.forward_denoising(&x, true, &dn).unwrap();
    assert!(max_abs_diff(&plain.detr.pred_logits, &with_dn.detr.pred_logits) < 1e-5);
    assert!(max_abs_diff(&plain.detr.pred_boxes, &with_dn.detr.pred_boxes) < 1e-5);
    assert!(max_abs_diff(&plain.detr.hs, &with_dn.detr.hs) < 1e-5);
    let (g0, g1) = (
        plain.graph_logits.as_ref().unwrap(),
        with_dn.graph_logits.as_ref().unwrap(),
    );
    assert!(max_abs_diff(g0, g1) < 1e-5);
    assert!(plain.detr.denoising.is_empty());
    assert_eq!(with_dn.detr.denoising.len(), cfg.detr.dec_layers);
    for (logits, boxes) in &with_dn.detr.denoising {
        assert_eq!(logits.dims(), [2, 4, cfg.detr.num_classes + 1]);
        assert_eq!(boxes.dims(), [2, 4, 4]);
    }
    let (logits, boxes) = &with_dn.detr.denoising[cfg.detr.dec_layers - 1];
    let loss = (logits.sqr()?.mean_all()? + boxes.mean_all()?)?;
    let grads = loss.backward()?;
    let data = vm.data().lock().unwrap();
    let label_enc = data["label_enc.weight"].as_tensor();
    let g = grads.get(label_enc).expect("label_enc gets a gradient");
    assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);

    // A model built without `denoising` has no label embedding to make them from.
    let (_, no_dn) = build(&D3gConfig::tiny());
    let err = no_dn.forward_denoising(&x, true, &dn).unwrap_err();
    assert!(err.to_string().contains("denoising"), "{err}");
    Ok(())
}
