//! Table I (samples per level and split) and Table II columns (average relations, objects,
//! depth, width per split) of a manifest.

use serde::Serialize;

use crate::level::Level;
use crate::manifest::Manifest;
use crate::split::Split;

/// Statistics of one split.
#[derive(Serialize, Clone, Debug, PartialEq)]
pub struct SplitSummary {
    /// The split name (`train`, `val`, `test`, `real`) or `all`.
    pub split: String,
    /// Number of samples.
    pub samples: usize,
    /// Samples per level: trivial, easy, medium, hard.
    pub levels: [usize; 4],
    /// Average number of relations (edges).
    pub avg_relations: f64,
    /// Average number of objects.
    pub avg_objects: f64,
    /// Average depth (nodes).
    pub avg_depth: f64,
    /// Average width (largest weakly connected component).
    pub avg_width: f64,
}

/// Statistics of a manifest, one row per non-empty split plus the total.
#[derive(Serialize, Clone, Debug, PartialEq)]
pub struct Summary {
    /// Rows in split order.
    pub splits: Vec<SplitSummary>,
    /// All samples together.
    pub total: SplitSummary,
}

fn summarise<'a>(
    split: &str,
    records: impl Iterator<Item = &'a crate::ManifestRecord>,
) -> SplitSummary {
    let mut s = SplitSummary {
        split: split.to_string(),
        samples: 0,
        levels: [0; 4],
        avg_relations: 0.0,
        avg_objects: 0.0,
        avg_depth: 0.0,
        avg_width: 0.0,
    };
    for r in records {
        s.samples += 1;
        s.levels[r.level as usize] += 1;
        s.avg_relations += r.stats.edges as f64;
        s.avg_objects += r.stats.objects as f64;
        s.avg_depth += r.stats.depth as f64;
        s.avg_width += r.stats.width as f64;
    }
    let n = s.samples.max(1) as f64;
    s.avg_relations /= n;
    s.avg_objects /= n;
    s.avg_depth /= n;
    s.avg_width /= n;
    s
}

impl Summary {
    /// Computes the tables.
    pub fn of(manifest: &Manifest) -> Summary {
        let splits = Split::ALL
            .into_iter()
            .map(|split| summarise(split.as_str(), manifest.split(split)))
            .filter(|s| s.samples > 0)
            .collect();
        let total = summarise("all", manifest.records.iter());
        Summary { splits, total }
    }

    /// Plain-text tables for the terminal.
    pub fn to_table(&self) -> String {
        let mut out = String::from("Table I: samples per level\n");
        out.push_str(&format!(
            "{:<7} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
            "split", "trivial", "easy", "medium", "hard", "total"
        ));
        let row = |name: &str, s: &SplitSummary| {
            format!(
                "{:<7} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
                name, s.levels[0], s.levels[1], s.levels[2], s.levels[3], s.samples
            )
        };
        for s in &self.splits {
            out.push_str(&row(&s.split, s));
        }
        out.push_str(&row("all", &self.total));
        out.push_str("\nTable II: averages per sample\n");
        out.push_str(&format!(
            "{:<7} {:>10} {:>9} {:>7} {:>7}\n",
            "split", "relations", "objects", "depth", "width"
        ));
        let avg = |name: &str, s: &SplitSummary| {
            format!(
                "{:<7} {:>10.2} {:>9.2} {:>7.2} {:>7.2}\n",
                name, s.avg_relations, s.avg_objects, s.avg_depth, s.avg_width
            )
        };
        for s in &self.splits {
            out.push_str(&avg(&s.split, s));
        }
        out.push_str(&avg("all", &self.total));
        out
    }

    /// Fraction of samples at `level` over all splits.
    pub fn fraction(&self, level: Level) -> f64 {
        self.total.levels[level as usize] as f64 / self.total.samples.max(1) as f64
    }
}
