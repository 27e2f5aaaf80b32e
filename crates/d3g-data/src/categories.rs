//! MetaGraspNetV2 category ids and names (`labels.csv`, embedded at compile time).
//!
//! Ids run 1..=97 with 33 unused (96 names); 0 is background. As in D3G, the classifier has
//! `NUM_CLASSES = 98` logits (max id + 1) so ids index logits directly.

use std::sync::OnceLock;

/// Number of class logits (max id + 1), D3G's `NUM_CLASSES`.
pub const NUM_CLASSES: usize = 98;

const LABELS_CSV: &str = include_str!("../data/labels.csv");

fn table() -> &'static [Option<&'static str>] {
    static TABLE: OnceLock<Vec<Option<&'static str>>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut table = vec![None; NUM_CLASSES];
        for line in LABELS_CSV.lines().skip(1) {
            let Some((id, name)) = line.split_once(',') else {
                continue;
            };
            if let Ok(id) = id.trim().parse::<usize>() {
                if id < NUM_CLASSES {
                    table[id] = Some(name.trim());
                }
            }
        }
        table
    })
}

/// The name of a category id, `None` for 0 (background), 33 and ids past 97.
pub fn name(id: u32) -> Option<&'static str> {
    table().get(id as usize).copied().flatten()
}

/// The id of a category name.
pub fn id(name: &str) -> Option<u32> {
    table()
        .iter()
        .position(|n| *n == Some(name))
        .map(|i| i as u32)
}

/// All `(id, name)` pairs in id order.
pub fn all() -> impl Iterator<Item = (u32, &'static str)> {
    table()
        .iter()
        .enumerate()
        .filter_map(|(i, n)| n.map(|n| (i as u32, n)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_matches_format_notes() {
        assert_eq!(all().count(), 96);
        assert_eq!(name(1), Some("sugar_box"));
        assert_eq!(name(97), Some("cracker_box"));
        assert_eq!(name(47), Some("airfilter"));
        assert_eq!(name(0), None);
        assert_eq!(name(33), None);
        assert_eq!(name(98), None);
        assert_eq!(id("garbage_bags"), Some(51));
        assert_eq!(all().map(|(i, _)| i).max(), Some(NUM_CLASSES as u32 - 1));
    }
}
