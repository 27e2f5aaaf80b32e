//! Writes the JPEGs of `fixtures/vmrd/` from its annotations: each object's box (1-based
//! inclusive corners) filled with a colour of its class on a grey background, objects later
//! in the file drawn over earlier ones, at the annotation's `<size>`.
//!
//! `cargo run --release -p d3g-data --example vmrd_fixture_images [-- <vmrd root>]`

use std::path::PathBuf;

use d3g_data::vmrd::annotation;
use image::codecs::jpeg::JpegEncoder;
use image::{Rgb, RgbImage};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = std::env::args().nth(1).map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/vmrd"),
        PathBuf::from,
    );
    let mut paths: Vec<PathBuf> = std::fs::read_dir(root.join("Annotations"))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()?;
    paths.sort();
    for xml in paths
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "xml"))
    {
        let ann = annotation::parse(&std::fs::read_to_string(xml)?, xml)?;
        let (w, h) = ann.size.ok_or("annotation without <size>")?;
        let mut img = RgbImage::from_pixel(w, h, Rgb([128, 128, 128]));
        for o in &ann.objects {
            let c = o.label * 37;
            let colour = Rgb([(c % 256) as u8, (c * 3 % 256) as u8, (c * 7 % 256) as u8]);
            let [x1, y1, x2, y2] = o.box_0based().map(|v| v as u32);
            for y in y1..=y2.min(h - 1) {
                for x in x1..=x2.min(w - 1) {
                    img.put_pixel(x, y, colour);
                }
            }
        }
        let stem = xml.file_stem().ok_or("no file name")?;
        let out = root.join("JPEGImages").join(stem).with_extension("jpg");
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, 90).encode_image(&img)?;
        std::fs::write(&out, bytes)?;
        println!("{}", out.display());
    }
    Ok(())
}
