//! The VMRD reader on `fixtures/vmrd/` (five 32×24 images written to the VMRD layout,
//! fixtures/README.md): records against hand-written expectations, bad annotations
//! reported with their file, the manifest's new fields through save and load, and the
//! loader refusing depth for an RGB-only dataset.

use std::path::Path;

use crate::common::fixture;
use d3g_data::build::{check_output, BuildConfig, BuildOutput};
use d3g_data::vmrd::{self, OneSided};
use d3g_data::{Dataset, Domain, Level, LoaderConfig, Manifest, Split};
use d3g_testkit::copy_tree;

fn cfg(seed: u64) -> BuildConfig {
    BuildConfig {
        seed,
        verify_images: true,
        previous: None,
    }
}

fn build(root: &Path) -> BuildOutput {
    vmrd::build_manifest(root, &cfg(0), &|_, _| {}).unwrap()
}

/// The record of image `id` as the fixture's XML says it, by hand: boxes are the 1-based
/// inclusive corners minus 1, labels the VMRN class indices, the graph `[i][j] = 1` when
/// object j lies on object i (j is a child of i).
struct Expected {
    boxes: Vec<[f32; 4]>,
    labels: Vec<u32>,
    object_ids: Vec<u32>,
    difficult: Vec<bool>,
    graph: Vec<Vec<u8>>,
    level: Level,
}

#[test]
fn the_fixture_tree_reads_as_written() {
    let out = build(&fixture("vmrd"));
    assert_eq!(out.skipped, vec![]);
    let m = &out.manifest;
    let ids: Vec<&str> = m.records.iter().map(|r| r.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "vmrd/00001",
            "vmrd/00002",
            "vmrd/00003",
            "vmrd/00004",
            "vmrd/00005"
        ]
    );
    let expected = [
        // box 1 ⊃ cup 2 ⊃ apple 3 (the apple's edge listed only under its father).
        Expected {
            boxes: vec![
                [0.0, 0.0, 19.0, 15.0],
                [4.0, 2.0, 13.0, 11.0],
                [7.0, 4.0, 11.0, 8.0],
            ],
            labels: vec![1, 18, 6],
            object_ids: vec![1, 2, 3],
            difficult: vec![],
            graph: vec![vec![0, 1, 0], vec![0, 0, 1], vec![0, 0, 0]],
            level: Level::Easy,
        },
        // "Mobile Phone" (index 4, first in the file) on a difficult notebook (index 1).
        Expected {
            boxes: vec![[9.0, 5.0, 17.0, 19.0], [1.0, 1.0, 29.0, 22.0]],
            labels: vec![8, 3],
            object_ids: vec![4, 1],
            difficult: vec![false, true],
            graph: vec![vec![0, 0], vec![1, 0]],
            level: Level::Trivial,
        },
        Expected {
            boxes: vec![[1.0, 2.0, 10.0, 8.0], [14.0, 9.0, 30.0, 13.0]],
            labels: vec![2, 4],
            object_ids: vec![1, 2],
            difficult: vec![],
            graph: vec![vec![0, 0], vec![0, 0]],
            level: Level::Trivial,
        },
        // glasses 2 on wallet 1 (listed only under the wallet's children), knife 3 apart.
        Expected {
            boxes: vec![
                [2.0, 3.0, 16.0, 17.0],
                [5.0, 5.0, 11.0, 9.0],
                [19.0, 1.0, 29.0, 21.0],
            ],
            labels: vec![21, 23, 16],
            object_ids: vec![1, 2, 3],
            difficult: vec![],
            graph: vec![vec![0, 1, 0], vec![0, 0, 0], vec![0, 0, 0]],
            level: Level::Easy,
        },
        // Test: apple 3 on cup 2 on box 1, tape 4 on box 1.
        Expected {
            boxes: vec![
                [0.0, 0.0, 31.0, 23.0],
                [3.0, 3.0, 13.0, 15.0],
                [5.0, 5.0, 9.0, 9.0],
                [19.0, 11.0, 27.0, 19.0],
            ],
            labels: vec![1, 18, 6, 15],
            object_ids: vec![1, 2, 3, 4],
            difficult: vec![],
            graph: vec![
                vec![0, 1, 0, 1],
                vec![0, 0, 1, 0],
                vec![0, 0, 0, 0],
                vec![0, 0, 0, 0],
            ],
            level: Level::Easy,
        },
    ];
    for (r, e) in m.records.iter().zip(&expected) {
        assert_eq!(r.domain, Domain::Vmrd, "{}", r.id);
        assert_eq!((r.width, r.height, r.crop), (32, 24, None), "{}", r.id);
        let stem = r.id.strip_prefix("vmrd/").unwrap();
        assert_eq!(r.scene, stem.parse::<u32>().unwrap());
        assert_eq!(
            r.rgb_path,
            Path::new("JPEGImages").join(format!("{stem}.jpg"))
        );
        assert_eq!(
            r.order_path,
            Path::new("Annotations").join(format!("{stem}.xml"))
        );
        assert_eq!(r.npz_path, Path::new(""));
        assert_eq!(r.boxes, e.boxes, "{}", r.id);
        assert_eq!(r.labels, e.labels, "{}", r.id);
        assert_eq!(r.object_ids, e.object_ids, "{}", r.id);
        assert_eq!(r.difficult, e.difficult, "{}", r.id);
        assert_eq!(r.graph, e.graph, "{}", r.id);
        assert_eq!(r.level, e.level, "{}", r.id);
    }
    // The test list is the test split; trainval is train plus a seeded tenth (one of four).
    let split = |id: &str| m.records.iter().find(|r| r.id == id).unwrap().split;
    assert_eq!(split("vmrd/00005"), Split::Test);
    let trainval: Vec<String> = (1..=4).map(|i| format!("{i:05}")).collect();
    let val = d3g_data::split::carve_val(&trainval, 0);
    assert_eq!(val.len(), 1);
    for id in &trainval {
        let want = if val.contains(id) {
            Split::Val
        } else {
            Split::Train
        };
        assert_eq!(split(&format!("vmrd/{id}")), want, "{id}");
    }
    // Trivial test images stay (the VMRN protocol scores all of them).
    assert!(out.excluded_trivial.is_empty());
    assert_eq!(
        out.one_sided,
        vec![
            OneSided {
                id: "vmrd/00001".into(),
                upper: 3,
                lower: 2,
                listed_in: "father".into()
            },
            OneSided {
                id: "vmrd/00004".into(),
                upper: 2,
                lower: 1,
                listed_in: "children".into()
            },
        ]
    );
    // A re-run with the manifest reuses every record and finds the same one-sided edges.
    let again = vmrd::build_manifest(
        &fixture("vmrd"),
        &BuildConfig {
            previous: Some(m.clone()),
            ..cfg(0)
        },
        &|_, _| {},
    )
    .unwrap();
    assert_eq!((again.reused, &again.manifest), (5, m));
    assert_eq!(again.one_sided, out.one_sided);
}

fn replace(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{} has no `{from}`", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).unwrap();
}

#[test]
fn bad_images_are_skipped_naming_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("vmrd");
    copy_tree(&fixture("vmrd"), &root);
    let ann = |id: &str| root.join(format!("Annotations/{id}.xml"));
    // Not well-formed: an unclosed element.
    replace(&ann("00001"), "</annotation>", "");
    replace(
        &ann("00002"),
        "<name>notebook</name>",
        "<name>laptop</name>",
    );
    // The banana's father names an index no object has.
    replace(
        &ann("00003"),
        "<father></father>",
        "<father><num>9</num></father>",
    );
    // The wallet lies on the glasses that lie on it.
    replace(
        &ann("00004"),
        "<father></father>",
        "<father><num>2</num></father>",
    );
    std::fs::remove_file(root.join("JPEGImages/00005.jpg")).unwrap();
    let out = build(&root);
    assert!(out.manifest.records.is_empty());
    let got: Vec<(&str, &str, &str)> = out
        .skipped
        .iter()
        .map(|s| (s.id.as_str(), s.kind.as_str(), s.reason.as_str()))
        .collect();
    let shown = |p: &Path| p.display().to_string();
    let want = [
        (
            "vmrd/00001",
            "bad_xml",
            format!("{}: not well-formed XML: ", shown(&ann("00001"))),
        ),
        (
            "vmrd/00002",
            "unknown_class",
            format!(
                "{}: object 2 (index 1): unknown class `laptop` (not one of the 31 VMRD classes)",
                shown(&ann("00002"))
            ),
        ),
        (
            "vmrd/00003",
            "bad_xml",
            format!(
                "{}: object 1 (index 1): father 9 names no object of this image (indices: 1, 2)",
                shown(&ann("00003"))
            ),
        ),
        (
            "vmrd/00004",
            "cycle",
            format!(
                "{}: the dependency graph has a cycle: index ",
                shown(&ann("00004"))
            ),
        ),
        (
            "vmrd/00005",
            "missing_file",
            format!(
                "{}: missing RGB image (.jpg)",
                shown(&root.join("JPEGImages/00005.jpg"))
            ),
        ),
    ];
    assert_eq!(got.len(), want.len(), "{got:?}");
    for ((id, kind, reason), (want_id, want_kind, want_reason)) in got.iter().zip(&want) {
        assert_eq!((*id, *kind), (*want_id, *want_kind), "{reason}");
        assert!(reason.starts_with(want_reason.as_str()), "{reason}");
    }
    assert!(
        got[3].2.contains("index 1 -> index 2 -> index 1")
            || got[3].2.contains("index 2 -> index 1 -> index 2"),
        "{}",
        got[3].2
    );
    // Nothing usable: the error says why, with the reasons.
    let err = out.check_usable().unwrap_err().to_string();
    assert!(err.contains("all 5 views skipped"), "{err}");
    assert!(err.contains("unknown class `laptop`"), "{err}");
}

#[test]
fn an_unusable_root_is_an_error_naming_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let err = vmrd::build_manifest(dir.path(), &cfg(0), &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("Annotations: missing VMRD Annotations/ folder"),
        "{err}"
    );
    std::fs::create_dir(dir.path().join("Annotations")).unwrap();
    let err = vmrd::build_manifest(dir.path(), &cfg(0), &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ImageSets/Main/trainval.txt: missing VMRD split list"),
        "{err}"
    );
}

#[test]
fn split_list_problems_are_reported_per_image() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("vmrd");
    copy_tree(&fixture("vmrd"), &root);
    std::fs::write(root.join("ImageSets/Main/test.txt"), "00005\n00004\n../x\n").unwrap();
    let out = build(&root);
    let kinds: Vec<(&str, &str)> = out
        .skipped
        .iter()
        .map(|s| (s.id.as_str(), s.kind.as_str()))
        .collect();
    assert_eq!(
        kinds,
        [
            ("vmrd/../x", "bad_split_list"),
            ("vmrd/00004", "bad_split_list")
        ]
    );
    assert!(out.skipped[1]
        .reason
        .contains("also listed in ImageSets/Main/trainval.txt"));
    assert_eq!(out.manifest.records.len(), 4);
    assert!(out.skipped.iter().all(|s| !s.is_scene_folder()));
}

#[test]
fn the_new_fields_survive_save_and_load_and_old_manifests_still_load() {
    let dir = tempfile::tempdir().unwrap();
    let out = build(&fixture("vmrd"));
    let path = dir.path().join("vmrd.json");
    out.manifest.save(&path).unwrap();
    let loaded = Manifest::load(&path).unwrap();
    assert_eq!(loaded.records, out.manifest.records);
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let record = |k: usize| json["records"][k].clone();
    assert_eq!(record(1)["domain"], "vmrd");
    assert_eq!(record(1)["difficult"], serde_json::json!([false, true]));
    assert!(
        record(0).get("difficult").is_none(),
        "no flag set: not written"
    );
    // A manifest from before the field (no `difficult` key anywhere) loads.
    let mut old = json.clone();
    for r in old["records"].as_array_mut().unwrap() {
        r.as_object_mut().unwrap().remove("difficult");
    }
    std::fs::write(&path, serde_json::to_vec(&old).unwrap()).unwrap();
    let loaded = Manifest::load(&path).unwrap();
    assert!(loaded.records.iter().all(|r| r.difficult.is_empty()));
    // A flag list of the wrong length is refused with the record named.
    let mut bad = json;
    bad["records"][1]["difficult"] = serde_json::json!([true]);
    std::fs::write(&path, serde_json::to_vec(&bad).unwrap()).unwrap();
    let err = Manifest::load(&path).unwrap_err().to_string();
    assert!(err.contains("record vmrd/00002: 2 boxes"), "{err}");
}

#[test]
fn the_loader_reads_the_jpegs_and_refuses_depth() {
    let m = build(&fixture("vmrd")).manifest;
    let config = LoaderConfig {
        image_size: 16,
        augment: false,
        cache: false,
        depth: false,
        masks: false,
    };
    let test = Dataset::new(&m, Split::Test, config.clone()).unwrap();
    let sample = test.get(0, 0).unwrap();
    assert_eq!((sample.id.as_str(), sample.size), ("vmrd/00005", (16, 16)));
    assert_eq!(sample.labels, vec![1, 18, 6, 15]);
    // Scaled by 16/32 and 16/24.
    let want = [1.5, 2.0, 6.5, 10.0];
    assert!(
        sample.boxes[1]
            .iter()
            .zip(want)
            .all(|(a, b)| (a - b).abs() < 1e-5),
        "{:?}",
        sample.boxes[1]
    );
    let err = Dataset::new(
        &m,
        Split::Test,
        LoaderConfig {
            depth: true,
            masks: false,
            ..config
        },
    )
    .err()
    .expect("depth on VMRD is refused")
    .to_string();
    assert!(
        err.contains("record vmrd/00005 is a VMRD image (RGB only, no depth map)"),
        "{err}"
    );
}

#[test]
fn an_output_inside_the_vmrd_tree_is_refused() {
    let root = fixture("vmrd");
    let err = check_output(&root, &root.join("Annotations/00001.xml"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("00001.xml: refusing to overwrite"), "{err}");
}
