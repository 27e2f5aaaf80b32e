//! Safetensors I/O: a save/load round trip gives identical outputs, every kind of key
//! difference is reported (and is an error when strict) by name, corrupt files give a clear
//! error naming the file, and a synthetic COCO-shaped DETR checkpoint (92 classes) loads
//! into our 98-class detector with `class_embed` re-initialised.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Result as CResult, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::{D3gConfig, QuerySelection};
use d3g_model::d3g::{D3g, ForwardOptions};
use d3g_model::weights::{load_into, read_tensors, save, save_tensors, LoadOptions};
use d3g_model::ModelError;
use d3g_testkit::tensor::max_abs_diff;

fn build(cfg: &D3gConfig) -> (VarMap, D3g) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (vm.clone(), D3g::new(cfg, vb).expect("model builds"))
}

fn tensors(vm: &VarMap) -> BTreeMap<String, Tensor> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect()
}

fn outputs(model: &D3g, x: &Tensor) -> Vec<Tensor> {
    let out = model.forward(x, ForwardOptions::inference()).unwrap();
    vec![
        out.detr.pred_logits,
        out.detr.pred_boxes,
        out.graph_logits.unwrap(),
    ]
}

#[test]
fn round_trip_gives_identical_outputs() -> CResult<()> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let cfg = D3gConfig::tiny();
    let (vm1, m1) = build(&cfg);
    let x = Tensor::randn(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu)?;
    let before = outputs(&m1, &x);
    save(&vm1, &path).unwrap();
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["model.safetensors"]);

    let (vm2, m2) = build(&cfg);
    let fresh = outputs(&m2, &x);
    assert!(
        max_abs_diff(&before[0], &fresh[0]) > 0.0,
        "fresh init must differ, or this test proves nothing"
    );
    let report = load_into(&vm2, &path, &LoadOptions::strict()).unwrap();
    assert!(
        report.missing.is_empty()
            && report.unexpected.is_empty()
            && report.shape_mismatches.is_empty()
    );
    assert_eq!(report.loaded.len(), vm1.all_vars().len());
    let after = outputs(&m2, &x);
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(max_abs_diff(a, b), 0.0);
    }
    // overwriting an existing checkpoint works
    save(&vm2, &path).unwrap();
    assert_eq!(read_tensors(&path).unwrap().len(), report.loaded.len());
    Ok(())
}

fn expect_state_dict_error(vm: &VarMap, path: &Path, needles: &[&str]) {
    match load_into(vm, path, &LoadOptions::strict()) {
        Err(e @ ModelError::StateDict { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(&path.display().to_string()), "{msg}");
            for n in needles {
                assert!(msg.contains(n), "{n:?} not in {msg}");
            }
        }
        other => panic!("expected a state-dict error, got {other:?}"),
    }
}

#[test]
fn missing_unexpected_and_mismatched_keys_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = D3gConfig::tiny();
    let (vm, _m) = build(&cfg);
    let all = tensors(&vm);
    let dev = Device::Cpu;

    let mut missing = all.clone();
    missing.remove("transformer.decoder.norm.weight");
    let p = dir.path().join("missing.safetensors");
    save_tensors(&missing, &p).unwrap();
    expect_state_dict_error(
        &vm,
        &p,
        &["missing keys", "transformer.decoder.norm.weight"],
    );
    let r = load_into(&vm, &p, &LoadOptions::lenient()).unwrap();
    assert_eq!(
        r.missing,
        vec!["transformer.decoder.norm.weight".to_string()]
    );
    assert_eq!(r.loaded.len(), all.len() - 1);

    let mut extra = all.clone();
    extra.insert(
        "foo.bar".into(),
        Tensor::zeros(3, DType::F32, &dev).unwrap(),
    );
    let p = dir.path().join("extra.safetensors");
    save_tensors(&extra, &p).unwrap();
    expect_state_dict_error(&vm, &p, &["unexpected keys: foo.bar"]);
    let r = load_into(&vm, &p, &LoadOptions::lenient()).unwrap();
    assert_eq!(r.unexpected, vec!["foo.bar".to_string()]);

    let mut wrong = all.clone();
    wrong.insert(
        "class_embed.weight".into(),
        Tensor::zeros((5, 32), DType::F32, &dev).unwrap(),
    );
    let p = dir.path().join("wrong.safetensors");
    save_tensors(&wrong, &p).unwrap();
    expect_state_dict_error(
        &vm,
        &p,
        &["shape mismatch: class_embed.weight model [99, 32] file [5, 32]"],
    );
    let r = load_into(&vm, &p, &LoadOptions::lenient()).unwrap();
    assert_eq!(r.shape_mismatches.len(), 1);
    assert_eq!(r.shape_mismatches[0].key, "class_embed.weight");
}

#[test]
fn a_failed_strict_load_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = D3gConfig::tiny();
    let (vm_a, _a) = build(&cfg);
    let (vm_b, _b) = build(&cfg);
    let mut t = tensors(&vm_a);
    t.remove("class_embed.bias");
    let p = dir.path().join("partial.safetensors");
    save_tensors(&t, &p).unwrap();
    let before = tensors(&vm_b);
    assert!(load_into(&vm_b, &p, &LoadOptions::strict()).is_err());
    let after = tensors(&vm_b);
    for (k, v) in &before {
        assert_eq!(max_abs_diff(v, &after[k]), 0.0, "{k} changed");
    }
}

#[test]
fn corrupt_and_truncated_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = D3gConfig::tiny();
    let (vm, _m) = build(&cfg);
    let good = dir.path().join("good.safetensors");
    save(&vm, &good).unwrap();
    let bytes = std::fs::read(&good).unwrap();

    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"this is not a safetensors file at all").unwrap();
    for p in [&truncated, &garbage] {
        match load_into(&vm, p, &LoadOptions::strict()) {
            Err(e @ ModelError::Safetensors { .. }) => {
                assert!(e.to_string().contains(&p.display().to_string()), "{e}");
            }
            other => panic!(
                "expected a safetensors error for {}, got {other:?}",
                p.display()
            ),
        }
    }
    let absent = dir.path().join("absent.safetensors");
    assert!(matches!(
        load_into(&vm, &absent, &LoadOptions::strict()),
        Err(ModelError::Io { .. })
    ));
}

#[test]
fn coco_shaped_detector_checkpoint_loads_with_class_head_reinitialised() -> CResult<()> {
    let dir = tempfile::tempdir().unwrap();
    // A "COCO DETR" of our tiny shape: learned queries, 91 classes -> class_embed of 92 rows,
    // detector keys only (no graph_embed.*), as a converted facebookresearch/detr checkpoint.
    let mut coco = D3gConfig::tiny();
    coco.detr.query_selection = QuerySelection::Learned;
    coco.detr.num_classes = 91;
    let (vm_coco, _c) = build(&coco);
    let detector: BTreeMap<String, Tensor> = tensors(&vm_coco)
        .into_iter()
        .filter(|(k, _)| !k.starts_with("graph_embed."))
        .collect();
    assert_eq!(detector["class_embed.weight"].dims(), &[92, 32]);
    let p = dir.path().join("detr-coco.safetensors");
    save_tensors(&detector, &p).unwrap();

    let mut ours = coco.clone();
    ours.detr.num_classes = 98;
    let (vm, model) = build(&ours);
    let class_before = tensors(&vm)["class_embed.weight"].clone();
    expect_state_dict_error(&vm, &p, &["class_embed.weight", "graph_embed."]);

    let r = load_into(&vm, &p, &LoadOptions::detector_from_coco()).unwrap();
    assert_eq!(
        r.reinitialised,
        vec![
            "class_embed.bias".to_string(),
            "class_embed.weight".to_string()
        ]
    );
    assert!(r.unexpected.is_empty() && r.shape_mismatches.is_empty());
    assert!(!r.missing.is_empty() && r.missing.iter().all(|k| k.starts_with("graph_embed.")));
    assert_eq!(r.loaded.len(), detector.len() - 2);
    let now = tensors(&vm);
    for k in &r.loaded {
        assert_eq!(max_abs_diff(&now[k], &detector[k]), 0.0, "{k}");
    }
    assert_eq!(max_abs_diff(&now["class_embed.weight"], &class_before), 0.0);
    let out = model
        .forward(
            &Tensor::randn(0f32, 1.0, (1, 3, 64, 64), &Device::Cpu)?,
            ForwardOptions::inference(),
        )
        .unwrap();
    assert_eq!(out.detr.pred_logits.dims(), &[1, 8, 99]);
    Ok(())
}

/// A save whose rename fails (the target is a non-empty folder) is an error naming the target
/// and leaves no `.tmp` file behind.
#[test]
fn failed_save_leaves_no_tmp_file() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("model.safetensors");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), b"x").unwrap();
    let mut t = BTreeMap::new();
    t.insert(
        "w".to_string(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let err = save_tensors(&t, &target).unwrap_err().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, vec!["model.safetensors".to_string()], "{left:?}");
}

/// A hard link placed where the temporary file used to be (`<name>.tmp`), pointing at the
/// model's card, is not written through: the card keeps its bytes.
#[cfg(unix)]
#[test]
fn a_link_at_the_old_temporary_name_is_not_written_through() {
    let dir = tempfile::tempdir().unwrap();
    let card = dir.path().join("model.json");
    std::fs::write(&card, b"{\"card\": true}").unwrap();
    std::fs::hard_link(&card, dir.path().join("model.safetensors.tmp")).unwrap();
    let mut t = BTreeMap::new();
    t.insert(
        "w".to_string(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let target = dir.path().join("model.safetensors");
    save_tensors(&t, &target).unwrap();
    assert_eq!(std::fs::read(&card).unwrap(), b"{\"card\": true}");
    assert_eq!(read_tensors(&target).unwrap()["w"].dims(), &[3]);
}

/// A model with denoising queries starts from a checkpoint without them: its label
/// embedding stays fresh, everything else loads.
#[test]
fn denoising_model_loads_a_detector_without_a_label_embedding() {
    let dir = tempfile::tempdir().unwrap();
    let plain = D3gConfig::tiny();
    let (vm_plain, _p) = build(&plain);
    let p = dir.path().join("plain.safetensors");
    save_tensors(&tensors(&vm_plain), &p).unwrap();
    let mut dn = plain.clone();
    dn.detr.denoising = Some(d3g_model::config::DenoisingConfig::dn_detr(2));
    let (vm, _m) = build(&dn);
    expect_state_dict_error(&vm, &p, &["label_enc.weight"]);
    let r = load_into(&vm, &p, &LoadOptions::detector_from_coco()).unwrap();
    assert_eq!(r.missing, vec!["label_enc.weight".to_string()]);
    assert!(r.unexpected.is_empty() && r.shape_mismatches.is_empty());
}
