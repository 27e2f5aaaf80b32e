//! The builder refuses or reports bad input instead of misreading it: an output path on the
//! dataset's own files, scene folders it cannot use, a build without a usable sample, images
//! whose extension lies, and a manifest root that only worked from one directory.

use crate::common;

use std::path::{Component, Path, PathBuf};

use common::{build, fixture};
use d3g_data::build::{build_manifest, check_output, report_path, write_report, BuildConfig};
use d3g_data::{Dataset, LoaderConfig, Manifest, Split};
use d3g_testkit::copy_tree;

fn tiny(root: &Path) {
    copy_tree(&fixture("synth/tiny"), root);
}

fn cfg(verify_images: bool) -> BuildConfig {
    BuildConfig {
        seed: 0,
        verify_images,
        previous: None,
    }
}

#[test]
fn an_output_path_on_the_datasets_own_files_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    tiny(&root);
    let order = root.join("dataset_sim/scene0/0_order.csv");
    let before = std::fs::read(&order).unwrap();
    let err = check_output(&root, &order).unwrap_err().to_string();
    assert!(
        err.contains("0_order.csv: refusing to overwrite: it lies inside the dataset under"),
        "{err}"
    );
    assert_eq!(std::fs::read(&order).unwrap(), before);
    // Any other file in the tree that is not a manifest, the root's own included.
    let notes = root.join("notes.json");
    std::fs::write(&notes, "{\"mine\": true}").unwrap();
    assert!(check_output(&root, &notes).is_err());
    // A path that does not exist yet, and a file outside the tree, are fine.
    let out = root.join("d3gd.json");
    check_output(&root, &out).unwrap();
    let outside = dir.path().join("elsewhere.txt");
    std::fs::write(&outside, "x").unwrap();
    check_output(&root, &outside).unwrap();
    // A manifest (and report) the builder wrote may be rebuilt in place.
    let built = build(&root);
    built.manifest.save(&out).unwrap();
    write_report(&report_path(&out), &built.skipped).unwrap();
    check_output(&root, &out).unwrap();
    // The report path counts too: here it would replace a dataset file.
    let other = root.join("m.json");
    std::fs::write(report_path(&other), "scene notes").unwrap();
    let err = check_output(&root, &other).unwrap_err().to_string();
    assert!(
        err.contains("m.json.skipped.json: refusing to overwrite"),
        "{err}"
    );
}

/// An output outside the tree by its path that is a hard link to one of the tree's files
/// is that file: refused, naming both.
#[cfg(unix)]
#[test]
fn an_output_hard_linked_to_a_dataset_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    tiny(&root);
    let order = root.join("dataset_sim/scene1/0_order.csv");
    let out = dir.path().join("d3gd.json");
    std::fs::hard_link(&order, &out).unwrap();
    let err = check_output(&root, &out).unwrap_err().to_string();
    assert!(
        err.contains("manifest output")
            && err.contains("dataset file")
            && err.contains("0_order.csv"),
        "{err}"
    );
    // The manifest and its report are one file.
    let m = dir.path().join("m.json");
    std::fs::write(&m, "{}").unwrap();
    std::fs::hard_link(&m, report_path(&m)).unwrap();
    let err = check_output(&root, &m).unwrap_err().to_string();
    assert!(
        err.contains("manifest output") && err.contains("skipped-sample report"),
        "{err}"
    );
}

#[cfg(unix)]
#[test]
fn a_scene_folder_reached_through_a_link_is_part_of_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    std::fs::create_dir_all(root.join("dataset_sim")).unwrap();
    let store = dir.path().join("store/scene0");
    copy_tree(&fixture("synth/tiny/dataset_sim/scene0"), &store);
    std::os::unix::fs::symlink(&store, root.join("dataset_sim/scene0")).unwrap();
    let err = check_output(&root, &store.join("1_rgb.png"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("1_rgb.png: refusing to overwrite"), "{err}");
}

#[test]
fn scene_folders_that_cannot_be_read_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    tiny(root);
    let sim = root.join("dataset_sim");
    copy_tree(&sim.join("scene1"), &sim.join("sceneabc"));
    std::fs::create_dir(sim.join("scene7")).unwrap();
    copy_tree(&sim.join("scene1"), &sim.join("scene01"));
    std::fs::write(sim.join("scene_list.txt"), "not a folder").unwrap();
    std::fs::create_dir_all(root.join("dataset_real/scene3")).unwrap();
    std::fs::copy(
        sim.join("scene0/0_rgb.png"),
        root.join("dataset_real/scene3/28_rgb.png"),
    )
    .unwrap();
    let out = build(root);
    assert_eq!(
        out.manifest.records.len(),
        4,
        "the good scenes are still read"
    );
    let folders: Vec<(&str, &str)> = out
        .skipped
        .iter()
        .filter(|s| s.is_scene_folder())
        .map(|s| (s.id.as_str(), s.kind.as_str()))
        .collect();
    assert_eq!(
        folders,
        [
            ("real/scene3", "empty_scene"),
            ("sim/scene01", "bad_scene_folder"),
            ("sim/scene7", "empty_scene"),
            ("sim/sceneabc", "bad_scene_folder"),
        ]
    );
    assert_eq!(out.skipped.len(), 4, "{:?}", out.skipped);
    let reason = |id: &str| &out.skipped.iter().find(|s| s.id == id).unwrap().reason;
    assert!(
        reason("sim/sceneabc").contains("sceneabc: folder name is not scene<N>"),
        "{}",
        reason("sim/sceneabc")
    );
    assert!(reason("sim/scene01").contains("scene number 1 is also scene1"));
    assert!(reason("sim/scene7").contains("scene7: no labelled view"));
    assert!(reason("real/scene3").contains("no <v>_order.csv or <v>_order.json"));
    out.check_usable().unwrap();
}

#[test]
fn a_build_without_a_usable_sample_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("bad");
    copy_tree(
        &fixture("synth/tiny/dataset_sim/scene0"),
        &root.join("dataset_sim/scene0"),
    );
    for v in 0..2 {
        std::fs::write(
            root.join(format!("dataset_sim/scene0/{v}_order.csv")),
            "0,x\n",
        )
        .unwrap();
    }
    std::fs::create_dir(root.join("dataset_sim/scene_old")).unwrap();
    let out = build(&root);
    assert!(out.manifest.records.is_empty());
    let err = out.check_usable().unwrap_err().to_string();
    for part in [
        "bad: no usable sample found: all 2 views skipped (2 bad_order)",
        "sim/scene0/0: ",
        "0_order.csv: line 1: column 2: `x` is not a number",
        "1 scene folders not read (sim/scene_old: ",
    ] {
        assert!(err.contains(part), "`{err}` lacks `{part}`");
    }
    // No view at all.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(empty.join("dataset_sim")).unwrap();
    let err = build(&empty).check_usable().unwrap_err().to_string();
    assert!(
        err.contains(
            "empty: no usable sample found: no labelled view in dataset_sim/ or dataset_real/"
        ),
        "{err}"
    );
}

#[test]
fn rgb_images_are_read_by_their_content() {
    let dir = tempfile::tempdir().unwrap();
    tiny(dir.path());
    // A JPEG under the PNG name the layout prescribes.
    let rgb = dir.path().join("dataset_sim/scene0/0_rgb.png");
    let img = image::open(&rgb).unwrap();
    img.save_with_format(&rgb, image::ImageFormat::Jpeg)
        .unwrap();
    for verify in [true, false] {
        let out = build_manifest(dir.path(), &cfg(verify), &|_, _| {}).unwrap();
        assert!(out.skipped.is_empty(), "verify {verify}: {:?}", out.skipped);
        assert_eq!(out.manifest.records.len(), 4);
    }
}

/// `to` relative to the current directory (both made absolute and canonical).
fn relative_to_cwd(to: &Path) -> PathBuf {
    let cwd = std::env::current_dir().unwrap().canonicalize().unwrap();
    let to = to.canonicalize().unwrap();
    let a: Vec<Component> = cwd.components().collect();
    let b: Vec<Component> = to.components().collect();
    let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..a.len() {
        out.push("..");
    }
    b[common..].iter().for_each(|c| out.push(c));
    out
}

fn first_sample_loads(m: &Manifest) {
    let loader = LoaderConfig {
        image_size: 32,
        augment: false,
        cache: false,
        depth: true,
        masks: false,
    };
    let ds = Dataset::new(m, Split::Train, loader).unwrap();
    assert!(!ds.is_empty());
    ds.get(0, 0).unwrap();
}

#[test]
fn a_relative_root_is_stored_relative_to_the_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    tiny(&data);
    let root = relative_to_cwd(&data);
    assert!(root.is_relative());
    let built = build_manifest(&root, &cfg(true), &|_, _| {}).unwrap();
    let path = dir.path().join("out/d3gd.json");
    built.manifest.save(&path).unwrap();
    let stored: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(stored["root"], "../data");
    let loaded = Manifest::load(&path).unwrap();
    assert_eq!(
        loaded.root.canonicalize().unwrap(),
        data.canonicalize().unwrap()
    );
    first_sample_loads(&loaded);
    // A rebuild with the root spelled as on the command line reuses every record.
    let again = build_manifest(
        &root,
        &BuildConfig {
            previous: Some(loaded),
            ..cfg(true)
        },
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(again.reused, 4);
    // A manifest whose relative root only works from the current directory still loads
    // (nested deeper than the `..`s of that root reach, so it means nothing from there).
    let mut old = stored.clone();
    old["root"] = serde_json::json!(root);
    let ups = root
        .components()
        .filter(|c| *c == Component::ParentDir)
        .count();
    let mut old_path = dir.path().to_path_buf();
    (0..=ups).for_each(|k| old_path.push(format!("d{k}")));
    std::fs::create_dir_all(&old_path).unwrap();
    assert!(!old_path.join(&root).exists());
    let old_path = old_path.join("old.json");
    std::fs::write(&old_path, serde_json::to_vec(&old).unwrap()).unwrap();
    let loaded = Manifest::load(&old_path).unwrap();
    assert_eq!(loaded.root, root);
    first_sample_loads(&loaded);
}
