//! The generator: determinism, physical consistency of the order matrix with depth, useful
//! level proportions, and the on-disk layout `data build` reads.

use std::collections::BTreeMap;

use d3g_data::synth::{generate, generate_into, Existing, SceneLayout, SynthConfig};
use d3g_data::{GraphStats, Level};

#[test]
fn same_seed_same_bytes_other_seed_other_scene() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let cfg = SynthConfig {
        scenes: 3,
        views: 2,
        size: 64,
        seed: 11,
    };
    let sa = generate(a.path(), &cfg).unwrap();
    generate(b.path(), &cfg).unwrap();
    generate(
        c.path(),
        &SynthConfig {
            seed: 12,
            ..cfg.clone()
        },
    )
    .unwrap();
    assert_eq!((sa.scenes, sa.views), (3, 6));
    for f in ["scene0/0_rgb.png", "scene1/1.npz", "scene2/1_order.csv"] {
        let read =
            |d: &tempfile::TempDir| std::fs::read(d.path().join("dataset_sim").join(f)).unwrap();
        assert_eq!(read(&a), read(&b), "{f}");
        assert_ne!(read(&a), read(&c), "{f}");
    }
}

#[test]
fn upper_objects_are_closer_to_the_camera() {
    // j lies on i ⇒ j's visible surface is higher, so its mean depth is smaller.
    let mut edges = 0;
    for scene in 0..12 {
        let layout = SceneLayout::new(5, scene, 128);
        for view in 0..3 {
            let v = layout.view(view);
            let n = v.graph.len();
            let mut sum = vec![0f64; n];
            let mut count = vec![0f64; n];
            for (&id, &d) in v.instances.iter().zip(v.depth.iter()) {
                if id > 0 {
                    sum[id as usize - 1] += f64::from(d);
                    count[id as usize - 1] += 1.0;
                }
            }
            assert!(
                count.iter().all(|&c| c > 0.0),
                "every written object is visible"
            );
            for i in 0..n {
                for j in 0..n {
                    if v.graph[i][j] == 1 {
                        edges += 1;
                        assert!(
                            sum[j] / count[j] < sum[i] / count[i],
                            "scene {scene} view {view}: {} on {}",
                            j + 1,
                            i + 1
                        );
                        // And j covers some of i's footprint: the two are adjacent in the image.
                        let adjacent = v.instances.indexed_iter().any(|((y, x), &id)| {
                            id as usize == j + 1
                                && [(0i64, 1i64), (1, 0), (0, -1), (-1, 0)].iter().any(
                                    |(dy, dx)| {
                                        let (yy, xx) = (y as i64 + dy, x as i64 + dx);
                                        yy >= 0
                                            && xx >= 0
                                            && yy < 128
                                            && xx < 128
                                            && v.instances[[yy as usize, xx as usize]] as usize
                                                == i + 1
                                    },
                                )
                        });
                        assert!(
                            adjacent,
                            "scene {scene} view {view}: {} on {} but not touching",
                            j + 1,
                            i + 1
                        );
                    }
                }
            }
        }
    }
    assert!(edges > 100, "only {edges} relations");
}

#[test]
fn default_style_yields_easy_medium_and_hard() {
    let mut levels: BTreeMap<Level, usize> = BTreeMap::new();
    let mut categories = std::collections::BTreeSet::new();
    for scene in 0..40 {
        let layout = SceneLayout::new(0, scene, 128);
        for view in 0..2 {
            let v = layout.view(view);
            *levels
                .entry(Level::classify(&GraphStats::compute(&v.graph)))
                .or_insert(0) += 1;
            categories.extend(v.semantic.iter().copied().filter(|&c| c > 0));
        }
    }
    for level in [Level::Easy, Level::Medium, Level::Hard] {
        let n = levels.get(&level).copied().unwrap_or(0);
        assert!(n >= 10, "{level}: {n} of 80 views ({levels:?})");
    }
    assert!(categories.len() >= 15, "{} categories", categories.len());
}

#[test]
fn views_differ_but_share_the_scene() {
    let layout = SceneLayout::new(2, 9, 64);
    let (a, b) = (layout.view(0), layout.view(1));
    assert_ne!(a.rgb, b.rgb);
    let cats = |v: &d3g_data::synth::SynthView| {
        let mut c: Vec<u8> = v.semantic.iter().copied().filter(|&c| c > 0).collect();
        c.sort_unstable();
        c.dedup();
        c
    };
    // Same objects (a view may lose one that became hidden).
    let (ca, cb) = (cats(&a), cats(&b));
    assert!(
        cb.iter().all(|c| ca.contains(c)) || ca.iter().all(|c| cb.contains(c)),
        "{ca:?} vs {cb:?}"
    );
}

#[test]
fn bad_config_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let err = generate(
        dir.path(),
        &SynthConfig {
            scenes: 0,
            views: 1,
            size: 64,
            seed: 0,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("scenes (0)"), "{err}");
    let err = generate(
        dir.path(),
        &SynthConfig {
            scenes: 1,
            views: 1,
            size: 8,
            seed: 0,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("size 8 is outside"), "{err}");
}

/// The files under `dir`, relative, sorted.
fn tree_files(dir: &std::path::Path) -> Vec<String> {
    d3g_testkit::tree(dir)
        .into_iter()
        .map(|(name, _)| name)
        .collect()
}

/// A second generation into a root that holds scenes is refused before anything is
/// written; with `Existing::Replace` the result is exactly a fresh tree, nothing of the old
/// one left; and a tree the generator did not write is refused even then.
#[test]
fn an_existing_tree_is_refused_or_replaced_whole_never_mixed() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = |scenes, seed| SynthConfig {
        scenes,
        views: 2,
        size: 32,
        seed,
    };
    generate(dir.path(), &cfg(3, 1)).unwrap();
    let first = tree_files(dir.path());
    let rgb = dir.path().join("dataset_sim/scene0/0_rgb.png");
    let before = std::fs::read(&rgb).unwrap();
    let err = generate(dir.path(), &cfg(2, 2)).unwrap_err().to_string();
    assert!(
        err.contains("dataset_sim") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(tree_files(dir.path()), first);
    assert_eq!(std::fs::read(&rgb).unwrap(), before);

    generate_into(dir.path(), &cfg(2, 2), Existing::Replace).unwrap();
    let fresh = tempfile::tempdir().unwrap();
    generate(fresh.path(), &cfg(2, 2)).unwrap();
    assert_eq!(tree_files(dir.path()), tree_files(fresh.path()));
    assert!(!dir.path().join("dataset_sim/scene2").exists());
    assert_eq!(
        std::fs::read(&rgb).unwrap(),
        std::fs::read(fresh.path().join("dataset_sim/scene0/0_rgb.png")).unwrap()
    );

    // A real tree (no marker) stays, with or without Replace.
    let real = tempfile::tempdir().unwrap();
    let scene = real.path().join("dataset_sim/scene0");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::write(scene.join("0_order.csv"), "00\n").unwrap();
    for existing in [Existing::Refuse, Existing::Replace] {
        let err = generate_into(real.path(), &cfg(1, 0), existing)
            .unwrap_err()
            .to_string();
        assert!(err.contains("did not write"), "{err}");
        assert_eq!(tree_files(real.path()), ["dataset_sim/scene0/0_order.csv"]);
    }
    // An empty dataset_sim/ is fresh.
    let empty = tempfile::tempdir().unwrap();
    std::fs::create_dir(empty.path().join("dataset_sim")).unwrap();
    generate(empty.path(), &cfg(1, 0)).unwrap();
    assert!(empty.path().join("dataset_sim/scene0/1_rgb.png").is_file());
}
