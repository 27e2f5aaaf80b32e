//! Refusing outputs that would destroy an input or each other: the shared guard of
//! `d3g_fsio` (files compared by device and inode, links resolved), and the inputs of a
//! manifest that an output could name.

use std::ffi::OsString;

use d3g_data::manifest::Manifest;

pub use d3g_fsio::{
    check_outputs, is_hard_linked, resolved_path, same_file, FileKey, NamedPath, OutputClash,
};

/// The files of `manifest`'s samples (image, depth file, order file) that one of `outputs`
/// could be, as inputs for [`check_outputs`]. A sample file can only be the same file as an
/// output if their names agree, as given or as resolved, or if the output is a file with
/// other hard links (which may have any name); keeping to those keeps this cheap for large
/// manifests.
pub fn sample_inputs(manifest: &Manifest, outputs: &[NamedPath]) -> Vec<NamedPath> {
    let linked = outputs.iter().any(|o| is_hard_linked(&o.path));
    let names: Vec<OsString> = outputs
        .iter()
        .flat_map(|o| [resolved_path(&o.path), o.path.clone()])
        .filter_map(|p| p.file_name().map(|n| n.to_os_string()))
        .collect();
    let mut inputs = Vec::new();
    for record in &manifest.records {
        for (role, rel) in [
            ("sample image", &record.rgb_path),
            ("sample depth file", &record.npz_path),
            ("sample order file", &record.order_path),
        ] {
            if linked
                || rel
                    .file_name()
                    .is_some_and(|n| names.iter().any(|m| m == n))
            {
                inputs.push(NamedPath::new(role, manifest.resolve(rel)));
            }
        }
    }
    inputs
}
