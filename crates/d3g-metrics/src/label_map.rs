//! A map from class labels to values, iterated in ascending label order, for the
//! per-class sums and lists the evaluator adds to for every image: a label below
//! [`DENSE_LABELS`] (class ids usually are) is an index into a vector, any other goes to a
//! `BTreeMap`.

use std::collections::BTreeMap;

/// Labels below this are kept in the vector.
const DENSE_LABELS: u32 = 4096;

/// Label → `T`, iterated by ascending label.
#[derive(Clone, Debug)]
pub(crate) struct LabelMap<T> {
    /// `dense[l]`: the value of label l, if it has one.
    dense: Vec<Option<T>>,
    sparse: BTreeMap<u32, T>,
}

impl<T> Default for LabelMap<T> {
    fn default() -> Self {
        Self {
            dense: Vec::new(),
            sparse: BTreeMap::new(),
        }
    }
}

impl<T: Default> LabelMap<T> {
    /// The value of `label`, made (`T::default()`) if it has none yet.
    pub(crate) fn entry(&mut self, label: u32) -> &mut T {
        if label >= DENSE_LABELS {
            return self.sparse.entry(label).or_default();
        }
        let l = label as usize;
        if self.dense.len() <= l {
            self.dense.resize_with(l + 1, || None);
        }
        self.dense[l].get_or_insert_with(T::default)
    }
}

impl<T> LabelMap<T> {
    /// The value of `label`, if it has one.
    pub(crate) fn get(&self, label: u32) -> Option<&T> {
        match label < DENSE_LABELS {
            true => self.dense.get(label as usize)?.as_ref(),
            false => self.sparse.get(&label),
        }
    }

    /// Every (label, value), by ascending label.
    pub(crate) fn iter(&self) -> impl Iterator<Item = (u32, &T)> {
        let dense = self
            .dense
            .iter()
            .zip(0u32..)
            .filter_map(|(v, l)| v.as_ref().map(|v| (l, v)));
        dense.chain(self.sparse.iter().map(|(&l, v)| (l, v)))
    }

    /// Every (label, value) taken out, by ascending label.
    pub(crate) fn into_iter_sorted(self) -> impl Iterator<Item = (u32, T)> {
        let dense = self
            .dense
            .into_iter()
            .zip(0u32..)
            .filter_map(|(v, l)| v.map(|v| (l, v)));
        dense.chain(self.sparse)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_come_in_ascending_order_whatever_their_size() {
        let mut m: LabelMap<u64> = LabelMap::default();
        for (l, v) in [
            (7, 1),
            (u32::MAX, 2),
            (0, 3),
            (DENSE_LABELS, 4),
            (7, 10),
            (4095, 5),
        ] {
            *m.entry(l) += v;
        }
        let want = vec![(0, 3), (7, 11), (4095, 5), (DENSE_LABELS, 4), (u32::MAX, 2)];
        assert_eq!(m.iter().map(|(l, &v)| (l, v)).collect::<Vec<_>>(), want);
        assert_eq!((m.get(7), m.get(8), m.get(5000)), (Some(&11), None, None));
        assert_eq!(m.into_iter_sorted().collect::<Vec<_>>(), want);
    }
}
