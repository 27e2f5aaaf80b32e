//! The error type of `d3g-loss`.
//!
//! Bad configurations, malformed targets and predictions that would make the matcher or a
//! loss ill-defined (NaN or infinite costs, wrong shapes) come back as a [`LossError`]
//! naming the image, layer and field; nothing in this crate panics on user data.

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, LossError>;

/// Everything that can go wrong while matching predictions to targets or computing losses.
///
/// Variants are appended, never renamed, so that downstream `match`es stay valid.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LossError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A configuration value breaks a rule.
    #[error("invalid loss config: {field} = {value}: {reason}")]
    Config {
        /// The offending field, e.g. `matcher.cost_bbox`.
        field: &'static str,
        /// Its value.
        value: f32,
        /// The rule it breaks.
        reason: &'static str,
    },
    /// `SetCriterion::loss` was called without any prediction layer.
    #[error("no prediction layers given to the criterion (need at least the final layer)")]
    NoLayers,
    /// A prediction tensor has the wrong shape.
    #[error("{layer}: {field} has shape {got:?}, expected {expected}")]
    PredictionShape {
        /// Which layer (`final layer`, `aux layer 0`, `enc proposals`).
        layer: String,
        /// Which tensor (`logits`, `boxes`, `blocked_by_logits`).
        field: &'static str,
        /// The shape it has.
        got: Vec<usize>,
        /// The shape it should have.
        expected: String,
    },
    /// A target tensor or field has the wrong shape or length.
    #[error("target of image {image}: {field} has shape {got:?}, expected {expected}")]
    TargetShape {
        /// Index of the image in the batch.
        image: usize,
        /// Which field (`boxes`, `labels`, `graph`).
        field: &'static str,
        /// The shape it has (a length for `labels`, the row lengths for ragged graphs).
        got: Vec<usize>,
        /// The shape it should have.
        expected: String,
    },
    /// A target label is not a real class (the no-object index is `num_classes`).
    #[error("target of image {image}: object {object} has label {label}, but labels must be below num_classes = {num_classes}")]
    LabelOutOfRange {
        /// Index of the image in the batch.
        image: usize,
        /// Index of the object in the image.
        object: usize,
        /// The label.
        label: u32,
        /// The number of real classes.
        num_classes: usize,
    },
    /// A target box is not finite or has a negative width or height.
    #[error("target of image {image}: box {object} = {value:?} (cx, cy, w, h) is not finite or has a negative size")]
    InvalidBox {
        /// Index of the image in the batch.
        image: usize,
        /// Index of the object in the image.
        object: usize,
        /// The box.
        value: [f32; 4],
    },
    /// A target graph entry is not a probability in `[0, 1]`.
    #[error("target of image {image}: graph[{row}][{col}] = {value} is not in [0, 1]")]
    InvalidGraph {
        /// Index of the image in the batch.
        image: usize,
        /// Row (the blocked object).
        row: usize,
        /// Column (the blocking object).
        col: usize,
        /// The value.
        value: f32,
    },
    /// A matching cost is NaN or infinite, i.e. the predictions contain NaN or infinity.
    #[error("{layer}, image {image}: matching cost between query {query} and target {target} is {value} (predictions contain NaN or infinity)")]
    NonFiniteCost {
        /// Which layer.
        layer: String,
        /// Index of the image in the batch.
        image: usize,
        /// Query index.
        query: usize,
        /// Target index.
        target: usize,
        /// The cost.
        value: f32,
    },
    /// A cost matrix passed to [`crate::matcher::linear_sum_assignment`] is malformed.
    #[error("cost matrix: {reason} (rows = {rows}, cols = {cols}, entries = {len})")]
    CostMatrix {
        /// Rows (queries).
        rows: usize,
        /// Columns (targets).
        cols: usize,
        /// Number of entries given.
        len: usize,
        /// What is wrong.
        reason: String,
    },
    /// A fixed (denoising) assignment does not fit the batch: a count or an index is out
    /// of range.
    #[error("{what}: got {got}, expected {}", expected_text(what, *expected))]
    Batch {
        /// What was checked (`denoising assignment`, `denoising query index`, …).
        what: &'static str,
        /// The value given.
        got: usize,
        /// The count it must equal (an assignment's images) or stay below (an index).
        expected: usize,
    },
    /// The class logits' width does not fit the configured class loss: `num_classes + 1`
    /// for the softmax cross-entropy (the last column is no-object), `num_classes` for the
    /// sigmoid focal loss.
    #[error("{layer}: logits of shape {shape:?} have {got} class columns, but {class_loss} over {num_classes} classes needs {expected} (softmax_cross_entropy: num_classes + 1, the last being no-object; sigmoid_focal: num_classes)")]
    LogitColumns {
        /// Which layer.
        layer: String,
        /// The logits' shape.
        shape: Vec<usize>,
        /// The columns the logits have.
        got: usize,
        /// The columns the class loss needs.
        expected: usize,
        /// The number of real classes of the criterion.
        num_classes: usize,
        /// The class loss's configuration name (`softmax_cross_entropy`, `sigmoid_focal`).
        class_loss: &'static str,
    },
    /// An operation is not defined under the configured class loss.
    #[error("{operation} is not defined with class_loss = {class_loss}: {reason}")]
    ClassLossUnsupported {
        /// What was asked (`denoising loss`).
        operation: &'static str,
        /// The class loss's configuration name.
        class_loss: &'static str,
        /// Why not.
        reason: &'static str,
    },
    /// An operation does not go with the configured relation loss: D3G's dense graph loss
    /// and EGTR's are computed by different calls.
    #[error("{operation} does not go with relation = {relation_loss} (SetCriterion::loss takes D3G's per-layer graph logits, SetCriterion::egtr_loss EGTR's relation logits)")]
    RelationLossUnsupported {
        /// What was asked.
        operation: &'static str,
        /// The configured relation loss (`dense`, `egtr`).
        relation_loss: &'static str,
    },
}

fn expected_text(what: &str, expected: usize) -> String {
    if what.ends_with("index") {
        format!("below {expected}")
    } else {
        expected.to_string()
    }
}
