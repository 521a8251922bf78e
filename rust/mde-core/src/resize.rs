//! Resizing. Images use antialiased convolution kernels (fast_image_resize). Sparse depth is
//! never interpolated: each target pixel takes one real measurement or stays invalid.

use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use crate::error::{CoreError, Result};
use crate::image::Rgb8;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFilter {
    /// Antialiased bilinear (triangle kernel scaled to the footprint), as PIL's BILINEAR.
    Bilinear,
    /// Box filter: the area average, as OpenCV's INTER_AREA when downscaling.
    Area,
}

impl ImageFilter {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "bilinear" => Some(Self::Bilinear),
            "area" => Some(Self::Area),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SparseResize {
    /// The valid source pixel whose centre is nearest the target centre, within the footprint.
    Nearest,
    /// The closest (smallest) valid depth within the footprint.
    MinPool,
}

impl SparseResize {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "nearest" => Some(Self::Nearest),
            "min" | "min-pool" | "closest" => Some(Self::MinPool),
            _ => None,
        }
    }
}

pub fn resize_rgb8(img: &Rgb8, width: u32, height: u32, filter: ImageFilter) -> Result<Rgb8> {
    if width == 0 || height == 0 {
        return Err(CoreError::Invalid(format!(
            "target size {width}x{height} must be positive"
        )));
    }
    if (img.width, img.height) == (width, height) {
        return Ok(img.clone());
    }
    let src = Image::from_vec_u8(img.width, img.height, img.data.clone(), PixelType::U8x3)
        .map_err(|e| CoreError::Invalid(format!("resize source: {e}")))?;
    let mut dst = Image::new(width, height, PixelType::U8x3);
    let alg = match filter {
        ImageFilter::Bilinear => ResizeAlg::Convolution(FilterType::Bilinear),
        ImageFilter::Area => ResizeAlg::Convolution(FilterType::Box),
    };
    Resizer::new()
        .resize(&src, &mut dst, &ResizeOptions::new().resize_alg(alg))
        .map_err(|e| CoreError::Invalid(format!("resize: {e}")))?;
    Ok(Rgb8 {
        width,
        height,
        data: dst.into_vec(),
    })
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

/// Resize a sparse depth map (0 = invalid). Output values are always source values or 0.
pub fn resize_sparse<T: Copy + PartialOrd + Default>(
    src: &[T],
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    mode: SparseResize,
) -> Result<Vec<T>> {
    if src.len() != src_w * src_h {
        return Err(CoreError::Invalid(format!(
            "depth buffer has {} values, expected {src_w}x{src_h}",
            src.len()
        )));
    }
    if dst_w == 0 || dst_h == 0 || src_w == 0 || src_h == 0 {
        return Err(CoreError::Invalid("sizes must be positive".into()));
    }
    // Scatter rather than gather: walk the (few) valid source pixels in row-major order and
    // offer each to every target whose footprint holds it. Each target sees its candidates in
    // the same order as a per-target scan would, so ties resolve identically, but the work is
    // one pass over the source plus the valid pixels, not every footprint of every target.
    let zero = T::default();
    let rows = inverse_footprints(src_h, dst_h);
    let cols = inverse_footprints(src_w, dst_w);
    let (sx, sy) = (src_w as f64 / dst_w as f64, src_h as f64 / dst_h as f64);
    let cx: Vec<f64> = (0..dst_w).map(|j| (j as f64 + 0.5) * sx).collect();
    let mut out = vec![zero; dst_w * dst_h];
    let mut key = match mode {
        SparseResize::Nearest => vec![f64::INFINITY; dst_w * dst_h],
        SparseResize::MinPool => Vec::new(),
    };
    for (r, row) in src.chunks_exact(src_w).enumerate() {
        let (i0, i1) = rows[r];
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
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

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

    /// The straightforward per-target scan the scatter form replaced: same answers, tie for tie.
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
        let mut st = crate::augment::sample_rng(1, 0, 0);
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
                assert_eq!(
                    resize_sparse(&src, sw, sh, dw, dh, mode).unwrap(),
                    gather(&src, sw, sh, dw, dh, mode)
                );
                let (a, b) = (
                    resize_sparse(&srcf, sw, sh, dw, dh, mode).unwrap(),
                    gather(&srcf, sw, sh, dw, dh, mode),
                );
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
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
    fn rgb_resize_shape_and_constant() {
        let img = Rgb8 {
            width: 10,
            height: 6,
            data: vec![77; 180],
        };
        for f in [ImageFilter::Bilinear, ImageFilter::Area] {
            let r = resize_rgb8(&img, 5, 3, f).unwrap();
            assert_eq!(r.data.len(), 45);
            assert!(r.data.iter().all(|&v| v == 77));
        }
    }
}
