//! Scene layout and dropping: objects are placed one after another, clustered so that stacks
//! form, and each lands on top of whatever is under its footprint. An object drawn over
//! another's visible pixels lies on it, and the order matrix records exactly that.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::catalog::{Kind, Shape, KINDS};
use crate::graph::Graph;

/// One object instance (pixel units of the image it is rendered into).
#[derive(Clone, Debug)]
pub(crate) struct Object {
    pub kind: &'static Kind,
    pub cx: f32,
    pub cy: f32,
    pub angle: f32,
    /// Half extents along and across the long axis.
    pub hu: f32,
    pub hv: f32,
    pub thickness: f32,
    pub base: [f32; 3],
    pub accent: [f32; 3],
    /// Shape / texture parameters (bag harmonics, texture phase).
    pub params: [f32; 6],
}

impl Object {
    /// Whether the local point (u, v) is inside, and the local surface normal there.
    pub fn local(&self, px: f32, py: f32) -> (f32, f32) {
        let (dx, dy) = (px - self.cx, py - self.cy);
        let (s, c) = self.angle.sin_cos();
        (c * dx + s * dy, -s * dx + c * dy)
    }

    /// Radius of a bounding circle.
    pub fn radius(&self) -> f32 {
        match self.kind.shape {
            Shape::Banana => self.hu * 1.1,
            _ => (self.hu * self.hu + self.hv * self.hv).sqrt(),
        }
    }

    /// Bag outline radius factor at angle `theta`.
    pub fn bag_factor(&self, theta: f32) -> f32 {
        let p = &self.params;
        1.0 + p[0] * (2.0 * theta + p[1]).cos()
            + p[2] * (3.0 * theta + p[3]).cos()
            + p[4] * (5.0 * theta + p[5]).cos()
    }

    /// Whether the local point lies inside the outline.
    pub fn contains_local(&self, u: f32, v: f32) -> bool {
        let (hu, hv) = (self.hu, self.hv);
        match self.kind.shape {
            Shape::Cuboid => u.abs() <= hu && v.abs() <= hv,
            Shape::Can | Shape::Ball => u * u + v * v <= hu * hu,
            Shape::Ring => {
                let r2 = u * u + v * v;
                r2 <= hu * hu && r2 >= (0.5 * hu) * (0.5 * hu)
            }
            Shape::Bottle | Shape::Capsule => {
                let w = self.half_width(u);
                w > 0.0 && v.abs() <= w
            }
            Shape::Bag => {
                let (nu, nv) = (u / hu, v / hv);
                let r = (nu * nu + nv * nv).sqrt();
                r <= self.bag_factor(nv.atan2(nu))
            }
            Shape::Banana => {
                let (rho, t) = banana_polar(u, v, hu);
                t.abs() <= 1.0 && (rho - 1.6 * hu).abs() <= hv * (1.0 - t * t).sqrt().max(0.25)
            }
        }
    }

    /// Half width of a lying bottle or capsule at local u (≤ 0 outside).
    pub fn half_width(&self, u: f32) -> f32 {
        let (hu, hv) = (self.hu, self.hv);
        if u.abs() > hu {
            return 0.0;
        }
        let cap = hv.min(hu);
        let end = hu - cap;
        let round = if u.abs() > end {
            (1.0 - ((u.abs() - end) / cap).powi(2)).max(0.0).sqrt()
        } else {
            1.0
        };
        let neck = if self.kind.shape == Shape::Bottle && u > 0.35 * hu {
            let t = ((u - 0.35 * hu) / (0.3 * hu)).min(1.0);
            1.0 - 0.5 * t * t * (3.0 - 2.0 * t)
        } else {
            1.0
        };
        let w = hv * neck;
        if self.kind.shape == Shape::Bottle && u > 0.35 * hu {
            // The neck keeps its width up to the (round) cap.
            w * if u.abs() > hu - 0.5 * w {
                (1.0 - ((u - (hu - 0.5 * w)) / (0.5 * w)).powi(2))
                    .max(0.0)
                    .sqrt()
            } else {
                1.0
            }
        } else {
            w * round
        }
    }
}

/// Polar coordinates of a banana arc centred at (0, 1.6·hu): radius and normalised angle
/// (−1..1 over the arc).
pub(crate) fn banana_polar(u: f32, v: f32, hu: f32) -> (f32, f32) {
    let r = 1.6 * hu;
    let (du, dv) = (u, v - r);
    let rho = (du * du + dv * dv).sqrt();
    let theta = du.atan2(-dv);
    let span = (hu / r).asin() * 1.15;
    (rho, theta / span)
}

/// Scale applied to the catalogue's size ranges (tuned so piles fill the bin).
const SIZE_GAIN: f32 = 1.25;

/// Draws a fresh object of a random kind.
pub(crate) fn random_object(rng: &mut ChaCha8Rng, size: f32) -> Object {
    let kind = &KINDS[rng.random_range(0..KINDS.len())];
    let pick =
        |rng: &mut ChaCha8Rng, (a, b): (f32, f32)| if b > a { rng.random_range(a..b) } else { a };
    let hu = pick(rng, kind.half_u) * size * SIZE_GAIN;
    let hv = match kind.shape {
        Shape::Can | Shape::Ball | Shape::Ring => hu,
        _ => pick(rng, kind.half_v) * size * SIZE_GAIN,
    };
    let jitter = |rng: &mut ChaCha8Rng, c: [u8; 3], amount: f32| {
        let shift = rng.random_range(1.0 - amount..1.0 + amount);
        c.map(|v| (f32::from(v) / 255.0 * shift * rng.random_range(0.95..1.05)).clamp(0.0, 1.0))
    };
    let mut base = jitter(rng, kind.base, 0.12);
    if kind.id == 87 {
        // Markers come in several colours.
        base = [
            [0.12, 0.35, 0.8],
            [0.8, 0.15, 0.12],
            [0.1, 0.6, 0.25],
            [0.1, 0.1, 0.1],
        ][rng.random_range(0..4)];
    }
    let params = [0; 6].map(|_| rng.random::<f32>());
    let params = [
        0.05 + 0.1 * params[0],
        params[1] * std::f32::consts::TAU,
        0.03 + 0.07 * params[2],
        params[3] * std::f32::consts::TAU,
        0.02 + 0.04 * params[4],
        params[5] * std::f32::consts::TAU,
    ];
    Object {
        kind,
        cx: 0.0,
        cy: 0.0,
        angle: rng.random_range(0.0..std::f32::consts::PI),
        hu,
        hv,
        thickness: pick(rng, kind.thickness),
        base,
        accent: jitter(rng, kind.accent, 0.08),
        params,
    }
}

/// Per-pixel result of dropping a list of objects.
pub(crate) struct Drop {
    /// Index+1 of the object seen at each pixel (0 = bin).
    pub top: Vec<u8>,
    /// Height of the surface above the bin floor (cm).
    pub height: Vec<f32>,
    /// `graph[i][j] = 1`: object j lies on object i.
    pub graph: Graph,
    /// Visible pixels per object.
    pub visible: Vec<u32>,
    /// Footprint pixels per object.
    pub area: Vec<u32>,
}

/// Pixels of an object's footprint (row-major indices into a `size × size` image).
pub(crate) fn footprint(obj: &Object, size: usize, out: &mut Vec<u32>) {
    out.clear();
    let r = obj.radius() + 1.0;
    let x0 = (obj.cx - r).floor().max(0.0) as usize;
    let y0 = (obj.cy - r).floor().max(0.0) as usize;
    let x1 = ((obj.cx + r).ceil() as usize).min(size);
    let y1 = ((obj.cy + r).ceil() as usize).min(size);
    for y in y0..y1 {
        for x in x0..x1 {
            let (u, v) = obj.local(x as f32 + 0.5, y as f32 + 0.5);
            if obj.contains_local(u, v) {
                out.push((y * size + x) as u32);
            }
        }
    }
}

/// Minimum shared pixels for "lies on".
pub(crate) fn min_overlap(size: usize) -> u32 {
    ((2 * size * size) as f32 / (128.0 * 128.0))
        .round()
        .max(2.0) as u32
}

/// Drops `objects` in order onto a bin whose height map is `base_height`. Object k lies on
/// every earlier object whose visible pixels it covers (at least [`min_overlap`] of them) and
/// still touches in the final image.
pub(crate) fn drop_all(objects: &[Object], size: usize, base_height: &[f32]) -> Drop {
    let n = objects.len();
    let mut top = vec![0u8; size * size];
    let mut height = base_height.to_vec();
    let mut graph = vec![vec![0u8; n]; n];
    let mut area = vec![0u32; n];
    let mut pixels = Vec::new();
    let mut overlap = vec![0u32; n];
    let min_px = min_overlap(size);
    for (k, obj) in objects.iter().enumerate() {
        footprint(obj, size, &mut pixels);
        area[k] = pixels.len() as u32;
        overlap.iter_mut().for_each(|o| *o = 0);
        let mut support = 0.0f32;
        for &p in &pixels {
            let p = p as usize;
            if top[p] > 0 {
                overlap[top[p] as usize - 1] += 1;
            }
            support = support.max(height[p]);
        }
        for (below, &count) in overlap.iter().enumerate().take(k) {
            if count >= min_px {
                graph[below][k] = 1;
            }
        }
        let surface = support + obj.thickness;
        for &p in &pixels {
            top[p as usize] = k as u8 + 1;
            height[p as usize] = surface;
        }
    }
    let mut visible = vec![0u32; n];
    for &t in &top {
        if t > 0 {
            visible[t as usize - 1] += 1;
        }
    }
    // Camera-side evidence: keep "j lies on i" only where the two share a visible boundary
    // in the final image (MetaGraspNetV2's relations have a positive edge_size).
    let mut touching = vec![vec![false; n]; n];
    for y in 0..size {
        for x in 0..size {
            let a = top[y * size + x] as usize;
            for b in [
                (x + 1 < size).then(|| top[y * size + x + 1]),
                (y + 1 < size).then(|| top[(y + 1) * size + x]),
            ]
            .into_iter()
            .flatten()
            {
                let b = b as usize;
                if a > 0 && b > 0 && a != b {
                    touching[a - 1][b - 1] = true;
                    touching[b - 1][a - 1] = true;
                }
            }
        }
    }
    for (i, row) in graph.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell &= u8::from(touching[i][j]);
        }
    }
    Drop {
        top,
        height,
        graph,
        visible,
        area,
    }
}
