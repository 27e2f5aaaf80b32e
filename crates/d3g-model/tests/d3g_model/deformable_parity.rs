//! The whole Deformable DETR detector against an independent PyTorch implementation of the
//! reference (`fixtures/deformable/detector_*.safetensors`, made by
//! `scripts/torch_reference_deformable.py`): [`D3gConfig::tiny_deformable`]'s detector with
//! random weights (non-zero sampling offsets and attention weights, random BN statistics),
//! converted to our names by `scripts/convert_pth_to_safetensors.py`, on a batch of two
//! 64² images.
//!
//! Compared: the encoder memory, every decoder layer's output `hs`, and every layer's class
//! logits and boxes (the last as `pred_logits` / `pred_boxes`, the others as
//! `aux_outputs`), for the sigmoid class head (98 logits, the reference's) and the softmax
//! one (99). The fixture's weights and images are exact in f64, so the f64 model is held to
//! 1e-12 of the largest reference value (it achieves 5e-13 on the memory, 1.2e-13 on
//! the outputs); the f32 model to 5e-6 (1e-6 achieved).
//!
//! Out of scope: padded batches. This model takes same-size images without a padding mask
//! (valid ratios of 1), so the reference's padding masks, masked value rows and valid-ratio
//! scaling of the reference points are not exercised here (the MSDA layer's padding mask
//! is, in `msda_parity`).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::deformable::encoder::DeformableEncoder;
use d3g_model::deformable::msda::{Levels, MsDeformAttnConfig};
use d3g_model::detr::{ClassHead, DetrOutput};
use d3g_model::position_encoding::PositionEmbeddingSine;
use d3g_model::transformer::TransformerConfig;
use d3g_model::weights::{load_into, read_tensors, save_tensors, LoadOptions, LoadReport};
use d3g_model::ModelError;
use d3g_testkit::tensor::max_abs_diff;

/// Each dtype with the largest error allowed, relative to the largest reference value.
const DTYPES: [(DType, f64); 2] = [(DType::F64, 1e-12), (DType::F32, 5e-6)];

fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/deformable")
        .join(name)
}

fn fixture(name: &str) -> HashMap<String, Tensor> {
    read_tensors(&fixture_path(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// The fixture's configuration: the tiny Deformable preset with the reference's sigmoid
/// class head (or the softmax one).
fn config(sigmoid: bool) -> D3gConfig {
    let mut cfg = D3gConfig::tiny_deformable();
    cfg.detr.deformable.as_mut().unwrap().sigmoid_classes = sigmoid;
    cfg
}

/// Strict on every detector key; the graph head is not part of the fixture.
fn detector_only() -> LoadOptions {
    LoadOptions {
        allow_missing_prefixes: vec!["graph_embed.".into()],
        ..LoadOptions::strict()
    }
}

fn build(cfg: &D3gConfig, dtype: DType) -> (D3g, VarMap) {
    let vm = VarMap::new();
    let model = D3g::new(cfg, VarBuilder::from_varmap(&vm, dtype, &Device::Cpu)).unwrap();
    (model, vm)
}

/// The model of `cfg` in `dtype` with the fixture's weights (and, for the softmax head, its
/// class head), checking that every detector key came from the file.
fn loaded(cfg: &D3gConfig, dtype: DType) -> (D3g, VarMap) {
    let (model, vm) = build(cfg, dtype);
    let sigmoid = cfg.detr.deformable.unwrap().sigmoid_classes;
    let weights = fixture_path("detector_weights.safetensors");
    let report = if sigmoid {
        load_into(&vm, &weights, &detector_only()).unwrap()
    } else {
        let opts = LoadOptions {
            reinit_prefixes: vec!["class_embed.".into()],
            ..detector_only()
        };
        let report = load_into(&vm, &weights, &opts).unwrap();
        assert_eq!(
            report.reinitialised,
            ["class_embed.0.bias", "class_embed.0.weight"]
        );
        let head = fixture_path("detector_softmax_head.safetensors");
        let head_report = load_into(&vm, &head, &LoadOptions::lenient()).unwrap();
        assert_eq!(
            head_report.loaded,
            ["class_embed.0.bias", "class_embed.0.weight"]
        );
        report
    };
    assert!(report.unexpected.is_empty(), "{:?}", report.unexpected);
    assert!(
        report.missing.iter().all(|k| k.starts_with("graph_embed.")),
        "{:?}",
        report.missing
    );
    let detector_keys = vm
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|k| !k.starts_with("graph_embed."))
        .count();
    let from_file = report.loaded.len() + report.reinitialised.len();
    assert_eq!(
        from_file, detector_keys,
        "every detector key comes from the file"
    );
    (model, vm)
}

/// The fixture's input: u8 pixels `u` as `(u − 128) / 64`, exact in every float type.
fn images(io: &HashMap<String, Tensor>, dtype: DType) -> Tensor {
    ((io["pixels"].to_dtype(DType::F64).unwrap() - 128.0).unwrap() / 64.0)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// `max |a − b| / max |b|` (`b` the f64 reference).
fn relative(a: &Tensor, b: &Tensor) -> f64 {
    let a = a.to_dtype(DType::F64).unwrap();
    let scale = b
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    max_abs_diff(&a, b) / scale.max(f64::MIN_POSITIVE)
}

/// Every compared output's relative error, by name: `hs`, each layer's boxes, and the class
/// logits of each layer (sigmoid head) or of the last one (the softmax variant, whose
/// reference stores those only: the head is shared by every layer).
fn errors(out: &DetrOutput, io: &HashMap<String, Tensor>) -> Vec<(String, f64)> {
    let mut errs = vec![("hs".to_string(), relative(&out.hs, &io["hs"]))];
    let layer = |key: &str, l: usize| io[key].get(l).unwrap();
    let mut per_layer: Vec<(&Tensor, &Tensor)> =
        out.aux_outputs.iter().map(|(c, b)| (c, b)).collect();
    per_layer.push((&out.pred_logits, &out.pred_boxes));
    assert_eq!(per_layer.len(), io["hs"].dim(0).unwrap());
    for (l, (logits, boxes)) in per_layer.into_iter().enumerate() {
        errs.push((format!("boxes[{l}]"), relative(boxes, &layer("boxes", l))));
        if out.class_head == ClassHead::Sigmoid {
            let err = relative(logits, &layer("logits", l));
            errs.push((format!("logits[{l}]"), err));
        }
    }
    if out.class_head == ClassHead::Softmax {
        let err = relative(&out.pred_logits, &io["softmax_logits"]);
        errs.push(("softmax logits".to_string(), err));
    }
    errs
}

#[track_caller]
fn check(what: &str, errs: &[(String, f64)], tol: f64) {
    eprintln!("{what}: {errs:?}");
    for (name, err) in errs {
        assert!(
            *err <= tol,
            "{what} {name}: relative error {err:e} > {tol:e}"
        );
    }
}

#[test]
fn sigmoid_detector_matches_pytorch() {
    let io = fixture("detector_io.safetensors");
    let cfg = config(true);
    for (dtype, tol) in DTYPES {
        let (model, _) = loaded(&cfg, dtype);
        let out = model
            .forward(&images(&io, dtype), ForwardOptions::inference())
            .unwrap();
        assert_eq!(out.detr.class_head, ClassHead::Sigmoid);
        assert_eq!(out.detr.pred_logits.dims(), [2, 8, 98]);
        check(&format!("sigmoid {dtype:?}"), &errors(&out.detr, &io), tol);
    }
}

#[test]
fn softmax_detector_matches_pytorch() {
    let io = fixture("detector_io.safetensors");
    let cfg = config(false);
    for (dtype, tol) in DTYPES {
        let (model, _) = loaded(&cfg, dtype);
        let out = model
            .forward(
                &images(&io, dtype),
                ForwardOptions::inference().without_graph(),
            )
            .unwrap();
        assert_eq!(out.detr.class_head, ClassHead::Softmax);
        assert_eq!(out.detr.pred_logits.dims(), [2, 8, 99]);
        check(&format!("softmax {dtype:?}"), &errors(&out.detr, &io), tol);
    }
}

/// The encoder memory of the loaded model, assembled from its public parts as the
/// reference does it: the last three backbone stages through `input_proj.{0,1,2}` (1×1
/// convolution, `GroupNorm(32, d)`), the last stage through `input_proj.3` (3×3 stride 2),
/// positions = Deformable sine + `level_embed[l]`, then `transformer.encoder`.
fn encoder_memory(model: &D3g, vm: &VarMap, cfg: &D3gConfig, images: &Tensor) -> Tensor {
    let (dtype, dev) = (images.dtype(), images.device());
    let vb = VarBuilder::from_varmap(vm, dtype, dev);
    let var = |key: &str| vm.data().lock().unwrap()[key].as_tensor().clone();
    let d = cfg.detr.hidden_dim;
    let stages = model
        .detector()
        .backbone()
        .forward_stages(images, false)
        .unwrap();
    let project = |l: usize, x: &Tensor, stride: usize| -> Tensor {
        let (w, b) = (
            var(&format!("input_proj.{l}.0.weight")),
            var(&format!("input_proj.{l}.0.bias")),
        );
        let k = w.dim(2).unwrap();
        let y = x
            .conv2d(&w, k / 2, stride, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, d, 1, 1)).unwrap())
            .unwrap();
        let norm = candle_nn::group_norm(32, d, 1e-5, vb.pp("input_proj").pp(l).pp(1)).unwrap();
        norm.forward(&y).unwrap()
    };
    let n = stages.len();
    let srcs = [
        project(0, &stages[n - 3], 1),
        project(1, &stages[n - 2], 1),
        project(2, &stages[n - 1], 1),
        project(3, &stages[n - 1], 2),
    ];
    let level_embed = var("transformer.level_embed");
    let sine = PositionEmbeddingSine::deformable(d);
    let (mut flat, mut pos, mut shapes) = (vec![], vec![], vec![]);
    for (l, src) in srcs.iter().enumerate() {
        let (b, _, h, w) = src.dims4().unwrap();
        shapes.push((h, w));
        flat.push(src.reshape((b, d, h * w)).unwrap().transpose(1, 2).unwrap());
        let p = sine
            .forward(h, w, dtype, dev)
            .unwrap()
            .reshape((1, d, h * w))
            .unwrap();
        let p = p.transpose(1, 2).unwrap();
        pos.push(p.broadcast_add(&level_embed.get(l).unwrap()).unwrap());
    }
    let def = cfg.detr.deformable.unwrap();
    let tcfg = TransformerConfig {
        d_model: d,
        nhead: cfg.detr.nheads,
        num_encoder_layers: cfg.detr.enc_layers,
        num_decoder_layers: cfg.detr.dec_layers,
        dim_feedforward: cfg.detr.dim_feedforward,
        dropout: 0.0,
        pre_norm: false,
    };
    let msda = MsDeformAttnConfig {
        d_model: d,
        n_levels: def.num_feature_levels,
        n_heads: cfg.detr.nheads,
        n_points: def.enc_n_points,
    };
    let encoder = DeformableEncoder::new(&tcfg, msda, vb.pp("transformer").pp("encoder")).unwrap();
    let src = Tensor::cat(&flat, 1).unwrap().contiguous().unwrap();
    let pos = Tensor::cat(&pos, 1).unwrap().contiguous().unwrap();
    let levels = Levels::new(shapes).unwrap();
    assert_eq!(levels.shapes(), [(8, 8), (4, 4), (2, 2), (1, 1)]);
    encoder.forward(&src, &pos, &levels, false).unwrap()
}

#[test]
fn encoder_memory_matches_pytorch() {
    let io = fixture("detector_io.safetensors");
    let cfg = config(true);
    for (dtype, tol) in DTYPES {
        let (model, vm) = loaded(&cfg, dtype);
        let memory = encoder_memory(&model, &vm, &cfg, &images(&io, dtype));
        let err = relative(&memory, &io["memory"]);
        check(&format!("memory {dtype:?}"), &[("memory".into(), err)], tol);
    }
}

/// A state dict in the reference layout keeps a per-layer copy of the shared heads
/// (`class_embed.1.*`); the converter drops them. Loaded unconverted, strict loading names
/// such a key as unexpected, lenient loading reports it and loads the rest.
#[test]
fn an_unconverted_head_copy_is_an_unexpected_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("with-copy.safetensors");
    let mut tensors: std::collections::BTreeMap<String, Tensor> =
        fixture("detector_weights.safetensors")
            .into_iter()
            .collect();
    let copy = tensors["class_embed.0.weight"].clone();
    tensors.insert("class_embed.1.weight".into(), copy);
    save_tensors(&tensors, &path).unwrap();
    let cfg = config(true);
    let (_, vm) = build(&cfg, DType::F32);
    match load_into(&vm, &path, &detector_only()) {
        Err(ModelError::StateDict { details, .. }) => {
            assert!(
                details.contains("unexpected keys: class_embed.1.weight"),
                "{details}"
            )
        }
        other => panic!("expected a state-dict error, got {other:?}"),
    }
    let report: LoadReport = load_into(&vm, &path, &LoadOptions::lenient()).unwrap();
    assert_eq!(report.unexpected, ["class_embed.1.weight"]);
    assert!(report.loaded.contains(&"class_embed.0.weight".to_string()));
}
