//! Loading detectron2 weights by name (`load_detectron2`): strictness, class-specific
//! predictors re-initialised, relation heads allowed missing, the RGB → RGB-D stem; and the
//! converter scripts/convert_detectron2_to_safetensors.py on a model-zoo style `.pkl` it
//! writes itself and on a `torch.save` checkpoint (fixtures/rcnn/detectron2_checkpoint.pth),
//! run with numpy alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use d3g_model::weights::save_tensors;
use d3g_model::ModelError;
use d3g_rcnn::backbone::STEM_WEIGHT_KEY;
use d3g_rcnn::weights::{Detectron2LoadOptions, D3G_RELATION_HEAD_PREFIXES};
use d3g_rcnn::{load_detectron2, NormKind, RcnnBackbone, RcnnBackboneConfig, RcnnError};
use safetensors::SafeTensors;

use crate::backbone::{build, fixture_path};
use crate::fixtures::{flat, get};

fn tensors(vm: &VarMap) -> BTreeMap<String, Tensor> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect()
}

fn values(vm: &VarMap) -> BTreeMap<String, Vec<f64>> {
    tensors(vm)
        .iter()
        .map(|(k, t)| (k.clone(), flat(t)))
        .collect()
}

fn detector() -> Detectron2LoadOptions {
    Detectron2LoadOptions::detector(&D3G_RELATION_HEAD_PREFIXES)
}

fn frozen_tiny() -> RcnnBackboneConfig {
    RcnnBackboneConfig {
        norm: NormKind::Frozen,
        ..RcnnBackboneConfig::tiny()
    }
}

/// A state-dict error's message, which must name the file.
fn state_dict_error(e: RcnnError, path: &Path) -> String {
    match &e {
        RcnnError::Model(ModelError::StateDict { path: p, .. }) => assert_eq!(p, path),
        other => panic!("expected a state-dict error, got {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    msg
}

#[test]
fn missing_and_misshapen_keys_are_errors_naming_them() {
    let dir = tempfile::tempdir().unwrap();
    let (_, source) = build(&frozen_tiny(), DType::F32);
    let mut file = tensors(&source);
    let missing = "backbone.bottom_up.res3.0.conv2.norm.running_var";
    let misshapen = "backbone.fpn_output4.weight";
    file.remove(missing);
    file.insert(
        misshapen.into(),
        Tensor::zeros((4, 4, 1, 1), DType::F32, &Device::Cpu).unwrap(),
    );
    let path = dir.path().join("broken.safetensors");
    save_tensors(&file, &path).unwrap();

    let (_, target) = build(&frozen_tiny(), DType::F32);
    let before = values(&target);
    let e = load_detectron2(&target, &path, &detector()).unwrap_err();
    let msg = state_dict_error(e, &path);
    assert!(msg.contains(&format!("missing keys: {missing}")), "{msg}");
    assert!(
        msg.contains(&format!(
            "shape mismatch: {misshapen} model [4, 4, 3, 3] file [4, 4, 1, 1]"
        )),
        "{msg}"
    );
    assert_eq!(values(&target), before, "a failed load changed the model");

    // Lenient, the same file loads what matches and reports the rest.
    let lenient = Detectron2LoadOptions {
        strict: false,
        ..detector()
    };
    let report = load_detectron2(&target, &path, &lenient).unwrap();
    assert_eq!(report.missing, [missing]);
    assert_eq!(report.shape_mismatches.len(), 1);
    assert_eq!(report.shape_mismatches[0].key, misshapen);
}

/// A tiny backbone plus stand-ins for the detector's class-specific predictors (for
/// `classes` classes, box head width 8) and a relation-head parameter, all under `vm`.
fn detector_model(classes: usize, with_relation_head: bool) -> VarMap {
    let (_, vm) = build(&frozen_tiny(), DType::F32);
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let init = Init::Randn {
        mean: 0.0,
        stdev: 0.01,
    };
    let p = vb.pp("roi_heads");
    p.get_with_hints((classes + 1, 8), "box_predictor.cls_score.weight", init)
        .unwrap();
    p.get_with_hints(classes + 1, "box_predictor.cls_score.bias", init)
        .unwrap();
    p.get_with_hints((4 * classes, 8), "box_predictor.bbox_pred.weight", init)
        .unwrap();
    p.get_with_hints((classes, 4, 1, 1), "mask_head.predictor.weight", init)
        .unwrap();
    p.get_with_hints((3, 4), "mask_head.mask_fcn1.weight", init)
        .unwrap();
    if with_relation_head {
        p.get_with_hints((3, 6), "relation_head.6.weight", init)
            .unwrap();
    }
    vm
}

#[test]
fn class_specific_predictors_are_reinitialised_and_relation_heads_may_be_missing() {
    let dir = tempfile::tempdir().unwrap();
    // The pretrained detector: 97 classes, no relation head.
    let path = dir.path().join("rcnn_pretrain.safetensors");
    let pretrained = detector_model(97, false);
    save_tensors(&tensors(&pretrained), &path).unwrap();
    let file = values(&pretrained);

    // The relation stage: 98 classes and a relation head.
    let model = detector_model(98, true);
    let before = values(&model);
    let report = load_detectron2(&model, &path, &detector()).unwrap();
    let reinit = [
        "roi_heads.box_predictor.bbox_pred.weight",
        "roi_heads.box_predictor.cls_score.bias",
        "roi_heads.box_predictor.cls_score.weight",
        "roi_heads.mask_head.predictor.weight",
    ];
    assert_eq!(report.reinitialised, reinit);
    assert_eq!(report.missing, ["roi_heads.relation_head.6.weight"]);
    assert!(report.unexpected.is_empty() && report.widened.is_empty());
    let after = values(&model);
    for (key, v) in &after {
        if reinit.contains(&key.as_str()) || key.contains("relation_head") {
            assert_eq!(v, &before[key], "{key} was overwritten");
        } else {
            assert_eq!(v, &file[key], "{key} was not loaded");
        }
    }
    assert_eq!(report.loaded.len(), after.len() - 5);

    // Without the relation prefixes the missing head is an error naming it.
    let model = detector_model(98, true);
    let e = load_detectron2(&model, &path, &Detectron2LoadOptions::detector(&[])).unwrap_err();
    let msg = state_dict_error(e, &path);
    assert!(
        msg.contains("missing keys: roi_heads.relation_head.6.weight"),
        "{msg}"
    );
    // A shape change outside the predictors stays an error.
    let (_, vm) = build(&frozen_tiny(), DType::F32);
    let mut wide = tensors(&vm);
    wide.insert(
        "roi_heads.mask_head.mask_fcn1.weight".into(),
        Tensor::zeros((3, 5), DType::F32, &Device::Cpu).unwrap(),
    );
    let mut rest = tensors(&detector_model(98, false));
    rest.extend(wide);
    let odd = dir.path().join("odd.safetensors");
    save_tensors(&rest, &odd).unwrap();
    let e = load_detectron2(&detector_model(98, true), &odd, &detector()).unwrap_err();
    let msg = state_dict_error(e, &odd);
    assert!(
        msg.contains("shape mismatch: roi_heads.mask_head.mask_fcn1.weight"),
        "{msg}"
    );
}

#[test]
fn an_rgb_stem_widens_into_an_rgbd_one() {
    let dir = tempfile::tempdir().unwrap();
    let (_, rgb) = build(&frozen_tiny(), DType::F32);
    let path = dir.path().join("rgb.safetensors");
    save_tensors(&tensors(&rgb), &path).unwrap();
    let rgbd_cfg = RcnnBackboneConfig {
        input_channels: 4,
        ..frozen_tiny()
    };
    let (_, rgbd) = build(&rgbd_cfg, DType::F32);
    let report = load_detectron2(&rgbd, &path, &detector()).unwrap();
    assert_eq!(report.widened, [STEM_WEIGHT_KEY]);
    let stem = rgbd.data().lock().unwrap()[STEM_WEIGHT_KEY]
        .as_tensor()
        .copy()
        .unwrap();
    let source = rgb.data().lock().unwrap()[STEM_WEIGHT_KEY]
        .as_tensor()
        .copy()
        .unwrap();
    assert_eq!(stem.dims(), [4, 4, 7, 7]);
    assert_eq!(flat(&stem.narrow(1, 0, 3).unwrap()), flat(&source));
    assert!(flat(&stem.narrow(1, 3, 1).unwrap())
        .iter()
        .all(|&v| v == 0.0));
    // Not widened when asked not to: a strict shape error.
    let no_widen = Detectron2LoadOptions {
        widen_stem: false,
        ..detector()
    };
    let e = load_detectron2(&rgbd, &path, &no_widen).unwrap_err();
    assert!(state_dict_error(e, &path).contains(STEM_WEIGHT_KEY));
}

/// The interpreter for the converter: `$D3G_PYTHON`, else the workspace's `.venv/bin/python`
/// (scripts/test.sh makes it), else `python3`, the first that imports numpy. `None` (after
/// saying why) when none does; under `$CI` that is a failure instead.
pub fn python(what: &str) -> Option<PathBuf> {
    let workspace = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let candidates: Vec<PathBuf> = std::env::var_os("D3G_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain([workspace.join(".venv/bin/python"), PathBuf::from("python3")])
        .collect();
    for py in &candidates {
        let ok = Command::new(py)
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|o| o.status.success());
        if ok {
            return Some(py.clone());
        }
    }
    if std::env::var_os("CI").is_some() {
        panic!("CI is set but none of {candidates:?} imports numpy (run scripts/test.sh)");
    }
    eprintln!(
        "SKIPPED {what}: none of {candidates:?} imports numpy; run scripts/test.sh or set \
         D3G_PYTHON"
    );
    None
}

fn converter() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../scripts/convert_detectron2_to_safetensors.py")
}

/// Runs the converter; (success, stdout, stderr).
pub fn convert(py: &Path, input: &Path, output: &Path) -> (bool, String, String) {
    let out = Command::new(py)
        .arg(converter())
        .arg(input)
        .arg(output)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Writes `{"model": state, "__author__": ..., "matching_heuristics": True}` as a pickle of
/// numpy arrays, `state` given as JSON `{name: [dtype, shape, values]}`, plus detectron2's
/// `pixel_mean` / `pixel_std` and a `num_batches_tracked` counter.
const WRITE_PKL: &str = r#"
import json, pickle, sys
import numpy as np
spec = json.load(open(sys.argv[1]))
model = {k: np.asarray(v, dtype=d).reshape(s) for k, (d, s, v) in spec.items()}
model["pixel_mean"] = np.array([103.53, 116.28, 123.675], dtype=np.float32).reshape(3, 1, 1)
model["pixel_std"] = np.ones((3, 1, 1), dtype=np.float32)
model["backbone.bottom_up.res2.0.conv1.norm.num_batches_tracked"] = np.array(3, dtype=np.int64)
with open(sys.argv[2], "wb") as f:
    pickle.dump({"model": model, "__author__": "Detectron2 Model Zoo", "matching_heuristics": True}, f)
"#;

fn write_pkl(py: &Path, dir: &Path, name: &str, spec: serde_json::Value) -> PathBuf {
    let json = dir.join(format!("{name}.json"));
    std::fs::write(&json, spec.to_string()).unwrap();
    let pkl = dir.join(format!("{name}.pkl"));
    let out = Command::new(py)
        .args(["-c", WRITE_PKL])
        .arg(&json)
        .arg(&pkl)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    pkl
}

fn spec_of(vm: &VarMap) -> serde_json::Map<String, serde_json::Value> {
    tensors(vm)
        .iter()
        .map(|(k, t)| {
            let v = serde_json::json!(["float32", t.dims(), flat(t)]);
            (k.clone(), v)
        })
        .collect()
}

#[test]
fn converted_model_zoo_pickles_load_by_name_into_the_backbone() {
    let Some(py) = python("the detectron2 converter test") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cfg = frozen_tiny();
    let (source_model, source) = build(&cfg, DType::F32);
    let pkl = write_pkl(&py, dir.path(), "tiny", spec_of(&source).into());
    let out = dir.path().join("tiny.safetensors");
    let (ok, stdout, stderr) = convert(&py, &pkl, &out);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains(
            "skipped 3 non-parameters: backbone.bottom_up.res2.0.conv1.norm.num_batches_tracked, \
             pixel_mean, pixel_std"
        ),
        "{stdout}"
    );

    let vm = VarMap::new();
    let model =
        RcnnBackbone::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let report = load_detectron2(&vm, &out, &detector()).unwrap();
    assert_eq!(report.loaded.len(), 96);
    assert_eq!(values(&vm), values(&source));
    let x = Tensor::randn(0f32, 1.0, (1, 3, 64, 32), &Device::Cpu).unwrap();
    let (a, b) = (
        model.forward(&x, false).unwrap(),
        source_model.forward(&x, false).unwrap(),
    );
    for (a, b) in a.iter().zip(&b) {
        assert_eq!(flat(a), flat(b));
    }

    // Float64 arrays become float32; an integer array that is no counter is refused.
    let mut spec = spec_of(&source);
    spec.insert(
        "backbone.fpn_output2.bias".into(),
        serde_json::json!(["float64", [4], [0.5, 1.5, 2.5, 3.5]]),
    );
    let pkl = write_pkl(&py, dir.path(), "f64", spec.clone().into());
    let (ok, _, stderr) = convert(&py, &pkl, &out);
    assert!(ok, "{stderr}");
    let bytes = std::fs::read(&out).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(
        st.tensor("backbone.fpn_output2.bias").unwrap().dtype(),
        safetensors::Dtype::F32
    );
    assert_eq!(
        get(&st, "backbone.fpn_output2.bias").1,
        [0.5, 1.5, 2.5, 3.5]
    );
    spec.insert(
        "backbone.fpn_output2.bias".into(),
        serde_json::json!(["int64", [4], [0, 1, 2, 3]]),
    );
    let pkl = write_pkl(&py, dir.path(), "int", spec.into());
    let (ok, _, stderr) = convert(&py, &pkl, &out);
    assert!(!ok);
    assert!(
        stderr.contains("int.pkl") && stderr.contains("backbone.fpn_output2.bias: dtype int64"),
        "{stderr}"
    );

    // Not a checkpoint at all.
    let text = dir.path().join("notes.pkl");
    std::fs::write(&text, "not a pickle").unwrap();
    let (ok, _, stderr) = convert(&py, &text, &out);
    assert!(!ok);
    assert!(
        stderr.contains("notes.pkl")
            && stderr.contains("neither a pickle nor a torch.save archive"),
        "{stderr}"
    );
}

#[test]
fn torch_save_checkpoints_convert_without_torch() {
    let Some(py) = python("the detectron2 converter test on a .pth") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ckpt.safetensors");
    let (ok, stdout, stderr) = convert(&py, &fixture_path("detectron2_checkpoint.pth"), &out);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("skipped 3 non-parameters"), "{stdout}");
    assert!(stdout.contains("wrote 3 tensors"), "{stdout}");
    let bytes = std::fs::read(&out).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut names = st.names();
    names.sort();
    assert_eq!(
        names,
        [
            "backbone.fpn_lateral2.bias",
            "backbone.fpn_lateral2.weight",
            "backbone.fpn_output2.weight"
        ]
    );
    let (shape, v) = get(&st, "backbone.fpn_lateral2.weight");
    assert_eq!(shape, [4, 4, 1, 1]);
    assert_eq!(v, (0..16).map(|i| i as f64 * 0.25).collect::<Vec<_>>());
    // Was float64: now float32.
    assert_eq!(
        st.tensor("backbone.fpn_lateral2.bias").unwrap().dtype(),
        safetensors::Dtype::F32
    );
    assert_eq!(
        get(&st, "backbone.fpn_lateral2.bias").1,
        [-1.5, -0.5, 0.5, 1.5]
    );
    // A transposed (non-contiguous) (3, 2) → (2, 3) view, written in its logical order.
    let (shape, v) = get(&st, "backbone.fpn_output2.weight");
    assert_eq!(shape, [2, 3]);
    assert_eq!(v, [0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
}
