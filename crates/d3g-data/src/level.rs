//! Difficulty levels of the D3GD testbed, exactly as the paper's Table I.
//!
//! | level   | objects | relative width | depth (nodes) |
//! |---------|---------|----------------|---------------|
//! | Trivial | < 3     |                |               |
//! | Easy    | ≥ 3     |                |               |
//! | Medium  | ≥ 6     | > 0.4          | ≥ 3           |
//! | Hard    | ≥ 10    | > 0.5          | ≥ 4           |
//!
//! A sample's level is the highest one it satisfies.

use serde::{Deserialize, Serialize};

use crate::graph::GraphStats;

/// Difficulty level of one sample.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// Fewer than 3 objects; left out of the test sets.
    Trivial,
    /// At least 3 objects.
    Easy,
    /// At least 6 objects, relative width > 0.4, depth ≥ 3.
    Medium,
    /// At least 10 objects, relative width > 0.5, depth ≥ 4.
    Hard,
}

impl Level {
    /// All levels, easiest first.
    pub const ALL: [Level; 4] = [Level::Trivial, Level::Easy, Level::Medium, Level::Hard];

    /// `"trivial" | "easy" | "medium" | "hard"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Level::Trivial => "trivial",
            Level::Easy => "easy",
            Level::Medium => "medium",
            Level::Hard => "hard",
        }
    }

    /// The highest level whose Table I thresholds `stats` meets.
    pub fn classify(stats: &GraphStats) -> Level {
        let (n, rw, d) = (stats.objects, stats.relative_width, stats.depth);
        if n >= 10 && rw > 0.5 && d >= 4 {
            Level::Hard
        } else if n >= 6 && rw > 0.4 && d >= 3 {
            Level::Medium
        } else if n >= 3 {
            Level::Easy
        } else {
            Level::Trivial
        }
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[track_caller]
    fn check(objects: usize, width: usize, depth: usize, expected: Level) {
        let stats = GraphStats {
            objects,
            edges: 0,
            is_dag: true,
            components: 1,
            width,
            relative_width: width as f64 / objects.max(1) as f64,
            depth,
            longest_chain: 0,
            edges_per_object: 0.0,
        };
        assert_eq!(
            Level::classify(&stats),
            expected,
            "{objects} objects, width {width}, depth {depth}"
        );
    }

    #[test]
    fn table_one_thresholds() {
        check(0, 0, 0, Level::Trivial);
        check(2, 2, 2, Level::Trivial);
        check(3, 1, 1, Level::Easy);
        check(6, 3, 3, Level::Medium); // relative width 0.5 > 0.4
        check(6, 2, 3, Level::Easy); // 0.33 ≤ 0.4
        check(5, 5, 5, Level::Easy); // too few objects for medium
        check(10, 5, 4, Level::Medium); // 0.5 is not > 0.5
        check(10, 6, 3, Level::Medium); // depth 3 < 4
        check(9, 9, 9, Level::Medium); // 9 < 10
        check(10, 6, 4, Level::Hard);
        check(12, 12, 6, Level::Hard);
    }
}
