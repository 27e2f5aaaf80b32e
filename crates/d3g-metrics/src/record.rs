//! The interchange record: one image with its ground truth and its predictions, as one line
//! of the JSON Lines input, and the checks that every record passes before it is scored.
//!
//! Graph convention (both GT and prediction): `graph[i][j]` concerns "object i is blocked by
//! object j" (j lies on i). The reference code works on the transpose `A = Gᵀ`
//! (`A[a][b]`: a lies on b); this crate converts where the reference semantics need it.

use serde::{Deserialize, Serialize};

use crate::error::FieldError;

/// One image: its ground truth and the model's predictions for it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ImageRecord {
    /// Any identifier; used in error messages.
    pub image_id: String,
    /// Optional subset name ("easy", "hard", "real", ...): every metric is also reported per
    /// subset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subset: Option<String>,
    /// The annotation.
    pub gt: GroundTruth,
    /// The model output: every prediction slot, unfiltered.
    pub pred: Prediction,
}

/// Ground truth of one image.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// Absolute pixel boxes `[x1, y1, x2, y2]`.
    pub boxes: Vec<[f64; 4]>,
    /// Class label of each box.
    pub labels: Vec<u32>,
    /// `graph[i][j] = 1`: object i is blocked by object j (j lies on i). n×n, entries 0/1.
    pub graph: Vec<Vec<u8>>,
}

/// Predictions of one image (every output slot; the metrics apply their own filters).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Absolute pixel boxes `[x1, y1, x2, y2]`.
    pub boxes: Vec<[f64; 4]>,
    /// Predicted class label of each slot.
    pub labels: Vec<u32>,
    /// Detection confidence of each slot, in [0, 1].
    pub scores: Vec<f64>,
    /// `graph[i][j]`: probability that slot i is blocked by slot j, in [0, 1]. n×n.
    pub graph: Vec<Vec<f64>>,
}

impl ImageRecord {
    /// Checks every field: finite boxes with x1 ≤ x2 and y1 ≤ y2, one label (and one score)
    /// per box, scores and edge probabilities finite in [0, 1], GT graph entries 0 or 1, and
    /// square graphs whose size is the box count. The diagonal is not used by any metric.
    pub fn validate(&self) -> Result<(), FieldError> {
        let n_gt = self.gt.boxes.len();
        check_boxes("gt.boxes", &self.gt.boxes)?;
        check_len("gt.labels", self.gt.labels.len(), "gt.boxes", n_gt)?;
        check_graph(
            "gt.graph",
            &self.gt.graph,
            n_gt,
            |v: &u8| *v <= 1,
            |v: &u8| format!("is {v}, expected 0 or 1"),
        )?;
        let n_pred = self.pred.boxes.len();
        check_boxes("pred.boxes", &self.pred.boxes)?;
        check_len("pred.labels", self.pred.labels.len(), "pred.boxes", n_pred)?;
        check_len("pred.scores", self.pred.scores.len(), "pred.boxes", n_pred)?;
        for (i, s) in self.pred.scores.iter().enumerate() {
            if let Some(problem) = probability_problem(*s) {
                return Err(FieldError::new(format!("pred.scores[{i}]"), problem));
            }
        }
        check_graph(
            "pred.graph",
            &self.pred.graph,
            n_pred,
            |p: &f64| (0.0..=1.0).contains(p),
            |p: &f64| probability_problem(*p).unwrap_or_default(),
        )
    }

    /// Replaces every GT and predicted label by 0 (class-agnostic evaluation).
    pub fn make_classless(&mut self) {
        self.gt.labels.iter_mut().for_each(|l| *l = 0);
        self.pred.labels.iter_mut().for_each(|l| *l = 0);
    }
}

/// What is wrong with a probability (a score or an edge probability): NaN, or outside
/// [0, 1].
pub(crate) fn probability_problem(p: f64) -> Option<String> {
    if p.is_nan() {
        Some("is NaN".to_string())
    } else if !(0.0..=1.0).contains(&p) {
        Some(format!("is {p}, outside [0, 1]"))
    } else {
        None
    }
}

fn check_boxes(field: &str, boxes: &[[f64; 4]]) -> Result<(), FieldError> {
    for (i, b) in boxes.iter().enumerate() {
        let field = || format!("{field}[{i}]");
        if b.iter().any(|v| !v.is_finite()) {
            return Err(FieldError::new(
                field(),
                format!("{b:?} has a non-finite coordinate"),
            ));
        }
        if b[2] < b[0] {
            return Err(FieldError::new(field(), format!("{b:?} has x2 < x1")));
        }
        if b[3] < b[1] {
            return Err(FieldError::new(field(), format!("{b:?} has y2 < y1")));
        }
    }
    Ok(())
}

fn check_len(field: &str, len: usize, other: &str, expected: usize) -> Result<(), FieldError> {
    if len == expected {
        Ok(())
    } else {
        Err(FieldError::new(
            field,
            format!("has {len} entries but {other} has {expected}"),
        ))
    }
}

/// Checks a square graph of `n` rows; `valid` tells a good entry (a cheap test, run on
/// every entry) and `problem` describes a bad one.
fn check_graph<T>(
    field: &str,
    graph: &[Vec<T>],
    n: usize,
    valid: impl Fn(&T) -> bool,
    problem: impl Fn(&T) -> String,
) -> Result<(), FieldError> {
    if graph.len() != n {
        return Err(FieldError::new(
            field,
            format!("has {} rows but there are {n} boxes", graph.len()),
        ));
    }
    for (i, row) in graph.iter().enumerate() {
        if row.len() != n {
            return Err(FieldError::new(
                format!("{field}[{i}]"),
                format!("has {} entries, expected {n} (ragged graph)", row.len()),
            ));
        }
        // Entry by entry only in a row that has a bad one.
        if row.iter().fold(true, |ok, v| ok & valid(v)) {
            continue;
        }
        if let Some((j, v)) = row.iter().enumerate().find(|(_, v)| !valid(v)) {
            return Err(FieldError::new(format!("{field}[{i}][{j}]"), problem(v)));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> ImageRecord {
        ImageRecord {
            image_id: "a".into(),
            subset: None,
            gt: GroundTruth {
                boxes: vec![[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 20.0, 20.0]],
                labels: vec![1, 2],
                graph: vec![vec![0, 1], vec![0, 0]],
            },
            pred: Prediction {
                boxes: vec![[0.0, 0.0, 10.0, 10.0]],
                labels: vec![1],
                scores: vec![0.9],
                graph: vec![vec![0.0]],
            },
        }
    }

    #[track_caller]
    fn check<R>(edit: impl FnOnce(&mut ImageRecord) -> R, field: &str, problem: &str) {
        let mut r = record();
        edit(&mut r);
        let err = r.validate().unwrap_err();
        assert_eq!(err.field, field);
        assert!(err.problem.contains(problem), "{err:?}");
    }

    #[test]
    fn valid_record_passes() {
        record().validate().unwrap();
    }

    #[test]
    fn each_problem_names_its_field() {
        check(|r| r.gt.boxes[1][2] = 1.0, "gt.boxes[1]", "x2 < x1");
        check(|r| r.pred.boxes[0][3] = -1.0, "pred.boxes[0]", "y2 < y1");
        check(
            |r| r.pred.boxes[0][0] = f64::NAN,
            "pred.boxes[0]",
            "non-finite",
        );
        check(|r| r.pred.scores[0] = f64::NAN, "pred.scores[0]", "NaN");
        check(
            |r| r.pred.scores[0] = 1.5,
            "pred.scores[0]",
            "outside [0, 1]",
        );
        check(|r| r.pred.scores.push(0.1), "pred.scores", "has 2 entries");
        check(|r| r.gt.labels.pop(), "gt.labels", "has 1 entries");
        check(|r| r.pred.labels.clear(), "pred.labels", "has 0 entries");
        check(|r| r.gt.graph.pop(), "gt.graph", "1 rows but there are 2");
        check(|r| r.gt.graph[1].pop(), "gt.graph[1]", "ragged");
        check(
            |r| r.gt.graph[0][0] = 2,
            "gt.graph[0][0]",
            "expected 0 or 1",
        );
        check(|r| r.pred.graph[0][0] = f64::NAN, "pred.graph[0][0]", "NaN");
        check(|r| r.pred.graph[0][0] = -0.1, "pred.graph[0][0]", "outside");
        check(|r| r.pred.graph.push(vec![0.0]), "pred.graph", "2 rows");
    }

    #[test]
    fn classless_zeroes_every_label() {
        let mut r = record();
        r.make_classless();
        assert_eq!(r.gt.labels, vec![0, 0]);
        assert_eq!(r.pred.labels, vec![0]);
    }
}
