//! Pictures of a prediction: a PNG overlay (numbered boxes, arrows blocker → blocked, free
//! objects marked) and the dependency graph as Graphviz DOT.

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

use d3g_plan::PredictionFile;

const FREE: Rgb<u8> = Rgb([40, 200, 60]);
const ARROW: Rgb<u8> = Rgb([255, 230, 0]);
const PALETTE: [Rgb<u8>; 6] = [
    Rgb([230, 60, 50]),
    Rgb([60, 120, 240]),
    Rgb([230, 130, 20]),
    Rgb([190, 60, 200]),
    Rgb([20, 190, 200]),
    Rgb([240, 80, 150]),
];

/// Smallest side of an overlay: smaller images are enlarged (pixel-exact, by an integer
/// factor) so that the 8×8 labels stay readable.
pub const MIN_OVERLAY_SIDE: u32 = 512;

/// Longest side an enlargement may reach: the factor stops at the largest one that keeps
/// the longest side within it, so that a thin image (1×5000) does not become gigabytes.
/// An image already longer than this is drawn at its own size, never shrunk.
pub const MAX_OVERLAY_SIDE: u32 = 4096;

/// Draws the prediction onto a copy of `img` (which must be the original image: boxes are in
/// its pixel frame). Free objects get a green box and a "free" tag. Images whose shortest
/// side is under [`MIN_OVERLAY_SIDE`] (512 px) are enlarged by an integer factor first, as
/// far as the longest side stays within [`MAX_OVERLAY_SIDE`] (4096 px).
pub fn overlay(img: &RgbImage, pred: &PredictionFile) -> RgbImage {
    let min_side = img.width().min(img.height()).max(1);
    let max_side = img.width().max(img.height()).max(1);
    let zoom = MIN_OVERLAY_SIDE
        .div_ceil(min_side)
        .min(MAX_OVERLAY_SIDE / max_side)
        .max(1);
    if zoom == 1 {
        return draw_overlay(img.clone(), pred, 1);
    }
    let (w, h) = (img.width() * zoom, img.height() * zoom);
    let enlarged = image::imageops::resize(img, w, h, image::imageops::FilterType::Nearest);
    draw_overlay(enlarged, pred, zoom)
}

/// Draws onto `out`, an image `zoom` times the size of the prediction's pixel frame.
fn draw_overlay(mut out: RgbImage, pred: &PredictionFile, zoom: u32) -> RgbImage {
    let z = f64::from(zoom);
    let bbox = |i: usize| pred.objects[i].bbox.map(|v| v * z);
    let scale = (out.width().min(out.height()) / 256).clamp(1, 4);
    let thick = scale as i64;
    let center = |i: usize| {
        let b = bbox(i);
        (((b[0] + b[2]) / 2.0) as i64, ((b[1] + b[3]) / 2.0) as i64)
    };
    for i in 0..pred.objects.len() {
        let colour = if pred.free.contains(&i) {
            FREE
        } else {
            PALETTE[i % PALETTE.len()]
        };
        let [x1, y1, x2, y2] = bbox(i).map(|v| v.round() as i64);
        for t in 0..thick {
            draw_rect(&mut out, x1 + t, y1 + t, x2 - t, y2 - t, colour);
        }
    }
    for e in &pred.edges {
        let (from, to) = (center(e.blocker), center(e.blocked));
        draw_arrow(&mut out, from, to, ARROW, thick, 6 * thick);
    }
    for i in 0..pred.objects.len() {
        let free = pred.free.contains(&i);
        let colour = if free {
            FREE
        } else {
            PALETTE[i % PALETTE.len()]
        };
        let tag = if free {
            format!("{i} free")
        } else {
            i.to_string()
        };
        let b = bbox(i);
        let x = b[0].max(0.0) as i64 + thick;
        let y = b[1].max(0.0) as i64 + thick;
        draw_text(&mut out, x, y, &tag, scale, Rgb([255, 255, 255]), colour);
    }
    out
}

/// The graph as Graphviz DOT: one node per object (label "id: category score"), one edge
/// blocker → blocked per kept dependency, labelled with its probability; free nodes green.
pub fn dot(pred: &PredictionFile) -> String {
    let mut s = String::from(
        "digraph d3g {\n  rankdir=TB;\n  node [shape=box, style=filled, fillcolor=white];\n",
    );
    for (i, obj) in pred.objects.iter().enumerate() {
        let fill = if pred.free.contains(&i) {
            ", fillcolor=palegreen"
        } else {
            ""
        };
        s.push_str(&format!(
            "  n{i} [label=\"{i}: {} ({:.2})\"{fill}];\n",
            escape(&obj.category),
            obj.score
        ));
    }
    for e in &pred.edges {
        s.push_str(&format!(
            "  n{} -> n{} [label=\"{:.2}\"];\n",
            e.blocker, e.blocked, e.prob
        ));
    }
    s.push_str("}\n");
    s
}

fn escape(text: &str) -> String {
    text.replace('\\', "\\\\").replace('"', "\\\"")
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn draw_rect(img: &mut RgbImage, x1: i64, y1: i64, x2: i64, y2: i64, c: Rgb<u8>) {
    // Only the part inside the image: `put` drops the rest, however far a box reaches.
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for x in x1.max(0)..=x2.min(w - 1) {
        put(img, x, y1, c);
        put(img, x, y2, c);
    }
    for y in y1.max(0)..=y2.min(h - 1) {
        put(img, x1, y, c);
        put(img, x2, y, c);
    }
}

fn draw_line(
    img: &mut RgbImage,
    (x0, y0): (i64, i64),
    (x1, y1): (i64, i64),
    c: Rgb<u8>,
    thick: i64,
) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for s in 0..=steps {
        let x = x0 + (x1 - x0) * s / steps;
        let y = y0 + (y1 - y0) * s / steps;
        for dx in 0..thick {
            for dy in 0..thick {
                put(img, x + dx, y + dy, c);
            }
        }
    }
}

fn draw_arrow(
    img: &mut RgbImage,
    from: (i64, i64),
    to: (i64, i64),
    c: Rgb<u8>,
    thick: i64,
    head: i64,
) {
    draw_line(img, from, to, c, thick);
    let (dx, dy) = ((to.0 - from.0) as f64, (to.1 - from.1) as f64);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1.0 {
        return;
    }
    let (ux, uy) = (dx / len, dy / len);
    for side in [-1.0, 1.0] {
        // Two strokes at ±30° from the reversed direction.
        let (cos, sin) = (0.866, 0.5 * side);
        let bx = -(ux * cos - uy * sin);
        let by = -(uy * cos + ux * sin);
        let tip = (
            to.0 + (bx * head as f64) as i64,
            to.1 + (by * head as f64) as i64,
        );
        draw_line(img, to, tip, c, thick);
    }
}

fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, fg: Rgb<u8>, bg: Rgb<u8>) {
    let s = scale as i64;
    let width = 8 * s * text.chars().count() as i64;
    for py in y..y + 8 * s + 2 {
        for px in x..x + width + 2 {
            put(img, px, py, bg);
        }
    }
    for (k, ch) in text.chars().enumerate() {
        let Some(rows) = font8x8::BASIC_FONTS.get(ch) else {
            continue;
        };
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) != 0 {
                    for dy in 0..s {
                        for dx in 0..s {
                            put(
                                img,
                                x + 1 + (k as i64 * 8 + col) * s + dx,
                                y + 1 + row as i64 * s + dy,
                                fg,
                            );
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use d3g_plan::Edge;
    use d3g_plan::PredictedObject;

    fn two_stacked() -> PredictionFile {
        let obj = |bbox, label: u32| PredictedObject {
            bbox,
            label,
            category: format!("cat\"{label}"),
            score: 0.9,
        };
        PredictionFile {
            image: "x.png".into(),
            width: 64,
            height: 48,
            score_thresh: 0.5,
            edge_thresh: 0.5,
            objects: vec![
                obj([4.0, 4.0, 40.0, 40.0], 1),
                obj([20.0, 10.0, 60.0, 30.0], 2),
            ],
            edge_probs: vec![vec![0.0, 0.9], vec![0.1, 0.0]],
            edges: vec![Edge {
                blocked: 0,
                blocker: 1,
                prob: 0.9,
            }],
            free: vec![1],
        }
    }

    #[test]
    fn overlay_enlarges_small_images() {
        let img = RgbImage::from_pixel(64, 48, Rgb([0, 0, 0]));
        let out = overlay(&img, &two_stacked());
        assert_eq!(out.dimensions(), (64 * 11, 48 * 11));
        let big = RgbImage::from_pixel(640, 512, Rgb([0, 0, 0]));
        assert_eq!(overlay(&big, &two_stacked()).dimensions(), (640, 512));
    }

    #[test]
    fn overlay_enlargement_keeps_the_longest_side_bounded() {
        let pred = two_stacked();
        for (w, h, want) in [
            (1, 5000, (1, 5000)),
            (5000, 1, (5000, 1)),
            (1, 1000, (4, 4000)),
            (100, 10, (4000, 400)),
            (4096, 2, (4096, 2)),
            (6000, 4000, (6000, 4000)),
        ] {
            let img = RgbImage::from_pixel(w, h, Rgb([0, 0, 0]));
            let out = overlay(&img, &pred);
            assert_eq!(out.dimensions(), want, "{w}×{h}");
            assert!(out.width().max(out.height()) <= MAX_OVERLAY_SIDE.max(w.max(h)));
        }
    }

    #[test]
    fn boxes_far_outside_the_image_draw_only_what_is_inside() {
        let mut pred = two_stacked();
        pred.objects[0].bbox = [-1e12, 36.0, 1e12, 46.0];
        pred.edges.clear();
        let out = draw_overlay(RgbImage::from_pixel(64, 48, Rgb([0, 0, 0])), &pred, 1);
        assert_eq!(*out.get_pixel(0, 46), PALETTE[0]);
        assert_eq!(*out.get_pixel(63, 46), PALETTE[0]);
        assert_eq!(*out.get_pixel(63, 40), Rgb([0, 0, 0]));
    }

    #[test]
    fn overlay_marks_boxes_free_objects_and_arrows() {
        let img = RgbImage::from_pixel(64, 48, Rgb([0, 0, 0]));
        let out = draw_overlay(img, &two_stacked(), 1);
        assert_eq!(out.dimensions(), (64, 48));
        // Bottom edge of box 0 (not free) is in its palette colour, box 1's is green.
        assert_eq!(*out.get_pixel(20, 40), PALETTE[0]);
        assert_eq!(*out.get_pixel(50, 30), FREE);
        // The arrow runs from centre of 1 (40, 20) to centre of 0 (22, 22).
        assert_eq!(*out.get_pixel(31, 21), ARROW);
        let changed = out.pixels().filter(|p| **p != Rgb([0, 0, 0])).count();
        assert!(changed > 100, "{changed}");
    }

    #[test]
    fn dot_has_nodes_and_blocker_to_blocked_edges() {
        let d = dot(&two_stacked());
        assert!(d.starts_with("digraph d3g {"));
        assert!(d.contains("n1 -> n0 [label=\"0.90\"]"), "{d}");
        assert!(d.contains("n0 [label=\"0: cat\\\"1 (0.90)\"]"), "{d}");
        assert!(
            d.contains("n1 [label=\"1: cat\\\"2 (0.90)\", fillcolor=palegreen]"),
            "{d}"
        );
        assert_eq!(d.matches("->").count(), 1);
    }
}
