//! Sizes read from files are checked before anything is allocated for them: an array's
//! `.npy` header against `MAX_ARRAY_VALUES` and against the image it belongs to, an image
//! header against `MAX_IMAGE_SIDE`, an order file's object count against `MAX_OBJECTS`; a
//! depth map without a valid pixel is read with a warning naming the file.

// A test binary of its own (not a module of tests/d3g_data): the warning test captures
// `tracing` events with a subscriber set for its thread, and tracing caches per log call
// site whether anyone listens; a test on another thread reaching the same call site while
// that subscriber is the only one set would cache "no one" and the event would be lost.
#[path = "d3g_data/common/mod.rs"]
mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use common::{build, fixture};
use d3g_data::depth::{self, DepthUnit};
use d3g_data::limits::{MAX_ARRAY_VALUES, MAX_IMAGE_SIDE, MAX_OBJECTS};
use d3g_data::npz::Npz;
use d3g_data::{order, preprocess, DataError};
use d3g_testkit::copy_tree;
use d3g_testkit::forge::{self, Body, Entry};

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// `depth` of `rows × cols` f32 zeros, really deflated (the archive is `4·rows·cols / 688`
/// bytes; reading it would inflate all of them).
fn zeros_npz(dir: &Path, name: &str, rows: u64, cols: u64) -> PathBuf {
    let entry = Entry::new("depth", "<f4", &[rows, cols], Body::Zeros(4 * rows * cols));
    write(dir, name, &forge::npz(&[entry]))
}

/// An archive whose arrays claim `rows × cols` values in streams that hold only their
/// headers: any reader that goes past a header fails.
fn header_only_npz(dir: &Path, name: &str, keys: &[(&str, &str)], rows: u64, cols: u64) -> PathBuf {
    let entries: Vec<Entry> = keys
        .iter()
        .map(|&(key, descr)| {
            let item = if descr == "|u1" { 1 } else { 4 };
            let header = forge::npy_header(descr, &[rows, cols]);
            let declared = header.len() as u64 + item * rows * cols;
            Entry {
                name: key.to_string(),
                header,
                body: Body::Claimed {
                    declared,
                    compressed: declared / 1000 + 200,
                },
            }
        })
        .collect();
    write(dir, name, &forge::npz(&entries))
}

#[test]
fn a_crafted_zeros_archive_is_a_valid_npz() {
    // The crafted deflate stream and CRC are what any reader accepts.
    let dir = tempfile::tempdir().unwrap();
    let path = zeros_npz(dir.path(), "small.npz", 30, 40);
    let depth = Npz::open(&path).unwrap().array_f32("depth").unwrap();
    assert_eq!(depth.dim(), (30, 40));
    assert!(depth.iter().all(|&v| v == 0.0));
}

#[test]
fn an_array_above_the_value_limit_is_refused_from_its_header() {
    let dir = tempfile::tempdir().unwrap();
    // 9000 × 9000 f32 zeros: 324 MB inflated from a 470 KB file.
    let path = zeros_npz(dir.path(), "huge.npz", 9000, 9000);
    assert!(std::fs::metadata(&path).unwrap().len() < 600_000);
    let limit = MAX_ARRAY_VALUES.to_string();
    for err in [
        Npz::open(&path).unwrap().shape("depth").unwrap_err(),
        Npz::open(&path).unwrap().array_f32("depth").unwrap_err(),
        depth::load_file(&path, DepthUnit::Metres).unwrap_err(),
        depth::load_plane(&path, (9000, 9000), None, 16).unwrap_err(),
    ] {
        assert_eq!(err.kind(), "too_large", "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("huge.npz")
                && msg.contains("array `depth`")
                && msg.contains("MAX_ARRAY_VALUES")
                && msg.contains(&limit)
                && msg.contains("81000000 values"),
            "{msg}"
        );
    }
}

#[test]
fn a_depth_shape_unlike_the_view_is_refused_before_inflating() {
    let dir = tempfile::tempdir().unwrap();
    // The stream holds the header only: reading on would be an error of another kind.
    let path = header_only_npz(dir.path(), "0.npz", &[("depth", "<f4")], 3000, 4000);
    let err = depth::load_plane(&path, (64, 48), None, 16).unwrap_err();
    assert_eq!(err.kind(), "size_mismatch", "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("0.npz") && msg.contains("depth is 4000×3000 but the view is 64×48"),
        "{msg}"
    );
    // For `d3g predict --depth`: against the image's size.
    let image = Path::new("scene.png");
    let err = depth::load_file_for(&path, DepthUnit::Metres, image, (64, 48)).unwrap_err();
    assert_eq!(err.kind(), "size_mismatch", "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("0.npz") && msg.contains("4000×3000") && msg.contains("scene.png is 64×48"),
        "{msg}"
    );
    // The header alone disagrees with the image's size: read_npy would not be reached.
    let mut npy = forge::npy_header("<f4", &[3, 5]);
    npy.extend_from_slice(&[0; 60]);
    let npy_path = write(dir.path(), "d.npy", &npy);
    let err = depth::load_file_for(&npy_path, DepthUnit::Metres, image, (64, 48)).unwrap_err();
    assert!(err.to_string().contains("the depth map is 5×3"), "{err}");
    assert!(depth::load_file_for(&npy_path, DepthUnit::Metres, image, (5, 3)).is_ok());
}

#[test]
fn instance_masks_unlike_the_image_are_refused_before_inflating() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    copy_tree(&fixture("synth/tiny"), root);
    let keys = [
        ("instances_objects", "|u1"),
        ("instances_semantic", "|u1"),
        ("depth", "<f4"),
    ];
    header_only_npz(&root.join("dataset_sim/scene0"), "0.npz", &keys, 5000, 5000);
    let out = build(root);
    assert_eq!(out.skipped.len(), 1, "{:?}", out.skipped);
    let skipped = &out.skipped[0];
    assert_eq!(skipped.kind, "size_mismatch", "{}", skipped.reason);
    assert!(
        skipped
            .reason
            .contains("instances_objects is 5000×5000 (H×W)"),
        "{}",
        skipped.reason
    );
}

#[test]
fn an_image_beyond_the_side_limit_is_refused_from_its_header() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wide.png");
    image::GrayImage::new(MAX_IMAGE_SIDE + 1, 1)
        .save(&path)
        .unwrap();
    for err in [
        preprocess::load_rgb(&path).unwrap_err(),
        preprocess::dimensions(&path).unwrap_err(),
        depth::load_file(&path, DepthUnit::Millimetres).unwrap_err(),
    ] {
        assert!(matches!(err, DataError::TooLarge { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("wide.png") && msg.contains("MAX_IMAGE_SIDE") && msg.contains("16384"),
            "{msg}"
        );
    }
}

#[test]
fn an_order_file_beyond_the_object_limit_is_refused() {
    let p = Path::new("0_order.json");
    let n = MAX_OBJECTS + 1;
    let text = format!(
        "{{{}}}",
        (1..=n)
            .map(|i| format!("\"{i}\": {{\"parents\": []}}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let err = order::parse_json(&text, p).unwrap_err();
    assert_eq!(err.kind(), "too_large", "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("0_order.json") && msg.contains("MAX_OBJECTS") && msg.contains("1000"),
        "{msg}"
    );
    let row = vec!["0"; n].join(",");
    let err = order::parse_csv(&row, Path::new("0_order.csv")).unwrap_err();
    assert_eq!(err.kind(), "too_large", "{err}");
    // At the limit itself the file is read.
    let text = format!(
        "{{{}}}",
        (1..=MAX_OBJECTS)
            .map(|i| format!("\"{i}\": {{\"parents\": []}}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    assert_eq!(order::parse_json(&text, p).unwrap().len(), MAX_OBJECTS);
}

/// The log lines (`tracing`, any level) written while `f` runs on this thread.
fn logged(f: impl FnOnce()) -> String {
    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);
    impl Write for Buffer {
        fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(bytes);
            Ok(bytes.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buffer = Buffer::default();
    let writer = buffer.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    tracing::subscriber::with_default(subscriber, f);
    let bytes = buffer.0.lock().unwrap().clone();
    String::from_utf8(bytes).unwrap()
}

#[test]
fn a_depth_map_without_a_valid_pixel_is_read_with_a_warning_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let nan = dir.path().join("all_nan.npy");
    ndarray_npy::write_npy(&nan, &ndarray::Array2::<f32>::from_elem((3, 4), f32::NAN)).unwrap();
    let log = logged(|| {
        let d = depth::load_file(&nan, DepthUnit::Metres).unwrap();
        assert!(d.iter().all(|&v| v == 0.0));
    });
    assert!(
        log.contains("WARN") && log.contains("all_nan.npy") && log.contains("no valid pixel"),
        "{log}"
    );
    // Once per file.
    let again = logged(|| {
        depth::load_file(&nan, DepthUnit::Metres).unwrap();
    });
    assert!(!again.contains("all_nan.npy"), "{again}");

    // A training view whose depth is all zero.
    let zeros = zeros_npz(dir.path(), "zero_view.npz", 8, 8);
    let log = logged(|| {
        let plane = depth::load_plane(&zeros, (8, 8), None, 4).unwrap();
        assert_eq!(plane.median_cm, None);
    });
    assert!(
        log.contains("WARN") && log.contains("zero_view.npz"),
        "{log}"
    );

    // A map with valid pixels is read silently.
    let fine = dir.path().join("fine.npy");
    ndarray_npy::write_npy(&fine, &ndarray::Array2::<f32>::from_elem((3, 4), 0.5)).unwrap();
    let log = logged(|| {
        depth::load_file(&fine, DepthUnit::Metres).unwrap();
    });
    assert!(log.is_empty(), "{log}");
}
