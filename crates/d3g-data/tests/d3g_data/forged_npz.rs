//! A view whose `.npz` states absurd sizes is reported as a skipped sample naming the file,
//! the array and both sizes; the build goes on with the other views.

use crate::common;

use std::io::Write;

use common::{build, fixture};
use d3g_testkit::copy_tree;

use d3g_testkit::forge::npy_of_dict as npy;

#[test]
fn forged_npz_is_a_skipped_sample_not_an_abort() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    copy_tree(&fixture("synth/tiny"), root);
    let before = build(root);
    assert!(before.skipped.is_empty(), "{:?}", before.skipped);
    let npz = root.join("dataset_sim/scene0/0.npz");
    let mut w = zip::ZipWriter::new(std::fs::File::create(&npz).unwrap());
    let deflated = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for key in ["instances_objects", "instances_semantic", "depth"] {
        w.start_file(format!("{key}.npy"), deflated).unwrap();
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
        w.write_all(&npy(header, &[0; 64])).unwrap();
    }
    w.finish().unwrap();

    let out = build(root);
    assert_eq!(out.skipped.len(), 1, "{:?}", out.skipped);
    let skipped = &out.skipped[0];
    assert_eq!(skipped.id, "sim/scene0/0");
    assert_eq!(skipped.kind, "bad_npz");
    assert!(
        skipped
            .reason
            .contains("scene0/0.npz: array `instances_objects`")
            && skipped.reason.contains("[100000, 100000]")
            && skipped.reason.contains("40000000128 bytes")
            && skipped.reason.contains("holds 192 bytes"),
        "{}",
        skipped.reason
    );
    assert_eq!(
        out.manifest.records.len(),
        before.manifest.records.len() - 1
    );
}
