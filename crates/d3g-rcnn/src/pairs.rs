//! The pair utilities that the VMRN, GVMRN and GGNN relation heads share: which object pairs
//! each head scores, in which order, which ROIs each node pools, the heads' 3-way training
//! labels, and the conversion of their 3-way outputs back to a dense graph.
//!
//! # Conventions
//!
//! At this module's public boundary graphs are in this project's **blocked-by** convention:
//! `blocked_by[i][j] == 1` ⇔ object `i` is blocked by object `j` ⇔ `j` lies on `i`.
//!
//! The baselines' code works with the **lies-on** matrix `A`: `A[a][b] == 1` ⇔ `a` lies on `b`,
//! so `A[a][b] == blocked_by[b][a]`, a transpose. That transpose is done in exactly one place,
//! the private `lies_on` function; every label and every dense rule below is written in terms
//! of `A`, as the baselines' code writes it.
//!
//! The 3-way label of an ordered pair `(s, o)` is `0` (no relation), `1` (`A[s][o]`: `s` lies
//! on `o`) or `2` (`A[o][s]`: `o` lies on `s`). Where both `A[s][o]` and `A[o][s]` hold (a
//! 2-cycle, which a stack never has) label 1 wins.
//!
//! # Orders
//!
//! - [`triu_pairs`]: the unordered pairs `(i, j)`, `i < j`, row-major, as numpy's
//!   `triu_indices(n, 1)`. VMRN scores one node per such pair.
//! - [`ordered_pairs`]: the triu pairs `(i, j)` followed by the reversed pairs `(j, i)`, in
//!   the same order. GGNN's nodes, and GVMRN's relation nodes after its `n` object nodes.
//!
//! # Argmax
//!
//! The dense rules take the class of a node as the argmax of its 3 logits (or probabilities),
//! ties going to the **first** maximum, as `torch.argmax` on CPU. A NaN entry is an error.
//!
//! # Limits
//!
//! At most [`MAX_OBJECTS`] (1,000) objects: 499,500 triu pairs, 999,000 ordered pairs. The
//! baselines keep at most 50 detections (1,225 triu pairs).
//!
//! Diagonal entries of an input graph are ignored (no pair has `i == j`); the dense graphs
//! returned have a zero diagonal.

pub use crate::boxes::Box4;
use crate::error::{RcnnError, Result};

/// The largest object count the pair utilities accept.
pub const MAX_OBJECTS: usize = 1000;

fn check_n(n: usize) -> Result<()> {
    if n > MAX_OBJECTS {
        return Err(RcnnError::TooManyObjects {
            n,
            max: MAX_OBJECTS,
        });
    }
    Ok(())
}

/// The unordered pairs `(i, j)` with `i < j < n`, row-major (numpy's `triu_indices(n, 1)`):
/// `(0,1), (0,2), …, (0,n-1), (1,2), …`. Empty for `n < 2`.
///
/// # Errors
/// [`RcnnError::TooManyObjects`] if `n > MAX_OBJECTS`.
pub fn triu_pairs(n: usize) -> Result<Vec<(usize, usize)>> {
    check_n(n)?;
    let mut pairs = Vec::with_capacity(n * n.saturating_sub(1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            pairs.push((i, j));
        }
    }
    Ok(pairs)
}

/// The ordered pairs: [`triu_pairs`] `(i, j)` followed by the same pairs reversed, `(j, i)`.
/// Pair `k` and pair `k + n(n-1)/2` are the two orders of one unordered pair.
///
/// # Errors
/// [`RcnnError::TooManyObjects`] if `n > MAX_OBJECTS`.
pub fn ordered_pairs(n: usize) -> Result<Vec<(usize, usize)>> {
    let triu = triu_pairs(n)?;
    let mut pairs = Vec::with_capacity(2 * triu.len());
    pairs.extend_from_slice(&triu);
    pairs.extend(triu.iter().map(|&(i, j)| (j, i)));
    Ok(pairs)
}

/// The smallest box holding both boxes: `[min x1, min y1, max x2, max y2]`.
pub fn union_box(a: Box4, b: Box4) -> Box4 {
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].max(b[2]),
        a[3].max(b[3]),
    ]
}

/// Checks that `blocked_by` is `n × n` with entries 0 or 1 and that `n <= MAX_OBJECTS`;
/// returns `n`.
fn check_graph<R: AsRef<[u8]>>(blocked_by: &[R]) -> Result<usize> {
    let n = blocked_by.len();
    check_n(n)?;
    for (i, row) in blocked_by.iter().enumerate() {
        let row = row.as_ref();
        if row.len() != n {
            return Err(RcnnError::BadGraph(format!(
                "row {i} has {} entries, expected {n}",
                row.len()
            )));
        }
        if let Some(j) = row.iter().position(|&v| v > 1) {
            return Err(RcnnError::BadGraph(format!(
                "entry [{i}][{j}] is {}, expected 0 or 1",
                row[j]
            )));
        }
    }
    Ok(n)
}

/// The lies-on matrix `A` of a checked blocked-by graph: `A[a][b] = blocked_by[b][a]`.
///
/// The one place where this module transposes between the two conventions (see the module
/// docs); its inverse for the dense rules is [`blocked_by_of`].
fn lies_on<R: AsRef<[u8]>>(blocked_by: &[R]) -> Vec<Vec<bool>> {
    let n = blocked_by.len();
    (0..n)
        .map(|a| (0..n).map(|b| blocked_by[b].as_ref()[a] == 1).collect())
        .collect()
}

/// The blocked-by graph of a lies-on matrix `A` (the inverse of [`lies_on`], and the same
/// transpose): `blocked_by[i][j] = A[j][i]`.
fn blocked_by_of(a: &[Vec<bool>]) -> Vec<Vec<u8>> {
    let n = a.len();
    (0..n)
        .map(|i| (0..n).map(|j| u8::from(a[j][i])).collect())
        .collect()
}

/// The 3-way label of the ordered pair `(s, o)` in the lies-on matrix `a`.
fn label(a: &[Vec<bool>], s: usize, o: usize) -> u8 {
    if a[s][o] {
        1
    } else if a[o][s] {
        2
    } else {
        0
    }
}

/// VMRN's labels, one per [`triu_pairs`] pair `(i, j)`: 1 if `A[i][j]` (i lies on j), 2 if
/// `A[j][i]`, 0 otherwise.
///
/// # Errors
/// [`RcnnError::BadGraph`] if `blocked_by` is not square or not 0/1;
/// [`RcnnError::TooManyObjects`].
pub fn vmrn_labels<R: AsRef<[u8]>>(blocked_by: &[R]) -> Result<Vec<u8>> {
    let n = check_graph(blocked_by)?;
    let a = lies_on(blocked_by);
    Ok(triu_pairs(n)?
        .into_iter()
        .map(|(i, j)| label(&a, i, j))
        .collect())
}

/// The labels of the [`ordered_pairs`] nodes: node `(s, o)` gets 1 if `A[s][o]`, 2 if
/// `A[o][s]`, 0 otherwise (so the reverse of a node labelled 1 is labelled 2). GGNN's labels,
/// and GVMRN's labels of its relation nodes (in relation-node order, object nodes left out).
///
/// # Errors
/// As [`vmrn_labels`].
pub fn ordered_pair_labels<R: AsRef<[u8]>>(blocked_by: &[R]) -> Result<Vec<u8>> {
    let n = check_graph(blocked_by)?;
    let a = lies_on(blocked_by);
    Ok(ordered_pairs(n)?
        .into_iter()
        .map(|(s, o)| label(&a, s, o))
        .collect())
}

/// GGNN's labels; the same as [`ordered_pair_labels`].
///
/// # Errors
/// As [`vmrn_labels`].
pub fn ggnn_labels<R: AsRef<[u8]>>(blocked_by: &[R]) -> Result<Vec<u8>> {
    ordered_pair_labels(blocked_by)
}

/// GVMRN's labels of its relation nodes; the same as [`ordered_pair_labels`].
///
/// # Errors
/// As [`vmrn_labels`].
pub fn gvmrn_labels<R: AsRef<[u8]>>(blocked_by: &[R]) -> Result<Vec<u8>> {
    ordered_pair_labels(blocked_by)
}

/// VMRN's ROIs per [`triu_pairs`] pair `(i, j)`: `[box i, box j, union box]`.
///
/// # Errors
/// [`RcnnError::TooManyObjects`].
pub fn vmrn_rois(boxes: &[Box4]) -> Result<Vec<[Box4; 3]>> {
    Ok(triu_pairs(boxes.len())?
        .into_iter()
        .map(|(i, j)| [boxes[i], boxes[j], union_box(boxes[i], boxes[j])])
        .collect())
}

/// GGNN's ROIs per [`ordered_pairs`] node `(s, o)`: `[box s, box o, union box]` (both orders of
/// a pair share the union box).
///
/// # Errors
/// [`RcnnError::TooManyObjects`].
pub fn ggnn_rois(boxes: &[Box4]) -> Result<Vec<[Box4; 3]>> {
    Ok(ordered_pairs(boxes.len())?
        .into_iter()
        .map(|(s, o)| [boxes[s], boxes[o], union_box(boxes[s], boxes[o])])
        .collect())
}

/// A node of GVMRN's object + relation graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GvmrnNode {
    /// Object node of this object.
    Object(usize),
    /// Relation node of the ordered pair `(s, d)`.
    Relation {
        /// The source object.
        s: usize,
        /// The destination object.
        d: usize,
    },
}

/// GVMRN's object + relation graph for `n` objects (`objgraph_to_objrelgraph`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GvmrnGraph {
    /// The object count.
    pub n_objects: usize,
    /// The nodes: `Object(0..n)`, then a `Relation` per [`ordered_pairs`] pair. Node
    /// `n + k` is relation node `k`.
    pub nodes: Vec<GvmrnNode>,
    /// Directed edges `(source node, target node)`: first a self-loop `(i, i)` on each object
    /// node, then for each relation node `r = (s, d)` in node order `(s, r)` and `(r, d)`.
    pub edges: Vec<(usize, usize)>,
}

impl GvmrnGraph {
    /// The graph for `n` objects.
    ///
    /// # Errors
    /// [`RcnnError::TooManyObjects`].
    pub fn new(n: usize) -> Result<Self> {
        let pairs = ordered_pairs(n)?;
        let mut nodes: Vec<GvmrnNode> = (0..n).map(GvmrnNode::Object).collect();
        let mut edges: Vec<(usize, usize)> = (0..n).map(|i| (i, i)).collect();
        for (k, &(s, d)) in pairs.iter().enumerate() {
            let r = n + k;
            nodes.push(GvmrnNode::Relation { s, d });
            edges.push((s, r));
            edges.push((r, d));
        }
        Ok(Self {
            n_objects: n,
            nodes,
            edges,
        })
    }

    /// The relation node count, `n(n-1)` (the count of logit rows the dense rule takes).
    pub fn n_relations(&self) -> usize {
        self.nodes.len() - self.n_objects
    }

    /// The ROI each node pools, in node order: an object node its box, a relation node
    /// `(s, d)` the union of boxes `s` and `d`.
    ///
    /// # Errors
    /// [`RcnnError::LengthMismatch`] if there is not one box per object.
    pub fn rois(&self, boxes: &[Box4]) -> Result<Vec<Box4>> {
        if boxes.len() != self.n_objects {
            return Err(RcnnError::LengthMismatch {
                what: "boxes",
                got: boxes.len(),
                expected: self.n_objects,
            });
        }
        Ok(self
            .nodes
            .iter()
            .map(|node| match *node {
                GvmrnNode::Object(i) => boxes[i],
                GvmrnNode::Relation { s, d } => union_box(boxes[s], boxes[d]),
            })
            .collect())
    }
}

/// The argmax of one node's 3 logits, the first maximum on ties (as `torch.argmax`).
fn argmax3(row: &[f32; 3], index: usize) -> Result<u8> {
    if row.iter().any(|v| v.is_nan()) {
        return Err(RcnnError::NaN {
            what: "logit row",
            index,
        });
    }
    let mut best = 0;
    for c in 1..3 {
        if row[c] > row[best] {
            best = c;
        }
    }
    Ok(best as u8)
}

fn check_rows(what: &'static str, got: usize, expected: usize) -> Result<()> {
    if got != expected {
        return Err(RcnnError::LengthMismatch {
            what,
            got,
            expected,
        });
    }
    Ok(())
}

/// VMRN's dense rule: for each [`triu_pairs`] pair `(i, j)`, class 1 sets `A[i][j]`, class 2
/// sets `A[j][i]`, class 0 nothing. Returns the `n × n` blocked-by graph.
///
/// `logits` holds one row of 3 logits (or probabilities) per triu pair, in triu order.
///
/// # Errors
/// [`RcnnError::LengthMismatch`] if there are not `n(n-1)/2` rows; [`RcnnError::NaN`];
/// [`RcnnError::TooManyObjects`].
pub fn vmrn_to_blocked_by(n: usize, logits: &[[f32; 3]]) -> Result<Vec<Vec<u8>>> {
    let pairs = triu_pairs(n)?;
    check_rows("VMRN logits", logits.len(), pairs.len())?;
    let mut a = vec![vec![false; n]; n];
    for (k, (&(i, j), row)) in pairs.iter().zip(logits).enumerate() {
        match argmax3(row, k)? {
            1 => a[i][j] = true,
            2 => a[j][i] = true,
            _ => {}
        }
    }
    Ok(blocked_by_of(&a))
}

/// The OR rule of GVMRN and GGNN over [`ordered_pairs`] nodes: `A[s][d]` = argmax(node
/// `(s, d)`) == 1 **or** argmax(node `(d, s)`) == 2. Returns the blocked-by graph.
///
/// `logits` holds one row per ordered-pair node, in node order (GVMRN: its relation nodes
/// only, object nodes left out).
///
/// # Errors
/// [`RcnnError::LengthMismatch`] if there are not `n(n-1)` rows; [`RcnnError::NaN`];
/// [`RcnnError::TooManyObjects`].
pub fn ordered_pairs_to_blocked_by(n: usize, logits: &[[f32; 3]]) -> Result<Vec<Vec<u8>>> {
    let pairs = ordered_pairs(n)?;
    check_rows("ordered-pair logits", logits.len(), pairs.len())?;
    let mut a = vec![vec![false; n]; n];
    for (k, (&(s, o), row)) in pairs.iter().zip(logits).enumerate() {
        // Node (s, o) with class 1 says A[s][o]; with class 2 it says A[o][s], which is the
        // second half of the OR rule for the pair (o, s).
        match argmax3(row, k)? {
            1 => a[s][o] = true,
            2 => a[o][s] = true,
            _ => {}
        }
    }
    Ok(blocked_by_of(&a))
}

/// GVMRN's dense rule ([`ordered_pairs_to_blocked_by`]) on the logits of its relation nodes.
///
/// # Errors
/// As [`ordered_pairs_to_blocked_by`].
pub fn gvmrn_to_blocked_by(n: usize, relation_logits: &[[f32; 3]]) -> Result<Vec<Vec<u8>>> {
    ordered_pairs_to_blocked_by(n, relation_logits)
}

/// GGNN's dense rule ([`ordered_pairs_to_blocked_by`]) on the logits of its pair nodes.
///
/// # Errors
/// As [`ordered_pairs_to_blocked_by`].
pub fn ggnn_to_blocked_by(n: usize, logits: &[[f32; 3]]) -> Result<Vec<Vec<u8>>> {
    ordered_pairs_to_blocked_by(n, logits)
}
