//! The builder on generated trees: records agree with an independent scan of the arrays,
//! real-format views (view 3, crop, two-digit CSV) are read, bad inputs are reported by file,
//! and a re-run reuses every record and writes the same manifest.

use crate::common;

use std::path::Path;

use common::{build, fixture};
use d3g_data::build::{build_manifest, report_path, write_report, BuildConfig};
use d3g_data::npz::{self, Npz};
use d3g_data::synth::{write_view, SceneLayout};
use d3g_data::{Domain, Level, Manifest, Split};
use d3g_testkit::copy_tree;
use image::RgbImage;
use ndarray::Array2;

#[test]
fn records_match_an_independent_scan_of_the_arrays() {
    let root = fixture("synth/tiny");
    let out = build(&root);
    assert!(out.skipped.is_empty(), "{:?}", out.skipped);
    assert_eq!(out.manifest.records.len(), 4);
    for r in &out.manifest.records {
        let mut npz = Npz::open(&root.join(&r.npz_path)).unwrap();
        let inst = npz.array_i64("instances_objects").unwrap();
        let sem = npz.array_i64("instances_semantic").unwrap();
        for (k, &id) in r.object_ids.iter().enumerate() {
            let px: Vec<(usize, usize)> = inst
                .indexed_iter()
                .filter(|(_, &v)| v == i64::from(id))
                .map(|(p, _)| p)
                .collect();
            let x1 = px.iter().map(|p| p.1).min().unwrap() as f32;
            let x2 = px.iter().map(|p| p.1).max().unwrap() as f32 + 1.0;
            let y1 = px.iter().map(|p| p.0).min().unwrap() as f32;
            let y2 = px.iter().map(|p| p.0).max().unwrap() as f32 + 1.0;
            assert_eq!(r.boxes[k], [x1, y1, x2, y2], "{} object {id}", r.id);
            // The generator paints one category per object.
            assert!(px.iter().all(|&p| sem[p] == i64::from(r.labels[k])));
        }
        assert_eq!((r.width, r.height), (64, 64));
        assert_eq!(r.domain, Domain::Sim);
        assert_eq!(r.level, Level::classify(&r.stats));
    }
}

#[test]
fn generated_graph_survives_write_and_read() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("dataset_sim/scene5");
    std::fs::create_dir_all(&scene).unwrap();
    let layout = SceneLayout::new(3, 5, 96);
    let views: Vec<_> = (0..3).map(|v| layout.view(v)).collect();
    for (v, view) in views.iter().enumerate() {
        write_view(&scene, v as u32, view).unwrap();
    }
    let out = build(dir.path());
    assert_eq!(out.manifest.records.len(), 3);
    for (r, view) in out.manifest.records.iter().zip(&views) {
        assert_eq!(r.graph, view.graph, "{}", r.id);
        let mut npz = Npz::open(&dir.path().join(&r.npz_path)).unwrap();
        let depth = npz.array_f32("depth").unwrap();
        assert_eq!(depth, view.depth);
    }
}

/// A real-style scene: 48×24 image (W×H) with view 3 labelled and view 28 image-only.
fn write_real_scene(root: &Path) {
    let dir = root.join("dataset_real/scene418");
    std::fs::create_dir_all(&dir).unwrap();
    let (w, h) = (48usize, 24usize);
    RgbImage::from_fn(w as u32, h as u32, |x, _| {
        image::Rgb([(x * 5) as u8, 80, 120])
    })
    .save(dir.join("3_rgb.png"))
    .unwrap();
    RgbImage::new(w as u32, h as u32)
        .save(dir.join("28_rgb.png"))
        .unwrap();
    // Objects: 1 at x 14..20 (lies on 2), 2 at x 16..30, 3 at x 40..44 (outside the crop).
    let inst = Array2::from_shape_fn((h, w), |(y, x)| match (x, y) {
        (14..=19, 4..=9) => 1u8,
        (16..=29, 4..=15) => 2,
        (40..=43, 2..=5) => 3,
        _ => 0,
    });
    let sem = inst.mapv(|v| [0u8, 47, 60, 62][v as usize]);
    npz::write_view(
        &dir.join("3.npz"),
        Array2::<f32>::zeros((h, w)).view(),
        inst.view(),
        sem.view(),
    )
    .unwrap();
    std::fs::write(dir.join("3_order.csv"), "00,01,00\n-1,00,00\n00,00,00\n").unwrap();
    std::fs::write(dir.join("scene_gt.json"), "{}").unwrap();
}

#[test]
fn real_view_three_is_read_with_crop_and_antisymmetric_csv() {
    let dir = tempfile::tempdir().unwrap();
    write_real_scene(dir.path());
    let out = build(dir.path());
    assert!(out.skipped.is_empty(), "{:?}", out.skipped);
    assert_eq!(out.manifest.records.len(), 1, "only the labelled view 3");
    let r = &out.manifest.records[0];
    assert_eq!(r.id, "real/scene418/3");
    assert_eq!(r.split, Split::Real);
    assert_eq!(r.crop, Some([12, 0, 24, 24]));
    assert_eq!(
        r.boxes,
        vec![
            [14.0, 4.0, 20.0, 10.0],
            [16.0, 4.0, 30.0, 16.0],
            [40.0, 2.0, 44.0, 6.0]
        ]
    );
    assert_eq!(r.labels, vec![47, 60, 62]);
    // Object 1 lies on object 2: 2 is blocked by 1.
    assert_eq!(r.graph, vec![vec![0, 0, 0], vec![1, 0, 0], vec![0, 0, 0]]);
    assert_eq!(r.level, Level::Easy);
}

#[test]
fn every_bad_input_is_reported_with_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    // Four copies of the tiny tree's scenes, renumbered, each broken in its own way.
    let tiny = fixture("synth/tiny/dataset_sim");
    for scene in 0..4 {
        copy_tree(
            &tiny.join(format!("scene{}", scene % 2)),
            &root.join(format!("dataset_sim/scene{scene}")),
        );
    }
    let s = |n: u32, f: &str| root.join(format!("dataset_sim/scene{n}/{f}"));
    // Corrupt PNG: truncated after the header.
    let png = std::fs::read(s(0, "0_rgb.png")).unwrap();
    std::fs::write(s(0, "0_rgb.png"), &png[..120]).unwrap();
    // npz without the instance key.
    npz_without_instances(&s(0, "1.npz"));
    // Ragged CSV.
    let csv = std::fs::read_to_string(s(1, "0_order.csv")).unwrap();
    let mut lines: Vec<&str> = csv.lines().collect();
    let short = lines[2].rsplit_once(',').unwrap().0.to_string();
    lines[2] = &short;
    std::fs::write(s(1, "0_order.csv"), lines.join("\n") + "\n").unwrap();
    // Matrix smaller than the object count.
    std::fs::write(s(1, "1_order.csv"), "0,0\n0,0\n").unwrap();
    // Cycle: objects 1 and 2 on each other.
    let n = std::fs::read_to_string(s(2, "0_order.csv"))
        .unwrap()
        .lines()
        .count();
    let mut g = vec![vec![0u8; n]; n];
    g[0][1] = 1;
    g[1][0] = 1;
    std::fs::write(s(2, "0_order.csv"), d3g_data::order::to_sim_csv(&g)).unwrap();
    // Non-square CSV.
    std::fs::write(s(2, "1_order.csv"), "0,0,0\n0,0,0\n").unwrap();
    // Missing RGB, and an npz that is a folder (unreadable).
    std::fs::remove_file(s(3, "0_rgb.png")).unwrap();
    std::fs::remove_file(s(3, "1.npz")).unwrap();
    std::fs::create_dir(s(3, "1.npz")).unwrap();

    let out = build(root);
    assert!(
        out.manifest.records.is_empty(),
        "{:?}",
        out.manifest
            .records
            .iter()
            .map(|r| &r.id)
            .collect::<Vec<_>>()
    );
    let find = |id: &str| {
        out.skipped
            .iter()
            .find(|k| k.id == id)
            .unwrap_or_else(|| panic!("{id} not skipped"))
    };
    let expect = [
        (
            "sim/scene0/0",
            "corrupt_image",
            "scene0/0_rgb.png: image error",
        ),
        (
            "sim/scene0/1",
            "bad_npz",
            "scene0/1.npz: no array `instances_objects`",
        ),
        (
            "sim/scene1/0",
            "bad_order",
            "scene1/0_order.csv: line 3: ragged row",
        ),
        (
            "sim/scene1/1",
            "size_mismatch",
            "scene1/1_order.csv: order matrix is 2×2",
        ),
        (
            "sim/scene2/0",
            "cycle",
            "scene2/0_order.csv: the dependency graph has a cycle: ",
        ),
        (
            "sim/scene2/1",
            "bad_order",
            "scene2/1_order.csv: line 2: matrix is not square",
        ),
        (
            "sim/scene3/0",
            "missing_file",
            "scene3/0_rgb.png: missing RGB image",
        ),
        ("sim/scene3/1", "unreadable", "scene3/1.npz: "),
    ];
    for (id, kind, text) in expect {
        let k = find(id);
        assert_eq!(k.kind, kind, "{id}: {}", k.reason);
        assert!(
            k.reason.contains(text),
            "{id}: `{}` lacks `{text}`",
            k.reason
        );
    }
    assert!(
        find("sim/scene2/0").reason.ends_with("1 -> 2 -> 1")
            || find("sim/scene2/0").reason.ends_with("2 -> 1 -> 2")
    );
    // The report round-trips through its file.
    let report = report_path(&root.join("m.json"));
    write_report(&report, &out.skipped).unwrap();
    let back: Vec<d3g_data::Skipped> =
        serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(back, out.skipped);
}

fn npz_without_instances(path: &Path) {
    let mut w = ndarray_npy::NpzWriter::new(std::fs::File::create(path).unwrap());
    w.add_array("depth", &Array2::<f32>::zeros((64, 64)))
        .unwrap();
    w.add_array("instances_semantic", &Array2::<u8>::zeros((64, 64)))
        .unwrap();
    w.finish().unwrap();
}

#[test]
fn unusable_root_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = BuildConfig {
        seed: 0,
        verify_images: false,
        previous: None,
    };
    let err = build_manifest(&dir.path().join("nope"), &cfg, &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope: missing dataset root folder"), "{err}");
    let err = build_manifest(dir.path(), &cfg, &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing dataset_sim/ or dataset_real/ folder"),
        "{err}"
    );
}

#[test]
fn rerun_reuses_records_and_is_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(&fixture("synth/tiny"), dir.path());
    write_real_scene(dir.path());
    let calls = std::sync::atomic::AtomicU64::new(0);
    let cfg = BuildConfig {
        seed: 3,
        verify_images: true,
        previous: None,
    };
    let first = build_manifest(dir.path(), &cfg, &|done, total| {
        assert!(done <= total);
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.into_inner(), 6, "one call at start and one per view");
    let path = dir.path().join("m.json");
    first.manifest.save(&path).unwrap();
    let loaded = Manifest::load(&path).unwrap();
    assert_eq!(loaded, first.manifest);
    let second = build_manifest(
        dir.path(),
        &BuildConfig {
            previous: Some(loaded),
            ..cfg.clone()
        },
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(second.reused, 5);
    second.manifest.save(&dir.path().join("m2.json")).unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(dir.path().join("m2.json")).unwrap()
    );
    // A changed file is re-read, not reused.
    std::fs::write(dir.path().join("dataset_sim/scene0/0_order.csv"), "bad\n").unwrap();
    let third = build_manifest(
        dir.path(),
        &BuildConfig {
            previous: Some(second.manifest),
            ..cfg
        },
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(third.reused, 4);
    assert_eq!(third.skipped.len(), 1);
}

#[test]
fn bad_manifest_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.json");
    std::fs::write(&p, "{\"version\": 1").unwrap();
    let err = Manifest::load(&p).unwrap_err().to_string();
    assert!(err.contains("m.json: not a d3g manifest"), "{err}");
}
