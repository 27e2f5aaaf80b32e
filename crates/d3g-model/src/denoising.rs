//! Denoising queries for two-stage decoding (DN-DETR, Li et al. 2022; the layout of DINO's
//! `prepare_for_cdn` without its negative copies).
//!
//! Training only. Each image's ground truth is copied `groups` times; each copy's labels
//! are replaced with probability `label_noise` by a uniformly drawn class and its boxes are
//! jittered (centre by up to `λ·w/2`, `λ·h/2`, each side scaled by `1 ± λ`). The copies
//! enter the decoder beside the matching queries: content `label_enc(label)`, reference
//! box = the noised box, refined layer by layer like every other query. Each denoising
//! query is supervised with the object it was made from, without matching, which gives the
//! decoder a stable target from the first step on instead of one that the Hungarian
//! matching moves from step to step.
//!
//! **Layout.** The decoder sees `[group 0 | … | group G−1 | matching queries]`; every group
//! has `group_size` slots (the most objects of an image in the batch), and object `t` of an
//! image sits in slot `t` of every group. Slots past an image's object count are padding.
//!
//! **Attention mask** of the decoder's self-attention (additive: 0 or [`MASKED`], whose
//! softmax weight is exactly 0):
//! - a matching query sees only matching queries, so the matching outputs are those of a
//!   step without denoising;
//! - a denoising query sees the real slots of its own group and every matching query;
//! - no query sees a padding slot, so padding changes no other output; padding rows are
//!   left out of the loss.
//!
//! Noise is drawn on the host from a ChaCha8 generator seeded per image by the caller, so
//! a step is reproducible and an image's noise does not depend on the rest of its batch.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::DenoisingConfig;
use crate::{ModelError, Result};

/// Additive mask value of a hidden key: `exp(MASKED − max)` is exactly 0 in f32.
pub const MASKED: f32 = -1e9;

/// Smallest side of a noised box (normalized).
const MIN_SIDE: f32 = 1e-3;

/// The ground truth of one image, as the denoising queries are made from it.
#[derive(Debug, Clone, Copy)]
pub struct DenoisingTarget<'a> {
    /// Class of every object, each below `num_classes`.
    pub labels: &'a [u32],
    /// Boxes, normalized `cx, cy, w, h`.
    pub boxes: &'a [[f32; 4]],
    /// Seed of this image's noise.
    pub seed: u64,
}

/// One batch's denoising queries and the decoder's self-attention mask.
#[derive(Debug, Clone)]
pub struct DenoisingQueries {
    /// Noised labels `(B, N)`, `N = groups · group_size` (padding slots: class 0).
    pub labels: Tensor,
    /// Noised reference boxes `(B, N, 4)`, normalized `cx, cy, w, h` (padding: a centred
    /// box of side 0.5).
    pub boxes: Tensor,
    /// Additive self-attention mask `(B, 1, N + Q, N + Q)` over `[denoising | matching]`.
    pub attn_mask: Tensor,
    groups: usize,
    group_size: usize,
    objects: Vec<usize>,
}

impl DenoisingQueries {
    /// Noises `targets` (one per image) into `cfg.groups` copies each, for a decoder of
    /// `num_queries` matching queries over `num_classes` classes.
    pub fn new(
        cfg: &DenoisingConfig,
        targets: &[DenoisingTarget],
        num_classes: usize,
        num_queries: usize,
        device: &Device,
    ) -> Result<Self> {
        let invalid = |image: usize, reason: String| ModelError::Input {
            what: format!("denoising target of image {image}"),
            reason,
        };
        for (image, t) in targets.iter().enumerate() {
            if t.labels.len() != t.boxes.len() {
                return Err(invalid(
                    image,
                    format!("{} labels for {} boxes", t.labels.len(), t.boxes.len()),
                ));
            }
            if let Some(&l) = t.labels.iter().find(|&&l| l as usize >= num_classes) {
                return Err(invalid(
                    image,
                    format!("label {l} is not below num_classes {num_classes}"),
                ));
            }
            if let Some(b) = t.boxes.iter().find(|b| b.iter().any(|v| !v.is_finite())) {
                return Err(invalid(image, format!("box {b:?} is not finite")));
            }
        }
        let batch = targets.len();
        let groups = cfg.groups;
        let group_size = targets.iter().map(|t| t.labels.len()).max().unwrap_or(0);
        let n = groups * group_size;
        let mut labels = vec![0u32; batch * n];
        let mut boxes = [0.5f32, 0.5, 0.5, 0.5].repeat(batch * n);
        for (image, t) in targets.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(t.seed);
            for g in 0..groups {
                for (slot, (&label, b)) in t.labels.iter().zip(t.boxes).enumerate() {
                    let i = image * n + g * group_size + slot;
                    labels[i] = noisy_label(label, num_classes, cfg.label_noise, &mut rng);
                    boxes[4 * i..4 * i + 4].copy_from_slice(&noisy_box(b, cfg.box_noise, &mut rng));
                }
            }
        }
        let objects: Vec<usize> = targets.iter().map(|t| t.labels.len()).collect();
        let mask = attention_mask(&objects, groups, group_size, num_queries);
        let side = n + num_queries;
        Ok(Self {
            labels: Tensor::from_vec(labels, (batch, n), device)?,
            boxes: Tensor::from_vec(boxes, (batch, n, 4), device)?,
            attn_mask: Tensor::from_vec(mask, (batch, 1, side, side), device)?,
            groups,
            group_size,
            objects,
        })
    }

    /// Number of denoising queries per image, padding included (`N`).
    pub fn len(&self) -> usize {
        self.groups * self.group_size
    }

    /// Whether there are no denoising queries (no image of the batch has an object).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Noised copies of the ground truth per image.
    pub fn groups(&self) -> usize {
        self.groups
    }

    /// Every real denoising query's `(query, target)` pair, per image, sorted by query: the
    /// fixed assignment the denoising loss uses in place of matching.
    pub fn assignment(&self) -> Vec<Vec<(usize, usize)>> {
        self.objects
            .iter()
            .map(|&p| {
                (0..self.groups)
                    .flat_map(|g| (0..p).map(move |t| (g * self.group_size + t, t)))
                    .collect()
            })
            .collect()
    }
}

fn noisy_label(label: u32, num_classes: usize, p: f64, rng: &mut ChaCha8Rng) -> u32 {
    // Both draws happen whatever the outcome, so one object's noise never shifts another's.
    let flip = rng.random::<f64>() < p;
    let other = rng.random_range(0..num_classes as u32);
    if flip {
        other
    } else {
        label
    }
}

fn noisy_box(b: &[f32; 4], lambda: f64, rng: &mut ChaCha8Rng) -> [f32; 4] {
    let lambda = lambda as f32;
    let mut u = || 2.0 * rng.random::<f32>() - 1.0;
    let [cx, cy, w, h] = *b;
    let cx = cx + u() * lambda * w / 2.0;
    let cy = cy + u() * lambda * h / 2.0;
    let w = w * (1.0 + u() * lambda);
    let h = h * (1.0 + u() * lambda);
    [
        cx.clamp(0.0, 1.0),
        cy.clamp(0.0, 1.0),
        w.clamp(MIN_SIDE, 1.0),
        h.clamp(MIN_SIDE, 1.0),
    ]
}

/// The additive mask of every image, row-major `(B, N + Q, N + Q)` (see the module docs).
fn attention_mask(
    objects: &[usize],
    groups: usize,
    group_size: usize,
    num_queries: usize,
) -> Vec<f32> {
    let n = groups * group_size;
    let side = n + num_queries;
    let mut mask = vec![0f32; objects.len() * side * side];
    for (image, &p) in objects.iter().enumerate() {
        let m = &mut mask[image * side * side..(image + 1) * side * side];
        for row in 0..side {
            for col in 0..n {
                let (col_group, col_slot) = (col / group_size, col % group_size);
                let visible = row < n && row / group_size == col_group && col_slot < p;
                if !visible {
                    m[row * side + col] = MASKED;
                }
            }
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    fn queries(cfg: DenoisingConfig, objects: &[usize], seed: u64) -> DenoisingQueries {
        let boxes: Vec<[f32; 4]> = (0..8)
            .map(|i| [0.1 + 0.1 * i as f32, 0.5, 0.2, 0.1])
            .collect();
        let labels: Vec<u32> = (0..8).collect();
        let targets: Vec<DenoisingTarget> = objects
            .iter()
            .enumerate()
            .map(|(i, &p)| DenoisingTarget {
                labels: &labels[..p],
                boxes: &boxes[..p],
                seed: seed + i as u64,
            })
            .collect();
        DenoisingQueries::new(&cfg, &targets, 10, 3, &Device::Cpu).unwrap()
    }

    #[test]
    fn mask_isolates_matching_queries_groups_and_padding() {
        // Two groups of 2 slots; image 0 has 2 objects, image 1 one (slot 1 is padding).
        let dn = queries(DenoisingConfig::dn_detr(2), &[2, 1], 0);
        assert_eq!(dn.len(), 4);
        let mask: Vec<Vec<Vec<f32>>> = (0..2)
            .map(|b| {
                dn.attn_mask
                    .get(b)
                    .unwrap()
                    .squeeze(0)
                    .unwrap()
                    .to_vec2()
                    .unwrap()
            })
            .collect();
        let seen = |b: usize, row: usize| -> Vec<usize> {
            (0..7).filter(|&c| mask[b][row][c] == 0.0).collect()
        };
        // Matching queries (rows 4..7) see only matching queries.
        for row in 4..7 {
            assert_eq!(seen(0, row), vec![4, 5, 6]);
            assert_eq!(seen(1, row), vec![4, 5, 6]);
        }
        // Image 0: group 0 = slots 0, 1; group 1 = slots 2, 3.
        assert_eq!(seen(0, 0), vec![0, 1, 4, 5, 6]);
        assert_eq!(seen(0, 3), vec![2, 3, 4, 5, 6]);
        // Image 1: slot 1 of each group is padding, seen by nobody.
        assert_eq!(seen(1, 0), vec![0, 4, 5, 6]);
        assert_eq!(seen(1, 1), vec![0, 4, 5, 6]);
        assert_eq!(seen(1, 2), vec![2, 4, 5, 6]);
        assert_eq!(
            dn.assignment(),
            vec![vec![(0, 0), (1, 1), (2, 0), (3, 1)], vec![(0, 0), (2, 0)]]
        );
    }

    #[test]
    fn noise_stays_within_its_bounds_and_depends_on_the_seed_only() {
        let cfg = DenoisingConfig {
            groups: 50,
            label_noise: 0.5,
            box_noise: 0.4,
        };
        let dn = queries(cfg, &[8], 7);
        let boxes = dn.boxes.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let labels = dn.labels.squeeze(0).unwrap().to_vec1::<u32>().unwrap();
        let (mut flipped, mut moved) = (0, 0);
        for (i, (b, &l)) in boxes.iter().zip(&labels).enumerate() {
            let t = i % 8;
            let (cx, w, h) = (0.1 + 0.1 * t as f32, 0.2f32, 0.1f32);
            assert!((b[0] - cx).abs() <= 0.4 * w / 2.0 + 1e-6, "{b:?}");
            assert!((b[1] - 0.5).abs() <= 0.4 * h / 2.0 + 1e-6, "{b:?}");
            assert!(b[2] >= 0.6 * w - 1e-6 && b[2] <= 1.4 * w + 1e-6, "{b:?}");
            assert!(b[3] >= 0.6 * h - 1e-6 && b[3] <= 1.4 * h + 1e-6, "{b:?}");
            assert!(l < 10);
            flipped += usize::from(l != t as u32);
            moved += usize::from((b[0] - cx).abs() > 1e-4);
        }
        // 400 copies, each flipped with probability 0.5 × 9/10 (a draw may repeat the label).
        assert!((120..240).contains(&flipped), "{flipped} flipped");
        assert!(moved > 390, "{moved} moved");
        let again = queries(cfg, &[8], 7);
        assert_eq!(
            again.labels.squeeze(0).unwrap().to_vec1::<u32>().unwrap(),
            labels
        );
        let other = queries(cfg, &[8], 8);
        assert_ne!(
            other.boxes.squeeze(0).unwrap().to_vec2::<f32>().unwrap(),
            boxes
        );
    }

    #[test]
    fn bad_targets_are_errors() {
        let cfg = DenoisingConfig::dn_detr(1);
        let t = |labels: &'static [u32], boxes: &'static [[f32; 4]]| DenoisingTarget {
            labels,
            boxes,
            seed: 0,
        };
        let dev = &Device::Cpu;
        let bad_label = t(&[10], &[[0.5, 0.5, 0.1, 0.1]]);
        let err = DenoisingQueries::new(&cfg, &[bad_label], 10, 3, dev).unwrap_err();
        assert!(err.to_string().contains("label 10"), "{err}");
        let nan = t(&[1], &[[f32::NAN, 0.5, 0.1, 0.1]]);
        assert!(DenoisingQueries::new(&cfg, &[nan], 10, 3, dev).is_err());
        let ragged = t(&[1, 2], &[[0.5, 0.5, 0.1, 0.1]]);
        assert!(DenoisingQueries::new(&cfg, &[ragged], 10, 3, dev).is_err());
        // No objects anywhere: no denoising queries, the mask is the matching queries'.
        let empty = DenoisingQueries::new(&cfg, &[t(&[], &[])], 10, 3, dev).unwrap();
        assert!(empty.is_empty());
        assert_eq!(empty.attn_mask.dims(), [1, 1, 3, 3]);
    }
}
