//! The training data stream: a seeded per-epoch permutation of the train split, augmentation
//! seeds derived from (seed, step, slot), and collation of samples into model tensors and
//! loss targets.
//!
//! Everything the stream needs to continue is in [`DataOrder`] (serialisable), and
//! `Dataset::get(index, aug_seed)` is pure, so a resumed run sees exactly the batches the
//! uninterrupted run would have seen.

use candle_core::{Device, Tensor};
use d3g_data::Sample;
use d3g_loss::Target;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::init::stream_seed;

/// Position in the data stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataOrder {
    /// Epochs started so far (the current one included).
    pub epoch: u64,
    /// Next position in `perm`.
    pub cursor: usize,
    /// The current epoch's order of dataset indices.
    pub perm: Vec<usize>,
    /// The shuffling generator, after drawing `perm`.
    pub rng: ChaCha8Rng,
}

impl DataOrder {
    /// A fresh stream over `len` samples.
    pub fn new(len: usize, seed: u64) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, "data-order"));
        Self {
            epoch: 0,
            cursor: len,
            perm: (0..len).collect(),
            rng,
        }
    }

    /// The next `batch` indices, reshuffling at each epoch boundary.
    pub fn next_batch(&mut self, batch: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(batch);
        while out.len() < batch && !self.perm.is_empty() {
            if self.cursor >= self.perm.len() {
                self.perm.sort_unstable();
                self.perm.shuffle(&mut self.rng);
                self.cursor = 0;
                self.epoch += 1;
            }
            out.push(self.perm[self.cursor]);
            self.cursor += 1;
        }
        out
    }
}

/// Augmentation seed of the sample in `slot` of the batch of `step`.
pub fn aug_seed(seed: u64, step: u64, slot: usize) -> u64 {
    stream_seed(
        seed ^ step.wrapping_mul(0x2545_f491_4f6c_dd1d),
        &format!("aug/{slot}"),
    )
}

/// Seed of the denoising noise of 0-based `step`.
pub fn noise_seed(seed: u64, step: u64) -> u64 {
    stream_seed(seed ^ step.wrapping_mul(0x2545_f491_4f6c_dd1d), "denoising")
}

/// A collated batch.
pub struct Batch {
    /// Images, (B, C, S, S): C = 3 (RGB) or 4 (RGB-D, [`Sample::input`]).
    pub images: Tensor,
    /// One loss target per image (normalised cx, cy, w, h).
    pub targets: Vec<Target>,
}

/// Stacks samples (all of side `size`) into a batch.
pub fn collate(samples: &[Sample], size: usize, device: &Device) -> Result<Batch> {
    let channels = samples.first().map_or(3, Sample::input_channels);
    let mut pixels = Vec::with_capacity(samples.len() * channels * size * size);
    let mut targets = Vec::with_capacity(samples.len());
    for s in samples {
        let before = pixels.len();
        s.extend_input(&mut pixels);
        let len = pixels.len() - before;
        if s.input_channels() != channels || len != channels * size * size {
            return Err(TrainError::Batch(format!(
                "sample {}: input has {len} values, expected {channels}×{size}×{size}",
                s.id
            )));
        }
        targets.push(target(s, size, device)?);
    }
    let images = Tensor::from_vec(pixels, (samples.len(), channels, size, size), device)?;
    Ok(Batch { images, targets })
}

fn target(s: &Sample, size: usize, device: &Device) -> Result<Target> {
    Target::from_pixel_xyxy(&s.boxes, (size, size), &s.labels, &s.graph, device).map_err(|source| {
        TrainError::Sample {
            id: s.id.clone(),
            source,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_epoch_is_a_permutation_and_state_resumes() {
        let mut order = DataOrder::new(5, 7);
        let mut seen = Vec::new();
        for _ in 0..5 {
            seen.extend(order.next_batch(2));
        }
        // 10 indices = two full epochs.
        let mut first: Vec<usize> = seen[..5].to_vec();
        first.sort();
        assert_eq!(first, vec![0, 1, 2, 3, 4]);
        assert_ne!(seen[..5], seen[5..], "epochs are reshuffled");
        assert_eq!(order.epoch, 2);

        let mut a = DataOrder::new(7, 1);
        a.next_batch(3);
        let json = serde_json::to_string(&a).unwrap();
        let mut b: DataOrder = serde_json::from_str(&json).unwrap();
        for _ in 0..6 {
            assert_eq!(a.next_batch(3), b.next_batch(3));
        }
    }

    #[test]
    fn aug_seeds_differ_by_step_and_slot() {
        assert_ne!(aug_seed(1, 0, 0), aug_seed(1, 1, 0));
        assert_ne!(aug_seed(1, 0, 0), aug_seed(1, 0, 1));
        assert_eq!(aug_seed(1, 5, 2), aug_seed(1, 5, 2));
    }
}
