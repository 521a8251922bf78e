//! Photometric RandAugment (Cubuk et al. 2020, the input noise of Noisy Student): `N`
//! operations drawn per sample from the list below, each at the magnitude `M`, applied in the
//! order drawn to the 8-bit geometric result (after crop-rescale and rotation, before the flip
//! and the colour block). Only photometric operations: the geometric ones of RandAugment
//! (rotate, shear, translate) would have to move the depth target too, and mde's own crop,
//! rotation and flip already do that, so depth is untouched here.
//!
//! The magnitude is on the 0–30 scale of torchvision's `RandAugment` (31 bins), with its
//! ranges: at level `l = M/30`,
//!
//! | operation | argument |
//! |---|---|
//! | `autocontrast` | – (per channel, min..max stretched to 0..255) |
//! | `equalize` | – (per-channel histogram equalisation, PIL's algorithm) |
//! | `brightness`, `color`, `contrast`, `sharpness` | factor `1 ± 0.9·l` (sign drawn), PIL's enhancers |
//! | `posterize` | keep `8 − round(4·l)` bits |
//! | `solarize` | invert values `≥ 255·(1 − l)` |
//!
//! Noisy Student's TensorFlow code divides M by 10 instead, so its M = 27 (B7) extrapolates past
//! every operation's nominal maximum (enhancement factor 4.96, solarize and posterize
//! degenerate); here M = 30 is the strongest and every M is in range.
//!
//! Per operation the generator gives two draws, the operation (uniform over the 8) and a sign
//! (used by the four enhancers only), so the draws never depend on which operation came up.
//! Arithmetic: blends `clip(round(d + f·(x − d)), 0, 255)` in f32; grey is PIL's
//! `L = (299 r + 587 g + 114 b) / 1000`, rounded; everything else is integer.

use rand_pcg::Pcg64;

use crate::rng::{below, unit};

/// A photometric RandAugment operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RandOp {
    AutoContrast,
    Equalize,
    Brightness,
    Color,
    Contrast,
    Sharpness,
    Posterize,
    Solarize,
}

impl RandOp {
    /// The operations, in the order the drawn index selects them.
    pub const ALL: [RandOp; 8] = [
        RandOp::AutoContrast,
        RandOp::Equalize,
        RandOp::Brightness,
        RandOp::Color,
        RandOp::Contrast,
        RandOp::Sharpness,
        RandOp::Posterize,
        RandOp::Solarize,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RandOp::AutoContrast => "autocontrast",
            RandOp::Equalize => "equalize",
            RandOp::Brightness => "brightness",
            RandOp::Color => "color",
            RandOp::Contrast => "contrast",
            RandOp::Sharpness => "sharpness",
            RandOp::Posterize => "posterize",
            RandOp::Solarize => "solarize",
        }
    }
}

/// One drawn operation with its argument: the enhancement factor (brightness, color, contrast,
/// sharpness), the bits kept (posterize), the threshold (solarize), or 0 (autocontrast,
/// equalize).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandAugmentOp {
    pub op: RandOp,
    pub arg: f64,
}

/// The `n` operations of one sample at magnitude `m` (0–30).
pub(super) fn draw(rng: &mut Pcg64, n: u32, m: f64) -> Vec<RandAugmentOp> {
    let level = m / 30.0;
    (0..n)
        .map(|_| {
            let op = RandOp::ALL[below(rng, RandOp::ALL.len() as u64) as usize];
            let sign = if unit(rng) < 0.5 { 1.0 } else { -1.0 };
            let arg = match op {
                RandOp::AutoContrast | RandOp::Equalize => 0.0,
                RandOp::Brightness | RandOp::Color | RandOp::Contrast | RandOp::Sharpness => {
                    1.0 + sign * 0.9 * level
                }
                RandOp::Posterize => 8.0 - (4.0 * level).round(),
                RandOp::Solarize => 255.0 * (1.0 - level),
            };
            RandAugmentOp { op, arg }
        })
        .collect()
}

/// Apply `ops` in order to the interleaved RGB8 `img` of `h`×`w`.
pub(super) fn apply(img: &mut [u8], h: usize, w: usize, ops: &[RandAugmentOp]) {
    debug_assert_eq!(img.len(), h * w * 3);
    for o in ops {
        match o.op {
            RandOp::AutoContrast => {
                let luts: [[u8; 256]; 3] = std::array::from_fn(|c| autocontrast_lut(img, c));
                apply_luts(img, &luts);
            }
            RandOp::Equalize => {
                let luts: [[u8; 256]; 3] = std::array::from_fn(|c| equalize_lut(img, c));
                apply_luts(img, &luts);
            }
            RandOp::Brightness => {
                let lut = blend_lut(0.0, o.arg as f32);
                apply_luts(img, &[lut; 3]);
            }
            RandOp::Contrast => {
                let n = (h * w).max(1) as f64;
                let sum: u64 = img.chunks_exact(3).map(|p| grey(p) as u64).sum();
                let mean = (sum as f64 / n + 0.5).floor() as f32;
                let lut = blend_lut(mean, o.arg as f32);
                apply_luts(img, &[lut; 3]);
            }
            RandOp::Color => {
                let f = o.arg as f32;
                for p in img.chunks_exact_mut(3) {
                    let g = grey(p) as f32;
                    for v in p.iter_mut() {
                        *v = blend(g, *v, f);
                    }
                }
            }
            RandOp::Sharpness => sharpness(img, h, w, o.arg as f32),
            RandOp::Posterize => {
                let bits = o.arg as u32;
                let mask = if bits >= 8 { 0xFF } else { 0xFFu8 << (8 - bits) };
                let lut: [u8; 256] = std::array::from_fn(|v| v as u8 & mask);
                apply_luts(img, &[lut; 3]);
            }
            RandOp::Solarize => {
                let t = o.arg;
                let lut: [u8; 256] =
                    std::array::from_fn(|v| if v as f64 >= t { 255 - v as u8 } else { v as u8 });
                apply_luts(img, &[lut; 3]);
            }
        }
    }
}

/// PIL's greyscale: `(299 r + 587 g + 114 b) / 1000`, rounded.
#[inline]
fn grey(p: &[u8]) -> u32 {
    (299 * p[0] as u32 + 587 * p[1] as u32 + 114 * p[2] as u32 + 500) / 1000
}

/// `clip(round(d + f·(x − d)), 0, 255)`.
#[inline]
fn blend(d: f32, x: u8, f: f32) -> u8 {
    (d + f * (x as f32 - d)).round().clamp(0.0, 255.0) as u8
}

fn blend_lut(d: f32, f: f32) -> [u8; 256] {
    std::array::from_fn(|v| blend(d, v as u8, f))
}

fn apply_luts(img: &mut [u8], luts: &[[u8; 256]; 3]) {
    for p in img.chunks_exact_mut(3) {
        for (c, v) in p.iter_mut().enumerate() {
            *v = luts[c][*v as usize];
        }
    }
}

fn histogram(img: &[u8], c: usize) -> [u64; 256] {
    let mut hist = [0u64; 256];
    for p in img.chunks_exact(3) {
        hist[p[c] as usize] += 1;
    }
    hist
}

/// Channel `c`'s min..max stretched to 0..255 (rounded); unchanged when the channel is flat.
fn autocontrast_lut(img: &[u8], c: usize) -> [u8; 256] {
    let hist = histogram(img, c);
    let lo = hist.iter().position(|&n| n > 0).unwrap_or(0) as u32;
    let hi = hist.iter().rposition(|&n| n > 0).unwrap_or(255) as u32;
    std::array::from_fn(|v| {
        let v = v as u32;
        if hi <= lo {
            v as u8
        } else {
            let d = hi - lo;
            ((v.clamp(lo, hi) - lo) * 510 + d).div_euclid(2 * d).min(255) as u8
        }
    })
}

/// PIL's `ImageOps.equalize` table for channel `c`.
fn equalize_lut(img: &[u8], c: usize) -> [u8; 256] {
    let hist = histogram(img, c);
    let identity: [u8; 256] = std::array::from_fn(|v| v as u8);
    let nonzero: Vec<u64> = hist.iter().copied().filter(|&n| n > 0).collect();
    if nonzero.len() <= 1 {
        return identity;
    }
    let step = (nonzero.iter().sum::<u64>() - nonzero[nonzero.len() - 1]) / 255;
    if step == 0 {
        return identity;
    }
    let mut lut = [0u8; 256];
    let mut n = step / 2;
    for (o, count) in lut.iter_mut().zip(hist) {
        *o = (n / step).min(255) as u8;
        n += count;
    }
    lut
}

/// PIL's `ImageEnhance.Sharpness`: a blend with the SMOOTH-filtered image (3×3 kernel
/// `[1 1 1; 1 5 1; 1 1 1] / 13`, rounded), whose border pixels are the original ones.
fn sharpness(img: &mut [u8], h: usize, w: usize, f: f32) {
    if h < 3 || w < 3 {
        return; // all border: the degenerate image is the image, any blend is the identity
    }
    let src = img.to_vec();
    let at = |y: usize, x: usize, c: usize| src[(y * w + x) * 3 + c] as u32;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            for c in 0..3 {
                let mut s = 4 * at(y, x, c);
                for (dy, dx) in [
                    (0, 0),
                    (0, 1),
                    (0, 2),
                    (1, 0),
                    (1, 1),
                    (1, 2),
                    (2, 0),
                    (2, 1),
                    (2, 2),
                ] {
                    s += at(y + dy - 1, x + dx - 1, c);
                }
                let smooth = ((s + 6) / 13) as f32;
                img[(y * w + x) * 3 + c] = blend(smooth, src[(y * w + x) * 3 + c], f);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::sample_rng;

    fn image(h: usize, w: usize) -> Vec<u8> {
        (0..h * w * 3)
            .map(|i| ((i * 37 + i / 7) % 200 + 20) as u8)
            .collect()
    }

    #[test]
    fn operations_do_what_they_say() {
        let (h, w) = (24, 32); // large enough for equalize (PIL's step is ⌊pixels / 255⌋)
        let img = image(h, w);
        let run = |op: RandOp, arg: f64| {
            let mut x = img.clone();
            apply(&mut x, h, w, &[RandAugmentOp { op, arg }]);
            x
        };
        // Factor 1 is the identity for the four enhancers.
        for op in [
            RandOp::Brightness,
            RandOp::Color,
            RandOp::Contrast,
            RandOp::Sharpness,
        ] {
            assert_eq!(run(op, 1.0), img, "{op:?}");
            assert_ne!(run(op, 1.8), img, "{op:?}");
        }
        // Factor 0: black, grey, the mean grey.
        assert!(run(RandOp::Brightness, 0.0).iter().all(|&v| v == 0));
        let g = run(RandOp::Color, 0.0);
        assert!(g.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));
        let c = run(RandOp::Contrast, 0.0);
        assert!(c.iter().all(|&v| v == c[0]));
        // Posterize keeps the top bits; 8 bits is the identity.
        assert!(run(RandOp::Posterize, 4.0).iter().all(|&v| v & 0x0F == 0));
        assert_eq!(run(RandOp::Posterize, 8.0), img);
        // Solarize inverts at and above the threshold; 255.0 leaves [20, 220) alone.
        let s = run(RandOp::Solarize, 128.0);
        for (a, b) in s.iter().zip(&img) {
            assert_eq!(*a, if *b >= 128 { 255 - b } else { *b });
        }
        assert_eq!(run(RandOp::Solarize, 255.0), img);
        // Autocontrast stretches every channel to 0..255.
        let a = run(RandOp::AutoContrast, 0.0);
        for ch in 0..3 {
            let v: Vec<u8> = a.iter().skip(ch).step_by(3).copied().collect();
            assert_eq!((*v.iter().min().unwrap(), *v.iter().max().unwrap()), (0, 255));
        }
        // Equalize: a monotone table per channel whose output reaches the top of the range.
        let e = run(RandOp::Equalize, 0.0);
        for ch in 0..3 {
            let pairs: Vec<(u8, u8)> = img
                .iter()
                .zip(&e)
                .skip(ch)
                .step_by(3)
                .map(|(a, b)| (*a, *b))
                .collect();
            for &(a, ea) in &pairs {
                for &(b, eb) in &pairs {
                    assert!(a > b || ea <= eb, "not monotone: {a}->{ea}, {b}->{eb}");
                }
            }
        }
        assert!(*e.iter().max().unwrap() > 230);
    }

    #[test]
    fn draws_are_keyed_and_in_range() {
        let a = draw(&mut sample_rng(1, 2, 3), 4, 27.0);
        assert_eq!(a, draw(&mut sample_rng(1, 2, 3), 4, 27.0));
        assert_ne!(a, draw(&mut sample_rng(1, 3, 3), 4, 27.0));
        let mut seen = [false; 8];
        for i in 0..200 {
            for o in draw(&mut sample_rng(0, 0, i), 2, 27.0) {
                seen[RandOp::ALL.iter().position(|x| *x == o.op).unwrap()] = true;
                match o.op {
                    RandOp::Posterize => assert_eq!(o.arg, 4.0),
                    RandOp::Solarize => assert!((o.arg - 25.5).abs() < 1e-9),
                    RandOp::AutoContrast | RandOp::Equalize => assert_eq!(o.arg, 0.0),
                    _ => assert!(
                        (o.arg - 1.81).abs() < 1e-9 || (o.arg - 0.19).abs() < 1e-9,
                        "{o:?}"
                    ),
                }
            }
        }
        assert!(seen.iter().all(|s| *s));
        // Magnitude 0: the enhancers and posterize are identities, solarize inverts only 255.
        for o in draw(&mut sample_rng(0, 0, 0), 8, 0.0) {
            match o.op {
                RandOp::Posterize => assert_eq!(o.arg, 8.0),
                RandOp::Solarize => assert_eq!(o.arg, 255.0),
                RandOp::AutoContrast | RandOp::Equalize => {}
                _ => assert_eq!(o.arg, 1.0),
            }
        }
    }
}
