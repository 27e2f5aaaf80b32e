//! The assembled R-CNN baselines (`d3g_rcnn::model`): the paper-size models carry exactly
//! detectron2's Mask R-CNN R50-FPN state-dict keys and shapes (the list written out from
//! detectron2's definitions by scripts/detectron2_mask_rcnn_keys.py) plus their relation
//! head's; a detectron2 checkpoint written by that script, converted by
//! scripts/convert_detectron2_to_safetensors.py, loads by name into the small model; the
//! relation scores follow the heads' dense rules; losses and predictions run end to end.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_rcnn::model::{relation_scores, RcnnConfig, RcnnModel, RelationKind, RELATION_PREFIXES};
use d3g_rcnn::weights::{load_detectron2, Detectron2LoadOptions};
use d3g_rcnn::{ggnn_to_blocked_by, vmrn_to_blocked_by, ImageTargets};

use crate::detectron2_weights::{convert, python};

const KINDS: [RelationKind; 3] = [RelationKind::Vmrn, RelationKind::Gvmrn, RelationKind::Ggnn];

fn build(cfg: &RcnnConfig) -> (RcnnModel, VarMap) {
    let vm = VarMap::new();
    let model =
        RcnnModel::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    (model, vm)
}

fn shapes(vm: &VarMap) -> BTreeMap<String, Vec<usize>> {
    let data = vm.data().lock().unwrap();
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect()
}

fn is_relation(key: &str) -> bool {
    RELATION_PREFIXES.iter().any(|p| key.starts_with(p))
}

/// The class-specific layers: their class dimension differs between detectron2's 97-class
/// pretraining and the 98-class model (`load_detectron2` re-initialises them).
fn class_specific(key: &str) -> bool {
    key.starts_with("roi_heads.box_predictor.") || key.starts_with("roi_heads.mask_head.predictor.")
}

#[test]
fn paper_models_carry_detectron2_mask_rcnn_keys_and_their_relation_head() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/rcnn/mask_rcnn_R_50_FPN_keys.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let detectron2: BTreeMap<String, Vec<usize>> = serde_json::from_str(&text).unwrap();
    assert_eq!(detectron2.len(), 307);
    for kind in KINDS {
        let (_, vm) = build(&RcnnConfig::paper(kind));
        let ours = shapes(&vm);
        for (key, shape) in &detectron2 {
            let got = ours
                .get(key)
                .unwrap_or_else(|| panic!("{kind:?}: detectron2 key {key} missing"));
            if class_specific(key) {
                assert_eq!(got.len(), shape.len(), "{key}");
                assert_eq!(&got[1..], &shape[1..], "{key}");
                assert_ne!(got[0], shape[0], "{key}: 98 classes against 97");
            } else {
                assert_eq!(got, shape, "{kind:?}: {key}");
            }
        }
        let extra: Vec<&String> = ours
            .keys()
            .filter(|k| !detectron2.contains_key(*k))
            .collect();
        assert!(!extra.is_empty(), "{kind:?}: no relation head");
        assert!(
            extra.iter().all(|k| is_relation(k)),
            "{kind:?}: keys neither detectron2's nor the relation head's: {:?}",
            extra.iter().filter(|k| !is_relation(k)).collect::<Vec<_>>()
        );
    }
}

/// The script's config of the tiny model's widths, with detectron2's 97 classes.
fn tiny_spec(cfg: &RcnnConfig) -> serde_json::Value {
    let b = &cfg.backbone;
    serde_json::json!({
        "input_channels": b.input_channels, "stem_channels": b.stem_channels,
        "blocks": b.blocks, "bottleneck_channels": b.bottleneck_channels,
        "out_channels": b.out_channels, "fpn_channels": b.fpn_channels,
        "anchors_per_location": 3, "fc_dim": cfg.roi_heads.fc_dim, "num_classes": 97,
        "mask_conv_dim": cfg.roi_heads.mask_conv_dim,
        "mask_num_conv": cfg.roi_heads.mask_num_conv,
        "pooler_resolution": cfg.roi_heads.box_pooler_resolution,
    })
}

#[test]
fn a_converted_detectron2_checkpoint_loads_by_name_into_the_tiny_model() {
    let Some(py) = python("the detectron2 checkpoint test of the R-CNN model") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cfg = RcnnConfig::tiny(RelationKind::Gvmrn);
    let spec = dir.path().join("tiny.json");
    std::fs::write(&spec, tiny_spec(&cfg).to_string()).unwrap();
    let pkl = dir.path().join("model_final.pkl");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../scripts/detectron2_mask_rcnn_keys.py");
    let out = Command::new(&py)
        .arg(&script)
        .args([
            "pkl".as_ref(),
            spec.as_os_str(),
            pkl.as_os_str(),
            "7".as_ref(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let converted = dir.path().join("model_final.safetensors");
    let (ok, _, stderr) = convert(&py, &pkl, &converted);
    assert!(ok, "{stderr}");

    let (model, vm) = build(&cfg);
    let before = shapes(&vm);
    let report = load_detectron2(
        &vm,
        &converted,
        &Detectron2LoadOptions::detector(&RELATION_PREFIXES),
    )
    .unwrap();
    // Every detector key loads by name; the class-specific predictors (97 → 98 classes)
    // are re-initialised; the relation head stays fresh.
    let detector: Vec<&String> = before.keys().filter(|k| !is_relation(k)).collect();
    assert_eq!(
        report.loaded.len() + report.reinitialised.len(),
        detector.len()
    );
    assert_eq!(report.reinitialised.len(), 6, "{:?}", report.reinitialised);
    assert!(report.reinitialised.iter().all(|k| class_specific(k)));
    assert!(report.missing.iter().all(|k| is_relation(k)) && !report.missing.is_empty());
    // A loaded value is the file's.
    let bytes = std::fs::read(&converted).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let key = "backbone.fpn_output3.weight";
    let file = crate::fixtures::get(&st, key).1;
    let ours = vm.data().lock().unwrap()[key]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(ours.iter().map(|&v| v as f64).collect::<Vec<_>>(), file);
    // The loaded model predicts.
    let images = Tensor::randn(0f32, 1.0, (1, 3, 64, 64), &Device::Cpu).unwrap();
    let pred = model.predict(&images).unwrap();
    assert_eq!(pred.len(), 1);
}

#[test]
fn relation_scores_follow_the_heads_dense_rules() {
    // 3 objects; VMRN rows per triu pair (0,1), (0,2), (1,2).
    let vmrn = vec![
        vec![0.1, 0.8, 0.1], // 0 on 1
        vec![0.7, 0.2, 0.1], // nothing
        vec![0.2, 0.1, 0.7], // 2 on 1
    ];
    let scores = relation_scores(RelationKind::Vmrn, 3, &vmrn).unwrap();
    // blocked_by[i][j]: j lies on i.
    assert_eq!(scores[1][0], 0.8);
    assert_eq!(scores[0][1], 0.1);
    assert_eq!(scores[1][2], 0.7);
    assert_eq!(scores[2][1], 0.1);
    assert_eq!(scores[0][2], 0.1);
    let dense = vmrn_to_blocked_by(
        3,
        &vmrn
            .iter()
            .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
            .collect::<Vec<_>>(),
    )
    .unwrap();
    for i in 0..3 {
        for j in 0..3 {
            assert_eq!(dense[i][j] == 1, scores[i][j] > 0.5, "({i}, {j})");
        }
    }
    // Ordered pairs (0,1), (1,0) for 2 objects: A[s][d] = max(P(s,d)[1], P(d,s)[2]).
    let ordered = vec![vec![0.3, 0.3, 0.4], vec![0.2, 0.2, 0.6]];
    let scores = relation_scores(RelationKind::Ggnn, 2, &ordered).unwrap();
    // A[0][1] = max(0.3, 0.6) = 0.6 → blocked_by[1][0]; A[1][0] = max(0.2, 0.4) = 0.4.
    assert_eq!(scores[1][0], 0.6);
    assert_eq!(scores[0][1], 0.4);
    let dense = ggnn_to_blocked_by(
        2,
        &ordered
            .iter()
            .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
            .collect::<Vec<_>>(),
    )
    .unwrap();
    // The argmax rule sets both (class 2 wins on both nodes); the scores put the weaker one,
    // whose winning class has 0.4, below 0.5.
    assert_eq!(dense, vec![vec![0, 1], vec![1, 0]]);
    assert!(relation_scores(RelationKind::Gvmrn, 3, &ordered).is_err());
}

#[test]
fn losses_and_predictions_run_on_every_tiny_model() {
    for kind in KINDS {
        let cfg = RcnnConfig::tiny(kind);
        let (model, vm) = build(&cfg);
        let images = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu).unwrap();
        let targets = vec![
            ImageTargets {
                boxes: vec![
                    [4.0, 4.0, 30.0, 30.0],
                    [20.0, 10.0, 50.0, 40.0],
                    [8.0, 40.0, 24.0, 60.0],
                ],
                classes: vec![3, 7, 3],
                masks: None,
            },
            ImageTargets {
                boxes: vec![[10.0, 12.0, 40.0, 44.0]],
                classes: vec![5],
                masks: None,
            },
        ];
        let graphs = vec![
            vec![vec![0, 1, 0], vec![0, 0, 0], vec![1, 0, 0]],
            vec![vec![0]],
        ];
        let terms = model.losses(&images, &targets, &graphs, true, 3).unwrap();
        let names: Vec<&str> = terms.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "loss_rpn_cls",
                "loss_rpn_loc",
                "loss_cls",
                "loss_box_reg",
                "loss_relation"
            ],
            "{kind:?}"
        );
        let mut total = terms[0].1.clone();
        for (_, t) in &terms[1..] {
            total = (total + t).unwrap();
        }
        let grads = total.backward().unwrap();
        // The relation loss reaches the relation head.
        let data = vm.data().lock().unwrap();
        let reached = data
            .iter()
            .filter(|(k, _)| {
                is_relation(k) && !k.ends_with("running_mean") && !k.ends_with("running_var")
            })
            .any(|(_, v)| grads.get(v.as_tensor()).is_some());
        assert!(reached, "{kind:?}: no gradient reaches the relation head");
        drop(data);
        // Stage 1 has no relation loss; a graph of the wrong size is an error.
        let stage1 = model.losses(&images, &targets, &graphs, false, 3).unwrap();
        assert!(stage1.iter().all(|(n, _)| n != "loss_relation"));
        let bad = vec![vec![vec![0]], vec![vec![0]]];
        assert!(model.losses(&images, &targets, &bad, true, 3).is_err());
        let wrong = Tensor::zeros((1, 3, 32, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(model.predict(&wrong).is_err());
        for p in model.predict(&images).unwrap() {
            let n = p.boxes.len();
            assert_eq!(
                (p.labels.len(), p.scores.len(), p.blocked_by.len()),
                (n, n, n)
            );
            assert!(p
                .blocked_by
                .iter()
                .all(|r| r.len() == n && r.iter().all(|v| (0.0..=1.0).contains(v))));
        }
    }
}
