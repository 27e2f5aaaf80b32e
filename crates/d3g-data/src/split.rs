//! Train / val / test split of the D3GD testbed: 80:10:10 **by scene**, deterministic from a
//! seed, so every view of a scene lands in one split. Real scenes form the cross-domain test
//! set. Trivial samples are left out of the test sets (see `build`).
//!
//! VMRD ships only `trainval` and `test`; [`carve_val`] holds a seeded tenth of `trainval`
//! out as the validation set, with the same count rule and shuffle.

use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which subset a sample belongs to.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Synthetic training scenes (80 %).
    Train,
    /// Synthetic validation scenes (10 %).
    Val,
    /// Synthetic test scenes (10 %).
    Test,
    /// The real images: the cross-domain test set.
    Real,
}

impl Split {
    /// All splits in table order.
    pub const ALL: [Split; 4] = [Split::Train, Split::Val, Split::Test, Split::Real];

    /// `"train" | "val" | "test" | "real"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::Real => "real",
        }
    }

    /// Whether this is a test set (Trivial samples are left out of these).
    pub fn is_test(self) -> bool {
        matches!(self, Split::Test | Split::Real)
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Split::ALL
            .into_iter()
            .find(|split| split.as_str() == s)
            .ok_or_else(|| format!("unknown split `{s}` (expected train, val, test or real)"))
    }
}

/// The size of a 10 % subset of `n`: rounded, at least 1 when `n ≥ 3`, none of fewer.
fn tenth(n: usize) -> usize {
    if n >= 3 {
        ((n as f64 * 0.1).round() as usize).max(1)
    } else {
        0
    }
}

/// The ids of a list without a validation split (VMRD's `trainval`) that become the
/// validation set: a tenth of them by the count rule of [`assign_scenes`], the first ones
/// of the sorted, deduplicated ids shuffled by the seeded ChaCha8 generator, so the choice
/// depends only on the set of ids and the seed.
pub fn carve_val(ids: &[String], seed: u64) -> BTreeSet<String> {
    let mut ids: Vec<&String> = ids.iter().collect();
    ids.sort_unstable();
    ids.dedup();
    ids.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = tenth(ids.len());
    ids.into_iter().take(n_val).cloned().collect()
}

/// Assigns each synthetic scene id to Train, Val or Test.
///
/// The sorted, de-duplicated scene ids are shuffled with ChaCha8 seeded by `seed`; the first
/// 80 % go to train, the next 10 % to val, the rest to test. With 3 or more scenes, val and
/// test get at least one scene each.
pub fn assign_scenes(scenes: &[u32], seed: u64) -> BTreeMap<u32, Split> {
    let mut ids: Vec<u32> = scenes.to_vec();
    ids.sort_unstable();
    ids.dedup();
    ids.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n = ids.len();
    let (n_val, n_test) = (tenth(n), tenth(n));
    let n_train = n - n_val - n_test;
    ids.iter()
        .enumerate()
        .map(|(k, &scene)| {
            let split = if k < n_train {
                Split::Train
            } else if k < n_train + n_val {
                Split::Val
            } else {
                Split::Test
            };
            (scene, split)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eighty_ten_ten_deterministic() {
        let scenes: Vec<u32> = (0..100).rev().collect();
        let a = assign_scenes(&scenes, 7);
        let count = |s: Split| a.values().filter(|&&x| x == s).count();
        assert_eq!(
            (count(Split::Train), count(Split::Val), count(Split::Test)),
            (80, 10, 10)
        );
        assert_eq!(
            a,
            assign_scenes(&(0..100).collect::<Vec<_>>(), 7),
            "order of input must not matter"
        );
        assert_ne!(a, assign_scenes(&scenes, 8), "seed must matter");
    }

    #[test]
    fn a_seeded_tenth_of_trainval_is_carved_out() {
        let ids: Vec<String> = (0..45).map(|i| format!("{i:05}")).collect();
        let val = carve_val(&ids, 3);
        assert_eq!(val.len(), 5); // round(4.5) = 5 (half away from zero)
        let mut reversed = ids.clone();
        reversed.reverse();
        assert_eq!(
            carve_val(&reversed, 3),
            val,
            "order of input must not matter"
        );
        assert_ne!(carve_val(&ids, 4), val, "seed must matter");
        assert_eq!(carve_val(&ids[..4], 0).len(), 1);
        assert!(carve_val(&ids[..2], 0).is_empty());
    }

    #[test]
    fn small_sets_keep_a_test_scene() {
        let a = assign_scenes(&[4, 9, 11], 0);
        assert_eq!(a.values().filter(|&&x| x == Split::Test).count(), 1);
        assert_eq!(a.values().filter(|&&x| x == Split::Val).count(), 1);
        assert_eq!(
            assign_scenes(&[1, 2], 0)
                .values()
                .filter(|&&x| x == Split::Train)
                .count(),
            2
        );
    }
}
