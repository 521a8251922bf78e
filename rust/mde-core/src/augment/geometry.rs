//! The geometric steps shared by image and depth: the crop-rescale (step 1, through
//! [`crate::resize`]), the inverse rotation map with its per-row coverage, and depth's nearest
//! rotation and flip (steps 2–3). The image's bilinear rotation is [`super::warp`].

use std::borrow::Cow;

use super::CropBox;
use crate::error::Result;
use crate::resize::{ImageFilter, SparseResize, resize_rgb8_window, resize_sparse_into};

/// 32.32 fixed point for stepping source coordinates along an output row.
pub(super) const FIX: f64 = 4294967296.0;

/// Step 1 for the image: crop box (or the whole frame) resized to the output size.
pub(super) fn crop_resize_rgb8<'a>(
    src: &'a [u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
) -> Result<Cow<'a, [u8]>> {
    if b == CropBox::full(h, w) && (oh, ow) == (h, w) {
        return Ok(Cow::Borrowed(src));
    }
    if (b.height, b.width) == (oh, ow) {
        // A pure crop: copy rows.
        let mut out = Vec::with_capacity(oh * ow * 3);
        for r in b.top..b.top + b.height {
            out.extend_from_slice(&src[(r * w + b.left) * 3..(r * w + b.left + b.width) * 3]);
        }
        return Ok(Cow::Owned(out));
    }
    Ok(Cow::Owned(resize_rgb8_window(
        src,
        w,
        h,
        b,
        ow,
        oh,
        ImageFilter::Bilinear,
    )?))
}

/// Step 1 for depth: the crop box resized with sparse-aware nearest, bit-identical to
/// [`crate::resize::resize_sparse`] of the cropped map (the crop is read in place).
pub(super) fn crop_resize_sparse<'a, T: Copy + PartialOrd + Default + 'static>(
    src: &'a [T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
    scratch: &'a mut Vec<T>,
) -> Result<&'a [T]> {
    if b == CropBox::full(h, w) && (oh, ow) == (h, w) {
        return Ok(src);
    }
    if (b.height, b.width) == (oh, ow) {
        // A pure crop copies values as they are (a resize would also turn NaN into 0).
        scratch.clear();
        for r in b.top..b.top + b.height {
            scratch.extend_from_slice(&src[r * w + b.left..r * w + b.left + b.width]);
        }
        return Ok(scratch);
    }
    resize_sparse_into(src, w, h, Some(b), ow, oh, SparseResize::Nearest, scratch)?;
    Ok(scratch)
}

/// The inverse rotation map shared by image and depth: output pixel centre → source point, or
/// `None` when that point lies outside the frame.
#[derive(Clone, Copy)]
pub(super) struct Rotation {
    pub(super) sin: f64,
    pub(super) cos: f64,
    cx: f64,
    cy: f64,
    w: f64,
    h: f64,
}

impl Rotation {
    pub(super) fn new(angle_deg: f64, h: usize, w: usize) -> Self {
        let (sin, cos) = angle_deg.to_radians().sin_cos();
        Self {
            sin,
            cos,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            w: w as f64,
            h: h as f64,
        }
    }
    #[inline]
    fn source(&self, x: usize, y: usize) -> Option<(f64, f64)> {
        let (sx, sy) = self.map(x, y);
        (sx >= 0.0 && sx < self.w && sy >= 0.0 && sy < self.h).then_some((sx, sy))
    }

    /// The inverse map of output pixel (x, y), inside the frame or not.
    #[inline]
    pub(super) fn map(&self, x: usize, y: usize) -> (f64, f64) {
        let dx = x as f64 + 0.5 - self.cx;
        let dy = y as f64 + 0.5 - self.cy;
        (
            self.cx + self.cos * dx - self.sin * dy,
            self.cy + self.sin * dx + self.cos * dy,
        )
    }

    /// The covered pixels `[start, end)` of output row `y` (of `ow`), exactly those for which
    /// [`Self::source`] is `Some`. Coverage of a row is an interval (two linear constraints), so
    /// an analytic estimate is refined with the exact predicate at its two ends only.
    pub(super) fn span(&self, y: usize, ow: usize) -> (usize, usize) {
        let covered = |x: usize| self.source(x, y).is_some();
        let (a, b) = self.map(0, y); // ux = a + cos·x, uy = b + sin·x
        let (mut lo, mut hi) = ((0.0 - a) / self.cos, (self.w - a) / self.cos);
        if self.sin > 0.0 {
            lo = lo.max((0.0 - b) / self.sin);
            hi = hi.min((self.h - b) / self.sin);
        } else if self.sin < 0.0 {
            lo = lo.max((self.h - b) / self.sin);
            hi = hi.min((0.0 - b) / self.sin);
        } else if !(0.0..self.h).contains(&b) {
            return (0, 0);
        }
        let owf = ow as f64;
        let mut s = lo.clamp(0.0, owf) as usize;
        while s > 0 && covered(s - 1) {
            s -= 1;
        }
        while s < ow && !covered(s) {
            s += 1;
        }
        if s == ow {
            return (0, 0);
        }
        let mut e = (hi.clamp(0.0, owf) as usize).max(s + 1);
        while e < ow && covered(e) {
            e += 1;
        }
        while e > s + 1 && !covered(e - 1) {
            e -= 1;
        }
        (s, e)
    }
}

/// Steps 2–3 for depth: nearest rotation (0 where uncovered, the same coverage as the image)
/// and the flip, writing `f(value)` straight into `out`.
pub(super) fn rotate_flip_into<T: Copy + Default, U: Copy>(
    src: &[T],
    h: usize,
    w: usize,
    angle: f64,
    flip: bool,
    out: &mut [U],
    f: impl Fn(T) -> U,
) {
    rotate_flip_with(src, h, w, angle, flip, out, f, |_, _, _, _, _| 0)
}

/// [`rotate_flip_into`] with a hook that may fill a covered span faster: called with the
/// span's output slice, its first source position, the step, and whether it is written
/// reversed (flip), it returns how many leading samples it wrote; the scalar loop does the rest.
#[allow(clippy::too_many_arguments)]
pub(super) fn rotate_flip_with<T: Copy + Default, U: Copy>(
    src: &[T],
    h: usize,
    w: usize,
    angle: f64,
    flip: bool,
    out: &mut [U],
    f: impl Fn(T) -> U,
    fast: impl Fn(&mut [U], (i64, i64), (i64, i64), bool, &[T]) -> usize,
) {
    if angle == 0.0 {
        for (srow, orow) in src.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
            if flip {
                for (o, v) in orow.iter_mut().zip(srow.iter().rev()) {
                    *o = f(*v);
                }
            } else {
                for (o, v) in orow.iter_mut().zip(srow) {
                    *o = f(*v);
                }
            }
        }
        return;
    }
    let zero = f(T::default());
    let rot = Rotation::new(angle, h, w);
    let (du, dv) = ((rot.cos * FIX) as i64, (rot.sin * FIX) as i64);
    let (wm, hm) = (w as i64 - 1, h as i64 - 1);
    for (y, orow) in out.chunks_exact_mut(w).enumerate() {
        let (s, e) = rot.span(y, w);
        // Output columns [s, e) are covered; flipped, they land on [w - e, w - s).
        let (a, b) = if flip { (w - e, w - s) } else { (s, e) };
        orow[..a].fill(zero);
        orow[b..].fill(zero);
        if s == e {
            continue;
        }
        let (ux, uy) = rot.map(s, y);
        let (mut u, mut v) = ((ux * FIX) as i64, (uy * FIX) as i64);
        let done = fast(&mut orow[a..b], (u, v), (du, dv), flip, src);
        u = u.wrapping_add((done as i64).wrapping_mul(du));
        v = v.wrapping_add((done as i64).wrapping_mul(dv));
        let mut sample = || {
            let (ix, iy) = ((u >> 32).clamp(0, wm) as usize, (v >> 32).clamp(0, hm) as usize);
            u = u.wrapping_add(du);
            v = v.wrapping_add(dv);
            f(src[iy.wrapping_mul(w).wrapping_add(ix)]) // clamped: cannot overflow
        };
        if flip {
            for o in orow[a..b - done].iter_mut().rev() {
                *o = sample();
            }
        } else {
            for o in &mut orow[a + done..b] {
                *o = sample();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::frame;
    use super::super::{AugmentConfig, AugmentParams, Normalize, augment_depth, augment_image};
    use super::*;
    use crate::rng::sample_rng;

    #[test]
    fn geometry_never_blends_depth() {
        let (h, w) = (32, 48);
        let (img, d) = frame(h, w);
        let cfg = AugmentConfig {
            rotate_p: 1.0,
            rotate_deg: 10.0,
            crop_p: 1.0,
            crop_scale: [0.5, 0.9],
            ..AugmentConfig::none()
        };
        for i in 0..20 {
            let p = AugmentParams::draw(&cfg, &mut sample_rng(0, 0, i), h, w);
            let mut od = vec![0u16; h * w];
            augment_depth(&d, h, w, h, w, &p, &mut od).unwrap();
            assert!(od.iter().all(|v| *v == 0 || d.contains(v)));
            let mut oi = vec![0f32; 3 * h * w];
            augment_image(&img, h, w, h, w, &p, Some(&Normalize::IMAGENET), &mut oi).unwrap();
            assert!(oi.iter().all(|v| v.is_finite()));
        }
        // A 90° rotation of a square frame is a pure permutation.
        let (img, d) = frame(8, 8);
        let mut p = AugmentParams::identity();
        p.angle = 90.0;
        let mut od = vec![0u16; 64];
        augment_depth(&d, 8, 8, 8, 8, &p, &mut od).unwrap();
        let mut a: Vec<u16> = od.clone();
        let mut b: Vec<u16> = d.clone();
        a.sort();
        b.sort();
        assert_eq!(a, b);
        let mut oi = vec![0f32; 3 * 64];
        augment_image(&img, 8, 8, 8, 8, &p, None, &mut oi).unwrap();
        // Content to the right of the centre moves up: output (x=4, y=3) comes from (x=3, y=3)... checked
        // against the inverse map directly.
        let rot = Rotation::new(90.0, 8, 8);
        let (sx, sy) = rot.source(2, 0).unwrap();
        assert_eq!(od[2], d[(sy as usize) * 8 + sx as usize]);
    }
}
