//! Unit tests of [`super`].
use super::*;
use ndarray::array;

fn write_one<T: ndarray_npy::WritableElement>(path: &Path, key: &str, a: &Array2<T>) {
    let mut w = NpzWriter::new(std::fs::File::create(path).unwrap());
    w.add_array(key, a).unwrap();
    w.finish().unwrap();
}

#[test]
fn any_dtype_reads_as_i64() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.npz");
    write_one(&p, "m", &array![[0u16, 3], [2, 1]]);
    assert_eq!(
        Npz::open(&p).unwrap().array_i64("m").unwrap(),
        array![[0i64, 3], [2, 1]]
    );
    write_one(&p, "m", &array![[0.0f32, 3.0], [2.0, 1.0]]);
    assert_eq!(
        Npz::open(&p).unwrap().array_i64("m").unwrap(),
        array![[0i64, 3], [2, 1]]
    );
    write_one(&p, "m", &array![[-1i32, 7]]);
    assert_eq!(
        Npz::open(&p).unwrap().array_f32("m").unwrap(),
        array![[-1.0f32, 7.0]]
    );
    write_one(&p, "m", &array![[f64::NAN, 1.0]]);
    let err = Npz::open(&p)
        .unwrap()
        .array_i64("m")
        .unwrap_err()
        .to_string();
    assert!(err.contains("a.npz") && err.contains("NaN"), "{err}");
}

#[test]
fn missing_key_lists_present_ones() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("0.npz");
    write_one(&p, "depth", &array![[1.0f32]]);
    let err = Npz::open(&p)
        .unwrap()
        .array_i64("instances_objects")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("0.npz: no array `instances_objects` (arrays present: depth)"),
        "{err}"
    );
}

use d3g_testkit::forge::npy_of_dict as npy;

/// An archive of one entry `name` holding `bytes`, stored or deflated.
fn zip_of(path: &Path, name: &str, bytes: &[u8], method: zip::CompressionMethod) {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options = zip::write::SimpleFileOptions::default().compression_method(method);
    w.start_file(name, options).unwrap();
    w.write_all(bytes).unwrap();
    w.finish().unwrap();
}

fn f32_err(path: &Path, key: &str) -> String {
    Npz::open(path)
        .unwrap()
        .array_f32(key)
        .unwrap_err()
        .to_string()
}

#[test]
fn a_header_claiming_more_than_the_entry_holds_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("forged.npz");
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
    for method in [
        zip::CompressionMethod::Stored,
        zip::CompressionMethod::Deflated,
    ] {
        zip_of(&p, "depth.npy", &npy(header, &[0; 16]), method);
        let err = f32_err(&p, "depth");
        assert!(
            err.contains(
                "forged.npz: array `depth`: its .npy header claims shape [100000, 100000] of '<f4'"
            ),
            "{err}"
        );
        // Both sizes: the header's 4·10¹⁰ data bytes + 128, and the entry's 128 + 16.
        assert!(
            err.contains("40000000128 bytes") && err.contains("holds 144 bytes"),
            "{err}"
        );
        let err = Npz::open(&p)
            .unwrap()
            .array_i64("depth")
            .unwrap_err()
            .to_string();
        assert!(err.contains("40000000128 bytes"), "{err}");
    }
    // Far past any address space, and past 64 bits.
    let huge = "{'descr': '<f4', 'fortran_order': False, 'shape': (10000000, 10000000), }";
    zip_of(
        &p,
        "depth.npy",
        &npy(huge, &[0; 16]),
        zip::CompressionMethod::Stored,
    );
    assert!(f32_err(&p, "depth").contains("400000000000128 bytes"));
    let over = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {}), }}",
        u64::MAX / 2,
        4
    );
    zip_of(
        &p,
        "depth.npy",
        &npy(&over, &[0; 16]),
        zip::CompressionMethod::Stored,
    );
    let err = f32_err(&p, "depth");
    assert!(err.contains("more bytes than 64 bits count"), "{err}");
    // A header shorter than its data is as wrong as a longer one.
    let small = "{'descr': '|u1', 'fortran_order': False, 'shape': (2, 2), }";
    zip_of(
        &p,
        "m.npy",
        &npy(small, &[1; 5]),
        zip::CompressionMethod::Stored,
    );
    let err = f32_err(&p, "m");
    assert!(
        err.contains("132 bytes with the header") && err.contains("holds 133 bytes"),
        "{err}"
    );
}

#[test]
fn a_header_longer_than_its_entry_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("long.npz");
    // Version 2 with a 4 GiB header length and 20 bytes in all.
    let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
    bytes.extend_from_slice(&u32::MAX.to_le_bytes());
    bytes.extend_from_slice(&[b' '; 8]);
    zip_of(&p, "m.npy", &bytes, zip::CompressionMethod::Deflated);
    let err = f32_err(&p, "m");
    assert!(
        err.contains("long.npz: array `m`: its .npy header claims 4294967295 header bytes"),
        "{err}"
    );
    zip_of(&p, "m.npy", b"\x93NUM", zip::CompressionMethod::Stored);
    assert!(f32_err(&p, "m").contains("too few for a .npy header"));
    zip_of(
        &p,
        "m.npy",
        b"not an npy file",
        zip::CompressionMethod::Stored,
    );
    assert!(f32_err(&p, "m").contains("not a .npy file"));
}

/// Overwrites the uncompressed size of the archive's only entry, in its local header
/// and in the central directory.
fn forge_uncompressed_size(path: &Path, size: u32) {
    let mut bytes = std::fs::read(path).unwrap();
    let find = |bytes: &[u8], sig: &[u8; 4]| bytes.windows(4).position(|w| w == sig).unwrap();
    let local = find(&bytes, b"PK\x03\x04");
    bytes[local + 22..local + 26].copy_from_slice(&size.to_le_bytes());
    let central = find(&bytes, b"PK\x01\x02");
    bytes[central + 24..central + 28].copy_from_slice(&size.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn an_entry_claiming_more_bytes_than_it_can_hold_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bomb.npz");
    // Header and zip entry agree on 1 GB, the archive stores 132 bytes.
    let claim = "{'descr': '|u1', 'fortran_order': False, 'shape': (1000, 1000000), }";
    zip_of(
        &p,
        "m.npy",
        &npy(claim, &[1; 4]),
        zip::CompressionMethod::Stored,
    );
    forge_uncompressed_size(&p, 1_000_000_128);
    let err = f32_err(&p, "m");
    assert!(
        err.contains("bomb.npz: array `m`: the zip entry claims 1000000128 bytes uncompressed"),
        "{err}"
    );
    // Deflated: more than deflate can expand the stored bytes to.
    zip_of(
        &p,
        "m.npy",
        &npy(claim, &[1; 4]),
        zip::CompressionMethod::Deflated,
    );
    forge_uncompressed_size(&p, 1_000_000_128);
    let err = f32_err(&p, "m");
    assert!(
        err.contains("claims 1000000128 bytes uncompressed"),
        "{err}"
    );
    // Header and entry agree on 140 bytes, within deflate's reach, but the stream ends
    // after 132.
    let twelve = "{'descr': '|u1', 'fortran_order': False, 'shape': (3, 4), }";
    zip_of(
        &p,
        "m.npy",
        &npy(twelve, &[1; 4]),
        zip::CompressionMethod::Deflated,
    );
    forge_uncompressed_size(&p, 140);
    let err = f32_err(&p, "m");
    assert!(
        err.contains(
            "bomb.npz: array `m`: the zip entry claims 140 bytes uncompressed but holds only 132"
        ),
        "{err}"
    );
}

#[test]
fn every_supported_dtype_passes_the_size_check() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ok.npz");
    let a = array![[1.0f64, 2.0], [3.0, 4.0]];
    write_one(&p, "m", &a);
    assert_eq!(
        Npz::open(&p).unwrap().array_f32("m").unwrap(),
        a.mapv(|v| v as f32)
    );
    write_one(&p, "m", &array![[true, false]]);
    assert_eq!(
        Npz::open(&p).unwrap().array_i64("m").unwrap(),
        array![[1i64, 0]]
    );
    write_one(&p, "m", &array![[-3i8, 4]]);
    assert_eq!(
        Npz::open(&p).unwrap().array_i64("m").unwrap(),
        array![[-3i64, 4]]
    );
    write_one(&p, "m", &Array2::<u16>::zeros((0, 5)));
    assert_eq!(Npz::open(&p).unwrap().array_i64("m").unwrap().dim(), (0, 5));
    // A fixed-size kind this reader does not hold stays "unsupported".
    let header = "{'descr': '<U3', 'fortran_order': False, 'shape': (1, 1), }";
    zip_of(
        &p,
        "s.npy",
        &npy(header, &[0; 12]),
        zip::CompressionMethod::Stored,
    );
    assert!(f32_err(&p, "s").contains("unsupported dtype"));
    for (descr, size) in [("<f4", 4), ("|u1", 1), ("B", 1), ("|b1", 1), (">i8", 8)] {
        assert_eq!(item_size(descr), Some(size), "{descr}");
    }
    for descr in ["<U3", "|S4", "<M8[ns]", "|V8", "<f", ""] {
        assert_eq!(item_size(descr), None, "{descr}");
    }
}

#[test]
fn standalone_npy_files_get_the_same_checks() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.npy");
    let a = array![[1.5f64, 2.0], [f64::NAN, 4.0]];
    ndarray_npy::write_npy(&p, &a).unwrap();
    let back = read_npy_f32(&p).unwrap();
    assert_eq!(back[[0, 0]], 1.5);
    assert!(back[[1, 0]].is_nan());
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
    std::fs::write(&p, npy(header, &[0; 16])).unwrap();
    let err = read_npy_f32(&p).unwrap_err().to_string();
    assert!(
        err.contains("d.npy: its .npy header claims shape [100000, 100000]")
            && err.contains("40000000128 bytes")
            && err.contains("the file holds 144 bytes"),
        "{err}"
    );
}

#[test]
fn garbage_is_not_an_archive() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.npz");
    std::fs::write(&p, b"not a zip").unwrap();
    let err = Npz::open(&p).err().unwrap().to_string();
    assert!(err.contains("bad.npz: not a valid npz archive"), "{err}");
}
