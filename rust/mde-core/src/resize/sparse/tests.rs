//! The sparse resize's tests: both strategies against a plain per-target scan and each other.

use super::*;
use crate::rng::{below, sample_rng, unit};

fn cb(top: usize, left: usize, height: usize, width: usize) -> CropBox {
    CropBox {
        top,
        left,
        height,
        width,
    }
}

#[test]
fn sparse_never_blends() {
    let (w, h) = (8, 4);
    let mut src = vec![0u16; w * h];
    src[0] = 500;
    src[1] = 300;
    src[2 * w + 5] = 900;
    for mode in [SparseResize::Nearest, SparseResize::MinPool] {
        let out = resize_sparse(&src, w, h, 4, 2, mode).unwrap();
        for v in &out {
            assert!(*v == 0 || src.contains(v));
        }
        assert_eq!(out[4 + 2], 900);
    }
    // Target (0,0) has its centre at (1,1) in the source: pixels (0,0) and (0,1) are
    // equally near, so nearest keeps the first in row-major order; min-pool the smaller.
    let near = resize_sparse(&src, w, h, 4, 2, SparseResize::Nearest).unwrap();
    let minp = resize_sparse(&src, w, h, 4, 2, SparseResize::MinPool).unwrap();
    assert_eq!((near[0], minp[0]), (500, 300));
    let mut src2 = src.clone();
    src2[w + 1] = 700; // (1,1): centre (1.5,1.5), distance² 0.5 ties again → still 500
    src2[0] = 0; // now (0,1) at d² 0.5 and (1,1) at d² 0.5 → first is (0,1)
    assert_eq!(
        resize_sparse(&src2, w, h, 4, 2, SparseResize::Nearest).unwrap()[0],
        300
    );
}

/// The straightforward per-target scan both strategies replace: same answers, tie for tie.
fn gather<T: Copy + PartialOrd + Default>(
    src: &[T],
    sw: usize,
    sh: usize,
    dw: usize,
    dh: usize,
    mode: SparseResize,
) -> Vec<T> {
    let zero = T::default();
    let (sx, sy) = (sw as f64 / dw as f64, sh as f64 / dh as f64);
    let mut out = vec![zero; dw * dh];
    for i in 0..dh {
        let (r0, r1) = footprint(i, sh, dh);
        for j in 0..dw {
            let (c0, c1) = footprint(j, sw, dw);
            let (cx, cy) = ((j as f64 + 0.5) * sx, (i as f64 + 0.5) * sy);
            let (mut best, mut key) = (zero, f64::INFINITY);
            for r in r0..r1 {
                for c in c0..c1 {
                    let v = src[r * sw + c];
                    if v.partial_cmp(&zero) != Some(std::cmp::Ordering::Greater) {
                        continue;
                    }
                    let (dx, dy) = (c as f64 + 0.5 - cx, r as f64 + 0.5 - cy);
                    match mode {
                        SparseResize::Nearest if dx * dx + dy * dy < key => {
                            key = dx * dx + dy * dy;
                            best = v;
                        }
                        SparseResize::MinPool if best == zero || v < best => best = v,
                        _ => {}
                    }
                }
            }
            out[i * dw + j] = best;
        }
    }
    out
}

#[test]
fn scatter_equals_gather() {
    use rand_core::Rng;
    let mut st = sample_rng(1, 0, 0);
    let mut next = || st.next_u32();
    for &(sw, sh, dw, dh) in &[
        (1242, 375, 512, 256),
        (37, 23, 16, 9),
        (16, 9, 37, 23),
        (50, 40, 50, 40),
        (7, 5, 3, 2),
    ] {
        // Dense enough for many ties and multi-candidate footprints; a few NaNs in the f32 copy.
        let src: Vec<u16> = (0..sw * sh)
            .map(|_| {
                if next() % 4 == 0 {
                    (next() % 5 + 1) as u16
                } else {
                    0
                }
            })
            .collect();
        let srcf: Vec<f32> = src
            .iter()
            .enumerate()
            .map(|(k, &v)| if k % 31 == 0 { f32::NAN } else { v as f32 })
            .collect();
        for mode in [SparseResize::Nearest, SparseResize::MinPool] {
            let want = gather(&src, sw, sh, dw, dh, mode);
            assert_eq!(resize_sparse(&src, sw, sh, dw, dh, mode).unwrap(), want);
            // The entry that picks a strategy (the gather on the upscaling cases).
            let mut picked = Vec::new();
            resize_sparse_into(&src, sw, sh, None, dw, dh, mode, &mut picked).unwrap();
            assert_eq!(picked, want);
            let (a, b) = (
                resize_sparse(&srcf, sw, sh, dw, dh, mode).unwrap(),
                gather(&srcf, sw, sh, dw, dh, mode),
            );
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
            let mut c = Vec::new();
            resize_sparse_into(&srcf, sw, sh, None, dw, dh, mode, &mut c).unwrap();
            assert!(c.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
}

#[test]
fn upsampling_keeps_values() {
    let src = vec![1.5f32, 0.0, 0.0, 2.5];
    let out = resize_sparse(&src, 2, 2, 4, 4, SparseResize::Nearest).unwrap();
    assert_eq!(out.iter().filter(|&&v| v == 1.5).count(), 4);
    assert_eq!(out.iter().filter(|&&v| v == 0.0).count(), 8);
}

#[test]
fn fast_sparse_nearest_equals_resize_sparse() {
    let mut rng = sample_rng(3, 1, 4);
    let mut strategies = [0usize; 2];
    for (h, w, b, oh, ow) in [
        (20, 30, cb(2, 3, 16, 25), 20, 30),
        (20, 30, cb(0, 0, 20, 30), 9, 13),
        (17, 23, cb(1, 5, 11, 17), 40, 51),
        (64, 128, cb(6, 11, 53, 107), 64, 128),
        // Touching the right and bottom edges: the last gathers end at the buffer's end.
        (40, 61, cb(7, 12, 33, 49), 40, 61),
        // Exactly 1.25×: candidates at equal distances, where the row-major tie-break decides.
        (32, 40, cb(0, 0, 32, 40), 40, 50),
    ] {
        let gathers = Taps::new(b.width, ow).is_some() && Taps::new(b.height, oh).is_some();
        strategies[gathers as usize] += 1;
        for density in [0.05, 0.3, 1.0] {
            let src: Vec<u16> = (0..h * w)
                .map(|_| {
                    if unit(&mut rng) < density {
                        1 + below(&mut rng, 999) as u16
                    } else {
                        0
                    }
                })
                .collect();
            let mut crop = Vec::new();
            for r in b.top..b.top + b.height {
                crop.extend_from_slice(&src[r * w + b.left..r * w + b.left + b.width]);
            }
            let want = resize_sparse(&crop, b.width, b.height, ow, oh, SparseResize::Nearest).unwrap();
            // Both the AVX2 kernel (where the CPU has it) and the scalar loop.
            for simd in [true, false] {
                let mut got = vec![7; 3]; // a reused buffer's stale values must not leak
                resample(&src, w, b, ow, oh, SparseResize::Nearest, &mut got, simd);
                assert_eq!(got, want, "{h}x{w} {b:?} -> {oh}x{ow} @ {density}, simd {simd}");
            }
            let mut got = Vec::new();
            resize_sparse_into(&src, w, h, Some(b), ow, oh, SparseResize::Nearest, &mut got).unwrap();
            assert_eq!(got, want);
        }
    }
    assert!(
        strategies.iter().all(|&n| n > 0),
        "both strategies covered: {strategies:?}"
    );
}

#[test]
fn window_outside_the_frame_is_an_error() {
    let src = vec![1u16; 6 * 4];
    let mut out = Vec::new();
    for b in [cb(1, 3, 3, 4), cb(0, 0, 0, 2)] {
        assert!(resize_sparse_into(&src, 6, 4, Some(b), 3, 3, SparseResize::Nearest, &mut out).is_err());
    }
}
