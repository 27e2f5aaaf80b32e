//! detectron2's `subsample_labels`: a seeded random subset of foreground and background
//! entries for a loss, at most `num_samples` in all and at most `positive_fraction` of them
//! foreground, topped up with background when foreground runs short.
//!
//! The subsets are drawn with a ChaCha8 generator from the caller's seed (not PyTorch's
//! generator, so the chosen entries differ from detectron2's while following the same law).

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The subsampling seed of image `index` of a batch drawn with `seed`: a SplitMix64 step of
/// `seed + (index + 1)·φ`, so that images and neighbouring seeds draw independent subsets
/// (the RPN's anchors and the box head's ROIs are both sampled with it).
pub fn image_seed(seed: u64, index: usize) -> u64 {
    let mut z = seed.wrapping_add((index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The chosen foreground and background indices, each ascending.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sampled {
    /// Indices with label 1.
    pub foreground: Vec<usize>,
    /// Indices with label 0.
    pub background: Vec<usize>,
}

/// A subset of `labels` (−1 ignore, 0 background, 1 foreground): `min(#fg, ⌊num_samples ·
/// positive_fraction⌋)` foreground entries and `min(#bg, num_samples − #chosen fg)`
/// background entries, uniformly at random given `seed`.
pub fn subsample_labels(
    labels: &[i8],
    num_samples: usize,
    positive_fraction: f32,
    seed: u64,
) -> Sampled {
    let fg: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] == 1).collect();
    let bg: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] == 0).collect();
    let num_pos = fg
        .len()
        .min((num_samples as f32 * positive_fraction) as usize);
    let num_neg = bg.len().min(num_samples - num_pos);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pick = |from: &[usize], k: usize| {
        let mut chosen: Vec<usize> = sample(&mut rng, from.len(), k)
            .into_iter()
            .map(|i| from[i])
            .collect();
        chosen.sort_unstable();
        chosen
    };
    let foreground = pick(&fg, num_pos);
    let background = pick(&bg, num_neg);
    Sampled {
        foreground,
        background,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_follow_the_fraction_and_top_up() {
        let mut labels = vec![0i8; 100];
        labels[..10].fill(1);
        labels[10..20].fill(-1);
        let s = subsample_labels(&labels, 16, 0.25, 7);
        assert_eq!((s.foreground.len(), s.background.len()), (4, 12));
        assert!(s.foreground.iter().all(|&i| labels[i] == 1));
        assert!(s.background.iter().all(|&i| labels[i] == 0));
        // Few foreground entries: the rest is background.
        let s = subsample_labels(&labels, 64, 0.5, 7);
        assert_eq!((s.foreground.len(), s.background.len()), (10, 54));
        // Fewer than asked in all: everything eligible, nothing ignored.
        let s = subsample_labels(&labels, 512, 0.25, 7);
        assert_eq!((s.foreground.len(), s.background.len()), (10, 80));
    }

    #[test]
    fn seeded_and_uniform() {
        let labels = vec![0i8; 50];
        assert_eq!(
            subsample_labels(&labels, 5, 0.5, 1),
            subsample_labels(&labels, 5, 0.5, 1)
        );
        assert_ne!(
            subsample_labels(&labels, 5, 0.5, 1),
            subsample_labels(&labels, 5, 0.5, 2)
        );
        // Every entry is drawn about equally often over many seeds.
        let mut counts = [0usize; 50];
        for seed in 0..2000 {
            for i in subsample_labels(&labels, 5, 0.5, seed).background {
                counts[i] += 1;
            }
        }
        // Expected 200 each; a fair draw stays well inside ±40 % with these counts.
        assert!(
            counts.iter().all(|&c| (120..=280).contains(&c)),
            "{counts:?}"
        );
    }
}
