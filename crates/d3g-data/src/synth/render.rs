//! Rasterising a dropped scene: the bin (rim, shaded walls, floor with ambient occlusion),
//! shaded and textured objects, cast shadows, exposure and sensor noise.

use super::catalog::{Shape, Texture};
use super::scene::{banana_polar, Drop, Object};

/// The bin, in pixel coordinates of the rendered image.
#[derive(Clone, Debug)]
pub(crate) struct Bin {
    /// Outer rim `[x0, y0, x1, y1]`.
    pub outer: [f32; 4],
    /// Floor `[x0, y0, x1, y1]`.
    pub inner: [f32; 4],
    pub floor: [f32; 3],
    pub wall: [f32; 3],
    pub table: [f32; 3],
    /// Wall height (cm).
    pub wall_height: f32,
}

enum Region {
    Table,
    Rim,
    Wall([f32; 3], f32),
    Floor(f32),
}

impl Bin {
    fn region(&self, x: f32, y: f32, size: f32) -> Region {
        let [ox0, oy0, ox1, oy1] = self.outer;
        let [ix0, iy0, ix1, iy1] = self.inner;
        if x < ox0 || y < oy0 || x >= ox1 || y >= oy1 {
            return Region::Table;
        }
        let rim = 0.012 * size;
        if x < ox0 + rim || y < oy0 + rim || x >= ox1 - rim || y >= oy1 - rim {
            return Region::Rim;
        }
        let (dl, dr, dt, db) = (ix0 - x, x - ix1, iy0 - y, y - iy1);
        let out = dl.max(dr).max(dt).max(db);
        if out > 0.0 {
            // Which wall: the side we are furthest outside of the floor.
            let wall_w = (ix0 - ox0 - rim).max(1.0);
            let t = (out / wall_w).clamp(0.0, 1.0);
            let normal = if out == dl {
                [0.6, 0.0, 0.8]
            } else if out == dr {
                [-0.6, 0.0, 0.8]
            } else if out == dt {
                [0.0, 0.6, 0.8]
            } else {
                [0.0, -0.6, 0.8]
            };
            return Region::Wall(normal, t);
        }
        Region::Floor((-out / (0.12 * size)).clamp(0.0, 1.0))
    }

    /// Height map of the empty bin (cm above the floor).
    pub fn heights(&self, size: usize) -> Vec<f32> {
        let mut h = vec![0.0f32; size * size];
        for y in 0..size {
            for x in 0..size {
                h[y * size + x] = match self.region(x as f32 + 0.5, y as f32 + 0.5, size as f32) {
                    Region::Table => -2.0,
                    Region::Rim => self.wall_height,
                    Region::Wall(_, t) => self.wall_height * t,
                    Region::Floor(_) => 0.0,
                };
            }
        }
        h
    }
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt().max(1e-6);
    a.map(|v| v / n)
}

fn lit(albedo: [f32; 3], normal: [f32; 3], light: [f32; 3], gloss: f32) -> [f32; 3] {
    let diffuse = dot(normal, light).max(0.0);
    let half = normalize([light[0], light[1], light[2] + 1.0]);
    let spec = gloss * dot(normal, half).max(0.0).powi(24) * 0.6;
    albedo.map(|a| a * (0.42 + 0.68 * diffuse) + spec)
}

fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    a.map(|v| v * s)
}

/// Albedo and local normal of an object at local (u, v).
fn surface(obj: &Object, u: f32, v: f32) -> ([f32; 3], [f32; 3]) {
    let (hu, hv) = (obj.hu, obj.hv);
    let (base, accent, p) = (obj.base, obj.accent, obj.params);
    let flat = [0.0, 0.0, 1.0];
    match obj.kind.shape {
        Shape::Cuboid => {
            let bevel = (0.1 * hu.min(hv)).max(1.0);
            let (du, dv) = (hu - u.abs(), hv - v.abs());
            let normal = if du < bevel && du <= dv {
                [0.6 * u.signum(), 0.0, 0.8]
            } else if dv < bevel {
                [0.0, 0.6 * v.signum(), 0.8]
            } else {
                flat
            };
            let albedo = match obj.kind.texture {
                Texture::Tape if v.abs() < 0.16 * hv => accent,
                Texture::Band
                    if (u - (p[1] - std::f32::consts::PI) * 0.05 * hu).abs() < 0.28 * hu =>
                {
                    accent
                }
                Texture::Print if u > -0.75 * hu && u < -0.1 * hu && v.abs() < 0.5 * hv => accent,
                Texture::Print
                    if u > 0.1 * hu && u < 0.8 * hu && (v / (0.25 * hv)).rem_euclid(1.0) < 0.3 =>
                {
                    scale(base, 0.55)
                }
                Texture::Grain => scale(
                    base,
                    0.84 + 0.16 * ((u / hu * 14.0 + 1.5 * (v / hv * 3.0 + p[1]).sin()).sin()),
                ),
                Texture::Dots => {
                    let cell = 0.28 * hv;
                    let (fu, fv) = (
                        (u / cell).rem_euclid(1.0) - 0.5,
                        (v / cell).rem_euclid(1.0) - 0.5,
                    );
                    if fu * fu + fv * fv < 0.1 {
                        accent
                    } else {
                        base
                    }
                }
                Texture::Keys => {
                    if v < -0.45 * hv && u.abs() < 0.8 * hu {
                        [0.45, 0.55, 0.45]
                    } else if v > -0.3 * hv && u.abs() < 0.85 * hu {
                        let (fu, fv) = (
                            ((u / hu + 1.0) * 2.0).rem_euclid(1.0),
                            ((v / hv + 1.0) * 3.0).rem_euclid(1.0),
                        );
                        if fu > 0.15 && fu < 0.85 && fv > 0.15 && fv < 0.85 {
                            accent
                        } else {
                            base
                        }
                    } else {
                        base
                    }
                }
                _ => base,
            };
            (albedo, normal)
        }
        Shape::Can => {
            let rho = (u * u + v * v).sqrt() / hu;
            if rho > 0.86 {
                (
                    accent,
                    normalize([u / (rho * hu) * 0.5, v / (rho * hu) * 0.5, 0.85]),
                )
            } else if rho > 0.76 {
                (scale(base, 0.7), flat)
            } else if (rho - 0.45).abs() < 0.04 {
                (scale(base, 0.85), flat)
            } else {
                (base, flat)
            }
        }
        Shape::Ball => {
            let (nu, nv) = (u / hu, v / hu);
            let nz = (1.0 - nu * nu - nv * nv).max(0.0).sqrt();
            let albedo = match obj.kind.texture {
                Texture::Seam if (nv - 0.45 * (nu * 3.8 + p[1]).sin()).abs() < 0.07 => accent,
                _ if obj.kind.texture == Texture::Plain
                    && (nu - 0.1).powi(2) + (nv + 0.1).powi(2) < 0.012 =>
                {
                    accent
                }
                _ => base,
            };
            (albedo, [nu, nv, nz])
        }
        Shape::Bottle | Shape::Capsule => {
            let w = obj.half_width(u).max(1e-3);
            let t = (v / w).clamp(-1.0, 1.0);
            let normal = [0.0, t, (1.0 - t * t).max(0.0).sqrt()];
            let albedo = match obj.kind.texture {
                Texture::Band
                    if obj.kind.shape == Shape::Bottle && u > -0.55 * hu && u < 0.25 * hu =>
                {
                    accent
                }
                Texture::Band if obj.kind.shape == Shape::Capsule && u > 0.6 * hu => accent,
                Texture::Ribs => scale(
                    base,
                    if (u / hv * 2.5).sin() > 0.0 {
                        1.0
                    } else {
                        0.84
                    },
                ),
                _ if obj.kind.shape == Shape::Bottle && u > 0.85 * hu => accent,
                _ => base,
            };
            (albedo, normal)
        }
        Shape::Bag => {
            let (nu, nv) = (u / hu, v / hv);
            let r = (nu * nu + nv * nv).sqrt();
            let rho = (r / obj.bag_factor(nv.atan2(nu))).min(1.0);
            let radial = if r > 1e-4 {
                [nu / r, nv / r]
            } else {
                [0.0, 0.0]
            };
            let wr = 0.35 * (nu * 7.0 + nv * 3.0 + p[1] * 3.0).sin()
                + 0.25 * (nv * 9.0 - nu * 2.0 + p[3]).sin();
            let normal = normalize([
                radial[0] * 0.8 * rho + wr * 0.6,
                radial[1] * 0.8 * rho + wr * 0.4,
                1.0,
            ]);
            let albedo = match obj.kind.texture {
                Texture::Cables if (nu * 9.0 + 2.5 * (nv * 4.0 + p[1]).sin()).sin().abs() < 0.2 => {
                    accent
                }
                _ => base,
            };
            (albedo, normal)
        }
        Shape::Ring => {
            let rho = (u * u + v * v).sqrt() / hu;
            let t = ((rho - 0.75) / 0.25).clamp(-1.0, 1.0);
            let radial = [u / (rho * hu).max(1e-4), v / (rho * hu).max(1e-4)];
            let albedo = if rho < 0.58 { accent } else { base };
            (
                albedo,
                normalize([radial[0] * t * 0.7, radial[1] * t * 0.7, 1.0]),
            )
        }
        Shape::Banana => {
            let (rho, t) = banana_polar(u, v, hu);
            let across = ((rho - 1.6 * hu) / hv).clamp(-1.0, 1.0);
            let dir = {
                let (du, dv) = (u, v - 1.6 * hu);
                let n = (du * du + dv * dv).sqrt().max(1e-4);
                [du / n, dv / n]
            };
            let albedo = if t.abs() > 0.86 { accent } else { base };
            (
                albedo,
                normalize([
                    dir[0] * across,
                    dir[1] * across,
                    (1.0 - across * across).max(0.05).sqrt(),
                ]),
            )
        }
    }
}

/// Small deterministic hash noise in [-1, 1).
pub(crate) fn noise(seed: u64, i: u64) -> f32 {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

/// Renders RGB (row-major, 3 bytes a pixel) of dropped `objects` in `bin`.
pub(crate) fn render(
    objects: &[Object],
    drop: &Drop,
    bin: &Bin,
    light: [f32; 3],
    exposure: f32,
    size: usize,
    seed: u64,
) -> Vec<u8> {
    let mut rgb = vec![0u8; size * size * 3];
    let sz = size as f32;
    let locals: Vec<[f32; 3]> = objects
        .iter()
        .map(|o| {
            let (s, c) = o.angle.sin_cos();
            [
                c * light[0] + s * light[1],
                -s * light[0] + c * light[1],
                light[2],
            ]
        })
        .collect();
    let shadow_dir = {
        let n = (light[0] * light[0] + light[1] * light[1]).sqrt().max(1e-4);
        [light[0] / n, light[1] / n]
    };
    let step = (sz / 64.0).max(1.0);
    for y in 0..size {
        for x in 0..size {
            let i = y * size + x;
            let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
            let grain = noise(seed ^ 0x5eed, i as u64);
            let mut colour = if drop.top[i] > 0 {
                let k = drop.top[i] as usize - 1;
                let obj = &objects[k];
                let (u, v) = obj.local(fx, fy);
                let (albedo, normal) = surface(obj, u, v);
                lit(albedo, normal, locals[k], obj.kind.gloss)
            } else {
                match bin.region(fx, fy, sz) {
                    Region::Table => scale(bin.table, 1.0 + 0.06 * grain),
                    Region::Rim => lit(scale(bin.wall, 1.12), [0.0, 0.0, 1.0], light, 0.1),
                    Region::Wall(n, _) => lit(bin.wall, normalize(n), light, 0.05),
                    Region::Floor(ao) => lit(
                        scale(bin.floor, (0.72 + 0.28 * ao) * (1.0 + 0.03 * grain)),
                        [0.0, 0.0, 1.0],
                        light,
                        0.0,
                    ),
                }
            };
            // Cast shadow: something higher lies toward the light.
            let h = drop.height[i];
            for (d, dark) in [(step, 0.72f32), (2.5 * step, 0.86)] {
                let (qx, qy) = (
                    (fx + shadow_dir[0] * d) as isize,
                    (fy + shadow_dir[1] * d) as isize,
                );
                if qx >= 0
                    && qy >= 0
                    && (qx as usize) < size
                    && (qy as usize) < size
                    && drop.height[qy as usize * size + qx as usize] > h + 1.5
                {
                    colour = scale(colour, dark);
                    break;
                }
            }
            for c in 0..3 {
                let n = noise(seed, (i * 3 + c) as u64) * 0.025;
                rgb[i * 3 + c] = ((colour[c] * exposure + n).clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
    }
    rgb
}
