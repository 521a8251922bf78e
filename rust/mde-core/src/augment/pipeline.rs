//! The image and depth pipelines: the size checks, then the steps of the module docs in order.

use std::borrow::Cow;

use super::geometry::{crop_resize_rgb8, crop_resize_sparse, rotate_flip_into, rotate_flip_with};
use super::photometric::flip_colour_into;
use super::randaugment;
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
    let in_src = geometric_rgb8(src, h, w, oh, ow, p, scratch)?;
    if p.randaugment.is_empty() {
        flip_colour_into(if in_src { src } else { scratch }, oh, ow, p, norm, out);
        return Ok(());
    }
    if in_src {
        scratch.clear();
        scratch.extend_from_slice(src);
    }
    randaugment::apply(scratch, oh, ow, &p.randaugment);
    flip_colour_into(scratch, oh, ow, p, norm, out);
    Ok(())
}

/// Steps 1–2 for the image: the `oh`×`ow` geometric result lands in `scratch`, or, when the
/// geometry is the identity, is `src` itself (returns true then).
fn geometric_rgb8(
    src: &[u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    scratch: &mut Vec<u8>,
) -> Result<bool> {
    let bx = p.crop.unwrap_or(CropBox::full(h, w));
    if bx.height <= oh && bx.width <= ow && (p.angle != 0.0 || bx != CropBox::full(oh, ow)) {
        // Crop-rescale (an upscale) and rotation folded into one bilinear pass.
        warp_rgb8(src, h, w, oh, ow, bx, p.angle, scratch);
        return Ok(false);
    }
    // Downscaling needs the antialiased resize first; then rotate the output if asked.
    match crop_resize_rgb8(src, h, w, oh, ow, bx)? {
        Cow::Borrowed(_) if p.angle == 0.0 => Ok(true),
        g if p.angle == 0.0 => {
            *scratch = g.into_owned();
            Ok(false)
        }
        g => {
            warp_rgb8(&g, oh, ow, oh, ow, CropBox::full(oh, ow), p.angle, scratch);
            Ok(false)
        }
    }
}

/// Depth values that a crop's depth scaling ([`super::CropDepth::Scale`]) can multiply. Zero
/// (invalid) stays zero and a valid value stays valid.
pub trait ScaleDepth: Copy {
    fn scale_depth(self, s: f64) -> Self;
}

impl ScaleDepth for f32 {
    #[inline]
    fn scale_depth(self, s: f64) -> Self {
        self * s as f32
    }
}

impl ScaleDepth for f64 {
    #[inline]
    fn scale_depth(self, s: f64) -> Self {
        self * s
    }
}

impl ScaleDepth for u16 {
    /// KITTI units (1/256 m), rounded, at least 1 (a valid value never becomes invalid).
    #[inline]
    fn scale_depth(self, s: f64) -> Self {
        if self == 0 {
            0
        } else {
            (self as f64 * s).round().clamp(1.0, u16::MAX as f64) as u16
        }
    }
}

fn scale_all<U: ScaleDepth>(out: &mut [U], p: &AugmentParams) {
    if p.depth_scale != 1.0 {
        for v in out {
            *v = v.scale_depth(p.depth_scale);
        }
    }
}

/// Apply the geometric part of `p` to a depth map (0 = invalid) of `h`×`w` into `out`
/// (`oh`×`ow`). Values are moved, never blended; under a crop with `crop_depth = "scale"` they
/// are then multiplied by `p.depth_scale`.
pub fn augment_depth<T: Copy + PartialOrd + Default + ScaleDepth + 'static>(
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

/// [`augment_depth`], writing `f(value)` (e.g. KITTI units → metres) straight into `out`; the
/// depth scaling acts on `f(value)`.
#[allow(clippy::too_many_arguments)]
pub fn augment_depth_map<T: Copy + PartialOrd + Default + 'static, U: ScaleDepth>(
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
pub fn augment_depth_map_with<T: Copy + PartialOrd + Default + 'static, U: ScaleDepth>(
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
    scale_all(out, p);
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
/// `augment_depth_map_with(.., |v| v as f32 / 256.0, ..)`: dividing by 256 is exact, and the
/// depth scaling multiplies the metres in f32 on both paths.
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
        scale_all(out, p);
        return Ok(());
    }
    let _ = simd;
    rotate_flip_into(geo, oh, ow, p.angle, p.flip, out, metres);
    scale_all(out, p);
    Ok(())
}

/// One pixel of the packed depth-and-confidence map that [`augment_depth_confidence_with`]
/// reads: `depth << 8 | confidence`, 0 where depth is invalid, so the map's validity is the
/// depth's.
#[inline]
pub fn pack_depth_confidence(depth: u16, confidence: u8) -> u32 {
    if depth == 0 {
        0
    } else {
        (depth as u32) << 8 | confidence as u32
    }
}

/// A pseudo-label's depth and confidence through the same geometry, from the packed map of
/// the loader ([`pack_depth_confidence`]): depth into `depth` in
/// metres, scaled as [`augment_depth_metres_with`] scales it and equal to its output, the
/// confidence into `conf` as c / 255 (0 where depth is invalid). The confidence is never
/// scaled: `crop_depth = "scale"` changes what a depth means, not how sure the teacher was.
#[allow(clippy::too_many_arguments)]
pub fn augment_depth_confidence_with(
    packed: &[u32],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    depth: &mut [f32],
    conf: &mut [f32],
    scratch: &mut Vec<u32>,
) -> Result<()> {
    check_len("confidence output", conf.len(), oh * ow)?;
    let geo = depth_crop(packed, h, w, oh, ow, p, depth.len(), scratch)?;
    rotate_flip_into(geo, oh, ow, p.angle, p.flip, depth, |v| {
        (v >> 8) as u16 as f32 / 256.0
    });
    scale_all(depth, p);
    rotate_flip_into(geo, oh, ow, p.angle, p.flip, conf, |v| {
        if v == 0 { 0.0 } else { (v & 0xff) as f32 / 255.0 }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::testing::frame;
    use super::super::{AugmentConfig, CropDepth};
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

    /// `n` KITTI-unit depths, each valid (1..=60000) with probability `p_valid`.
    fn sparse_depth(st: &mut rand_pcg::Pcg64, n: usize, p_valid: f64) -> Vec<u16> {
        (0..n)
            .map(|_| {
                if unit(st) < p_valid {
                    1 + below(st, 60000) as u16
                } else {
                    0
                }
            })
            .collect()
    }

    #[test]
    fn metres_depth_path_equals_generic() {
        // The loader's u16 → metres path (AVX2 rotation where available) against the generic
        // one, for drawn student parameters (crops, rotations, flips, depth scaling) and odd sizes.
        let mut st = sample_rng(9, 0, 0);
        let sizes = [(1, 1), (1, 9), (2, 3), (5, 8), (17, 23), (64, 128), (37, 200)];
        let configs = [AugmentConfig::student(), AugmentConfig::student_strong()];
        for ((h, w), base) in sizes
            .into_iter()
            .flat_map(|s| configs.iter().map(move |c| (s, c)))
        {
            let cfg = AugmentConfig {
                rotate_deg: 10.0,
                ..base.clone()
            };
            let src = sparse_depth(&mut st, h * w, 0.4);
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

    #[test]
    fn packed_confidence_follows_depth_and_leaves_it_unchanged() {
        // Depth through the packed path equals the loader's depth path bit for bit (with
        // output resizes, crops, rotations, flips and depth scaling), and each output pixel's
        // confidence is its depth's source pixel's: here a function of the depth value.
        let conf_of = |d: u16| ((d as u32 * 7919 + 13) % 256) as u8;
        let mut st = sample_rng(11, 0, 0);
        let configs = [AugmentConfig::student(), AugmentConfig::student_strong()];
        for ((h, w, oh, ow), base) in [(5, 8, 5, 8), (17, 23, 12, 16), (37, 64, 40, 70)]
            .into_iter()
            .flat_map(|s| configs.iter().map(move |c| (s, c)))
        {
            let cfg = AugmentConfig {
                rotate_deg: 10.0,
                ..base.clone()
            };
            let depth = sparse_depth(&mut st, h * w, 0.5);
            let packed: Vec<u32> = depth
                .iter()
                .map(|&d| pack_depth_confidence(d, conf_of(d)))
                .collect();
            for i in 0..30 {
                let p = AugmentParams::draw(&cfg, &mut sample_rng(11, 1, i), h, w);
                let mut want = vec![0f32; oh * ow];
                augment_depth_metres_with(&depth, h, w, oh, ow, &p, &mut want, &mut Vec::new()).unwrap();
                let (mut got, mut conf) = (vec![-1f32; oh * ow], vec![-1f32; oh * ow]);
                augment_depth_confidence_with(
                    &packed,
                    h,
                    w,
                    oh,
                    ow,
                    &p,
                    &mut got,
                    &mut conf,
                    &mut Vec::new(),
                )
                .unwrap();
                assert_eq!(got, want, "{h}x{w} → {oh}x{ow} {p:?}");
                for (&d, &c) in got.iter().zip(&conf) {
                    if d == 0.0 {
                        assert_eq!(c, 0.0);
                    } else {
                        let units = (d as f64 / p.depth_scale * 256.0).round() as u16;
                        assert_eq!(c, conf_of(units) as f32 / 255.0, "{p:?}");
                    }
                }
            }
        }
    }

    /// A fronto-parallel square of `side` pixels at depth `z` metres, centred in an `h`×`w`
    /// frame whose background is a farther plane (dark, at 3·z): image and KITTI-unit depth.
    fn square_scene(h: usize, w: usize, side: usize, z: f64) -> (Vec<u8>, Vec<u16>) {
        let mut img = vec![30u8; h * w * 3];
        let mut d = vec![(3.0 * z * 256.0) as u16; h * w];
        let (t, l) = ((h - side) / 2, (w - side) / 2);
        for y in t..t + side {
            for x in l..l + side {
                img[(y * w + x) * 3..(y * w + x) * 3 + 3].fill(220);
                d[y * w + x] = (z * 256.0).round() as u16;
            }
        }
        (img, d)
    }

    /// The square's apparent side (√ of its bright area, in output pixels) and its depth (the
    /// median output depth over those pixels).
    fn measure(img: &[f32], depth: &[f32], plane: usize) -> (f64, f64) {
        let mut zs: Vec<f32> = (0..plane).filter(|&i| img[i] > 0.5).map(|i| depth[i]).collect();
        zs.sort_by(f32::total_cmp);
        ((zs.len() as f64).sqrt(), zs[zs.len() / 2] as f64)
    }

    #[test]
    fn crop_and_stretch_keeps_metric_depth_with_scaling() {
        // The pinhole relation: apparent size a = f·S/Z, so a·Z = f·S is fixed for an object
        // and a camera. A crop of side scale s stretched to the frame makes the square look 1/s
        // times larger; with crop_depth "scale" its depth becomes s·Z and a·Z stays f·S,
        // with "keep" a·Z grows by 1/s.
        let (h, w, side, z) = (200, 400, 60, 20.0);
        let (img, d) = square_scene(h, w, side, z);
        let before = side as f64 * z;
        for s in [0.6, 0.75, 0.9] {
            for (mode, consistent) in [(CropDepth::Scale, true), (CropDepth::Keep, false)] {
                let cfg = AugmentConfig {
                    crop_p: 1.0,
                    crop_scale: [s, s],
                    crop_depth: mode,
                    ..AugmentConfig::none()
                };
                for i in 0..5 {
                    let p = AugmentParams::draw(&cfg, &mut sample_rng(3, 0, i), h, w);
                    let (mut oi, mut od) = (vec![0f32; 3 * h * w], vec![0f32; h * w]);
                    augment_image(&img, h, w, h, w, &p, None, &mut oi).unwrap();
                    augment_depth_metres_with(&d, h, w, h, w, &p, &mut od, &mut Vec::new()).unwrap();
                    let (a, zd) = measure(&oi, &od, h * w);
                    let ratio = a * zd / before;
                    assert!(
                        (a * s / side as f64 - 1.0).abs() < 0.02,
                        "s {s}: apparent side {a}"
                    );
                    if consistent {
                        assert!((ratio - 1.0).abs() < 0.02, "s {s} {mode:?}: a·Z ratio {ratio}");
                    } else {
                        assert!(
                            (ratio * s - 1.0).abs() < 0.02,
                            "s {s} {mode:?}: a·Z ratio {ratio}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn randaugment_changes_the_image_only() {
        let (h, w) = (24, 40);
        let (img, d) = frame(h, w);
        let off = AugmentConfig::student();
        let on = AugmentConfig {
            randaugment_n: 2,
            randaugment_m: 27.0,
            ..off.clone()
        };
        let run = |cfg: &AugmentConfig, seed: u64, epoch: u64, i: u64| {
            let p = AugmentParams::draw(cfg, &mut sample_rng(seed, epoch, i), h, w);
            let (mut oi, mut od) = (vec![0f32; 3 * h * w], vec![0u16; h * w]);
            augment_image(&img, h, w, h, w, &p, Some(&Normalize::IMAGENET), &mut oi).unwrap();
            augment_depth(&d, h, w, h, w, &p, &mut od).unwrap();
            (oi, od)
        };
        let mut changed = 0;
        for i in 0..40 {
            let (ai, ad) = run(&off, 5, 1, i);
            let (bi, bd) = run(&on, 5, 1, i);
            assert_eq!(ad, bd, "RandAugment must not touch depth");
            changed += (ai != bi) as usize;
            assert_eq!(
                run(&on, 5, 1, i),
                (bi, bd),
                "deterministic in (seed, epoch, index)"
            );
        }
        // An operation can be an identity on a given image (e.g. equalize twice), rarely both.
        assert!(changed >= 36, "{changed} of 40 images changed");
        assert_ne!(run(&on, 5, 1, 0).0, run(&on, 5, 2, 0).0);
    }
}
