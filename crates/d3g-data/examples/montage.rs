//! Temporary: tile images for a visual check.
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = &args[1];
    let cols: u32 = args[2].parse().unwrap();
    let imgs: Vec<image::RgbImage> = args[3..].iter().map(|p| image::open(p).unwrap().into_rgb8()).collect();
    let (w, h) = imgs[0].dimensions();
    let rows = (imgs.len() as u32).div_ceil(cols);
    let mut canvas = image::RgbImage::new(w * cols * 2, h * rows * 2);
    for (k, img) in imgs.iter().enumerate() {
        let big = image::imageops::resize(img, w * 2, h * 2, image::imageops::FilterType::Nearest);
        image::imageops::replace(&mut canvas, &big, (k as u32 % cols * w * 2) as i64, (k as u32 / cols * h * 2) as i64);
    }
    canvas.save(out).unwrap();
}
