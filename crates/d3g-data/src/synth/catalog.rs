//! The synthetic object catalogue: MetaGraspNetV2 categories whose names fit a shape seen from
//! above (boxes, upright cans, balls, lying bottles, bags, tape rolls, bananas, flat items),
//! with size ranges (fractions of the image side), thickness (cm), colours and textures.

/// Outline and shading model of a category, seen from a top-down camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum Shape {
    /// Cuboid: flat top with bevelled edges.
    Cuboid,
    /// Upright can: metal lid, coloured rim.
    Can,
    /// Sphere.
    Ball,
    /// Lying bottle: cylinder with a neck at +u.
    Bottle,
    /// Lying pen-like cylinder (capsule) without neck.
    Capsule,
    /// Soft bag with a wobbly outline and wrinkles.
    Bag,
    /// Roll of tape: annulus, the hole shows what lies beneath.
    Ring,
    /// Curved, tapering arc.
    Banana,
}

/// Surface pattern drawn in the accent colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Texture {
    /// Base colour only.
    Plain,
    /// Packing tape along the long axis.
    Tape,
    /// A band across the object (box print, bottle label, marker cap).
    Band,
    /// A printed logo block and text lines.
    Print,
    /// Wood grain.
    Grain,
    /// Bubble-wrap dots.
    Dots,
    /// Display and key grid.
    Keys,
    /// Tennis-ball seam.
    Seam,
    /// Ribs across a plastic bottle.
    Ribs,
    /// Coloured cables seen through a bag.
    Cables,
}

/// One category of the catalogue.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Kind {
    /// MetaGraspNetV2 category id (labels.csv).
    pub id: u32,
    pub shape: Shape,
    /// Half extent along the object's long axis, as a fraction of the image side.
    pub half_u: (f32, f32),
    /// Half extent across, as a fraction of the image side (ignored for round shapes).
    pub half_v: (f32, f32),
    /// Thickness range in cm (height of the top above the support).
    pub thickness: (f32, f32),
    pub base: [u8; 3],
    pub accent: [u8; 3],
    pub texture: Texture,
    /// Specular strength (0 = matte).
    pub gloss: f32,
}

/// Table-row constructor, one argument per column of the catalogue.
#[allow(clippy::too_many_arguments)]
const fn k(
    id: u32,
    shape: Shape,
    half_u: (f32, f32),
    half_v: (f32, f32),
    thickness: (f32, f32),
    base: [u8; 3],
    accent: [u8; 3],
    texture: Texture,
    gloss: f32,
) -> Kind {
    Kind {
        id,
        shape,
        half_u,
        half_v,
        thickness,
        base,
        accent,
        texture,
        gloss,
    }
}

use Shape::*;
use Texture::*;

/// The catalogue (20 categories; ids and names from labels.csv).
pub(crate) const KINDS: [Kind; 20] = [
    k(
        60,
        Cuboid,
        (0.09, 0.135),
        (0.06, 0.095),
        (8.0, 14.0),
        [184, 142, 96],
        [205, 170, 120],
        Tape,
        0.0,
    ), // box_1
    k(
        97,
        Cuboid,
        (0.10, 0.125),
        (0.065, 0.085),
        (5.0, 7.0),
        [196, 42, 36],
        [236, 200, 60],
        Band,
        0.1,
    ), // cracker_box
    k(
        1,
        Cuboid,
        (0.06, 0.08),
        (0.04, 0.055),
        (4.0, 6.0),
        [236, 228, 170],
        [40, 90, 170],
        Print,
        0.1,
    ), // sugar_box
    k(
        61,
        Cuboid,
        (0.08, 0.11),
        (0.07, 0.09),
        (6.0, 10.0),
        [226, 226, 220],
        [30, 70, 150],
        Print,
        0.05,
    ), // box_2
    k(
        2,
        Can,
        (0.045, 0.055),
        (0.0, 0.0),
        (9.0, 10.0),
        [178, 178, 184],
        [200, 30, 30],
        Plain,
        0.6,
    ), // tomato_soup_can
    k(
        10,
        Can,
        (0.06, 0.07),
        (0.0, 0.0),
        (18.0, 24.0),
        [160, 160, 166],
        [40, 140, 60],
        Plain,
        0.6,
    ), // chips_can
    k(
        12,
        Ball,
        (0.035, 0.045),
        (0.0, 0.0),
        (7.0, 8.0),
        [176, 30, 34],
        [120, 160, 40],
        Plain,
        0.5,
    ), // apple
    k(
        69,
        Ball,
        (0.03, 0.036),
        (0.0, 0.0),
        (6.5, 6.5),
        [204, 228, 62],
        [240, 240, 235],
        Seam,
        0.05,
    ), // tennis_ball
    k(
        3,
        Bottle,
        (0.085, 0.105),
        (0.035, 0.045),
        (6.0, 8.0),
        [232, 200, 32],
        [200, 40, 30],
        Band,
        0.4,
    ), // mustard_bottle
    k(
        54,
        Bottle,
        (0.09, 0.12),
        (0.03, 0.04),
        (6.0, 8.0),
        [62, 128, 72],
        [230, 230, 210],
        Plain,
        0.9,
    ), // bottle_glass
    k(
        91,
        Capsule,
        (0.10, 0.13),
        (0.035, 0.045),
        (7.0, 9.0),
        [172, 204, 232],
        [120, 160, 210],
        Ribs,
        0.7,
    ), // water_bottle_deformed
    k(
        51,
        Bag,
        (0.10, 0.14),
        (0.09, 0.12),
        (5.0, 9.0),
        [46, 46, 52],
        [90, 90, 100],
        Plain,
        0.5,
    ), // garbage_bags
    k(
        37,
        Bag,
        (0.08, 0.11),
        (0.07, 0.09),
        (4.0, 6.0),
        [206, 210, 214],
        [40, 60, 200],
        Cables,
        0.6,
    ), // cables_in_transparent_bag
    k(
        45,
        Cuboid,
        (0.05, 0.07),
        (0.03, 0.045),
        (3.0, 4.0),
        [242, 212, 64],
        [60, 150, 70],
        Band,
        0.0,
    ), // sponge
    k(
        77,
        Ring,
        (0.045, 0.06),
        (0.0, 0.0),
        (4.0, 5.0),
        [214, 196, 146],
        [150, 120, 80],
        Plain,
        0.3,
    ), // tape
    k(
        5,
        Banana,
        (0.10, 0.12),
        (0.022, 0.028),
        (3.5, 4.5),
        [236, 206, 52],
        [110, 90, 30],
        Plain,
        0.2,
    ), // banana
    k(
        93,
        Cuboid,
        (0.09, 0.12),
        (0.025, 0.035),
        (3.0, 5.0),
        [184, 132, 82],
        [150, 100, 60],
        Grain,
        0.0,
    ), // woodblock_a
    k(
        82,
        Cuboid,
        (0.06, 0.075),
        (0.085, 0.105),
        (1.5, 2.5),
        [52, 56, 62],
        [150, 156, 164],
        Keys,
        0.2,
    ), // calculator
    k(
        92,
        Cuboid,
        (0.12, 0.16),
        (0.09, 0.12),
        (0.8, 1.5),
        [198, 218, 232],
        [236, 244, 250],
        Dots,
        0.4,
    ), // bubble_wrap
    k(
        87,
        Capsule,
        (0.06, 0.075),
        (0.012, 0.016),
        (1.5, 2.0),
        [30, 90, 200],
        [20, 20, 24],
        Band,
        0.3,
    ), // marker_big
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::categories;

    #[test]
    fn catalogue_uses_real_category_ids() {
        let mut ids: Vec<u32> = KINDS.iter().map(|k| k.id).collect();
        for id in &ids {
            assert!(categories::name(*id).is_some(), "id {id} not in labels.csv");
        }
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), KINDS.len(), "duplicate category");
        assert!(
            KINDS
                .iter()
                .map(|k| k.shape)
                .collect::<std::collections::HashSet<_>>()
                .len()
                >= 8
        );
    }
}
