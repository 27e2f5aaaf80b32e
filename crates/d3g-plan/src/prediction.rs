//! The prediction file: what `d3g predict` writes per image and what planning reads. Any
//! detector can write it (it is plain JSON), so a robot stack can plan on predictions of
//! its own models with this crate alone.
//!
//! `edge_probs[i][j]` is the probability that object i is **blocked by** object j (j lies on
//! i and must be picked first), objects indexed as in `objects`; the diagonal is 0. `edges`
//! and `free` are derived from `edge_probs` at `edge_thresh` ([`assemble`]); planning
//! recomputes them ([`crate::plan::plan`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::PlanError;

/// An edge "blocked is blocked by blocker" with its probability.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    /// The object underneath.
    pub blocked: usize,
    /// The object lying on it (to pick first).
    pub blocker: usize,
    /// Predicted probability.
    pub prob: f64,
}

/// One detected object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictedObject {
    /// Pixel `[x1, y1, x2, y2]` in the input image.
    #[serde(rename = "box")]
    pub bbox: [f64; 4],
    /// Category id (MetaGraspNetV2 labels.csv).
    pub label: u32,
    /// Category name.
    pub category: String,
    /// Detection score.
    pub score: f64,
}

/// The JSON `d3g predict` writes per image (and `d3g plan` reads).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionFile {
    /// The input image path.
    pub image: String,
    /// Its width in pixels.
    pub width: u32,
    /// Its height in pixels.
    pub height: u32,
    /// Objects scoring below this were dropped.
    pub score_thresh: f64,
    /// Edges below this are not listed in `edges` (they stay in `edge_probs`).
    pub edge_thresh: f64,
    /// Kept objects, by decreasing score; an object's id is its index here.
    pub objects: Vec<PredictedObject>,
    /// `edge_probs[i][j]`: probability that object i is blocked by object j (diagonal 0).
    pub edge_probs: Vec<Vec<f64>>,
    /// Edges with probability ≥ `edge_thresh`.
    pub edges: Vec<Edge>,
    /// Objects with no listed edge in their row: free to pick now.
    pub free: Vec<usize>,
}

impl PredictionFile {
    /// Reads and checks a prediction JSON; errors name the file (and, for JSON errors, the
    /// line and column).
    pub fn load(path: &Path) -> Result<Self, PlanError> {
        let text = std::fs::read_to_string(path).map_err(|source| PlanError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text).map_err(|problem| PlanError::Format {
            path: path.to_path_buf(),
            problem,
        })
    }

    /// Parses and checks a prediction JSON held in memory (a byte-order mark is skipped);
    /// the error says what is wrong.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let pred: Self = serde_json::from_str(text).map_err(|e| e.to_string())?;
        let n = pred.objects.len();
        if pred.edge_probs.len() != n || pred.edge_probs.iter().any(|r| r.len() != n) {
            return Err(format!("edge_probs must be {n}×{n} for {n} objects"));
        }
        if let Some(e) = pred.edges.iter().find(|e| e.blocked >= n || e.blocker >= n) {
            return Err(format!(
                "edge {} → {} names an object that does not exist",
                e.blocker, e.blocked
            ));
        }
        Ok(pred)
    }
}

/// A prediction file from its objects and edge probabilities: fills `edges` (every
/// off-diagonal probability ≥ `edge_thresh`) and `free` (objects no such edge leaves).
pub fn assemble(
    image: &str,
    (width, height): (u32, u32),
    score_thresh: f64,
    edge_thresh: f64,
    objects: Vec<PredictedObject>,
    edge_probs: Vec<Vec<f64>>,
) -> PredictionFile {
    let n = objects.len();
    let edges: Vec<Edge> = (0..n)
        .flat_map(|i| (0..n).map(move |j| (i, j)))
        .filter(|&(i, j)| i != j && edge_probs[i][j] >= edge_thresh)
        .map(|(i, j)| Edge {
            blocked: i,
            blocker: j,
            prob: edge_probs[i][j],
        })
        .collect();
    let free = (0..n)
        .filter(|&i| !edges.iter().any(|e| e.blocked == i))
        .collect();
    PredictionFile {
        image: image.to_string(),
        width,
        height,
        score_thresh,
        edge_thresh,
        objects,
        edge_probs,
        edges,
        free,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn object(score: f64) -> PredictedObject {
        PredictedObject {
            bbox: [0.0, 0.0, 10.0, 10.0],
            label: 1,
            category: "sugar_box".into(),
            score,
        }
    }

    #[test]
    fn assemble_derives_edges_and_free_and_the_file_round_trips() {
        let pred = assemble(
            "x.png",
            (20, 10),
            0.5,
            0.5,
            vec![object(0.9), object(0.8), object(0.7)],
            vec![
                vec![0.0, 0.9, 0.2],
                vec![0.1, 0.0, 0.5],
                vec![0.3, 0.4, 0.0],
            ],
        );
        assert_eq!(
            pred.edges,
            vec![
                Edge {
                    blocked: 0,
                    blocker: 1,
                    prob: 0.9
                },
                Edge {
                    blocked: 1,
                    blocker: 2,
                    prob: 0.5
                },
            ]
        );
        assert_eq!(pred.free, vec![2]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.json");
        std::fs::write(&path, serde_json::to_string_pretty(&pred).unwrap()).unwrap();
        assert_eq!(PredictionFile::load(&path).unwrap(), pred);
        // With a byte-order mark too.
        let text = format!("\u{feff}{}", serde_json::to_string(&pred).unwrap());
        assert_eq!(PredictionFile::from_json(&text).unwrap(), pred);
    }

    #[test]
    fn bad_files_are_named_with_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.json");
        let err = PredictionFile::load(&missing).unwrap_err();
        assert!(matches!(err, PlanError::Read { .. }), "{err}");
        assert!(err.to_string().contains("missing.json"), "{err}");
        let mut pred = assemble(
            "x.png",
            (1, 1),
            0.5,
            0.5,
            vec![object(0.9)],
            vec![vec![0.0]],
        );
        pred.edge_probs = vec![vec![0.0, 0.1]];
        let ragged = dir.path().join("ragged.json");
        std::fs::write(&ragged, serde_json::to_string(&pred).unwrap()).unwrap();
        let err = PredictionFile::load(&ragged).unwrap_err().to_string();
        assert!(err.contains("ragged.json") && err.contains("1×1"), "{err}");
        pred.edge_probs = vec![vec![0.0]];
        pred.edges = vec![Edge {
            blocked: 0,
            blocker: 3,
            prob: 0.9,
        }];
        let dangling = dir.path().join("dangling.json");
        std::fs::write(&dangling, serde_json::to_string(&pred).unwrap()).unwrap();
        let err = PredictionFile::load(&dangling).unwrap_err().to_string();
        assert!(err.contains("does not exist"), "{err}");
        let broken = dir.path().join("broken.json");
        std::fs::write(&broken, "{\"image\": ").unwrap();
        let err = PredictionFile::load(&broken).unwrap_err().to_string();
        assert!(
            err.contains("broken.json") && err.contains("line 1"),
            "{err}"
        );
    }
}
