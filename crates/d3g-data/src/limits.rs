//! The largest inputs `d3g-data` accepts. Every size read from a file (an image header, a
//! `.npy` header, an order file's object count) is compared with these before memory is set
//! aside for it, so that a forged or mistaken file is an error naming the limit instead of
//! an allocation that aborts the process or exhausts the machine.
//!
//! The values sit far above every real view (MetaGraspNetV2: 1280 × 720 images, at most a
//! few dozen objects) and far below what a 16 GB machine runs out of, and are repeated with
//! their reasons in docs/ARCHITECTURE.md ("Limits").

/// The longest side of an image or depth map, in pixels. 16384 is above any camera's
/// resolution; the decoders' own limits start near it.
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// The most pixels of one image or depth map: 2²⁶ = 67,108,864 (8192 × 8192). Decoded as
/// 8-bit RGB that is 192 MiB, as an `f32` depth map 256 MiB; the loader holds a few such
/// copies at once.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// The most values of one array of a `.npz` / `.npy` file (depth, instance masks): the same
/// 2²⁶ as [`MAX_IMAGE_PIXELS`], since every array is one plane of a view. Checked against
/// the `.npy` header's shape before anything is inflated.
pub const MAX_ARRAY_VALUES: u64 = MAX_IMAGE_PIXELS;

/// The largest `.npz` / `.npy` file read (bytes): an archive is read into memory whole,
/// and three arrays of [`MAX_ARRAY_VALUES`] 8-byte values stored uncompressed are 1.5 GiB.
pub const MAX_ARRAY_FILE_BYTES: u64 = 2 << 30;

/// The most objects of one view (the side of its order matrix). An order file's object
/// count sizes an `n × n` graph before its entries are read; 1000 objects is a 1 MB graph
/// and twenty times the most crowded MetaGraspNetV2 bin.
pub const MAX_OBJECTS: usize = 1000;

/// The largest VMRD annotation (VOC XML) read, in bytes. A real one is about 2 KB (a few
/// objects); 16 MiB leaves room for [`MAX_OBJECTS`] objects with every relation listed, and
/// the parsed document of such a file stays well under 1 GB.
pub const MAX_ANNOTATION_BYTES: u64 = 16 << 20;

/// `Err(problem)` when an image of `width × height` exceeds [`MAX_IMAGE_SIDE`] or
/// [`MAX_IMAGE_PIXELS`]; the problem names the limit and its value.
pub fn check_image_size(width: u64, height: u64) -> Result<(), String> {
    let side = width.max(height);
    if side > u64::from(MAX_IMAGE_SIDE) {
        return Err(format!(
            "{width}×{height} pixels: a side of {side} exceeds the limit of {MAX_IMAGE_SIDE} \
             pixels (MAX_IMAGE_SIDE)"
        ));
    }
    let pixels = width.saturating_mul(height);
    if pixels > MAX_IMAGE_PIXELS {
        return Err(format!(
            "{width}×{height} pixels: {pixels} pixels exceed the limit of {MAX_IMAGE_PIXELS} \
             (MAX_IMAGE_PIXELS)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_sizes_are_checked_by_side_and_area() {
        assert!(check_image_size(1280, 720).is_ok());
        assert!(check_image_size(8192, 8192).is_ok());
        let err = check_image_size(20_000, 10).unwrap_err();
        assert!(
            err.contains("MAX_IMAGE_SIDE") && err.contains("16384"),
            "{err}"
        );
        let err = check_image_size(16_000, 16_000).unwrap_err();
        assert!(
            err.contains("MAX_IMAGE_PIXELS") && err.contains("67108864"),
            "{err}"
        );
        assert!(check_image_size(u64::MAX, u64::MAX).is_err());
    }
}
