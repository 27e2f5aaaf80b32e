//! The evaluator's pooled lists, put in pooled order once for every group.
//!
//! A ranked list (the COCO or VOC detections of one label, the AP_rel, phrase or oracle
//! candidates) holds one [`Entry`] per scored item, in the order the images came and, within
//! an image, in rank order. Its pooled order is score descending, ties in list order;
//! [`flags_by_group`] sorts it once and hands each group (a bucket, or all of them) its
//! TP flags in that order, which is the group's own pooled order.
//!
//! The relation samples need no order within a score: they are kept per bucket as
//! [`edge_key`]s and summed up into [`ScoreBlock`]s ([`edge_blocks`], [`merge_blocks`]).

use std::collections::BinaryHeap;

use crate::relation::{descending, descending_f32};
use crate::relation_quality::ScoreBlock;

/// One scored entry of a ranked list.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Entry {
    pub(crate) score: f64,
    /// The bucket of its image.
    pub(crate) bucket: u32,
    /// TP flags: bit t for COCO threshold t; bit 0 elsewhere.
    pub(crate) tp: u16,
}

/// The TP flags of the entries of `pieces` (one list, cut in consecutive pieces) in
/// pooled order, by group: `flags[b]` holds those of bucket b's entries, `flags[buckets]`
/// those of all.
pub(crate) fn flags_by_group(pieces: &[&[Entry]], buckets: usize) -> Vec<Vec<u16>> {
    let entries = || pieces.iter().flat_map(|p| p.iter());
    let n = pieces.iter().map(|p| p.len()).sum();
    let order = pooled_order(entries().map(|e| e.score), n);
    // (bucket, flags) of each entry, read in pooled order.
    let mut counts = vec![0usize; buckets];
    let tags: Vec<(u32, u16)> = entries()
        .map(|e| {
            counts[e.bucket as usize] += 1;
            (e.bucket, e.tp)
        })
        .collect();
    let mut flags: Vec<Vec<u16>> = counts
        .iter()
        .map(|&n| Vec::with_capacity(n))
        .chain([Vec::with_capacity(n)])
        .collect();
    let (by_bucket, all) = flags.split_at_mut(buckets);
    for &i in &order {
        let (bucket, tp) = tags[i as usize];
        by_bucket[bucket as usize].push(tp);
        all[0].push(tp);
    }
    flags
}

/// The positions of the `n` `scores` in pooled order: by score descending
/// (`f64::total_cmp`), ties in position order.
///
/// Long lists are sorted by radix on 32-bit keys packed with the position into one u64.
/// Where every score is an f32 (the `d3g` protocol rounds scores through f32, as the
/// reference's tensors), whose order as f64 is its order as f32, the key is the f32's;
/// elsewhere it is the high half of the f64's, and the runs that tie there are sorted by
/// the whole key.
pub(crate) fn pooled_order(scores: impl Iterator<Item = f64> + Clone, n: usize) -> Vec<u32> {
    assert!(
        u32::try_from(n).is_ok(),
        "a pooled list of 2³² entries or more"
    );
    if n < 1024 {
        let scores: Vec<f64> = scores.collect();
        let mut order: Vec<u32> = (0..n as u32).collect();
        order.sort_by_key(|&i| descending(scores[i as usize]));
        return order;
    }
    let as_f32 = |s: f64| {
        let f = s as f32;
        (f64::from(f).to_bits() == s.to_bits()).then_some(f)
    };
    if scores.clone().all(|s| as_f32(s).is_some()) {
        let mut items: Vec<u64> = scores
            .zip(0u64..)
            .map(|(s, i)| u64::from(descending_f32(s as f32)) << 32 | i)
            .collect();
        radix_sort(&mut items, 32);
        return items.into_iter().map(|item| item as u32).collect();
    }
    // By the high 32 bits of the key first (the sign, the exponent and 20 bits of the
    // mantissa: most distinct scores differ there), then each run of equal high bits by
    // the whole key, ties by position.
    let keys: Vec<u64> = scores.map(descending).collect();
    let mut items: Vec<u64> = keys
        .iter()
        .zip(0u64..)
        .map(|(&k, i)| k & !u64::from(u32::MAX) | i)
        .collect();
    radix_sort(&mut items, 32);
    for_each_run(&mut items, |run| {
        run.sort_unstable_by_key(|&item| (keys[item as u32 as usize], item as u32))
    });
    items.into_iter().map(|item| item as u32).collect()
}

/// Calls `f` on every run of two or more items with the same high 32 bits (`items` sorted
/// by them).
fn for_each_run(items: &mut [u64], mut f: impl FnMut(&mut [u64])) {
    let high = |item: u64| item >> 32;
    let mut start = 0;
    while start < items.len() {
        let h = high(items[start]);
        let end = start
            + items[start..]
                .iter()
                .position(|&item| high(item) != h)
                .unwrap_or(items.len() - start);
        if end - start > 1 {
            f(&mut items[start..end]);
        }
        start = end;
    }
}

/// Digits of the radix sorts.
const BITS: u32 = 11;
const RADIX: usize = 1 << BITS;
const MASK: u64 = (1 << BITS) - 1;

/// Sorts `items` by their bits from `low_bit` up, stably (least significant digit first,
/// 11-bit digits, skipping the digits that all items share).
fn radix_sort(items: &mut Vec<u64>, low_bit: u32) {
    let n = items.len();
    let digits = (64 - low_bit).div_ceil(BITS) as usize;
    let shift = |d: usize| low_bit + BITS * d as u32;
    let mut counts = vec![[0usize; RADIX]; digits];
    for &item in items.iter() {
        for (d, c) in counts.iter_mut().enumerate() {
            c[((item >> shift(d)) & MASK) as usize] += 1;
        }
    }
    let mut scratch = vec![0u64; n];
    for (d, c) in counts.iter_mut().enumerate() {
        if c.contains(&n) {
            continue;
        }
        let mut start = 0;
        for slot in c.iter_mut() {
            let count = *slot;
            *slot = start;
            start += count;
        }
        for &item in items.iter() {
            let digit = ((item >> shift(d)) & MASK) as usize;
            scratch[c[digit]] = item;
            c[digit] += 1;
        }
        std::mem::swap(items, &mut scratch);
    }
}

/// A relation sample as a sort key: the bits of its score (a probability, `-0.0` taken as
/// `+0.0`), which order non-negative scores as their values, then the GT edge.
pub(crate) fn edge_key(score: f64, edge: bool) -> u64 {
    debug_assert!(
        score >= 0.0,
        "edge probabilities are checked to lie in [0, 1]"
    );
    (score + 0.0).to_bits() << 1 | u64::from(edge)
}

/// The samples of `keys` ([`edge_key`]s) as blocks of equal score, from the highest.
pub(crate) fn edge_blocks(mut keys: Vec<u64>) -> Vec<ScoreBlock> {
    if keys.len() < 1024 {
        keys.sort_unstable();
    } else {
        // By the high 32 bits, then each run of equal ones whole.
        radix_sort(&mut keys, 32);
        for_each_run(&mut keys, <[u64]>::sort_unstable);
    }
    let mut blocks: Vec<ScoreBlock> = Vec::new();
    for &key in keys.iter().rev() {
        let score = f64::from_bits(key >> 1);
        let edge = key & 1 == 1;
        match blocks.last_mut() {
            Some(b) if b.score.to_bits() == score.to_bits() => {
                b.positives += u64::from(edge);
                b.negatives += u64::from(!edge);
            }
            _ => blocks.push(ScoreBlock {
                score,
                positives: u64::from(edge),
                negatives: u64::from(!edge),
            }),
        }
    }
    blocks
}

/// The blocks of several lists of [`edge_blocks`] together: the union of their samples.
pub(crate) fn merge_blocks(lists: &[&[ScoreBlock]]) -> Vec<ScoreBlock> {
    // (score bits, list, position in it) of each list's next block, highest score first.
    let mut heads: BinaryHeap<(u64, usize, usize)> = lists
        .iter()
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, l)| (l[0].score.to_bits(), i, 0))
        .collect();
    let mut out: Vec<ScoreBlock> =
        Vec::with_capacity(lists.iter().map(|l| l.len()).max().unwrap_or(0));
    while let Some((bits, i, k)) = heads.pop() {
        let b = lists[i][k];
        match out.last_mut() {
            Some(last) if last.score.to_bits() == bits => {
                last.positives += b.positives;
                last.negatives += b.negatives;
            }
            _ => out.push(b),
        }
        if let Some(next) = lists[i].get(k + 1) {
            heads.push((next.score.to_bits(), i, k + 1));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relation_quality::{edge_summary, EdgePair};
    use crate::testutil::lcg;

    #[test]
    fn pooled_order_is_the_stable_sort() {
        let mut next = lcg(0x0bad_cafe_f00d_d00d);
        for n in [0, 1, 5, 1023, 1024, 1025, 5000, 40_000] {
            for spread in [1, 3, 1000, u64::MAX] {
                for as_f32 in [false, true] {
                    // Few distinct scores (ties) or many; negative, -0.0 and large ones too.
                    let scores: Vec<f64> = (0..n)
                        .map(|_| match next(spread.min(1 << 31)) {
                            0 => -0.0,
                            1 => -2.5,
                            v if spread == u64::MAX => (v as f64).sqrt() * 1e30,
                            v => v as f64 / 7.0,
                        })
                        .map(|s| if as_f32 { s as f32 as f64 } else { s })
                        .collect();
                    let entries: Vec<Entry> = scores
                        .iter()
                        .map(|&score| Entry {
                            score,
                            bucket: 0,
                            tp: 0,
                        })
                        .collect();
                    let mut want: Vec<u32> = (0..n as u32).collect();
                    want.sort_by(|&a, &b| scores[b as usize].total_cmp(&scores[a as usize]));
                    assert_eq!(
                        pooled_order(entries.iter().map(|e| e.score), entries.len()),
                        want,
                        "n {n}, spread {spread}, f32 {as_f32}"
                    );
                }
            }
        }
    }

    #[test]
    fn flags_by_group_filter_the_pooled_order() {
        let mut next = lcg(0x00f1_a9b7_0000_0003);
        for n in [0, 7, 3000] {
            let entries: Vec<Entry> = (0..n)
                .map(|_| Entry {
                    score: next(50) as f64 / 49.0,
                    bucket: next(3) as u32,
                    tp: next(1024) as u16,
                })
                .collect();
            let flags = flags_by_group(&[&entries], 3);
            let order = pooled_order(entries.iter().map(|e| e.score), entries.len());
            // Cut in pieces, the same list.
            let (a, rest) = entries.split_at(n / 3);
            let (b, c) = rest.split_at(rest.len() / 2);
            assert_eq!(flags_by_group(&[a, &[], b, c], 3), flags, "n {n}, pieces");
            let all: Vec<u16> = order.iter().map(|&i| entries[i as usize].tp).collect();
            assert_eq!(flags[3], all);
            for b in 0..3u32 {
                let want: Vec<u16> = order
                    .iter()
                    .map(|&i| entries[i as usize])
                    .filter(|e| e.bucket == b)
                    .map(|e| e.tp)
                    .collect();
                assert_eq!(flags[b as usize], want, "n {n}, bucket {b}");
            }
        }
    }

    #[test]
    fn blocks_give_the_edge_summary_of_the_samples() {
        let mut next = lcg(0x0000_b10c_5000_0007);
        for case in 0..300 {
            let n = [0, 5, 200, 3000][case % 4];
            let levels = [2, 50, 1 << 30][case % 3];
            let samples: Vec<(usize, EdgePair)> = (0..n)
                .map(|_| {
                    let score = match next(levels) {
                        0 => -0.0,
                        v => v as f64 / (levels - 1) as f64,
                    };
                    let pair = EdgePair {
                        score,
                        edge: next(3) == 0,
                    };
                    (next(3) as usize, pair)
                })
                .collect();
            let lists: Vec<Vec<ScoreBlock>> = (0..3)
                .map(|b| {
                    edge_blocks(
                        samples
                            .iter()
                            .filter(|(bucket, _)| *bucket == b)
                            .map(|(_, p)| edge_key(p.score, p.edge))
                            .collect(),
                    )
                })
                .collect();
            for thresh in [0.0, 0.5] {
                for (b, blocks) in lists.iter().enumerate() {
                    let pairs: Vec<EdgePair> = samples
                        .iter()
                        .filter(|(bucket, _)| *bucket == b)
                        .map(|(_, p)| *p)
                        .collect();
                    let got = crate::relation_quality::edge_summary_of_blocks(
                        blocks.iter().copied(),
                        thresh,
                    );
                    let want = edge_summary(&pairs, thresh);
                    assert_eq!(
                        format!("{got:?}"),
                        format!("{want:?}"),
                        "case {case}, bucket {b}"
                    );
                }
                let refs: Vec<&[ScoreBlock]> = lists.iter().map(Vec::as_slice).collect();
                let all: Vec<EdgePair> = samples.iter().map(|(_, p)| *p).collect();
                let got =
                    crate::relation_quality::edge_summary_of_blocks(merge_blocks(&refs), thresh);
                let want = edge_summary(&all, thresh);
                assert_eq!(format!("{got:?}"), format!("{want:?}"), "case {case}, all");
            }
        }
    }
}
