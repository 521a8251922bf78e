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
    let zero = T::default();
    let cols: Vec<(usize, usize)> = (0..dst_w).map(|j| footprint(j, src_w, dst_w)).collect();
    let (sx, sy) = (src_w as f64 / dst_w as f64, src_h as f64 / dst_h as f64);
    let mut out = vec![zero; dst_w * dst_h];
    for i in 0..dst_h {
        let (r0, r1) = footprint(i, src_h, dst_h);
        let cy = (i as f64 + 0.5) * sy;
        for (j, &(c0, c1)) in cols.iter().enumerate() {
            let cx = (j as f64 + 0.5) * sx;
            let mut best = zero;
            let mut best_key = f64::INFINITY;
            for r in r0..r1 {
                let row = &src[r * src_w..(r + 1) * src_w];
                let dy = r as f64 + 0.5 - cy;
                for (c, &v) in row[c0..c1].iter().enumerate() {
                    if v.partial_cmp(&zero) != Some(std::cmp::Ordering::Greater) {
                        continue;
                    }
                    match mode {
                        SparseResize::Nearest => {
                            let dx = (c0 + c) as f64 + 0.5 - cx;
                            let d2 = dx * dx + dy * dy;
                            // Strict `<`: ties keep the first pixel in row-major order.
                            if d2 < best_key {
                                best_key = d2;
                                best = v;
                            }
                        }
                        SparseResize::MinPool => {
                            if best == zero || v < best {
                                best = v;
                            }
                        }
                    }
                }
            }
            out[i * dst_w + j] = best;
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
