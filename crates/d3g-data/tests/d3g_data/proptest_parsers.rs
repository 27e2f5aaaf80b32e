//! Property tests of the parsers that read user files: order CSV / JSON, `.npz` / `.npy`,
//! images and depth files. Arbitrary bytes and mutated fixture files give `Ok` or `Err`,
//! never a panic; what a writer makes reads back as it was written.
//!
//! The same parsers run under libFuzzer in `fuzz/` (docs/fuzzing.md).

use d3g_testkit::{edit, mutate, temp_file, Edit};
use std::io::Cursor;
use std::path::Path;

use d3g_data::depth::{self, DepthUnit};
use d3g_data::limits::MAX_ARRAY_VALUES;
use d3g_data::{npz, order, preprocess, Graph};
use d3g_testkit::forge::{self, Body, Entry};
use ndarray::Array2;
use ndarray_npy::WriteNpyExt;
use proptest::prelude::*;

fn fixture(rel: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures")
        .join(rel);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Up to 8 edits of a fixture, and which fixture (an index into the caller's list).
fn mutation() -> impl Strategy<Value = (usize, Vec<Edit>)> {
    (any::<usize>(), proptest::collection::vec(edit(), 1..8))
}

fn square(graph: &Graph) -> bool {
    graph.iter().all(|row| row.len() == graph.len()) && graph.iter().flatten().all(|&c| c <= 1)
}

/// A graph with no edge in both directions and none on the diagonal (what the real,
/// antisymmetric CSV format can hold).
fn one_sided_graph() -> impl Strategy<Value = Graph> {
    (0usize..10).prop_flat_map(|n| {
        proptest::collection::vec(0u8..3, n * n).prop_map(move |cells| {
            let mut g = vec![vec![0u8; n]; n];
            for i in 0..n {
                for j in (i + 1)..n {
                    match cells[i * n + j] {
                        1 => g[i][j] = 1,
                        2 => g[j][i] = 1,
                        _ => {}
                    }
                }
            }
            g
        })
    })
}

fn any_graph() -> impl Strategy<Value = Graph> {
    (0usize..12)
        .prop_flat_map(|n| proptest::collection::vec(proptest::collection::vec(0u8..=1, n), n))
}

/// The real MetaGraspNetV2 CSV of `graph`: `-1` where i is blocked by j, `01` on the mirror.
fn real_csv(graph: &Graph) -> String {
    let n = graph.len();
    let mut out = String::new();
    for (i, row) in graph.iter().enumerate() {
        let cells: Vec<&str> = (0..n)
            .map(|j| match (row[j], graph[j][i]) {
                (1, _) => "-1",
                (_, 1) => "01",
                _ => "00",
            })
            .collect();
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    out
}

/// The sim `<v>_order.json` of `graph`: object ids from 1, a `parents` list per object with
/// the "no parent" sentinel 0 where it has none.
fn order_json(graph: &Graph) -> String {
    let mut objects = serde_json::Map::new();
    for (i, row) in graph.iter().enumerate() {
        let mut parents: Vec<serde_json::Value> = row
            .iter()
            .enumerate()
            .filter(|(_, &c)| c == 1)
            .map(|(j, _)| serde_json::json!({ "id": j + 1 }))
            .collect();
        if parents.is_empty() {
            parents.push(serde_json::json!({ "id": 0 }));
        }
        objects.insert(
            (i + 1).to_string(),
            serde_json::json!({ "id": i + 1, "parents": parents }),
        );
    }
    serde_json::Value::Object(objects).to_string()
}

const ORDER_FIXTURES: [&str; 4] = [
    "metagraspnet/sim/scene1557/0_order.csv",
    "metagraspnet/sim/scene1557/0_order.json",
    "metagraspnet/real/scene418/3_order.csv",
    "metagraspnet/real/scene46/3_order.csv",
];

const NPZ_FIXTURES: [&str; 2] = [
    "synth/tiny/dataset_sim/scene0/0.npz",
    "demo/scene1976_0.npz",
];

fn config() -> ProptestConfig {
    ProptestConfig::with_cases(256)
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn order_text_never_panics(text in any::<String>()) {
        let path = Path::new("0_order.csv");
        if let Ok(g) = order::parse_csv(&text, path) {
            prop_assert!(square(&g));
        }
        if let Ok(g) = order::parse_json(&text, path) {
            prop_assert!(square(&g));
        }
    }

    #[test]
    fn order_csv_like_text_never_panics(
        rows in proptest::collection::vec(
            proptest::collection::vec(
                prop_oneof![
                    Just("00"), Just("01"), Just("-1"), Just("1"), Just("0"), Just(""),
                    Just("-1.000000000000000000e+00"), Just("0.000000000000000000e+00"),
                    Just("nan"), Just("inf"), Just(" "), Just("2"),
                ],
                0..6,
            ),
            0..6,
        )
    ) {
        let text: String = rows.iter().map(|r| r.join(",") + "\n").collect();
        if let Ok(g) = order::parse_csv(&text, Path::new("0_order.csv")) {
            prop_assert!(square(&g));
        }
    }

    #[test]
    fn mutated_order_files_never_panic((which, edits) in mutation()) {
        let rel = ORDER_FIXTURES[which % ORDER_FIXTURES.len()];
        let bytes = mutate(fixture(rel), &edits);
        let name = Path::new(rel).file_name().unwrap().to_str().unwrap();
        let (_dir, path) = temp_file(name, &bytes);
        if let Ok(g) = order::read(&path) {
            prop_assert!(square(&g));
        }
    }

    #[test]
    fn sim_csv_round_trips(graph in any_graph()) {
        let text = order::to_sim_csv(&graph);
        prop_assert_eq!(order::parse_csv(&text, Path::new("0_order.csv")).unwrap(), graph);
    }

    #[test]
    fn real_csv_round_trips(graph in one_sided_graph()) {
        let text = real_csv(&graph);
        prop_assert_eq!(order::parse_csv(&text, Path::new("3_order.csv")).unwrap(), graph);
    }

    #[test]
    fn order_json_round_trips(graph in any_graph()) {
        let text = order_json(&graph);
        prop_assert_eq!(order::parse_json(&text, Path::new("0_order.json")).unwrap(), graph);
    }

    #[test]
    fn npz_and_npy_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let (_dir, path) = temp_file("0.npz", &bytes);
        if let Ok(mut archive) = npz::Npz::open(&path) {
            let _ = archive.array_i64("depth");
            let _ = archive.array_f32("depth");
        }
        let _ = depth::load_file(&path, DepthUnit::Metres);
        let (_dir, path) = temp_file("depth.npy", &bytes);
        let _ = npz::read_npy_f32(&path);
    }

    #[test]
    fn npy_with_arbitrary_header_never_panics(
        descr in prop_oneof![
            Just("<f4"), Just("<f8"), Just("|u1"), Just("<i8"), Just("|b1"), Just(">f4"),
            Just("<U3"), Just("<c8"), Just("O"), Just("<f0"), Just("<u99999999999"),
        ],
        fortran in any::<bool>(),
        shape in proptest::collection::vec(0u64..=u64::MAX, 0..4),
        data in proptest::collection::vec(any::<u8>(), 0..128),
    ) {
        let dims: Vec<String> = shape.iter().map(|d| format!("{d}, ")).collect();
        let header = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': ({}), }}",
            if fortran { "True" } else { "False" },
            dims.concat()
        );
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16 + 1).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.push(b'\n');
        bytes.extend_from_slice(&data);
        let (_dir, path) = temp_file("depth.npy", &bytes);
        let _ = npz::read_npy_f32(&path);
    }

    /// An `.npz` whose `depth` header states a shape that its data (or its zip entry's
    /// sizes) may disagree with, read against a view of another or the same size: only a
    /// header whose shape × item size is the data, within the value limit, reads; the
    /// reader never inflates more than it states; a view of another size is a size
    /// mismatch from the header alone, whatever the data.
    #[test]
    fn npz_headers_that_disagree_with_their_data_are_refused(
        rows in prop_oneof![0u64..6, Just(9000u64), Just(1u64 << 33), Just(u64::MAX)],
        cols in prop_oneof![0u64..6, Just(9000u64), Just(1u64 << 33)],
        descr in prop_oneof![Just("<f4"), Just("|u1"), Just("<f8"), Just("<i2")],
        body in prop_oneof![
            proptest::collection::vec(any::<u8>(), 0..200).prop_map(Body::Bytes),
            (0u64..200).prop_map(Body::Zeros),
            (0u64..u64::from(u32::MAX), 0u64..300_000)
                .prop_map(|(declared, compressed)| Body::Claimed { declared, compressed }),
        ],
        view in (0u32..6, 0u32..6),
    ) {
        let entry = Entry::new("depth", descr, &[rows, cols], body.clone());
        let item = match descr { "|u1" => 1, "<i2" => 2, "<f4" => 4, _ => 8 };
        let consistent = match &body {
            Body::Bytes(data) => rows.checked_mul(cols).and_then(|n| n.checked_mul(item))
                == Some(data.len() as u64),
            Body::Zeros(n) => rows.checked_mul(cols).and_then(|v| v.checked_mul(item)) == Some(*n),
            Body::Claimed { .. } => false,
        };
        let (_dir, path) = temp_file("0.npz", &forge::npz(&[entry]));
        let mut archive = npz::Npz::open(&path).unwrap();
        let shape = archive.shape("depth");
        let read = archive.array_f32("depth");
        match read {
            Ok(a) => {
                // Read: a consistent header within the limit (or, by the rarest chance, a
                // claimed size that happens to be an empty array's).
                prop_assert!(
                    (consistent && rows.max(cols) <= MAX_ARRAY_VALUES && rows * cols <= MAX_ARRAY_VALUES)
                        || (matches!(body, Body::Claimed { .. }) && a.is_empty()),
                    "read {:?} of {}", a.dim(), descr
                );
                prop_assert_eq!(a.dim(), (rows as usize, cols as usize));
                prop_assert_eq!(shape.unwrap(), vec![rows as usize, cols as usize]);
            }
            Err(err) => {
                prop_assert!(!(consistent && rows.max(cols) <= MAX_ARRAY_VALUES && rows * cols <= MAX_ARRAY_VALUES), "{}", err);
                prop_assert!(err.to_string().contains("0.npz"), "{}", err);
                let kind = if consistent { "too_large" } else { "bad_npz" };
                prop_assert_eq!(err.kind(), kind, "{}", err);
            }
        }
        let (w, h) = view;
        let plane = depth::load_plane(&path, (w, h), None, 4);
        if let Ok(header_shape) = archive.shape("depth") {
            if header_shape != [h as usize, w as usize] {
                let err = plane.unwrap_err();
                prop_assert_eq!(err.kind(), "size_mismatch", "{}", err);
            }
        } else {
            prop_assert!(plane.is_err());
        }
        let image = Path::new("img.png");
        let for_image = depth::load_file_for(&path, DepthUnit::Metres, image, (w, h));
        if let Ok(d) = for_image {
            prop_assert_eq!(d.dim(), (h as usize, w as usize));
        }
    }

    #[test]
    fn mutated_npz_files_never_panic((which, edits) in mutation()) {
        let bytes = mutate(fixture(NPZ_FIXTURES[which % NPZ_FIXTURES.len()]), &edits);
        let (_dir, path) = temp_file("0.npz", &bytes);
        if let Ok(mut archive) = npz::Npz::open(&path) {
            for key in ["depth", "instances_objects", "instances_semantic"] {
                let _ = archive.array_i64(key);
                let _ = archive.array_f32(key);
            }
        }
        let _ = depth::load_file(&path, DepthUnit::Metres);
    }

    #[test]
    fn npz_view_round_trips(
        (h, w, depth_values, ids) in (1usize..8, 1usize..8).prop_flat_map(|(h, w)| (
            Just(h),
            Just(w),
            proptest::collection::vec(any::<f32>(), h * w),
            proptest::collection::vec(any::<u8>(), h * w),
        ))
    ) {
        let depth_map = Array2::from_shape_vec((h, w), depth_values).unwrap();
        let instances = Array2::from_shape_vec((h, w), ids).unwrap();
        let semantic = instances.mapv(|v| v / 2);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("0.npz");
        npz::write_view(&path, depth_map.view(), instances.view(), semantic.view()).unwrap();
        let mut archive = npz::Npz::open(&path).unwrap();
        let back = archive.array_f32("depth").unwrap();
        prop_assert_eq!(back.dim(), (h, w));
        prop_assert!(back.iter().zip(depth_map.iter()).all(|(a, b)| a.to_bits() == b.to_bits()));
        prop_assert_eq!(archive.array_i64("instances_objects").unwrap(), instances.mapv(i64::from));
        prop_assert_eq!(archive.array_i64("instances_semantic").unwrap(), semantic.mapv(i64::from));
    }

    #[test]
    fn npy_f32_and_f64_round_trip(
        (h, w, values) in (0usize..8, 0usize..8).prop_flat_map(|(h, w)| (
            Just(h),
            Just(w),
            proptest::collection::vec(any::<f32>(), h * w),
        )),
        as_f64 in any::<bool>(),
    ) {
        let a = Array2::from_shape_vec((h, w), values).unwrap();
        let mut bytes = Cursor::new(Vec::new());
        if as_f64 {
            a.mapv(f64::from).write_npy(&mut bytes).unwrap();
        } else {
            a.write_npy(&mut bytes).unwrap();
        }
        let (_dir, path) = temp_file("depth.npy", bytes.get_ref());
        let back = npz::read_npy_f32(&path).unwrap();
        prop_assert_eq!(back.dim(), (h, w));
        prop_assert!(back.iter().zip(a.iter()).all(|(x, y)| x.to_bits() == y.to_bits()));
    }

    #[test]
    fn image_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512), png_magic in any::<bool>()) {
        let mut bytes = bytes;
        if png_magic {
            bytes.splice(0..0, *b"\x89PNG\r\n\x1a\n");
        }
        let (_dir, path) = temp_file("0_rgb.png", &bytes);
        let _ = preprocess::dimensions(&path);
        let _ = preprocess::load_rgb(&path);
        let _ = depth::load_file(&path, DepthUnit::Millimetres);
    }

    #[test]
    fn mutated_png_never_panics(edits in proptest::collection::vec(edit(), 1..8)) {
        let bytes = mutate(fixture("synth/tiny/dataset_sim/scene0/0_rgb.png"), &edits);
        let (_dir, path) = temp_file("0_rgb.png", &bytes);
        let dims = preprocess::dimensions(&path);
        if let Ok(image) = preprocess::load_rgb(&path) {
            prop_assert_eq!(dims.ok(), Some((image.width(), image.height())));
        }
        let _ = depth::load_file(&path, DepthUnit::Millimetres);
    }

    #[test]
    fn png_round_trips(
        (w, h, pixels) in (1u32..12, 1u32..12).prop_flat_map(|(w, h)| (
            Just(w),
            Just(h),
            proptest::collection::vec(any::<u8>(), (3 * w * h) as usize),
        )),
        jpeg_name in any::<bool>(),
    ) {
        let image = image::RgbImage::from_raw(w, h, pixels).unwrap();
        let mut png = Cursor::new(Vec::new());
        image.write_to(&mut png, image::ImageFormat::Png).unwrap();
        // Opened by content: a PNG named `.jpg` is still read as a PNG.
        let name = if jpeg_name { "photo.jpg" } else { "0_rgb.png" };
        let (_dir, path) = temp_file(name, png.get_ref());
        prop_assert_eq!(preprocess::dimensions(&path).unwrap(), (w, h));
        prop_assert_eq!(preprocess::load_rgb(&path).unwrap(), image);
    }

    #[test]
    fn depth_png_round_trips(
        (w, h, values) in (1u32..12, 1u32..12).prop_flat_map(|(w, h)| (
            Just(w),
            Just(h),
            proptest::collection::vec(any::<u16>(), (w * h) as usize),
        )),
    ) {
        let image = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, values.clone()).unwrap();
        let mut png = Cursor::new(Vec::new());
        image.write_to(&mut png, image::ImageFormat::Png).unwrap();
        let (_dir, path) = temp_file("depth.png", png.get_ref());
        let cm = depth::load_file(&path, DepthUnit::Millimetres).unwrap();
        prop_assert_eq!(cm.dim(), (h as usize, w as usize));
        for (got, &mm) in cm.iter().zip(&values) {
            prop_assert_eq!(*got, f32::from(mm) * 0.1);
        }
    }
}

/// A header with an axis beyond any array's reach and another axis of 0 holds no values, so
/// its data (none) agrees with it; it is refused as too large, naming the file, where
/// building the array would overflow.
#[test]
fn an_empty_array_with_an_axis_beyond_the_limit_is_refused() {
    for rows in [u64::MAX, 1 << 63, MAX_ARRAY_VALUES + 1] {
        let entry = Entry::new("depth", "<f4", &[rows, 0], Body::Zeros(0));
        let (_dir, path) = temp_file("0.npz", &forge::npz(&[entry]));
        let mut archive = npz::Npz::open(&path).unwrap();
        for err in [
            archive.shape("depth").unwrap_err(),
            archive.array_f32("depth").unwrap_err(),
        ] {
            assert_eq!(err.kind(), "too_large", "{err}");
            assert!(err.to_string().contains("0.npz"), "{err}");
        }
    }
    let entry = Entry::new("depth", "<f4", &[MAX_ARRAY_VALUES, 0], Body::Zeros(0));
    let (_dir, path) = temp_file("0.npz", &forge::npz(&[entry]));
    let a = npz::Npz::open(&path).unwrap().array_f32("depth").unwrap();
    assert_eq!(a.dim(), (MAX_ARRAY_VALUES as usize, 0));
}
