//! Depth through the loader: the `.npz` depth of each view in the model frame, normalised to
//! the view's median, masked where missing, flipped with the image and untouched by the
//! colour jitter; and the errors for a depth array of the wrong size.

use crate::common;

use common::{build, fixture};
use d3g_data::depth::{DepthPlane, DEPTH_SCALE_CM};
use d3g_data::npz::Npz;
use d3g_data::{Dataset, LoaderConfig, Manifest, Split};
use d3g_testkit::copy_tree;
use ndarray::Array2;

fn loader(size: u32, augment: bool, depth: bool) -> LoaderConfig {
    LoaderConfig {
        image_size: size,
        augment,
        cache: false,
        depth,
        masks: false,
    }
}

/// The expected plane, computed here from the raw array: nearest pixel centre, median of the
/// valid values (sorted), `(d − median) / 10`.
fn expected(raw: &Array2<f32>, size: usize) -> (Vec<f32>, Vec<bool>) {
    let (h, w) = raw.dim();
    let mut picked = Vec::new();
    for y in 0..size {
        for x in 0..size {
            let sy = ((y as f64 + 0.5) * h as f64 / size as f64).floor() as usize;
            let sx = ((x as f64 + 0.5) * w as f64 / size as f64).floor() as usize;
            picked.push(raw[[sy.min(h - 1), sx.min(w - 1)]]);
        }
    }
    let ok = |d: f32| d.is_finite() && d > 0.0;
    let mut valid_values: Vec<f32> = picked.iter().copied().filter(|&d| ok(d)).collect();
    valid_values.sort_by(f32::total_cmp);
    let median = valid_values[valid_values.len() / 2];
    let values = picked
        .iter()
        .map(|&d| {
            if ok(d) {
                (d - median) / DEPTH_SCALE_CM
            } else {
                0.0
            }
        })
        .collect();
    (values, picked.iter().map(|&d| ok(d)).collect())
}

fn raw_depth(m: &Manifest, index: usize) -> Array2<f32> {
    let r = &m.split(Split::Train).nth(index).unwrap();
    Npz::open(&m.root.join(&r.npz_path))
        .unwrap()
        .array_f32("depth")
        .unwrap()
}

#[test]
fn depth_plane_is_the_resized_normalised_npz_depth() {
    let m = build(&fixture("synth/tiny")).manifest;
    let ds = Dataset::new(&m, Split::Train, loader(32, false, true)).unwrap();
    for i in 0..ds.len() {
        let s = ds.get(i, 0).unwrap();
        let plane = s.depth.as_ref().expect("depth was asked for");
        let (values, valid) = expected(&raw_depth(&m, i), 32);
        assert_eq!(plane.values, values, "sample {i}");
        assert_eq!(plane.valid, valid);
        // The synthetic bin: objects stand above the floor, so depth varies.
        assert!(plane.values.iter().any(|&v| v < -0.1), "sample {i}");
        assert_eq!(s.input_channels(), 4);
        let input = s.input();
        assert_eq!(input.len(), 4 * 32 * 32);
        assert_eq!(&input[..3 * 32 * 32], &s.image[..]);
        assert_eq!(&input[3 * 32 * 32..], &plane.values[..]);
    }
    // Without depth the input stays RGB, as before.
    let rgb = Dataset::new(&m, Split::Train, loader(32, false, false)).unwrap();
    let s = rgb.get(0, 0).unwrap();
    assert!(s.depth.is_none());
    assert_eq!((s.input_channels(), s.input()), (3, s.image.clone()));
}

#[test]
fn augmentation_flips_depth_with_the_image_and_never_jitters_it() {
    let m = build(&fixture("synth/tiny")).manifest;
    let plain = Dataset::new(&m, Split::Train, loader(32, false, true)).unwrap();
    let aug = Dataset::new(&m, Split::Train, loader(32, true, true)).unwrap();
    let (mut flipped, mut kept) = (0, 0);
    for seed in 0..16 {
        let base = plain.get(0, seed).unwrap();
        let s = aug.get(0, seed).unwrap();
        let (want, got) = (base.depth.unwrap(), s.depth.unwrap());
        let was_flipped = s.boxes != base.boxes;
        let mirror = |p: &DepthPlane| -> (Vec<f32>, Vec<bool>) {
            let mut v = p.values.clone();
            let mut ok = p.valid.clone();
            v.chunks_exact_mut(32).for_each(|r| r.reverse());
            ok.chunks_exact_mut(32).for_each(|r| r.reverse());
            (v, ok)
        };
        if was_flipped {
            flipped += 1;
            assert_eq!(
                (got.values.clone(), got.valid.clone()),
                mirror(&want),
                "seed {seed}"
            );
            // The image was flipped too: its mirrored boxes say so.
            assert_eq!(
                s.boxes[0],
                [
                    32.0 - base.boxes[0][2],
                    base.boxes[0][1],
                    32.0 - base.boxes[0][0],
                    base.boxes[0][3]
                ]
            );
        } else {
            kept += 1;
            assert_eq!(got, want, "seed {seed}: jitter must not touch depth");
            assert_ne!(s.image, base.image, "seed {seed}: the colour was jittered");
        }
    }
    assert!(
        flipped > 0 && kept > 0,
        "both cases seen ({flipped} flipped, {kept} kept)"
    );
}

/// A copy of the tiny fixture whose first training view's depth is replaced by what `edit`
/// makes of it: the manifest, that view's `.npz` and the new depth.
fn with_depth(
    dir: &std::path::Path,
    edit: impl FnOnce(Array2<f32>) -> Array2<f32>,
) -> (Manifest, std::path::PathBuf, Array2<f32>) {
    copy_tree(&fixture("synth/tiny"), dir);
    let m = build(dir).manifest;
    let r = m.split(Split::Train).next().unwrap().clone();
    let npz_path = m.root.join(&r.npz_path);
    let mut npz = Npz::open(&npz_path).unwrap();
    let to_u8 = |a: Array2<i64>| a.mapv(|v| v as u8);
    let instances = to_u8(npz.array_i64("instances_objects").unwrap());
    let semantic = to_u8(npz.array_i64("instances_semantic").unwrap());
    let depth = edit(npz.array_f32("depth").unwrap());
    d3g_data::npz::write_view(&npz_path, depth.view(), instances.view(), semantic.view()).unwrap();
    (m, npz_path, depth)
}

#[test]
fn missing_depth_is_masked() {
    let tmp = tempfile::tempdir().unwrap();
    // The left half of the view unmeasured: zeros in the top rows, NaN below (as MGN-Real).
    let (m, _, depth) = with_depth(tmp.path(), |mut depth| {
        let (h, w) = depth.dim();
        for y in 0..h {
            for x in 0..w / 2 {
                depth[[y, x]] = if y < h / 2 { 0.0 } else { f32::NAN };
            }
        }
        depth
    });
    let ds = Dataset::new(&m, Split::Train, loader(16, false, true)).unwrap();
    let plane = ds.get(0, 0).unwrap().depth.unwrap();
    for (i, (&v, &ok)) in plane.values.iter().zip(&plane.valid).enumerate() {
        let left = i % 16 < 8;
        assert_eq!(ok, !left, "pixel {i}");
        assert!(v.is_finite());
        if left {
            assert_eq!(v, 0.0);
        }
    }
    let (values, valid) = expected(&depth, 16);
    assert_eq!((plane.values, plane.valid), (values, valid));
}

#[test]
fn a_depth_array_of_another_size_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let (m, npz_path, _) = with_depth(tmp.path(), |_| Array2::<f32>::from_elem((3, 5), 100.0));
    let ds = Dataset::new(&m, Split::Train, loader(16, false, true)).unwrap();
    let err = ds.get(0, 0).unwrap_err().to_string();
    assert!(err.contains(&npz_path.display().to_string()), "{err}");
    assert!(err.contains("depth is 5×3"), "{err}");
    // RGB loading does not read depth and is unaffected.
    let rgb = Dataset::new(&m, Split::Train, loader(16, false, false)).unwrap();
    assert!(rgb.get(0, 0).is_ok());
}
