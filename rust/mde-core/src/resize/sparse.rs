//! Sparse depth resizing (0 = invalid, NaN too for floats). Values are never blended: each
//! target pixel takes one valid source value from its footprint, or 0.
//!
//! Target index `i` of an axis of `src` pixels mapped to `dst` covers the source footprint
//! `[floor(i·s), ceil((i+1)·s))`, `s = src/dst`, at least one pixel wide. `Nearest` keeps the
//! valid footprint pixel whose centre is nearest the target centre (squared f64 distance,
//! strictly nearer wins, so ties keep the first in row-major order); `MinPool` the smallest.
//!
//! Two strategies give those values tie for tie (tests below check them against a plain
//! per-target scan and against each other), and [`resize_sparse_into`] picks one:
//! - **scatter** (any mode and scale): walk the valid source pixels in row-major order and offer
//!   each to the targets whose footprint holds it, so the cost follows the valid pixels (lidar
//!   maps are ~95 % empty) rather than every footprint of every target;
//! - **gather** (`Nearest` when no footprint is wider than two pixels, i.e. no axis shrinks, as in
//!   the augmentation's crop-rescale): per target at most 2×2 candidates whose per-axis distances
//!   are computed once, branch-free, with an AVX2 kernel for u16 maps.

use super::{CropBox, SparseResize};
use crate::error::{CoreError, Result};

/// Footprint of target index `i` along an axis of `src` source pixels mapped to `dst`:
/// [floor(i·s), ceil((i+1)·s)) with s = src/dst, at least one pixel wide.
#[inline]
fn footprint(i: usize, src: usize, dst: usize) -> (usize, usize) {
    let s = src as f64 / dst as f64;
    let a = ((i as f64) * s).floor() as usize;
    let b = (((i + 1) as f64) * s).ceil() as usize;
    let a = a.min(src - 1);
    (a, b.clamp(a + 1, src))
}

/// For each source index along an axis, the range of target indices whose footprint holds it
/// (contiguous, since both footprint ends grow with the target index).
fn inverse_footprints(src: usize, dst: usize) -> Vec<(usize, usize)> {
    let mut inv = vec![(usize::MAX, 0); src];
    for t in 0..dst {
        let (a, b) = footprint(t, src, dst);
        for e in &mut inv[a..b] {
            e.0 = e.0.min(t);
            e.1 = t + 1;
        }
    }
    inv.iter()
        .map(|&(a, b)| if a == usize::MAX { (0, 0) } else { (a, b) })
        .collect()
}

/// The checks shared by both entries; returns the source window.
fn check(
    len: usize,
    src_w: usize,
    src_h: usize,
    window: Option<CropBox>,
    dst_w: usize,
    dst_h: usize,
) -> Result<CropBox> {
    if len != src_w * src_h {
        return Err(CoreError::Invalid(format!(
            "depth buffer has {len} values, expected {src_w}x{src_h}"
        )));
    }
    if dst_w == 0 || dst_h == 0 || src_w == 0 || src_h == 0 {
        return Err(CoreError::Invalid("sizes must be positive".into()));
    }
    let b = window.unwrap_or(CropBox::full(src_h, src_w));
    if !b.fits(src_h, src_w) {
        return Err(CoreError::Invalid(format!(
            "crop box {b:?} is not inside the {src_w}x{src_h} frame"
        )));
    }
    Ok(b)
}

/// Resize a whole sparse depth map. Output values are always source values or 0.
///
/// This form asks no `'static` of the value type (the bindings call it generically over numpy
/// element types), so it cannot pick the u16 kernel and always scatters; the values are those
/// of [`resize_sparse_into`].
pub fn resize_sparse<T: Copy + PartialOrd + Default>(
    src: &[T],
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    mode: SparseResize,
) -> Result<Vec<T>> {
    let b = check(src.len(), src_w, src_h, None, dst_w, dst_h)?;
    let mut out = Vec::new();
    scatter(src, src_w, b, dst_w, dst_h, mode, &mut out);
    Ok(out)
}

/// Resize the `window` (default: all) of a sparse depth map of `src_w`×`src_h` to
/// `dst_w`×`dst_h` into `out` (resized; a reused buffer spares an allocation per call), reading
/// the window in place. Picks the faster strategy; the values do not depend on the choice.
#[allow(clippy::too_many_arguments)]
pub fn resize_sparse_into<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    src_w: usize,
    src_h: usize,
    window: Option<CropBox>,
    dst_w: usize,
    dst_h: usize,
    mode: SparseResize,
    out: &mut Vec<T>,
) -> Result<()> {
    let b = check(src.len(), src_w, src_h, window, dst_w, dst_h)?;
    resample(src, src_w, b, dst_w, dst_h, mode, out, true);
    Ok(())
}

/// The strategy choice of [`resize_sparse_into`]; `simd` = false keeps the gather scalar (for
/// the tests comparing the two).
#[allow(clippy::too_many_arguments)]
fn resample<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    stride: usize,
    b: CropBox,
    dst_w: usize,
    dst_h: usize,
    mode: SparseResize,
    out: &mut Vec<T>,
    simd: bool,
) {
    if mode == SparseResize::Nearest
        && let Some(cols) = Taps::new(b.width, dst_w)
        && let Some(rows) = Taps::new(b.height, dst_h)
    {
        return gather_2x2(src, stride, b, &cols, &rows, out, simd);
    }
    scatter(src, stride, b, dst_w, dst_h, mode, out);
}

/// The scatter strategy over window `b` of a map whose rows are `stride` values apart.
fn scatter<T: Copy + PartialOrd + Default>(
    src: &[T],
    stride: usize,
    b: CropBox,
    dst_w: usize,
    dst_h: usize,
    mode: SparseResize,
    out: &mut Vec<T>,
) {
    // Each target sees its candidates in the same row-major order as a per-target scan would,
    // so ties resolve identically.
    let zero = T::default();
    let rows = inverse_footprints(b.height, dst_h);
    let cols = inverse_footprints(b.width, dst_w);
    let (sx, sy) = (b.width as f64 / dst_w as f64, b.height as f64 / dst_h as f64);
    let cx: Vec<f64> = (0..dst_w).map(|j| (j as f64 + 0.5) * sx).collect();
    // Targets no valid pixel reaches stay 0, so this pass must clear.
    out.clear();
    out.resize(dst_w * dst_h, zero);
    let mut key = match mode {
        SparseResize::Nearest => vec![f64::INFINITY; dst_w * dst_h],
        SparseResize::MinPool => Vec::new(),
    };
    for (r, &(i0, i1)) in rows.iter().enumerate() {
        let row = &src[(b.top + r) * stride + b.left..][..b.width];
        // Skip empty runs 16 at a time (a branch-free test that vectorises; lidar maps are ~95% empty).
        let valid = row
            .chunks(16)
            .enumerate()
            .filter(|(_, ch)| ch.iter().fold(false, |a, &v| a | (v > zero)))
            .flat_map(|(k, ch)| ch.iter().enumerate().map(move |(o, &v)| (16 * k + o, v)));
        for (c, v) in valid {
            // `>` is false for NaN, so NaN counts as invalid like 0.
            if v.partial_cmp(&zero) != Some(std::cmp::Ordering::Greater) {
                continue;
            }
            let (j0, j1) = cols[c];
            for i in i0..i1 {
                let dy = r as f64 + 0.5 - (i as f64 + 0.5) * sy;
                let base = i * dst_w;
                for j in j0..j1 {
                    let o = base + j;
                    match mode {
                        SparseResize::Nearest => {
                            let dx = c as f64 + 0.5 - cx[j];
                            let d2 = dx * dx + dy * dy;
                            // Strict `<`: ties keep the first pixel in row-major order.
                            if d2 < key[o] {
                                key[o] = d2;
                                out[o] = v;
                            }
                        }
                        SparseResize::MinPool => {
                            if out[o] == zero || v < out[o] {
                                out[o] = v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The gather strategy's view of one axis, where every footprint is one or two pixels: per
/// target index, the first footprint pixel, the second (the first again when there is none),
/// and the squared distances of their centres to the target centre (∞ for an absent second).
struct Taps {
    first: Vec<usize>,
    second: Vec<usize>,
    d_first: Vec<f64>,
    d_second: Vec<f64>,
}

impl Taps {
    /// `None` when some footprint is wider than two pixels (the axis shrinks).
    fn new(src: usize, dst: usize) -> Option<Self> {
        let s = src as f64 / dst as f64;
        let mut t = Self {
            first: Vec::with_capacity(dst),
            second: Vec::with_capacity(dst),
            d_first: Vec::with_capacity(dst),
            d_second: Vec::with_capacity(dst),
        };
        for i in 0..dst {
            let (a, e) = footprint(i, src, dst);
            if e - a > 2 {
                return None;
            }
            let c = (i as f64 + 0.5) * s;
            let d2 = |k: usize| {
                let d = k as f64 + 0.5 - c;
                d * d
            };
            let (second, d_second) = if e - a == 2 {
                (a + 1, d2(a + 1))
            } else {
                (a, f64::INFINITY)
            };
            t.first.push(a);
            t.second.push(second);
            t.d_first.push(d2(a));
            t.d_second.push(d_second);
        }
        Some(t)
    }
}

/// The gather strategy over window `b` (rows `stride` apart) into `cols.len()`×`rows.len()`.
fn gather_2x2<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    stride: usize,
    b: CropBox,
    cols: &Taps,
    rows: &Taps,
    out: &mut Vec<T>,
    simd: bool,
) {
    let zero = T::default();
    let ow = cols.first.len();
    // Every output value is written below: no clearing pass.
    out.resize(ow * rows.first.len(), zero);
    // The AVX2 kernel (u16 maps) reads each candidate pair as one 32-bit word, so it stops
    // before the first column whose right neighbour would lie past the window's row.
    #[cfg(target_arch = "x86_64")]
    let avx2 = (simd
        && std::any::TypeId::of::<T>() == std::any::TypeId::of::<u16>()
        && b.width <= i32::MAX as usize
        && std::arch::is_x86_feature_detected!("avx2"))
    .then(|| {
        let lim = cols.first.iter().take_while(|&&c| c + 1 < b.width).count();
        (
            cols.first[..lim].iter().map(|&c| c as i32).collect::<Vec<i32>>(),
            lim,
        )
    });
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    for (i, orow) in out.chunks_exact_mut(ow).enumerate() {
        let row0 = &src[(b.top + rows.first[i]) * stride + b.left..][..b.width];
        let row1 = &src[(b.top + rows.second[i]) * stride + b.left..][..b.width];
        let (dya, dyb) = (rows.d_first[i], rows.d_second[i]);
        #[allow(unused_mut)]
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if let Some((ca, lim)) = &avx2 {
            // SAFETY: T is u16 (checked above), so these casts only restate the types; AVX2
            // was detected at run time.
            unsafe {
                let cast = |r: &[T]| std::slice::from_raw_parts(r.as_ptr() as *const u16, r.len());
                let o16 = std::slice::from_raw_parts_mut(orow.as_mut_ptr() as *mut u16, orow.len());
                done = super::sparse_x86::nearest_2x2_u16_avx2(
                    (cast(row0), cast(row1)),
                    ca,
                    (&cols.d_first[..*lim], &cols.d_second[..*lim]),
                    (dya, dyb),
                    o16,
                );
            }
        }
        // Branch-free: an absent candidate repeats the first but has distance ∞, which never
        // beats the running key (∞ < ∞ is false), so the selects reproduce the visit order.
        for (j, o) in orow.iter_mut().enumerate().skip(done) {
            let (ca, cb) = (cols.first[j], cols.second[j]);
            let (dxa, dxb) = (cols.d_first[j], cols.d_second[j]);
            let mut best = zero;
            let mut key = f64::INFINITY;
            // Validity first, then strictly nearer, in the scatter's row-major order.
            for (v, d2) in [
                (row0[ca], dxa + dya),
                (row0[cb], dxb + dya),
                (row1[ca], dxa + dyb),
                (row1[cb], dxb + dyb),
            ] {
                let better = (v > zero) & (d2 < key);
                key = if better { d2 } else { key };
                best = if better { v } else { best };
            }
            *o = best;
        }
    }
}

#[cfg(test)]
mod tests;
