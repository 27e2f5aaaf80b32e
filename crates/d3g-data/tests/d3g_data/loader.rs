//! The training loader: shapes, ImageNet normalisation, resize scaling, real crops, and seeded
//! augmentation (pure in `(index, aug_seed)`, flips mirror boxes, jitter changes pixels).

use crate::common;

use common::{build, fixture};
use d3g_data::preprocess::{IMAGENET_MEAN, IMAGENET_STD};
use d3g_data::{Dataset, LoaderConfig, Manifest, Split};

fn manifest() -> Manifest {
    build(&fixture("synth/tiny")).manifest
}

fn loader(size: u32, augment: bool) -> LoaderConfig {
    LoaderConfig {
        image_size: size,
        augment,
        cache: true,
        depth: false,
        masks: false,
    }
}

#[test]
fn plain_sample_is_the_normalised_image() {
    let m = manifest();
    let ds = Dataset::new(&m, Split::Train, loader(64, false)).unwrap();
    assert_eq!(ds.len(), 4);
    let s = ds.get(1, 0).unwrap();
    let record = ds.record(1).unwrap();
    assert_eq!(s.id, record.id);
    assert_eq!(s.size, (64, 64));
    assert_eq!(s.image.len(), 3 * 64 * 64);
    assert_eq!(s.boxes, record.boxes);
    assert_eq!(s.graph, record.graph);
    let rgb = image::open(m.root.join(&record.rgb_path))
        .unwrap()
        .into_rgb8();
    let (x, y) = (10u32, 37u32);
    for c in 0..3 {
        let expected =
            (f32::from(rgb.get_pixel(x, y)[c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        assert!((s.image[c * 4096 + (y * 64 + x) as usize] - expected).abs() < 1e-5);
    }
    assert!(ds
        .get(4, 0)
        .unwrap_err()
        .to_string()
        .contains("index 4 out of range"));
}

#[test]
fn resize_scales_boxes() {
    let m = manifest();
    let ds = Dataset::new(&m, Split::Train, loader(32, false)).unwrap();
    let s = ds.get(0, 0).unwrap();
    assert_eq!(s.image.len(), 3 * 32 * 32);
    for (b, r) in s.boxes.iter().zip(&ds.record(0).unwrap().boxes) {
        assert_eq!(*b, r.map(|v| v * 0.5));
    }
}

#[test]
fn augmentation_is_seeded_and_flips_boxes() {
    let m = manifest();
    let plain = Dataset::new(&m, Split::Train, loader(64, false)).unwrap();
    let aug = Dataset::new(&m, Split::Train, loader(64, true)).unwrap();
    let base = plain.get(0, 0).unwrap();
    let (mut flips, mut keeps) = (0, 0);
    for seed in 0..16u64 {
        let a = aug.get(0, seed).unwrap();
        assert_eq!(a, aug.get(0, seed).unwrap(), "seed {seed} must reproduce");
        assert_ne!(a.image, base.image, "jitter changes pixels");
        if a.boxes == base.boxes {
            keeps += 1;
        } else {
            flips += 1;
            let mirrored: Vec<[f32; 4]> = base
                .boxes
                .iter()
                .map(|b| [64.0 - b[2], b[1], 64.0 - b[0], b[3]])
                .collect();
            assert_eq!(a.boxes, mirrored);
        }
        assert_eq!(a.graph, base.graph);
        assert_eq!(a.labels, base.labels);
    }
    assert!(flips > 0 && keeps > 0, "{flips} flips, {keeps} not");
    assert_ne!(aug.get(0, 1).unwrap().image, aug.get(0, 2).unwrap().image);
}

#[test]
fn flip_mirrors_pixels() {
    // Colour jitter nearly preserves the order of two neighbouring pixels' values, so in a
    // flipped sample the pair at (x, x+1) appears in the same order mirrored at (63-x, 62-x).
    let m = manifest();
    let aug = Dataset::new(&m, Split::Train, loader(64, true)).unwrap();
    let plain = Dataset::new(&m, Split::Train, loader(64, false))
        .unwrap()
        .get(0, 0)
        .unwrap();
    let seed = (0..32u64)
        .find(|&s| aug.get(0, s).unwrap().boxes != plain.boxes)
        .unwrap();
    let a = aug.get(0, seed).unwrap();
    let px = |img: &[f32], x: usize, y: usize| img[y * 64 + x];
    let mut agree = 0;
    let mut total = 0;
    for y in (0..64).step_by(7) {
        for x in (0..63).step_by(5) {
            let (p0, p1) = (px(&plain.image, x, y), px(&plain.image, x + 1, y));
            if (p0 - p1).abs() > 0.3 {
                total += 1;
                let (q0, q1) = (px(&a.image, 63 - x, y), px(&a.image, 62 - x, y));
                agree += usize::from((p0 > p1) == (q0 > q1));
            }
        }
    }
    assert!(total > 5 && agree * 10 >= total * 9, "{agree}/{total}");
}

#[test]
fn zero_size_is_a_config_error() {
    let err = Dataset::new(&manifest(), Split::Train, loader(0, false))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("image_size must be at least 1"), "{err}");
}
