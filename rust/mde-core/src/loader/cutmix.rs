//! CutMix between the pseudo-labelled samples of a batch (as in Depth Anything and UniMatch):
//! a target sample receives a box of another sample's image and label at the same position.
//!
//! It runs on a finished batch, after every sample's own augmentation, so it is a pure function
//! of the batch's draws: the same for `load_batch`, for any thread count or prefetch depth, and
//! on every rank (each builds its own batches). Only samples of sources with a pseudo-label
//! generation (`depth_from`) take part, as targets and as donors. For each such target, in
//! batch order, a generator keyed on `(seed, epoch, seed_index)` in its own stream
//! ([`crate::rng::STREAM_CUTMIX`]) draws, always in this order:
//!
//! 1. whether it receives a box (`unit < cutmix_p`); nothing more is drawn when it does not;
//! 2. the donor, uniform among the *other* pseudo-labelled samples of the batch (with none, no
//!    box and nothing drawn);
//! 3. the area fraction `a ~ U(cutmix_area)`; the box has the image's aspect ratio,
//!    `round(H·√a) × round(W·√a)`, each side at least 1 and at most the image's;
//! 4. its top, then its left, uniform over the positions that keep it inside the image.
//!
//! The pasted values are the donor's *pre-CutMix* ones (every box is cut before any is pasted),
//! in every delivered buffer: image, depth, confidence, and in pair mode both views. Every
//! pixel outside a box is the sample's own, bit for bit; with `cutmix_p = 0` nothing is drawn
//! and the batch is what it was without CutMix.

use crate::augment::AugmentConfig;
use crate::rng::{STREAM_CUTMIX, below, keyed_rng, range, unit};

/// A sample's CutMix record, `[donor, top, left, height, width]` (donor a batch index); this
/// when it received no box.
pub const NO_BOX: [i32; 5] = [-1, 0, 0, 0, 0];

/// The sides of a box of area fraction `a` with the aspect ratio of an `h`×`w` image.
pub(super) fn box_size(a: f64, (h, w): (usize, usize)) -> (usize, usize) {
    let s = a.sqrt();
    let side = |n: usize| ((n as f64 * s).round() as usize).clamp(1, n);
    (side(h), side(w))
}

/// Which sample receives which box: one record per sample of the batch (`seed_index` and
/// `pseudo`, whether its source is pseudo-labelled, in batch order) on an `h`×`w` output.
pub(super) fn plan(
    cfg: &AugmentConfig,
    seed: u64,
    epoch: u64,
    seed_index: &[u64],
    pseudo: &[bool],
    (h, w): (usize, usize),
) -> Vec<[i32; 5]> {
    let mut out = vec![NO_BOX; seed_index.len()];
    if cfg.cutmix_p <= 0.0 {
        return out;
    }
    let members: Vec<usize> = (0..pseudo.len()).filter(|&i| pseudo[i]).collect();
    if members.len() < 2 {
        return out;
    }
    for (pos, &i) in members.iter().enumerate() {
        let mut rng = keyed_rng(seed, epoch, seed_index[i], STREAM_CUTMIX);
        if unit(&mut rng) >= cfg.cutmix_p {
            continue;
        }
        let k = below(&mut rng, members.len() as u64 - 1) as usize;
        let donor = members[if k < pos { k } else { k + 1 }];
        let (bh, bw) = box_size(range(&mut rng, cfg.cutmix_area), (h, w));
        let top = below(&mut rng, (h - bh + 1) as u64) as usize;
        let left = below(&mut rng, (w - bw + 1) as u64) as usize;
        out[i] = [donor, top, left, bh, bw].map(|v| v as i32);
    }
    out
}

/// Paste the planned boxes into one batch buffer of `channels` planes of `h`×`w` per sample.
pub(super) fn apply(plan: &[[i32; 5]], buf: &mut [f32], channels: usize, (h, w): (usize, usize)) {
    let per = channels * h * w;
    debug_assert_eq!(buf.len(), plan.len() * per);
    let rows = |b: &[i32; 5]| {
        let [_, top, left, bh, bw] = b.map(|v| v as usize);
        (0..channels).flat_map(move |c| {
            (top..top + bh).map(move |y| (c * h + y) * w + left..(c * h + y) * w + left + bw)
        })
    };
    // Cut every patch first, so that a donor which is itself a target gives its own values.
    let patches: Vec<Vec<f32>> = plan
        .iter()
        .map(|b| match usize::try_from(b[0]) {
            Ok(j) => rows(b).flat_map(|r| &buf[j * per..][r]).copied().collect(),
            Err(_) => Vec::new(),
        })
        .collect();
    for (i, (b, patch)) in plan.iter().zip(&patches).enumerate() {
        if b[0] < 0 {
            continue;
        }
        let bw = b[4] as usize;
        let target = &mut buf[i * per..(i + 1) * per];
        for (r, src) in rows(b).zip(patch.chunks_exact(bw)) {
            target[r].copy_from_slice(src);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_sides_keep_the_aspect_and_stay_inside() {
        assert_eq!(box_size(0.25, (32, 64)), (16, 32));
        assert_eq!(box_size(1.0, (5, 7)), (5, 7));
        assert_eq!(box_size(1e-9, (5, 7)), (1, 1));
    }

    #[test]
    fn apply_pastes_pre_cutmix_values_only_inside_boxes() {
        // Three samples of 2 channels, 3x4; 0 and 1 swap boxes, 2 receives none.
        let (h, w, c) = (3usize, 4usize, 2usize);
        let per = c * h * w;
        let orig: Vec<f32> = (0..3 * per).map(|v| v as f32).collect();
        let plan = [[1, 1, 2, 2, 2], [0, 0, 0, 1, 3], NO_BOX];
        let mut buf = orig.clone();
        apply(&plan, &mut buf, c, (h, w));
        for (i, b) in plan.iter().enumerate() {
            for ch in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        let o = ch * h * w + y * w + x;
                        let inside = b[0] >= 0
                            && (b[1] as usize..(b[1] + b[3]) as usize).contains(&y)
                            && (b[2] as usize..(b[2] + b[4]) as usize).contains(&x);
                        let from = if inside { b[0] as usize } else { i };
                        assert_eq!(
                            buf[i * per + o],
                            orig[from * per + o],
                            "sample {i} c{ch} y{y} x{x}"
                        );
                    }
                }
            }
        }
    }

    use std::path::Path;

    use crate::loader::test_support::{source, write_keyed_split, write_pseudo_split, write_split};
    use crate::loader::{Batch, Loader, LoaderOptions, SourceSpec};
    use crate::shard::Compression;

    const OUT: (usize, usize) = (12, 16);

    /// Source 0: 10 GT rows (6x8, depth stored, every fifth null); source 1: 14 pseudo-labelled
    /// rows (12x16, depth and confidence from a generation).
    fn sources(dir: &Path) -> Vec<SourceSpec> {
        write_split(&dir.join("gt"), 10, 10, 4, Compression::None, true);
        let keys: Vec<String> = (0..14).map(|i| format!("u {i:010} l")).collect();
        vec![
            source(&dir.join("gt")),
            write_pseudo_split(&dir.join("unl"), &dir.join("gen"), &keys, OUT),
        ]
    }

    fn cutmix(p: f64, area: [f64; 2], base: AugmentConfig) -> AugmentConfig {
        AugmentConfig {
            cutmix_p: p,
            cutmix_area: area,
            ..base
        }
    }

    fn open(specs: &[SourceSpec], augment: AugmentConfig, o: LoaderOptions) -> Loader {
        Loader::new(
            specs,
            LoaderOptions {
                batch_size: 8,
                normalize: None,
                output_size: Some(OUT),
                augment,
                ..o
            },
        )
        .unwrap()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Every batch of an epoch, streamed.
    fn epoch(l: &Loader, e: u64) -> Vec<Batch> {
        let mut it = l.iter(e, 0).unwrap();
        let mut out = Vec::new();
        while let Some(b) = it.next_blocking() {
            out.push(b.unwrap());
        }
        out
    }

    /// `b` against `r`, the same batch decoded without CutMix, in every delivered buffer: inside
    /// each recorded box the donor's values of `r`, everywhere else the sample's own. Boxes go
    /// only between distinct samples of source `pseudo_source`, lie inside the image and have a
    /// size of the area range; with `all`, every such sample with another beside it has one.
    /// Returns the number of boxes.
    fn check_against(b: &Batch, r: &Batch, pseudo_source: i32, area: [f64; 2], all: bool) -> usize {
        assert_eq!(
            (&b.rows, &b.seed_index, &b.source),
            (&r.rows, &r.seed_index, &r.source)
        );
        assert!(r.cutmix.iter().all(|x| *x == NO_BOX));
        let (h, w) = (b.height, b.width);
        let pseudo: Vec<usize> = (0..b.len).filter(|&i| b.source[i] == pseudo_source).collect();
        let (lo, hi) = (box_size(area[0], (h, w)), box_size(area[1], (h, w)));
        let mut boxes = 0;
        for i in 0..b.len {
            let rec = b.cutmix[i];
            let [donor, top, left, bh, bw] = rec;
            if donor < 0 {
                assert_eq!(rec, NO_BOX);
                assert!(
                    !(all && pseudo.contains(&i) && pseudo.len() >= 2),
                    "sample {i} got no box"
                );
            } else {
                boxes += 1;
                let j = donor as usize;
                assert!(
                    pseudo.contains(&i) && pseudo.contains(&j) && j != i,
                    "{rec:?} on {i}"
                );
                assert!(top >= 0 && left >= 0 && top + bh <= h as i32 && left + bw <= w as i32);
                let (bh, bw) = (bh as usize, bw as usize);
                assert!(lo.0 <= bh && bh <= hi.0 && lo.1 <= bw && bw <= hi.1, "{rec:?}");
            }
            let mut bufs = vec![(&b.image, &r.image, 3), (&b.depth, &r.depth, 1)];
            for (x, y, c) in [
                (&b.confidence, &r.confidence, 1),
                (&b.image_right, &r.image_right, 3),
                (&b.depth_right, &r.depth_right, 1),
            ] {
                assert_eq!(x.is_some(), y.is_some());
                if let (Some(x), Some(y)) = (x, y) {
                    bufs.push((x, y, c));
                }
            }
            for (got, want, c) in bufs {
                let per = c * h * w;
                for o in 0..per {
                    let (y, x) = ((o / w) % h, o % w);
                    let inside = donor >= 0
                        && (top..top + rec[3]).contains(&(y as i32))
                        && (left..left + rec[4]).contains(&(x as i32));
                    let from = if inside { donor as usize } else { i };
                    assert_eq!(
                        got[i * per + o].to_bits(),
                        want[from * per + o].to_bits(),
                        "sample {i} value {o} ({c} planes, box {rec:?})"
                    );
                }
            }
        }
        boxes
    }

    #[test]
    fn cutmix_off_is_bit_identical() {
        let dir = crate::scratch::ScratchDir::new();
        let specs = sources(dir.path());
        let o = LoaderOptions {
            confidence: true,
            ..Default::default()
        };
        let plain = open(&specs, AugmentConfig::student(), o.clone());
        // cutmix_p = 0 with another area: nothing is drawn, whatever the range.
        let off = open(&specs, cutmix(0.0, [0.1, 0.2], AugmentConfig::student()), o);
        for e in 0..2 {
            for (a, b) in epoch(&plain, e).iter().zip(&epoch(&off, e)) {
                assert_eq!(a.keys, b.keys);
                assert_eq!(bits(&a.image), bits(&b.image));
                assert_eq!(bits(&a.depth), bits(&b.depth));
                assert_eq!(
                    bits(a.confidence.as_ref().unwrap()),
                    bits(b.confidence.as_ref().unwrap())
                );
                assert!(a.cutmix.iter().chain(&b.cutmix).all(|x| *x == NO_BOX));
                assert_eq!(a.cutmix.len(), a.len);
            }
        }
    }

    #[test]
    fn cutmix_pastes_pre_cutmix_donor_boxes_between_pseudo_labelled_samples() {
        let dir = crate::scratch::ScratchDir::new();
        let specs = sources(dir.path());
        let area = [0.05, 0.5];
        let o = LoaderOptions {
            confidence: true,
            drop_last: false,
            ..Default::default()
        };
        let on = open(&specs, cutmix(1.0, area, AugmentConfig::student()), o.clone());
        let reference = open(&specs, AugmentConfig::student(), o);
        let (mut boxes, mut mixed) = (0, 0);
        for e in 0..3 {
            let got = epoch(&on, e);
            assert_eq!(got.len(), 3);
            for (b, r) in got.iter().zip(&epoch(&reference, e)) {
                boxes += check_against(b, r, 1, area, true);
                let n_pseudo = b.source.iter().filter(|&&s| s == 1).count();
                mixed += (n_pseudo >= 2 && n_pseudo < b.len) as usize;
                // GT samples are never touched and never donors.
                for i in (0..b.len).filter(|&i| b.source[i] == 0) {
                    assert_eq!(b.cutmix[i], NO_BOX);
                    assert!(b.cutmix.iter().all(|x| x[0] != i as i32));
                }
            }
        }
        // 14 pseudo-labelled samples an epoch, all but a batch's lone one boxed.
        assert!(boxes >= 3 * 12, "{boxes}");
        assert!(mixed >= 3, "{mixed}");
    }

    #[test]
    fn cutmix_is_reproducible_and_seeded() {
        let dir = crate::scratch::ScratchDir::new();
        let specs = sources(dir.path());
        let cfg = cutmix(0.5, [0.02, 0.4], AugmentConfig::default_preset());
        let streamed = open(
            &specs,
            cfg.clone(),
            LoaderOptions {
                threads: 2,
                prefetch: 3,
                ..Default::default()
            },
        );
        let random_access = open(
            &specs,
            cfg.clone(),
            LoaderOptions {
                threads: 1,
                prefetch: 0,
                ..Default::default()
            },
        );
        let reference = open(&specs, AugmentConfig::default_preset(), LoaderOptions::default());
        let other_seed = open(
            &specs,
            cfg.clone(),
            LoaderOptions {
                seed: 1,
                ..Default::default()
            },
        );
        let records = |bs: &[Batch]| bs.iter().map(|b| b.cutmix.clone()).collect::<Vec<_>>();
        let (mut boxed, mut unboxed) = (0, 0);
        for e in 0..2 {
            let a = epoch(&streamed, e);
            let draws = random_access.epoch_draws(e);
            for (k, (x, r)) in a.iter().zip(&epoch(&reference, e)).enumerate() {
                let y = random_access
                    .load_batch(e, k, &draws[k * 8..(k + 1) * 8])
                    .unwrap();
                assert_eq!(
                    (&x.cutmix, bits(&x.image), bits(&x.depth)),
                    (&y.cutmix, bits(&y.image), bits(&y.depth))
                );
                boxed += check_against(x, r, 1, cfg.cutmix_area, false);
                unboxed += (0..x.len)
                    .filter(|&i| x.source[i] == 1 && x.cutmix[i] == NO_BOX)
                    .count();
            }
            // Another seed or another epoch draws other boxes.
            assert_ne!(records(&a), records(&epoch(&other_seed, e)));
            assert_ne!(records(&a), records(&epoch(&streamed, 1 - e)));
        }
        assert!(
            boxed > 0 && unboxed > 0,
            "{boxed} boxed, {unboxed} pseudo-labelled without"
        );
    }

    #[test]
    fn cutmix_in_pair_mode_pastes_one_box_into_both_views() {
        let dir = crate::scratch::ScratchDir::new();
        let pair_keys = |p: &str, n: usize| -> Vec<String> {
            (0..n)
                .flat_map(|f| [format!("{p} {f:010} l"), format!("{p} {f:010} r")])
                .collect()
        };
        write_keyed_split(&dir.path().join("gt"), &pair_keys("g", 4));
        let specs = vec![
            source(&dir.path().join("gt")),
            write_pseudo_split(
                &dir.path().join("unl"),
                &dir.path().join("gen"),
                &pair_keys("u", 8),
                OUT,
            ),
        ];
        let o = LoaderOptions {
            pairs: true,
            drop_last: false,
            ..Default::default()
        };
        let area = [0.1, 0.4];
        let on = open(&specs, cutmix(1.0, area, AugmentConfig::monodepth()), o.clone());
        let reference = open(&specs, AugmentConfig::monodepth(), o);
        let mut boxes = 0;
        for e in 0..2 {
            for (b, r) in epoch(&on, e).iter().zip(&epoch(&reference, e)) {
                assert!(b.image_right.is_some() && b.depth_right.is_some());
                boxes += check_against(b, r, 1, area, true);
            }
        }
        // Every pseudo-labelled pair with another in its batch was boxed (check_against's `all`).
        assert!(boxes >= 2 * 6, "{boxes}");
    }
}
