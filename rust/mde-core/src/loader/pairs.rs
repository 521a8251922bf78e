//! Stereo pairs: the frames of each source that have both a left (`l`) and a right (`r`) row.
//!
//! Keys are `<date>/<drive> <frame:010d> <l|r>` and a prepared split stores the two cameras of a
//! frame as two rows, so a pair is two keys of the same source that differ only in the last
//! field. Pairs are joined within a source, never across sources: two sources may hold the
//! same frame (e.g. a labelled and a pseudo-labelled copy) and each is its own sample there.
//! A row without its partner (or whose key has no `l`/`r` side) is left out and counted.

use std::collections::HashMap;

use super::dataset::Dataset;
use crate::error::{CoreError, Result};

/// The stem (`<drive> <frame>`) and side of a key, when its last field is `l` or `r`.
pub(super) fn stem_side(key: &str) -> Option<(&str, usize)> {
    let (stem, side) = key.rsplit_once(' ')?;
    match side {
        "l" => Some((stem, 0)),
        "r" => Some((stem, 1)),
        _ => None,
    }
}

/// The pair index: global pair ids, source by source, each pair's (left, right) global rows.
#[derive(Debug, Default)]
pub(super) struct PairIndex {
    /// (left row, right row) of each pair, in the order of the left rows within a source.
    pub rows: Vec<[u64; 2]>,
    /// First pair id of each source.
    pub first: Vec<u64>,
    /// Pairs of each source.
    pub count: Vec<u64>,
    /// Rows of each source left out for want of a partner (or of a side).
    pub unpaired: Vec<u64>,
}

impl PairIndex {
    pub fn build(ds: &Dataset) -> Self {
        let mut out = Self::default();
        for s in 0..ds.num_sources() {
            let first = ds.sources[s].first;
            let rows = first..first + ds.source_rows(s);
            // stem → the first row of each side (a repeated (stem, side) stays unpaired).
            let mut by_stem: HashMap<&str, [Option<u64>; 2]> = HashMap::new();
            for r in rows.clone() {
                if let Some((stem, side)) = stem_side(ds.key(r)) {
                    by_stem.entry(stem).or_default()[side].get_or_insert(r);
                }
            }
            let start = out.rows.len();
            // Left rows in stored order fix the pair order (a pure function of the split).
            for r in rows {
                if let Some((stem, 0)) = stem_side(ds.key(r))
                    && let Some([Some(l), Some(rr)]) = by_stem.get(stem).copied()
                    && l == r
                {
                    out.rows.push([l, rr]);
                }
            }
            let n = (out.rows.len() - start) as u64;
            out.first.push(start as u64);
            out.count.push(n);
            out.unpaired.push(ds.source_rows(s) - 2 * n);
        }
        out
    }

    /// Refuse pair mode over sources that hold no pair: all of them (nothing to train on), or
    /// one with rows but none paired (most likely a split prepared with one camera, whose
    /// share of the epoch would silently vanish).
    pub fn check(&self, ds: &Dataset) -> Result<()> {
        let how = "a pair is a frame with both an `l` and an `r` row, keys `<drive> <frame> <l|r>`";
        if self.rows.is_empty() {
            return Err(CoreError::Invalid(format!(
                "pairs = true: no stereo pair in the sources ({} rows, all unpaired; {how})",
                ds.num_rows()
            )));
        }
        for s in 0..ds.num_sources() {
            if self.count[s] == 0 && ds.source_rows(s) > 0 {
                return Err(CoreError::Invalid(format!(
                    "pairs = true: {} has {} rows but no stereo pair ({how})",
                    ds.source_path(s).display(),
                    ds.source_rows(s)
                )));
            }
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::{AugmentConfig, AugmentParams, color_lut};
    use crate::loader::test_support::{source, write_keyed_split};
    use crate::loader::{Loader, LoaderOptions};
    use crate::rng::sample_rng;

    #[test]
    fn stems_and_sides() {
        assert_eq!(stem_side("2011/d 0000000005 l"), Some(("2011/d 0000000005", 0)));
        assert_eq!(stem_side("2011/d 0000000005 r"), Some(("2011/d 0000000005", 1)));
        assert_eq!(stem_side("2011/d 0000000005 x"), None);
        assert_eq!(stem_side("nospace"), None);
    }

    #[test]
    fn pairs_join_within_a_source_and_count_the_rest() {
        let dir = crate::scratch::ScratchDir::new();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        // a: frames 0..4 both sides (right rows first, interleaved), 4 left only, 5 right only,
        // a duplicate left of frame 1 and a key without a side.
        let mut ka: Vec<String> = Vec::new();
        for f in 0..4 {
            ka.push(format!("d {f:010} r"));
            ka.push(format!("d {f:010} l"));
        }
        ka.extend(
            [
                "d 0000000004 l",
                "d 0000000005 r",
                "d 0000000001 l",
                "d 0000000006",
            ]
            .map(String::from),
        );
        write_keyed_split(&a, &ka);
        // b: frame 0 both sides (also in a: not joined across sources), frame 9 left only.
        write_keyed_split(
            &b,
            &["d 0000000000 l", "d 0000000000 r", "d 0000000009 l"].map(String::from),
        );
        let ds = Dataset::open(&[source(&a), source(&b)]).unwrap();
        let p = PairIndex::build(&ds);
        assert_eq!(p.count, vec![4, 1]);
        assert_eq!(p.first, vec![0, 4]);
        assert_eq!(p.unpaired, vec![4, 1]);
        for (i, &[l, r]) in p.rows.iter().enumerate() {
            let (sl, sr) = (stem_side(ds.key(l)).unwrap(), stem_side(ds.key(r)).unwrap());
            assert_eq!((sl.0, sl.1, sr.1), (sr.0, 0, 1), "pair {i}");
            assert_eq!(ds.source_of(l), ds.source_of(r));
            let s = ds.source_of(l);
            assert!((p.first[s]..p.first[s] + p.count[s]).contains(&(i as u64)));
        }
        // In the order of the left rows; the first left of frame 1 wins over its duplicate.
        assert_eq!(p.rows[..4], [[1, 0], [3, 2], [5, 4], [7, 6]]);
        assert_eq!(p.rows[4], [12, 13]);

        let pairs = |paths: &[&std::path::Path]| {
            let specs: Vec<_> = paths.iter().map(|p| source(p)).collect();
            Loader::new(
                &specs,
                LoaderOptions {
                    pairs: true,
                    batch_size: 2,
                    normalize: None,
                    ..Default::default()
                },
            )
        };
        let l = pairs(&[&a, &b]).unwrap();
        assert_eq!((l.epoch_len(), l.unpaired()), (5, 5));
        // A split with no pair at all is refused, naming what was found.
        let c = dir.path().join("c");
        write_keyed_split(&c, &["d 0000000000 l", "d 0000000001 l"].map(String::from));
        let e = pairs(&[&c]).err().unwrap().to_string();
        assert!(e.contains("no stereo pair") && e.contains("2 rows"), "{e}");
        let e = pairs(&[&a, &c]).err().unwrap().to_string();
        assert!(e.contains("c") && e.contains("no stereo pair"), "{e}");
    }

    /// The flip-swap: with the flip drawn, the left output is the mirrored right row and the
    /// right output the mirrored left row (image and depth); without it, the rows as stored.
    /// One draw per pair: both views get the same colour parameters.
    #[test]
    fn flip_swap_and_one_draw_per_pair() {
        let dir = crate::scratch::ScratchDir::new();
        let a = dir.path().join("a");
        let keys: Vec<String> = (0..6)
            .flat_map(|f| [format!("d {f:010} l"), format!("d {f:010} r")])
            .collect();
        write_keyed_split(&a, &keys);
        let (h, w) = (6usize, 8usize);
        let plane = h * w;
        let img = |i: usize, y: usize, x: usize, c: usize| {
            let _ = y;
            ((7 * i + 3 * x + c) % 256) as f32 / 255.0
        };
        let open = |augment: AugmentConfig| {
            Loader::new(
                &[source(&a)],
                LoaderOptions {
                    pairs: true,
                    batch_size: 6,
                    shuffle: false,
                    normalize: None,
                    augment,
                    ..Default::default()
                },
            )
            .unwrap()
        };
        let flip = AugmentConfig {
            hflip_p: 1.0,
            ..AugmentConfig::none()
        };
        for (cfg, flipped) in [(AugmentConfig::none(), false), (flip, true)] {
            let l = open(cfg);
            let b = l.load_batch(0, 0, &l.epoch_draws(0)).unwrap();
            let (ir, dr) = (b.image_right.as_ref().unwrap(), b.depth_right.as_ref().unwrap());
            for k in 0..6 {
                assert_eq!(b.keys[k], format!("d {k:010} l"));
                assert_eq!(
                    l.sample_rows(b.rows[k] as u64),
                    (2 * k as u64, Some(2 * k as u64 + 1))
                );
                // Stored rows 2k (left) and 2k + 1 (right).
                let (to_l, to_r) = if flipped {
                    (2 * k + 1, 2 * k)
                } else {
                    (2 * k, 2 * k + 1)
                };
                for y in 0..h {
                    for x in 0..w {
                        let sx = if flipped { w - 1 - x } else { x };
                        for c in 0..3 {
                            let o = k * 3 * plane + c * plane + y * w + x;
                            assert_eq!(b.image[o], img(to_l, y, sx, c));
                            assert_eq!(ir[o], img(to_r, y, sx, c));
                        }
                        let o = k * plane + y * w + x;
                        assert_eq!(b.depth[o], (100 * to_l + sx + 1) as f32 / 256.0);
                        assert_eq!(dr[o], (100 * to_r + sx + 1) as f32 / 256.0);
                    }
                }
            }
        }
        // The colour block: the same LUT on both views (frame k's right row is its left row's
        // image shifted by 7 grey levels, so compare each view with its own LUT of one draw).
        let l = open(AugmentConfig {
            color_p: 1.0,
            ..AugmentConfig::monodepth()
        });
        let draws = l.epoch_draws(0);
        let b = l.load_batch(0, 0, &draws).unwrap();
        let ir = b.image_right.as_ref().unwrap();
        for (k, d) in draws.iter().enumerate() {
            let p = AugmentParams::draw(&l.options().augment, &mut sample_rng(0, 0, d.seed_index), h, w);
            assert!(p.color);
            let (to_l, to_r) = if p.flip {
                (2 * k + 1, 2 * k)
            } else {
                (2 * k, 2 * k + 1)
            };
            for c in 0..3 {
                let lut = color_lut(&p, c);
                for x in 0..w {
                    let sx = if p.flip { w - 1 - x } else { x };
                    let o = k * 3 * plane + c * plane + x;
                    let v = |i: usize| lut[(7 * i + 3 * sx + c) % 256];
                    assert_eq!((b.image[o], ir[o]), (v(to_l), v(to_r)), "pair {k}");
                }
            }
        }
    }
}
