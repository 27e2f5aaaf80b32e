//! Instance masks through the loader: each object's pixels of the view's `instances_objects`,
//! relabelled to its index in the sample, resized to the model frame by nearest neighbour,
//! flipped with the image; refused for VMRD records, which have no masks.

use crate::common;

use common::{build, fixture};
use d3g_data::masks::MaskPlane;
use d3g_data::npz::Npz;
use d3g_data::{Dataset, LoaderConfig, Manifest, Split};

fn loader(size: u32, augment: bool) -> LoaderConfig {
    LoaderConfig {
        image_size: size,
        augment,
        cache: false,
        depth: false,
        masks: true,
    }
}

/// The expected plane, computed here from the raw array and the record's object ids.
fn expected(m: &Manifest, index: usize, size: usize) -> Vec<u16> {
    let r = m.split(Split::Train).nth(index).unwrap();
    let raw = Npz::open(&m.root.join(&r.npz_path))
        .unwrap()
        .array_i64("instances_objects")
        .unwrap();
    let (h, w) = raw.dim();
    let mut out = Vec::new();
    for y in 0..size {
        for x in 0..size {
            let sy = (((y as f64 + 0.5) * h as f64 / size as f64) as usize).min(h - 1);
            let sx = (((x as f64 + 0.5) * w as f64 / size as f64) as usize).min(w - 1);
            let id = raw[[sy, sx]];
            let k = r.object_ids.iter().position(|&o| i64::from(o) == id);
            out.push(k.map_or(0, |k| k as u16 + 1));
        }
    }
    out
}

#[test]
fn masks_are_the_relabelled_resized_instances() {
    let m = build(&fixture("synth/tiny")).manifest;
    let ds = Dataset::new(&m, Split::Train, loader(48, false)).unwrap();
    for i in 0..ds.len() {
        let s = ds.get(i, 0).unwrap();
        let plane = s.masks.as_ref().expect("masks were asked for");
        assert_eq!(plane.size, 48);
        assert_eq!(plane.labels, expected(&m, i, 48), "sample {i}");
        // Every visible object's pixels lie within its box (up to the nearest-pixel
        // rounding of the resize), and most objects are visible at 48².
        let mut visible = 0;
        for (k, b) in s.boxes.iter().enumerate() {
            if plane.area(k) > 0 {
                visible += 1;
            }
            for (p, &l) in plane.labels.iter().enumerate() {
                if usize::from(l) == k + 1 {
                    let (x, y) = ((p % 48) as f32 + 0.5, (p / 48) as f32 + 0.5);
                    assert!(
                        x >= b[0] - 1.0 && x <= b[2] + 1.0 && y >= b[1] - 1.0 && y <= b[3] + 1.0,
                        "sample {i} object {k}: pixel ({x}, {y}) outside box {b:?}"
                    );
                }
            }
        }
        assert!(
            2 * visible >= s.boxes.len(),
            "sample {i}: {visible} visible"
        );
        assert!(plane
            .labels
            .iter()
            .all(|&l| usize::from(l) <= s.boxes.len()));
    }
}

#[test]
fn augmentation_flips_masks_with_the_image() {
    let m = build(&fixture("synth/tiny")).manifest;
    let plain = Dataset::new(&m, Split::Train, loader(32, false)).unwrap();
    let aug = Dataset::new(&m, Split::Train, loader(32, true)).unwrap();
    let (mut flipped, mut kept) = (0, 0);
    for seed in 0..16 {
        let base = plain.get(0, seed).unwrap();
        let s = aug.get(0, seed).unwrap();
        let (want, got): (MaskPlane, MaskPlane) = (base.masks.unwrap(), s.masks.unwrap());
        if s.boxes != base.boxes {
            flipped += 1;
            let mut mirrored = want.labels.clone();
            mirrored.chunks_exact_mut(32).for_each(|r| r.reverse());
            assert_eq!(got.labels, mirrored, "seed {seed}");
        } else {
            kept += 1;
            assert_eq!(got, want, "seed {seed}");
        }
    }
    assert!(flipped > 0 && kept > 0, "{flipped} flipped, {kept} kept");
}

#[test]
fn vmrd_records_refuse_masks() {
    let cfg = d3g_data::build::BuildConfig {
        seed: 0,
        verify_images: true,
        previous: None,
    };
    let m = d3g_data::vmrd::build_manifest(&fixture("vmrd"), &cfg, &|_, _| {})
        .unwrap()
        .manifest;
    let err = Dataset::new(&m, Split::Train, loader(32, false))
        .err()
        .expect("VMRD has no masks");
    let text = err.to_string();
    assert!(
        text.contains("instance masks") && text.contains("VMRD"),
        "{text}"
    );
}
