//! The Deformable detector as a whole: output shapes and class heads, state-dict names,
//! the reference initialisation (boxes start on their reference points), gradients of the
//! deformable encoder and decoder layers against finite differences, and every parameter
//! of the whole model receiving a gradient.

use candle_core::{DType, Device, Result, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{postprocess, D3g, ForwardOptions};
use d3g_model::deformable::decoder::DeformableDecoderLayer;
use d3g_model::deformable::detector::reset_parameters;
use d3g_model::deformable::encoder::{encoder_reference_points, DeformableEncoderLayer};
use d3g_model::deformable::msda::{Levels, MsDeformAttnConfig};
use d3g_model::detr::ClassHead;
use d3g_model::position_encoding::PositionEmbeddingSine;
use d3g_model::transformer::TransformerConfig;

use crate::detr_gradients::{check, params, rand_var, with_inputs};

fn build(cfg: &D3gConfig) -> (D3g, VarMap) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = D3g::new(cfg, vb).unwrap();
    (model, vm)
}

fn images(cfg: &D3gConfig, b: usize) -> Tensor {
    let s = cfg.detr.image_size;
    Tensor::randn(0f32, 1.0, (b, cfg.input_channels(), s, s), &Device::Cpu).unwrap()
}

#[test]
fn outputs_have_the_detr_layout_with_either_class_head() {
    for sigmoid in [false, true] {
        let mut cfg = D3gConfig::tiny_deformable();
        cfg.detr.deformable.as_mut().unwrap().sigmoid_classes = sigmoid;
        let (model, _) = build(&cfg);
        let out = model
            .forward(&images(&cfg, 2), ForwardOptions::inference())
            .unwrap();
        let (q, c, d) = (
            cfg.detr.num_queries,
            cfg.detr.num_classes,
            cfg.detr.hidden_dim,
        );
        let logits = if sigmoid { c } else { c + 1 };
        assert_eq!(out.detr.pred_logits.dims(), [2, q, logits]);
        assert_eq!(out.detr.pred_boxes.dims(), [2, q, 4]);
        assert_eq!(out.detr.hs.dims(), [cfg.detr.dec_layers, 2, q, d]);
        assert_eq!(out.detr.aux_outputs.len(), cfg.detr.dec_layers - 1);
        assert!(out.detr.enc_outputs.is_none() && out.detr.denoising.is_empty());
        let head = if sigmoid {
            ClassHead::Sigmoid
        } else {
            ClassHead::Softmax
        };
        assert_eq!(out.detr.class_head, head);
        let graph = out.graph_logits.as_ref().unwrap();
        assert_eq!(graph.dims(), [cfg.detr.dec_layers, 2, q, q]);
        // A sigmoid head scores every class (none is "no object"), each in (0, 1).
        let det = postprocess(&out, 1, 64.0, 64.0).unwrap();
        assert_eq!(det.scores.len(), q);
        assert!(det.labels.iter().all(|&l| (l as usize) < c));
        if sigmoid {
            let expected = candle_nn::ops::sigmoid(&out.detr.pred_logits.get(1).unwrap())
                .unwrap()
                .max(D::Minus1)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (s, e) in det.scores.iter().zip(expected) {
                assert!((s - e as f64).abs() < 1e-6, "{s} vs {e}");
            }
        }
    }
}

#[test]
fn parameters_carry_the_reference_state_dict_names() {
    let cfg = D3gConfig::tiny_deformable();
    let (_, vm) = build(&cfg);
    let data = vm.data().lock().unwrap();
    let d = cfg.detr.hidden_dim;
    let shape = |k: &str| -> Vec<usize> {
        data.get(k)
            .unwrap_or_else(|| panic!("no parameter {k}"))
            .dims()
            .to_vec()
    };
    // Backbone levels are 1×1 projections of the last three stages (8, 16, 16 channels);
    // the extra level is a 3×3 convolution of the last stage.
    assert_eq!(shape("input_proj.0.0.weight"), [d, 8, 1, 1]);
    assert_eq!(shape("input_proj.2.0.weight"), [d, 16, 1, 1]);
    assert_eq!(shape("input_proj.3.0.weight"), [d, 16, 3, 3]);
    assert_eq!(shape("input_proj.3.1.weight"), [d]);
    assert_eq!(shape("transformer.level_embed"), [4, d]);
    assert_eq!(shape("transformer.reference_points.weight"), [2, d]);
    assert_eq!(shape("query_embed.weight"), [cfg.detr.num_queries, 2 * d]);
    // M = 4 heads, L = 4 levels, P = 2 points.
    let enc = "transformer.encoder.layers.0.self_attn";
    assert_eq!(shape(&format!("{enc}.sampling_offsets.weight")), [64, d]);
    assert_eq!(shape(&format!("{enc}.attention_weights.weight")), [32, d]);
    assert_eq!(shape(&format!("{enc}.value_proj.weight")), [d, d]);
    let dec = "transformer.decoder.layers.1";
    assert_eq!(shape(&format!("{dec}.cross_attn.output_proj.bias")), [d]);
    assert_eq!(
        shape(&format!("{dec}.self_attn.in_proj_weight")),
        [3 * d, d]
    );
    for norm in ["norm1", "norm2", "norm3"] {
        assert_eq!(shape(&format!("{dec}.{norm}.weight")), [d]);
    }
    assert_eq!(shape("class_embed.0.weight"), [cfg.detr.num_classes + 1, d]);
    assert_eq!(shape("bbox_embed.0.layers.2.weight"), [4, d]);
    for absent in [
        "transformer.decoder.norm.weight",
        "class_embed.1.weight",
        "input_proj.weight",
    ] {
        assert!(!data.contains_key(absent), "{absent} should not exist");
    }
}

#[test]
fn after_the_reference_init_boxes_start_on_their_reference_points() {
    let cfg = D3gConfig::tiny_deformable();
    let (model, vm) = build(&cfg);
    reset_parameters(&cfg.detr, &vm).unwrap();
    let data = vm.data().lock().unwrap();
    let get = |k: &str| data[k].as_tensor().clone();
    let bias = get("transformer.encoder.layers.0.self_attn.sampling_offsets.bias")
        .to_vec1::<f32>()
        .unwrap();
    // Head 0 points along +x at distances 1, 2 on every level; head 1 (θ = π/2 with 4
    // heads) along +y.
    assert_eq!(&bias[..4], &[1.0, 0.0, 2.0, 0.0]);
    let head1 = &bias[16..20];
    assert!(
        head1[0].abs() < 1e-6 && head1[1] == 1.0 && head1[3] == 2.0,
        "{head1:?}"
    );
    let query_embed = get("query_embed.weight");
    let w = get("transformer.reference_points.weight");
    let b = get("transformer.reference_points.bias");
    drop(data);
    let d = cfg.detr.hidden_dim;
    let query_pos = query_embed.narrow(1, 0, d).unwrap();
    let reference = candle_nn::ops::sigmoid(
        &query_pos
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap(),
    )
    .unwrap();
    let out = model
        .forward(&images(&cfg, 1), ForwardOptions::inference())
        .unwrap();
    let boxes = out.detr.pred_boxes.get(0).unwrap();
    let centres = boxes.narrow(1, 0, 2).unwrap();
    let diff = (centres - &reference)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        diff < 1e-5,
        "box centres are {diff} from the reference points"
    );
    let side = 1.0 / (1.0 + 2f32.exp());
    let sides = boxes.narrow(1, 2, 2).unwrap().flatten_all().unwrap();
    for s in sides.to_vec1::<f32>().unwrap() {
        assert!((s - side).abs() < 1e-6, "{s} vs sigmoid(-2) = {side}");
    }
}

#[test]
fn the_deformable_sine_embedding_sits_at_cell_centres() {
    let pe = PositionEmbeddingSine::deformable(4);
    let v = pe.values(2, 1);
    // Rows of a 2-row map are at (i + 0.5) / 2 · 2π: π/2 and 3π/2; channel 0 is sin.
    let (first, second) = (v[0] as f64, v[1] as f64);
    assert!(
        (first - 1.0).abs() < 1e-5 && (second + 1.0).abs() < 1e-5,
        "{v:?}"
    );
    let detr = PositionEmbeddingSine::detr(4).values(2, 1);
    assert!((detr[0] as f64 - std::f64::consts::PI.sin()).abs() < 1e-5);
}

#[test]
fn encoder_reference_points_are_cell_centres_of_each_level() {
    let levels = Levels::new(vec![(2, 3), (1, 1)]).unwrap();
    let r = encoder_reference_points(&levels, DType::F64, &Device::Cpu).unwrap();
    assert_eq!(r.dims(), [1, 7, 2, 2]);
    let r = r.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    // Token 4 is row 1, column 1 of the 2×3 level, repeated for both levels it samples.
    assert_eq!(&r[16..20], &[0.5, 0.75, 0.5, 0.75]);
    // Token 6 is the 1×1 level.
    assert_eq!(&r[24..28], &[0.5, 0.5, 0.5, 0.5]);
}

fn tcfg() -> TransformerConfig {
    TransformerConfig {
        d_model: 8,
        nhead: 2,
        num_encoder_layers: 1,
        num_decoder_layers: 1,
        dim_feedforward: 12,
        dropout: 0.1, // inactive: the checks run with train = false
        pre_norm: false,
    }
}

/// Every variable of `vm` redrawn from N(0, σ²), so that no check runs at the
/// zero-initialised (degenerate) offsets and attention weights.
fn randomize(vm: &VarMap, sigma: f64) -> Result<()> {
    for (_, v) in params(vm) {
        v.set(&(Tensor::randn(0f64, 1.0, v.shape(), &Device::Cpu)? * sigma)?)?;
    }
    Ok(())
}

fn levels() -> Levels {
    Levels::new(vec![(3, 4), (2, 2)]).unwrap()
}

fn msda_cfg() -> MsDeformAttnConfig {
    MsDeformAttnConfig {
        d_model: 8,
        n_levels: 2,
        n_heads: 2,
        n_points: 2,
    }
}

#[test]
fn deformable_encoder_layer_gradients_match_finite_differences() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let layer = DeformableEncoderLayer::new(&tcfg(), msda_cfg(), vb.pp("enc")).unwrap();
    randomize(&vm, 0.3)?;
    let lv = levels();
    let src = rand_var(&[2, lv.total(), 8])?;
    let pos = Tensor::randn(0f64, 1.0, (2, lv.total(), 8), &Device::Cpu)?;
    let reference = encoder_reference_points(&lv, DType::F64, &Device::Cpu)
        .unwrap()
        .broadcast_as((2, lv.total(), 2, 2))?
        .contiguous()?;
    let vars = with_inputs(&vm, &[("src", &src)]);
    check(&vars, &|| {
        layer
            .forward(src.as_tensor(), &pos, &reference, &lv, false)
            .map_err(candle_core::Error::wrap)
    })
}

#[test]
fn deformable_decoder_layer_gradients_match_finite_differences() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let layer = DeformableDecoderLayer::new(&tcfg(), msda_cfg(), vb.pp("dec")).unwrap();
    randomize(&vm, 0.3)?;
    let lv = levels();
    let tgt = rand_var(&[2, 3, 8])?;
    let memory = rand_var(&[2, lv.total(), 8])?;
    let query_pos = Tensor::randn(0f64, 1.0, (2, 3, 8), &Device::Cpu)?;
    let reference = Var::from_tensor(&Tensor::rand(0.1f64, 0.9, (2, 3, 2, 2), &Device::Cpu)?)?;
    let vars = with_inputs(
        &vm,
        &[
            ("tgt", &tgt),
            ("memory", &memory),
            ("reference", &reference),
        ],
    );
    check(&vars, &|| {
        layer
            .forward(
                tgt.as_tensor(),
                &query_pos,
                reference.as_tensor(),
                memory.as_tensor(),
                &lv,
                false,
            )
            .map_err(candle_core::Error::wrap)
    })
}

#[test]
fn every_parameter_of_the_whole_model_receives_a_gradient() {
    // At 128² the extra level is 2 × 2, so its group norm has more than one value per group.
    let mut cfg = D3gConfig::tiny_deformable().with_input_channels(4);
    cfg.detr.image_size = 128;
    let (model, vm) = build(&cfg);
    // Move the zero-initialised weights off zero (as one optimiser step would): at zero
    // offsets and attention weights the query positions (and the level embedding in
    // them) reach nothing, hiding their gradients.
    for (name, var) in vm.data().lock().unwrap().iter() {
        let zero_init = [
            "sampling_offsets.",
            "attention_weights.",
            "in_proj_bias",
            "out_proj.bias",
        ];
        if zero_init.iter().any(|p| name.contains(p)) {
            var.set(&Tensor::randn(0f32, 0.1, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let out = model
        .forward(&images(&cfg, 2), ForwardOptions::training())
        .unwrap();
    let graph = out.graph_logits.as_ref().unwrap();
    let mut loss = (out.detr.pred_logits.sqr().unwrap().mean_all().unwrap()
        + out.detr.pred_boxes.mean_all().unwrap())
    .unwrap();
    for (l, b) in &out.detr.aux_outputs {
        loss = (loss + l.sqr().unwrap().mean_all().unwrap() + b.mean_all().unwrap()).unwrap();
    }
    loss = (loss + graph.sqr().unwrap().mean_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    // The last graph layer's node stream feeds nothing (only edges reach `edge_cls`), as in
    // the reference.
    let last = format!(
        "graph_embed.graph_transformer_layers.{}.",
        cfg.graph.num_layers - 1
    );
    let node_path = ["attention.V.", "O_h.", "norm1_h.", "norm2_h.", "FFN_h_"];
    let mut missing = Vec::new();
    let mut checked = 0;
    for (name, var) in params(&vm) {
        // Batch-norm running statistics are buffers, updated in place, never trained.
        if name.contains("running_")
            || (name.starts_with(&last) && node_path.iter().any(|p| name.contains(p)))
        {
            continue;
        }
        let norm = grads
            .get(var.as_tensor())
            .map(|g| {
                g.sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        if !(norm > 0.0 && norm.is_finite()) {
            missing.push(name);
        }
        checked += 1;
    }
    assert!(missing.is_empty(), "no gradient reaches {missing:?}");
    assert!(checked > 80, "{checked}");
}
