//! One image's GT objects and detections grouped by label, as the per-class metrics (COCO
//! and VOC mAP) walk them.

/// The indices of one image's GT objects and detections sorted by label (ascending
/// indices within a label), built once for every per-class metric.
#[derive(Debug, Default)]
pub(crate) struct ByLabel {
    gt: Vec<u32>,
    det: Vec<u32>,
    /// Scratch of the counting sort.
    counts: Vec<u32>,
}

/// Labels below this many times the number of indices (and below [`COUNTING_MAX`]) are
/// sorted by counting.
const COUNTING_SPREAD: usize = 4;
const COUNTING_MAX: u32 = 1 << 16;

/// `idx` := the indices of `labels` by label, ascending within a label: by counting where
/// the labels are small (the usual class ids), else by a sort of (label, index) pairs.
fn sort_by_label(idx: &mut Vec<u32>, labels: &[u32], counts: &mut Vec<u32>) {
    idx.clear();
    let max = labels.iter().copied().max().unwrap_or(0);
    if max < COUNTING_MAX && (max as usize) < COUNTING_SPREAD * labels.len().max(16) {
        counts.clear();
        counts.resize(max as usize + 2, 0);
        for &l in labels {
            counts[l as usize + 1] += 1;
        }
        for k in 1..counts.len() {
            counts[k] += counts[k - 1];
        }
        idx.resize(labels.len(), 0);
        for (i, &l) in labels.iter().enumerate() {
            let slot = &mut counts[l as usize];
            idx[*slot as usize] = i as u32;
            *slot += 1;
        }
    } else {
        let mut keyed: Vec<u64> = labels
            .iter()
            .zip(0u64..)
            .map(|(&l, i)| u64::from(l) << 32 | i)
            .collect();
        // (label, index) are distinct: the unstable sort is the stable one.
        keyed.sort_unstable();
        idx.extend(keyed.into_iter().map(|k| k as u32));
    }
}

impl ByLabel {
    /// Sorts the indices of `gt_labels` and `det_labels` by label, reusing the buffers.
    pub(crate) fn fill(&mut self, gt_labels: &[u32], det_labels: &[u32]) {
        for (idx, labels) in [(&mut self.gt, gt_labels), (&mut self.det, det_labels)] {
            sort_by_label(idx, labels, &mut self.counts);
        }
    }

    /// Calls `f(label, gt, det)` once for every label that the GT or the detections carry,
    /// in ascending label order; `gt` and `det` are the indices (into `gt_labels` and
    /// `det_labels`, the labels [`ByLabel::fill`] was given) of that label, ascending.
    pub(crate) fn for_each(
        &self,
        gt_labels: &[u32],
        det_labels: &[u32],
        mut f: impl FnMut(u32, &[u32], &[u32]),
    ) {
        let (gt_idx, det_idx) = (&self.gt[..], &self.det[..]);
        let run = |idx: &[u32], labels: &[u32], label: u32| {
            idx.iter()
                .take_while(|&&i| labels[i as usize] == label)
                .count()
        };
        let (mut gi, mut di) = (0, 0);
        loop {
            let next_gt = gt_idx.get(gi).map(|&g| gt_labels[g as usize]);
            let next_det = det_idx.get(di).map(|&d| det_labels[d as usize]);
            let Some(label) = next_gt.into_iter().chain(next_det).min() else {
                break;
            };
            let g_end = gi + run(&gt_idx[gi..], gt_labels, label);
            let d_end = di + run(&det_idx[di..], det_labels, label);
            f(label, &gt_idx[gi..g_end], &det_idx[di..d_end]);
            (gi, di) = (g_end, d_end);
        }
    }
}

/// Calls `f(label, gt, det)` once for every label that the GT or the detections of one
/// image carry, in ascending label order; `gt` and `det` are the indices (into
/// `gt_labels` and `det_labels`) of that label, ascending.
#[cfg(test)]
pub(crate) fn for_each_label(
    gt_labels: &[u32],
    det_labels: &[u32],
    f: impl FnMut(u32, &[u32], &[u32]),
) {
    let mut by = ByLabel::default();
    by.fill(gt_labels, det_labels);
    by.for_each(gt_labels, det_labels, f);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_come_in_label_order_with_indices_ascending() {
        let mut seen = Vec::new();
        for_each_label(&[3, 1, 3], &[2, 3, 1, 3], |l, g, d| {
            seen.push((l, g.to_vec(), d.to_vec()))
        });
        assert_eq!(
            seen,
            vec![
                (1, vec![1], vec![2]),
                (2, vec![], vec![0]),
                (3, vec![0, 2], vec![1, 3]),
            ]
        );
        for_each_label(&[], &[], |_, _, _| panic!("no labels"));
    }

    #[test]
    fn counting_and_comparison_sorts_agree() {
        let mut next = crate::testutil::lcg(0x0b1a_be15_0000_0001);
        let mut counts = Vec::new();
        for n in [0, 1, 7, 100, 1000] {
            for spread in [1, 20, 5000, 1 << 20, u32::MAX as u64] {
                let labels: Vec<u32> = (0..n).map(|_| next(spread) as u32).collect();
                let mut want: Vec<u32> = (0..n as u32).collect();
                want.sort_by_key(|&i| labels[i as usize]);
                let mut got = Vec::new();
                sort_by_label(&mut got, &labels, &mut counts);
                assert_eq!(got, want, "n {n}, spread {spread}");
            }
        }
    }
}
