//! Which samples an epoch visits, in what order, on which rank: a pure function of the
//! sample space (rows, or stereo pairs), the options, the seed and the epoch.

use super::dataset::Dataset;
use super::pairs::PairIndex;
use super::pipeline::LoaderOptions;
use crate::error::{CoreError, Result};
use crate::rng::{STREAM_EPOCH, STREAM_QUASI, STREAM_SOURCE, below, keyed_rng};

/// One sample of an epoch: the global sample id (a row, or in pair mode a pair) and the index
/// that seeds its augmentation (`row + repeat·total` for the `repeat`-th draw of an
/// oversampled sample, else `row`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    pub row: u64,
    pub seed_index: u64,
}

/// One source's run of sample ids.
#[derive(Debug, Clone)]
pub(super) struct Span {
    pub first: u64,
    pub len: u64,
    pub weight: f64,
}

/// What an epoch samples from: each source's ids (rows, or pairs) and what one is called in
/// errors. The sampler sees only this, so pairs are sampled exactly as rows are.
#[derive(Debug, Clone)]
pub(super) struct Space {
    pub spans: Vec<Span>,
    pub total: u64,
    pub noun: &'static str,
}

impl Space {
    pub fn rows(ds: &Dataset) -> Self {
        let spans: Vec<Span> = ds
            .sources
            .iter()
            .map(|s| Span {
                first: s.first,
                len: s.rows,
                weight: s.weight,
            })
            .collect();
        Self {
            spans,
            total: ds.num_rows(),
            noun: "rows",
        }
    }

    pub fn pairs(ds: &Dataset, p: &PairIndex) -> Self {
        let spans: Vec<Span> = (0..ds.num_sources())
            .map(|s| Span {
                first: p.first[s],
                len: p.count[s],
                weight: ds.sources[s].weight,
            })
            .collect();
        Self {
            spans,
            total: p.len() as u64,
            noun: "stereo pairs",
        }
    }
}

fn permute<T>(v: &mut [T], seed: u64, epoch: u64, index: u64, stream: u64) {
    let mut rng = keyed_rng(seed, epoch, index, stream);
    for i in (1..v.len()).rev() {
        let j = below(&mut rng, i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

/// Split `total` among masses by largest remainder (ties → the earlier source).
fn apportion(total: u64, masses: &[f64]) -> Vec<u64> {
    let m: f64 = masses.iter().sum();
    let exact: Vec<f64> = masses.iter().map(|x| total as f64 * x / m).collect();
    let mut out: Vec<u64> = exact.iter().map(|x| x.floor() as u64).collect();
    let mut left = total - out.iter().sum::<u64>().min(total);
    let mut order: Vec<usize> = (0..masses.len()).collect();
    order.sort_by(|&a, &b| {
        (exact[b] - exact[b].floor())
            .total_cmp(&(exact[a] - exact[a].floor()))
            .then(a.cmp(&b))
    });
    for &i in order.iter().cycle() {
        if left == 0 {
            break;
        }
        if masses[i] > 0.0 {
            out[i] += 1;
            left -= 1;
        }
    }
    out
}

/// Samples each source contributes per epoch: its rows when every source has the same weight
/// and no shares are given, else the epoch's length apportioned by share (or rows × weight).
pub(super) fn epoch_counts(ds: &Dataset, sp: &Space, opts: &LoaderOptions) -> Result<Vec<u64>> {
    let inv = |m: String| Err(CoreError::Invalid(m));
    let total = sp.total;
    let masses: Vec<f64> = match &opts.shares {
        Some(sh) => {
            if sh.len() != ds.num_sources() {
                return inv(format!("{} weights for {} sources", sh.len(), ds.num_sources()));
            }
            if sh.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || sh.iter().sum::<f64>() <= 0.0 {
                return inv(format!("weights must be finite, >= 0 and not all 0, got {sh:?}"));
            }
            sh.clone()
        }
        None => sp.spans.iter().map(|s| s.weight * s.len as f64).collect(),
    };
    let counts = if masses.iter().sum::<f64>() > 0.0 {
        let same = sp.spans.iter().all(|s| s.weight == sp.spans[0].weight) && opts.shares.is_none();
        if same {
            sp.spans.iter().map(|s| s.len).collect()
        } else {
            apportion(total, &masses)
        }
    } else {
        return inv("every source has weight 0".into());
    };
    for (i, s) in sp.spans.iter().enumerate() {
        if counts[i] > 0 && s.len == 0 {
            return inv(format!(
                "{} has no {} but a non-zero weight",
                ds.source_path(i).display(),
                sp.noun
            ));
        }
    }
    Ok(counts)
}

/// The epoch's order over all ranks: each source's rows (permuted and cycled when it is over-
/// or undersampled), then the whole list permuted, or with `quasi_window` > 0 put in the
/// quasi-random order ([`quasi_order`]; `block_of` names the record batch of a sample).
pub(super) fn global_order(
    sp: &Space,
    counts: &[u64],
    opts: &LoaderOptions,
    epoch: u64,
    block_of: &dyn Fn(u64) -> u64,
) -> Vec<Draw> {
    let total = sp.total;
    let mut out = Vec::with_capacity(counts.iter().sum::<u64>() as usize);
    for (si, s) in sp.spans.iter().enumerate() {
        let c = counts[si];
        if c == s.len {
            out.extend((s.first..s.first + s.len).map(|row| Draw { row, seed_index: row }));
        } else if c > 0 {
            let mut perm: Vec<u64> = (0..s.len).collect();
            if opts.shuffle {
                permute(&mut perm, opts.seed, epoch, si as u64, STREAM_SOURCE);
            }
            for k in 0..c {
                let row = s.first + perm[(k % s.len) as usize];
                out.push(Draw {
                    row,
                    seed_index: row + (k / s.len) * total,
                });
            }
        }
    }
    if opts.shuffle && opts.quasi_window > 0 {
        return quasi_order(out, block_of, opts.quasi_window, opts.seed, epoch);
    }
    if opts.shuffle {
        permute(&mut out, opts.seed, epoch, 0, STREAM_EPOCH);
    }
    out
}

/// The quasi-random order (FFCV's QUASI_RANDOM, adapted to record batches): the draws grouped
/// by the record batch that holds them, the groups permuted, then the draws of every `window`
/// consecutive groups permuted among themselves. A compressed batch is then decompressed about
/// once per epoch, while its columns sit in the cache, instead of once per row.
///
/// Every draw still comes exactly once an epoch (the marginal is the shuffled order's), but
/// the samples of one training batch come from at most `window` record batches: neighbouring
/// frames of few drives, correlated, where a uniform shuffle mixes the whole split.
fn quasi_order(
    mut draws: Vec<Draw>,
    block_of: &dyn Fn(u64) -> u64,
    window: usize,
    seed: u64,
    epoch: u64,
) -> Vec<Draw> {
    // Sorted by (block, row, seed index): the grouping depends on the draws only, not on the
    // order the sources produced them in.
    draws.sort_by_key(|d| (block_of(d.row), d.row, d.seed_index));
    let mut groups: Vec<&[Draw]> = draws
        .chunk_by(|a, b| block_of(a.row) == block_of(b.row))
        .collect();
    permute(&mut groups, seed, epoch, 0, STREAM_QUASI);
    let mut out = Vec::with_capacity(draws.len());
    for (w, win) in groups.chunks(window).enumerate() {
        let start = out.len();
        for g in win {
            out.extend_from_slice(g);
        }
        permute(&mut out[start..], seed, epoch, w as u64 + 1, STREAM_QUASI);
    }
    out
}

/// One rank's share of an epoch's order: `order[rank::world_size]`, truncated to `samples`
/// so that every rank runs the same number of steps. In the quasi-random order a rank takes
/// the contiguous run `order[rank·samples..(rank + 1)·samples]` instead: interleaved, every
/// rank would read (and decompress) every record batch for a few of its rows.
pub(super) fn rank_draws(order: &[Draw], opts: &LoaderOptions, samples: usize) -> Vec<Draw> {
    if opts.shuffle && opts.quasi_window > 0 {
        return order[opts.rank * samples..(opts.rank + 1) * samples].to_vec();
    }
    (0..samples)
        .map(|i| order[opts.rank + i * opts.world_size])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loader::Loader;
    use crate::loader::test_support::{opts, source, write_split};
    use crate::shard::Compression;

    #[test]
    fn ranks_are_disjoint_and_deterministic() {
        let dir = crate::scratch::ScratchDir::new();
        write_split(dir.path(), 31, 8, 3, Compression::None, false);
        let src = [source(dir.path())];
        let mut all = Vec::new();
        for rank in 0..3 {
            let l = Loader::new(
                &src,
                LoaderOptions {
                    rank,
                    world_size: 3,
                    ..opts()
                },
            )
            .unwrap();
            assert_eq!(l.num_samples(), 10);
            let d = l.epoch_draws(5);
            assert_eq!(d, l.epoch_draws(5));
            assert_ne!(d, l.epoch_draws(6));
            all.extend(d.iter().map(|x| x.row));
        }
        let mut u = all.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 30);
    }

    #[test]
    fn quasi_order_reads_record_batches_together() {
        let dir = crate::scratch::ScratchDir::new();
        // 2 shards of 20 rows in batches of 4: row r is in record batch r / 4.
        write_split(dir.path(), 40, 20, 4, Compression::None, false);
        let src = [source(dir.path())];
        let quasi = |rank, world_size, quasi_window| {
            Loader::new(
                &src,
                LoaderOptions {
                    rank,
                    world_size,
                    quasi_window,
                    ..opts()
                },
            )
            .unwrap()
        };
        let l = quasi(0, 1, 2);
        let order = l.global_order(3);
        let mut rows: Vec<u64> = order.iter().map(|d| d.row).collect();
        // Each window of 8 draws is the 8 rows of two whole record batches, shuffled.
        for win in rows.chunks(8) {
            let mut blocks: Vec<u64> = win.iter().map(|r| r / 4).collect();
            blocks.sort();
            blocks.dedup();
            assert_eq!(blocks.len(), 2, "{win:?}");
            assert!(
                blocks
                    .iter()
                    .all(|b| win.iter().filter(|r| *r / 4 == *b).count() == 4)
            );
        }
        assert_ne!(
            rows.chunks(4).map(|c| c[0] / 4).collect::<Vec<_>>(),
            (0..10).collect::<Vec<_>>()
        );
        assert_eq!(order, l.global_order(3));
        assert_ne!(order, l.global_order(4));
        rows.sort();
        assert_eq!(rows, (0..40).collect::<Vec<_>>(), "every row once an epoch");
        // Ranks take contiguous runs of the same order: disjoint, whole record batches.
        let halves: Vec<Vec<Draw>> = (0..2).map(|r| quasi(r, 2, 2).epoch_draws(3)).collect();
        assert_eq!(halves.concat(), order);
        // The window is an option of the order only: 0 is the uniform shuffle.
        assert_eq!(
            quasi(0, 1, 0).global_order(3),
            Loader::new(&src, opts()).unwrap().global_order(3)
        );
    }

    #[test]
    fn weights_apportion_epochs() {
        assert_eq!(apportion(10, &[1.0, 1.0, 1.0]), vec![4, 3, 3]);
        assert_eq!(apportion(7, &[1.0, 6.0]), vec![1, 6]);
        assert_eq!(apportion(5, &[0.0, 1.0]), vec![0, 5]);
        let dir = crate::scratch::ScratchDir::new();
        write_split(&dir.path().join("a"), 4, 4, 4, Compression::None, false);
        write_split(&dir.path().join("b"), 20, 10, 4, Compression::None, false);
        let src = [source(&dir.path().join("a")), source(&dir.path().join("b"))];
        let l = Loader::new(
            &src,
            LoaderOptions {
                shares: Some(vec![1.0, 1.0]),
                ..opts()
            },
        )
        .unwrap();
        assert_eq!(l.source_counts(), &[12, 12]);
        let d = l.global_order(0);
        let from_a: Vec<_> = d.iter().filter(|x| x.row < 4).collect();
        assert_eq!(from_a.len(), 12);
        // Each of the 4 rows three times, with distinct augmentation seeds.
        let mut seeds: Vec<u64> = from_a.iter().map(|x| x.seed_index).collect();
        seeds.sort();
        seeds.dedup();
        assert_eq!(seeds.len(), 12);
    }
}
