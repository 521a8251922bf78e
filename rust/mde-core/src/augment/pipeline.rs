//! The image and depth pipelines: the size checks, then the steps of the module docs in order.

use std::borrow::Cow;

use super::geometry::{crop_resize_rgb8, crop_resize_sparse, rotate_flip_into, rotate_flip_with};
use super::photometric::flip_colour_into;
#[cfg(target_arch = "x86_64")]
use super::simd_x86;
use super::warp::warp_rgb8;
use super::{AugmentParams, CropBox, Normalize};
use crate::error::{CoreError, Result};

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(CoreError::Invalid(format!(
            "{what} has {got} values, expected {want}"
        )));
    }
    Ok(())
}

/// Augment an interleaved RGB8 frame of `h`×`w` into `out`: planar (3, oh, ow) f32, values in
/// [0, 1], or normalised when `norm` is given.
#[allow(clippy::too_many_arguments)]
pub fn augment_image(
    src: &[u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    norm: Option<&Normalize>,
    out: &mut [f32],
) -> Result<()> {
    augment_image_with(src, h, w, oh, ow, p, norm, out, &mut Vec::new())
}

/// [`augment_image`] with a caller-owned scratch buffer for the geometric stage (reused across
/// calls, it spares a large allocation and its page faults per sample).
#[allow(clippy::too_many_arguments)]
pub fn augment_image_with(
    src: &[u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    norm: Option<&Normalize>,
    out: &mut [f32],
    scratch: &mut Vec<u8>,
) -> Result<()> {
    check_len("image", src.len(), h * w * 3)?;
    check_len("image output", out.len(), oh * ow * 3)?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(CoreError::Invalid("augment: sizes must be positive".into()));
    }
    let bx = p.crop.unwrap_or(CropBox::full(h, w));
    let geo: &[u8] = if bx.height <= oh && bx.width <= ow && (p.angle != 0.0 || bx != CropBox::full(oh, ow)) {
        // Crop-rescale (an upscale) and rotation folded into one bilinear pass.
        warp_rgb8(src, h, w, oh, ow, bx, p.angle, scratch);
        scratch
    } else {
        // Downscaling needs the antialiased resize first; then rotate the output if asked.
        match crop_resize_rgb8(src, h, w, oh, ow, bx)? {
            Cow::Borrowed(g) if p.angle == 0.0 => g,
            g if p.angle == 0.0 => {
                *scratch = g.into_owned();
                scratch
            }
            g => {
                warp_rgb8(&g, oh, ow, oh, ow, CropBox::full(oh, ow), p.angle, scratch);
                scratch
            }
        }
    };
    flip_colour_into(geo, oh, ow, p, norm, out);
    Ok(())
}

/// Apply the geometric part of `p` to a depth map (0 = invalid) of `h`×`w` into `out`
/// (`oh`×`ow`). Values are moved, never blended.
pub fn augment_depth<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [T],
) -> Result<()> {
    augment_depth_map(src, h, w, oh, ow, p, out, |v| v)
}

/// [`augment_depth`], writing `f(value)` (e.g. KITTI units → metres) straight into `out`.
#[allow(clippy::too_many_arguments)]
pub fn augment_depth_map<T: Copy + PartialOrd + Default + 'static, U: Copy>(
    src: &[T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [U],
    f: impl Fn(T) -> U,
) -> Result<()> {
    augment_depth_map_with(src, h, w, oh, ow, p, out, f, &mut Vec::new())
}

/// [`augment_depth_map`] with a caller-owned scratch buffer for the crop-rescale stage.
#[allow(clippy::too_many_arguments)]
pub fn augment_depth_map_with<T: Copy + PartialOrd + Default + 'static, U: Copy>(
    src: &[T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [U],
    f: impl Fn(T) -> U,
    scratch: &mut Vec<T>,
) -> Result<()> {
    let geo = depth_crop(src, h, w, oh, ow, p, out.len(), scratch)?;
    rotate_flip_into(geo, oh, ow, p.angle, p.flip, out, f);
    Ok(())
}

/// The size checks and step 1 (crop-rescale) of every depth path; `out_len` is the output's.
#[allow(clippy::too_many_arguments)]
fn depth_crop<'a, T: Copy + PartialOrd + Default + 'static>(
    src: &'a [T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out_len: usize,
    scratch: &'a mut Vec<T>,
) -> Result<&'a [T]> {
    check_len("depth", src.len(), h * w)?;
    check_len("depth output", out_len, oh * ow)?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(CoreError::Invalid("augment: sizes must be positive".into()));
    }
    crop_resize_sparse(src, h, w, oh, ow, p.crop.unwrap_or(CropBox::full(h, w)), scratch)
}

/// [`augment_depth_map_with`] for the loader's case, KITTI units (u16) to metres (f32, value /
/// 256), with an AVX2 kernel for the rotation where the CPU has one. Same values as
/// `augment_depth_map_with(.., |v| v as f32 / 256.0, ..)`: dividing by 256 is exact.
#[allow(clippy::too_many_arguments)]
pub fn augment_depth_metres_with(
    src: &[u16],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [f32],
    scratch: &mut Vec<u16>,
) -> Result<()> {
    depth_metres(src, h, w, oh, ow, p, out, scratch, true)
}

#[allow(clippy::too_many_arguments)]
fn depth_metres(
    src: &[u16],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [f32],
    scratch: &mut Vec<u16>,
    simd: bool,
) -> Result<()> {
    let geo = depth_crop(src, h, w, oh, ow, p, out.len(), scratch)?;
    let metres = |v: u16| v as f32 / 256.0;
    #[cfg(target_arch = "x86_64")]
    if simd
        && std::arch::is_x86_feature_detected!("avx2")
        && geo.len() >= 2
        && geo.len() <= i32::MAX as usize
        && geo.len() >= oh * ow
    {
        let fast = |dst: &mut [f32], uv, step, rev, src: &[u16]| {
            // SAFETY: AVX2 was detected; 2 ≤ src.len() ≤ i32::MAX and src.len() ≥ ow·oh were
            // checked (src is `geo`).
            unsafe { simd_x86::rotate_span_metres_avx2(src, ow, oh, dst, uv, step, rev) }
        };
        rotate_flip_with(geo, oh, ow, p.angle, p.flip, out, metres, fast);
        return Ok(());
    }
    let _ = simd;
    rotate_flip_into(geo, oh, ow, p.angle, p.flip, out, metres);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::AugmentConfig;
    use super::super::testing::frame;
    use super::*;
    use crate::rng::{below, sample_rng, unit};

    #[test]
    fn flip_keeps_alignment_and_depth_values() {
        let (h, w) = (16, 24);
        let (img, d) = frame(h, w);
        let mut p = AugmentParams::identity();
        p.flip = true;
        let mut oi = vec![0f32; 3 * h * w];
        let mut od = vec![0u16; h * w];
        augment_image(&img, h, w, h, w, &p, None, &mut oi).unwrap();
        augment_depth(&d, h, w, h, w, &p, &mut od).unwrap();
        for y in 0..h {
            for x in 0..w {
                assert_eq!(od[y * w + x], d[y * w + (w - 1 - x)]);
                assert_eq!(oi[y * w + x], img[(y * w + w - 1 - x) * 3] as f32 / 255.0);
            }
        }
    }

    #[test]
    fn metres_depth_path_equals_generic() {
        // The loader's u16 → metres path (AVX2 rotation where available) against the generic
        // one, for drawn student parameters (crops, rotations, flips) and odd sizes.
        let mut st = sample_rng(9, 0, 0);
        let cfg = AugmentConfig {
            rotate_deg: 10.0,
            ..AugmentConfig::student()
        };
        for (h, w) in [(1, 1), (1, 9), (2, 3), (5, 8), (17, 23), (64, 128), (37, 200)] {
            let src: Vec<u16> = (0..h * w)
                .map(|_| {
                    if unit(&mut st) < 0.4 {
                        1 + below(&mut st, 60000) as u16
                    } else {
                        0
                    }
                })
                .collect();
            for i in 0..40 {
                let p = AugmentParams::draw(&cfg, &mut sample_rng(9, 1, i), h, w);
                let mut want = vec![0f32; h * w];
                augment_depth_map_with(
                    &src,
                    h,
                    w,
                    h,
                    w,
                    &p,
                    &mut want,
                    |v: u16| v as f32 / 256.0,
                    &mut Vec::new(),
                )
                .unwrap();
                for simd in [true, false] {
                    let mut got = vec![-1f32; h * w];
                    depth_metres(&src, h, w, h, w, &p, &mut got, &mut Vec::new(), simd).unwrap();
                    assert_eq!(got, want, "{h}x{w} {p:?} simd {simd}");
                }
            }
        }
    }
}
