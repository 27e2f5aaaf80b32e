//! Synthetic bin-picking scenes in the MetaGraspNetV2 layout, so every command runs out of the
//! box and `data build` reads them like the real thing.
//!
//! A scene is a bin (rim, shaded walls, floor) and 3–16 objects of 20 categories (boxes, cans,
//! balls, bottles, bags, tape, bananas, flat items), dropped one after another with clustering
//! so real stacks form: each object lands on whatever lies under its footprint, is drawn over
//! it, and lies on every object whose visible pixels it covers (≥ 2 px at 128²). Placements
//! that would hide more than 70 % of an object are retried, so occlusion stays partial. Views
//! of a scene re-drop the same objects with jittered poses, a jittered camera, sometimes two
//! neighbours in the drop order swapped, and a random mirror, so relations vary per view as in
//! MetaGraspNetV2. Everything is a pure function of `(seed, scene, view)`.

mod catalog;
mod render;
mod scene;

use std::path::Path;

use image::RgbImage;
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{DataError, Result};
use crate::graph::{Graph, GraphStats};
use crate::level::Level;
use crate::order;
use render::Bin;
use scene::{drop_all, random_object, Object};

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    /// Number of scenes (`scene0` .. `scene<N-1>`).
    pub scenes: u32,
    /// Viewpoints per scene.
    pub views: u32,
    /// Image side in pixels (square images).
    pub size: u32,
    /// Master seed.
    pub seed: u64,
}

impl SynthConfig {
    /// Checks the ranges: at least one scene and view, size 32..=1024.
    pub fn validate(&self) -> Result<()> {
        let bad = |problem: String| Err(DataError::Config { problem });
        if self.scenes == 0 || self.views == 0 {
            return bad(format!(
                "scenes ({}) and views ({}) must be at least 1",
                self.scenes, self.views
            ));
        }
        if !(32..=1024).contains(&self.size) {
            return bad(format!("size {} is outside 32..=1024", self.size));
        }
        Ok(())
    }
}

/// Totals of a generated tree.
#[derive(Serialize, Clone, Debug, Default, PartialEq)]
pub struct SynthSummary {
    /// Scenes written.
    pub scenes: usize,
    /// Views written.
    pub views: usize,
    /// Objects over all views.
    pub objects: usize,
    /// Views per level: trivial, easy, medium, hard.
    pub levels: [usize; 4],
}

/// One rendered view, before it is written.
pub struct SynthView {
    /// Colour image.
    pub rgb: RgbImage,
    /// Depth from the camera in cm.
    pub depth: Array2<f32>,
    /// Object id per pixel (0 = bin).
    pub instances: Array2<u8>,
    /// Category id per pixel (0 = bin).
    pub semantic: Array2<u8>,
    /// `graph[i][j] = 1`: object i+1 is blocked by object j+1.
    pub graph: Graph,
}

/// The fixed part of a scene: bin, light, camera and the dropped objects in order.
pub struct SceneLayout {
    size: usize,
    seed: u64,
    bin: Bin,
    light: [f32; 3],
    camera_height: f32,
    objects: Vec<Object>,
}

fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_add(0x9E37_79B9_7F4A_7C15)
        .wrapping_mul(0xD6E8_FEB8_6659_FD93);
    z = (z ^ (z >> 32)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    z ^ (z >> 32)
}

/// Rotated half extents of an object along x and y.
fn extents(o: &Object) -> (f32, f32) {
    if o.kind.shape == catalog::Shape::Banana || o.kind.shape == catalog::Shape::Bag {
        let r = o.radius() * 1.1;
        return (r, r);
    }
    let (s, c) = o.angle.sin_cos();
    (
        c.abs() * o.hu + s.abs() * o.hv,
        s.abs() * o.hu + c.abs() * o.hv,
    )
}

fn clamp_into(o: &mut Object, inner: [f32; 4]) -> bool {
    let (ex, ey) = extents(o);
    if inner[2] - inner[0] < 2.0 * ex || inner[3] - inner[1] < 2.0 * ey {
        return false;
    }
    o.cx = o.cx.clamp(inner[0] + ex, inner[2] - ex);
    o.cy = o.cy.clamp(inner[1] + ey, inner[3] - ey);
    true
}

impl SceneLayout {
    /// Lays out scene `scene` of a tree generated with `seed` at `size × size`.
    pub fn new(seed: u64, scene: u32, size: u32) -> SceneLayout {
        let size = size as usize;
        let sz = size as f32;
        let seed = mix_seed(seed, u64::from(scene));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let m = rng.random_range(0.025..0.05) * sz;
        let wall = rng.random_range(0.06..0.08) * sz;
        let outer = [
            m,
            m * rng.random_range(0.8..1.2),
            sz - m,
            sz - m * rng.random_range(0.8..1.2),
        ];
        let inner = [
            outer[0] + wall,
            outer[1] + wall,
            outer[2] - wall,
            outer[3] - wall,
        ];
        let palette = [
            [0.42, 0.47, 0.55],
            [0.35, 0.5, 0.42],
            [0.55, 0.55, 0.57],
            [0.62, 0.42, 0.28],
            [0.3, 0.36, 0.5],
        ];
        let floor = palette[rng.random_range(0..palette.len())]
            .map(|c: f32| c * rng.random_range(0.85..1.15));
        let bin = Bin {
            outer,
            inner,
            floor,
            wall: floor.map(|c| c * 0.9 + 0.06),
            table: [0.22, 0.21, 0.2].map(|c: f32| c * rng.random_range(0.8..1.3)),
            wall_height: rng.random_range(12.0..20.0),
        };
        let angle = rng.random_range(0.0..std::f32::consts::TAU);
        let light = {
            let (s, c) = angle.sin_cos();
            let l = [0.55 * c, 0.55 * s, 0.83];
            let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
            l.map(|v| v / n)
        };
        // Scene style: sparse, medium or dense clutter.
        let style: f32 = rng.random();
        let (n_target, p_cluster, p_chain) = if style < 0.22 {
            (rng.random_range(3..=6), 0.35, 0.3)
        } else if style < 0.55 {
            (rng.random_range(6..=10), 0.75, 0.5)
        } else {
            (rng.random_range(10..=16), 0.92, 0.75)
        };
        let heights = bin.heights(size);
        let min_visible = (40.0 * sz * sz / (128.0 * 128.0)).max(8.0) as u32;
        let mut objects: Vec<Object> = Vec::new();
        for _ in 0..n_target {
            let mut obj = random_object(&mut rng, sz);
            let mut placed = false;
            for _ in 0..16 {
                if !objects.is_empty() && rng.random_bool(p_cluster) {
                    let anchor = if rng.random_bool(p_chain) {
                        objects.len() - 1
                    } else {
                        rng.random_range(0..objects.len())
                    };
                    let a = &objects[anchor];
                    let dir = rng.random_range(0.0..std::f32::consts::TAU);
                    let reach = (a.hu * a.hv).sqrt() + (obj.hu * obj.hv).sqrt();
                    let dist = rng.random_range(0.3..0.85) * reach;
                    obj.cx = a.cx + dist * dir.cos();
                    obj.cy = a.cy + dist * dir.sin();
                } else {
                    obj.cx = rng.random_range(inner[0]..inner[2]);
                    obj.cy = rng.random_range(inner[1]..inner[3]);
                }
                obj.angle = rng.random_range(0.0..std::f32::consts::PI);
                if !clamp_into(&mut obj, inner) {
                    break;
                }
                objects.push(obj.clone());
                let d = drop_all(&objects, size, &heights);
                let ok = d
                    .visible
                    .iter()
                    .zip(&d.area)
                    .all(|(&v, &a)| v >= min_visible.min(a) && v * 10 >= a * 3);
                if ok {
                    placed = true;
                    break;
                }
                objects.pop();
            }
            let _ = placed;
        }
        SceneLayout {
            size,
            seed,
            bin,
            light,
            camera_height: rng.random_range(95.0..105.0),
            objects,
        }
    }

    /// Renders viewpoint `view` (view 0 is the layout as dropped).
    pub fn view(&self, view: u32) -> SynthView {
        let size = self.size;
        let sz = size as f32;
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.seed, 0x7_1e57 + u64::from(view)));
        let mut objects = self.objects.clone();
        let mut bin = self.bin.clone();
        let mut mirror = false;
        let mut exposure = 1.0;
        if view > 0 {
            // Camera jitter: shift and zoom about the centre; object pose jitter; re-drop.
            let (dx, dy) = (
                rng.random_range(-0.02..0.02) * sz,
                rng.random_range(-0.02..0.02) * sz,
            );
            let zoom = rng.random_range(0.97..1.03);
            let cam = |x: f32, d: f32| (x - sz / 2.0) * zoom + sz / 2.0 + d;
            bin.outer = [
                cam(bin.outer[0], dx),
                cam(bin.outer[1], dy),
                cam(bin.outer[2], dx),
                cam(bin.outer[3], dy),
            ];
            bin.inner = [
                cam(bin.inner[0], dx),
                cam(bin.inner[1], dy),
                cam(bin.inner[2], dx),
                cam(bin.inner[3], dy),
            ];
            for o in &mut objects {
                o.cx = cam(o.cx + rng.random_range(-0.012..0.012) * sz, dx);
                o.cy = cam(o.cy + rng.random_range(-0.012..0.012) * sz, dy);
                o.hu *= zoom;
                o.hv *= zoom;
                o.angle += rng.random_range(-0.12..0.12);
                clamp_into(o, bin.inner);
            }
            if objects.len() >= 2 && rng.random_bool(0.3) {
                let k = rng.random_range(0..objects.len() - 1);
                objects.swap(k, k + 1);
            }
            mirror = rng.random_bool(0.5);
            exposure = rng.random_range(0.92..1.08);
        }
        let heights = bin.heights(size);
        let min_visible = (12.0 * sz * sz / (128.0 * 128.0)).max(4.0) as u32;
        let mut drop = drop_all(&objects, size, &heights);
        for _ in 0..4 {
            let keep: Vec<bool> = drop
                .visible
                .iter()
                .zip(&drop.area)
                .map(|(&v, &a)| v >= min_visible.min(a).max(1) && v * 100 >= a * 12)
                .collect();
            if keep.iter().all(|&k| k) {
                break;
            }
            objects = objects
                .into_iter()
                .zip(&keep)
                .filter(|(_, &k)| k)
                .map(|(o, _)| o)
                .collect();
            drop = drop_all(&objects, size, &heights);
        }
        let rgb = render::render(
            &objects,
            &drop,
            &bin,
            self.light,
            exposure,
            size,
            mix_seed(self.seed, u64::from(view)),
        );
        let at = |x: usize, y: usize| {
            if mirror {
                y * size + (size - 1 - x)
            } else {
                y * size + x
            }
        };
        let depth = Array2::from_shape_fn((size, size), |(y, x)| {
            self.camera_height - drop.height[at(x, y)]
        });
        let instances = Array2::from_shape_fn((size, size), |(y, x)| drop.top[at(x, y)]);
        let semantic = instances.mapv(|t| {
            if t == 0 {
                0
            } else {
                objects[t as usize - 1].kind.id as u8
            }
        });
        let rgb = RgbImage::from_fn(size as u32, size as u32, |x, y| {
            let i = at(x as usize, y as usize) * 3;
            image::Rgb([rgb[i], rgb[i + 1], rgb[i + 2]])
        });
        SynthView {
            rgb,
            depth,
            instances,
            semantic,
            graph: drop.graph,
        }
    }
}

/// Writes `<v>_rgb.png`, `<v>.npz` and `<v>_order.csv` of one view into `dir`, each
/// replacing an existing file atomically.
pub fn write_view(dir: &Path, view: u32, v: &SynthView) -> Result<()> {
    write_view_with(dir, view, v, &|path, bytes| {
        crate::fsio::write_atomic(path, bytes)
    })
}

/// [`write_view`] through `put(path, bytes)`.
fn write_view_with(
    dir: &Path,
    view: u32,
    v: &SynthView,
    put: &dyn Fn(&Path, &[u8]) -> Result<()>,
) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let rgb_path = dir.join(format!("{view}_rgb.png"));
    let mut png = Vec::new();
    v.rgb
        .write_with_encoder(PngEncoder::new_with_quality(
            &mut png,
            CompressionType::Fast,
            FilterType::Sub,
        ))
        .map_err(|source| DataError::Image {
            path: rgb_path.clone(),
            source,
        })?;
    put(&rgb_path, &png)?;
    let npz_path = dir.join(format!("{view}.npz"));
    put(
        &npz_path,
        &crate::npz::view_bytes(
            &npz_path,
            v.depth.view(),
            v.instances.view(),
            v.semantic.view(),
        )?,
    )?;
    let csv_path = dir.join(format!("{view}_order.csv"));
    put(&csv_path, order::to_sim_csv(&v.graph).as_bytes())
}

/// The file inside a generated `dataset_sim/` that marks it as written by [`generate`]: only
/// such a tree may be replaced ([`Existing::Replace`]). The builder reads `scene<N>` folders
/// only, so it does not see it.
pub const MARKER: &str = ".d3g-synth.json";

/// What [`generate_into`] does with a `dataset_sim/` that already holds entries. New scenes
/// are never written among old ones: a tree either is fresh or is replaced whole.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Existing {
    /// Refuse to generate (the default, and `d3g data synth` without `--force`).
    Refuse,
    /// Replace a tree that [`generate`] wrote (it holds [`MARKER`]): the new tree is
    /// generated beside it and swapped in, and the old one removed. A tree without the
    /// marker (a real MetaGraspNetV2 tree, say) is still refused.
    Replace,
}

/// Generates `<out_root>/dataset_sim/scene<N>/…` for every scene and view (scenes in
/// parallel). Refuses a `dataset_sim/` that holds anything already ([`Existing::Refuse`]).
pub fn generate(out_root: &Path, cfg: &SynthConfig) -> Result<SynthSummary> {
    generate_into(out_root, cfg, Existing::Refuse)
}

/// Whether `tree` is missing or an empty folder (`Ok(true)`), holds entries (`Ok(false)`),
/// or is something else (an error).
fn is_fresh(tree: &Path) -> Result<bool> {
    match std::fs::symlink_metadata(tree) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(DataError::io(tree, e)),
        Ok(_) if !tree.is_dir() => Err(DataError::Output {
            path: tree.to_path_buf(),
            problem: "it exists and is not a folder; choose another --out".into(),
        }),
        Ok(_) => {
            let mut entries = std::fs::read_dir(tree).map_err(|e| DataError::io(tree, e))?;
            Ok(entries.next().is_none())
        }
    }
}

/// Checks what [`generate_into`] may do with the `dataset_sim/` of `out_root` before any
/// scene is rendered: `Ok(true)` when it holds entries that are to be replaced.
pub fn check_tree(out_root: &Path, existing: Existing) -> Result<bool> {
    let tree = out_root.join("dataset_sim");
    if is_fresh(&tree)? {
        return Ok(false);
    }
    let ours = tree.join(MARKER).is_file();
    let problem = match (existing, ours) {
        (Existing::Replace, true) => return Ok(true),
        (Existing::Refuse, true) => "it holds the scenes of an earlier `d3g data synth`, which \
            new scenes would mix with; pass --force to replace them, or choose another --out"
            .to_string(),
        (_, false) => format!(
            "it holds files that `d3g data synth` did not write (no {MARKER}), such as a real \
             MetaGraspNetV2 tree; new scenes are never mixed with them and --force does not \
             delete them: choose another --out, or move them away"
        ),
    };
    Err(DataError::Output {
        path: tree,
        problem,
    })
}

/// Generates `<out_root>/dataset_sim/scene<N>/…` for every scene and view (scenes in
/// parallel), into a fresh temporary folder beside it ([`d3g_fsio::TempDir`]) that is
/// renamed into place when complete (a failed generation removes it and leaves `out_root`
/// as it was; the folder of a killed one is removed by the next generation into the same
/// `out_root`). What happens
/// to a `dataset_sim/` that holds entries already is `existing`'s choice ([`check_tree`]);
/// the old and the new scenes are never mixed.
pub fn generate_into(
    out_root: &Path,
    cfg: &SynthConfig,
    existing: Existing,
) -> Result<SynthSummary> {
    cfg.validate()?;
    let tree = out_root.join("dataset_sim");
    let replace = check_tree(out_root, existing)?;
    std::fs::create_dir_all(out_root).map_err(|e| DataError::io(out_root, e))?;
    // What a generation killed before its rename left (its lock free): of no use.
    for stale in d3g_fsio::remove_stale_temp_dirs(out_root, "dataset_sim")? {
        tracing::info!("removed {}, left by a killed generation", stale.display());
    }
    let tmp = d3g_fsio::TempDir::create(out_root, "dataset_sim")?;
    let summary = generate_scenes(tmp.path(), cfg)?;
    let marker = format!(
        "{{\"generator\": \"d3g data synth\", \"scenes\": {}, \"views\": {}, \"size\": {}, \"seed\": {}}}\n",
        cfg.scenes, cfg.views, cfg.size, cfg.seed
    );
    d3g_fsio::write_new(&tmp.path().join(MARKER), marker.as_bytes())?;
    swap_in(tmp.path(), &tree, replace)?;
    tmp.keep();
    Ok(summary)
}

/// Renames the complete tree `tmp` to `tree`: `tree` is missing or empty, or (`replace`) a
/// tree to replace, which is renamed aside first and removed once the new one is in place.
fn swap_in(tmp: &Path, tree: &Path, replace: bool) -> Result<()> {
    let rename = |from: &Path, to: &Path| {
        std::fs::rename(from, to).map_err(|e| {
            DataError::from(d3g_fsio::WriteError::new(
                format!("renaming {} to", from.display()),
                to,
                e,
            ))
        })
    };
    if !replace {
        if tree.is_dir() {
            // Empty (checked before generating): make room for the rename.
            std::fs::remove_dir(tree).map_err(|e| DataError::io(tree, e))?;
        }
        return rename(tmp, tree);
    }
    let old = d3g_fsio::temp_name(tree);
    rename(tree, &old)?;
    if let Err(e) = rename(tmp, tree) {
        let _ = std::fs::rename(&old, tree);
        return Err(e);
    }
    d3g_fsio::sync_parent(tree);
    std::fs::remove_dir_all(&old).map_err(|e| DataError::io(&old, e))
}

/// Writes every scene into `tree`, a fresh folder: each file is created new.
fn generate_scenes(tree: &Path, cfg: &SynthConfig) -> Result<SynthSummary> {
    let put = |path: &Path, bytes: &[u8]| -> Result<()> { Ok(d3g_fsio::write_new(path, bytes)?) };
    let per_scene: Vec<SynthSummary> = (0..cfg.scenes)
        .into_par_iter()
        .map(|scene| {
            let dir = tree.join(format!("scene{scene}"));
            std::fs::create_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
            let layout = SceneLayout::new(cfg.seed, scene, cfg.size);
            let mut s = SynthSummary {
                scenes: 1,
                ..SynthSummary::default()
            };
            for view in 0..cfg.views {
                let v = layout.view(view);
                write_view_with(&dir, view, &v, &put)?;
                let stats = GraphStats::compute(&v.graph);
                s.views += 1;
                s.objects += stats.objects;
                s.levels[Level::classify(&stats) as usize] += 1;
            }
            Ok(s)
        })
        .collect::<Result<_>>()?;
    Ok(per_scene
        .into_iter()
        .fold(SynthSummary::default(), |mut acc, s| {
            acc.scenes += s.scenes;
            acc.views += s.views;
            acc.objects += s.objects;
            for (a, b) in acc.levels.iter_mut().zip(s.levels) {
                *a += b;
            }
            acc
        }))
}
