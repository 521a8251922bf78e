//! Per-sample augmentation (SPEC §1.6 input noise), deterministic given `(seed, epoch, index)`.
//!
//! The parameters of one sample are drawn from a PCG-64 generator seeded from
//! `(seed, epoch, index)` ([`sample_rng`]), always in the same order and always all of them, so
//! a parameter never depends on thread scheduling, world size or which other operations are
//! switched on. They are then applied in a fixed order:
//!
//! 1. **crop-rescale** (or a plain resize when the output size differs from the stored size):
//!    an integer box of side scale `s` of the frame, resized back to the output size, bilinear
//!    for the image (antialiased when it shrinks) and sparse-aware nearest for depth (bit-identical
//!    to [`crate::resize::resize_sparse`]);
//! 2. **rotation** by `angle` degrees about the output centre (counter-clockwise for a positive
//!    angle): bilinear for the image, nearest for depth; pixels whose source falls outside the
//!    frame become black / invalid (0) depth;
//! 3. **horizontal flip** of image and depth together;
//! 4. **photometric** (the "colour" block, all-or-nothing with probability `color_p`), on
//!    values in [0, 1]: `x ← clip(x^gamma · brightness · gain[c], 0, 1)` per channel (computed in
//!    f64 on the 256 possible inputs, then rounded to f32), then optionally
//!    `x ← clip(grey + saturation·(x − grey), 0, 1)` with `grey = 0.299 r + 0.587 g + 0.114 b` (f32);
//! 5. optional normalisation `(x − mean[c]) · (1 / std[c])` in f32 (the loader's, not the
//!    augmentation's; a multiply, not a division per value: within one ulp of the quotient).
//!
//! Geometric operations move image and depth identically and never blend depth values: every
//! output depth is a source depth or 0.

use std::borrow::Cow;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use rand_core::Rng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};

/// Which augmentations run and with which ranges. Ranges are `[lo, hi]`, drawn uniformly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Probability of a horizontal flip.
    pub hflip_p: f64,
    /// Probability that the photometric block (gamma, brightness, gain, saturation) is applied.
    pub color_p: f64,
    pub gamma: [f64; 2],
    pub brightness: [f64; 2],
    /// Per-channel colour gain, one independent draw per channel.
    pub gain: [f64; 2],
    /// Saturation factor (1 = unchanged, 0 = grey).
    pub saturation: [f64; 2],
    /// Probability of a random crop-rescale.
    pub crop_p: f64,
    /// Side scale of the crop box relative to the frame, `0 < lo ≤ hi ≤ 1`.
    pub crop_scale: [f64; 2],
    /// Probability of a rotation.
    pub rotate_p: f64,
    /// Largest rotation in degrees; the angle is uniform in `[-rotate_deg, rotate_deg]`.
    pub rotate_deg: f64,
}

impl AugmentConfig {
    /// No augmentation at all (evaluation, pseudo-labelling, the plain teacher).
    pub fn none() -> Self {
        Self {
            hflip_p: 0.0,
            color_p: 0.0,
            gamma: [1.0, 1.0],
            brightness: [1.0, 1.0],
            gain: [1.0, 1.0],
            saturation: [1.0, 1.0],
            crop_p: 0.0,
            crop_scale: [1.0, 1.0],
            rotate_p: 0.0,
            rotate_deg: 0.0,
        }
    }

    /// SPEC §1.6 default (BTS KITTI): h-flip p 0.5; with p 0.5 gamma, brightness and per-channel
    /// gain each U(0.9, 1.1), clip [0, 1]; rotation U(−1°, 1°) on every sample.
    pub fn default_preset() -> Self {
        Self {
            hflip_p: 0.5,
            color_p: 0.5,
            gamma: [0.9, 1.1],
            brightness: [0.9, 1.1],
            gain: [0.9, 1.1],
            rotate_p: 1.0,
            rotate_deg: 1.0,
            ..Self::none()
        }
    }

    /// Stronger input noise for noisy students [decision]: the default plus crop-rescale with
    /// scale U(0.8, 1) on half the samples, brightness, gain and saturation U(0.8, 1.2), and
    /// rotation U(−2.5°, 2.5°).
    pub fn student() -> Self {
        Self {
            brightness: [0.8, 1.2],
            gain: [0.8, 1.2],
            saturation: [0.8, 1.2],
            crop_p: 0.5,
            crop_scale: [0.8, 1.0],
            rotate_deg: 2.5,
            ..Self::default_preset()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "none" => Some(Self::none()),
            "default" => Some(Self::default_preset()),
            "student" => Some(Self::student()),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 3] = ["none", "default", "student"];

    /// Parse a JSON object. An optional `"preset"` key names the base configuration (default
    /// `"none"`); the other keys override it. Unknown keys are errors.
    pub fn from_json(s: &str) -> Result<Self> {
        let bad = |m: String| CoreError::Invalid(format!("augmentation config: {m}"));
        let mut v: serde_json::Value = serde_json::from_str(s).map_err(|e| bad(e.to_string()))?;
        let obj = v.as_object_mut().ok_or_else(|| bad("must be an object".into()))?;
        let base = match obj.remove("preset") {
            None => Self::none(),
            Some(serde_json::Value::String(p)) => Self::preset(&p).ok_or_else(|| {
                bad(format!(
                    "unknown preset {p:?} (expected one of {:?})",
                    Self::PRESETS
                ))
            })?,
            Some(other) => return Err(bad(format!("preset must be a string, got {other}"))),
        };
        let mut merged = serde_json::to_value(&base).expect("config serialises");
        let m = merged.as_object_mut().expect("config is an object");
        for (k, val) in obj.iter() {
            if !m.contains_key(k) {
                return Err(bad(format!(
                    "unknown key {k:?} (expected one of {:?})",
                    m.keys().collect::<Vec<_>>()
                )));
            }
            m.insert(k.clone(), val.clone());
        }
        let cfg: Self = serde_json::from_value(merged).map_err(|e| bad(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(CoreError::Invalid(format!("augmentation config: {m}")));
        for (n, p) in [
            ("hflip_p", self.hflip_p),
            ("color_p", self.color_p),
            ("crop_p", self.crop_p),
            ("rotate_p", self.rotate_p),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(format!("{n} = {p} must be in [0, 1]"));
            }
        }
        for (n, [lo, hi], min) in [
            ("gamma", self.gamma, f64::MIN_POSITIVE),
            ("brightness", self.brightness, 0.0),
            ("gain", self.gain, 0.0),
            ("saturation", self.saturation, 0.0),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi && lo >= min) {
                return bad(format!(
                    "{n} = [{lo}, {hi}] must be finite, ordered and non-negative (gamma positive)"
                ));
            }
        }
        let [lo, hi] = self.crop_scale;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return bad(format!(
                "crop_scale = [{lo}, {hi}] must satisfy 0 < lo <= hi <= 1"
            ));
        }
        if !(0.0..=45.0).contains(&self.rotate_deg) {
            return bad(format!("rotate_deg = {} must be in [0, 45]", self.rotate_deg));
        }
        Ok(())
    }
}

/// An integer box in stored-frame pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

/// The parameters actually applied to one sample (identity values for switched-off operations).
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentParams {
    pub flip: bool,
    /// Whether the photometric block was applied; when false the values below are 1.
    pub color: bool,
    pub gamma: f64,
    pub brightness: f64,
    pub gain: [f64; 3],
    pub saturation: f64,
    /// The crop box, when a crop-rescale was drawn.
    pub crop: Option<CropBox>,
    /// The drawn side scale of the crop (1 when no crop).
    pub crop_scale: f64,
    /// Rotation in degrees (0 when no rotation).
    pub angle: f64,
}

impl AugmentParams {
    pub fn identity() -> Self {
        Self {
            flip: false,
            color: false,
            gamma: 1.0,
            brightness: 1.0,
            gain: [1.0; 3],
            saturation: 1.0,
            crop: None,
            crop_scale: 1.0,
            angle: 0.0,
        }
    }

    /// Draw the parameters for a frame of `height`×`width` stored pixels. Always consumes the
    /// same number of draws in the same order (documented in docs/loader.md).
    pub fn draw(cfg: &AugmentConfig, rng: &mut Pcg64, height: usize, width: usize) -> Self {
        let u_flip = unit(rng);
        let u_color = unit(rng);
        let gamma = range(rng, cfg.gamma);
        let brightness = range(rng, cfg.brightness);
        let gain = [range(rng, cfg.gain), range(rng, cfg.gain), range(rng, cfg.gain)];
        let saturation = range(rng, cfg.saturation);
        let u_crop = unit(rng);
        let scale = range(rng, cfg.crop_scale);
        let u_top = unit(rng);
        let u_left = unit(rng);
        let u_rot = unit(rng);
        let angle = range(rng, [-cfg.rotate_deg, cfg.rotate_deg]);

        let mut p = Self::identity();
        p.flip = u_flip < cfg.hflip_p;
        if u_color < cfg.color_p {
            p.color = true;
            p.gamma = gamma;
            p.brightness = brightness;
            p.gain = gain;
            p.saturation = saturation;
        }
        if u_crop < cfg.crop_p && height > 0 && width > 0 {
            let ch = ((scale * height as f64).round() as usize).clamp(1, height);
            let cw = ((scale * width as f64).round() as usize).clamp(1, width);
            let top = ((u_top * (height - ch + 1) as f64) as usize).min(height - ch);
            let left = ((u_left * (width - cw + 1) as f64) as usize).min(width - cw);
            p.crop = Some(CropBox {
                top,
                left,
                height: ch,
                width: cw,
            });
            p.crop_scale = scale;
        }
        if u_rot < cfg.rotate_p {
            p.angle = angle;
        }
        p
    }
}

/// SplitMix64's finaliser: a bijective 64-bit mixer.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A PCG-64 generator for `(seed, epoch, index)` in the domain `stream` (0 = per-sample
/// augmentation; the loader uses other streams for its permutations).
pub fn keyed_rng(seed: u64, epoch: u64, index: u64, stream: u64) -> Pcg64 {
    let a = mix64(seed ^ 0x243F_6A88_85A3_08D3);
    let b = mix64(a ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let c = mix64(b ^ mix64(index ^ 0x1319_8A2E_0370_7344));
    let s = mix64(stream ^ 0xA409_3822_299F_31D0);
    Pcg64::new(
        ((b as u128) << 64) | c as u128,
        ((s as u128) << 64) | 0x5851_F42D_4C95_7F2D,
    )
}

/// The generator of one sample's augmentation parameters.
pub fn sample_rng(seed: u64, epoch: u64, index: u64) -> Pcg64 {
    keyed_rng(seed, epoch, index, 0)
}

/// Uniform in [0, 1) with 53 random bits.
#[inline]
pub fn unit(rng: &mut Pcg64) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[inline]
fn range(rng: &mut Pcg64, [lo, hi]: [f64; 2]) -> f64 {
    lo + (hi - lo) * unit(rng)
}

/// Uniform integer in [0, n) (multiply-shift; the bias is below 2⁻⁶⁴·n).
#[inline]
pub fn below(rng: &mut Pcg64, n: u64) -> u64 {
    ((rng.next_u64() as u128 * n as u128) >> 64) as u64
}

/// Per-channel normalisation applied after augmentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Normalize {
    pub const IMAGENET: Self = Self {
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
    };
}

/// The photometric lookup table of channel `c`: input byte → value in [0, 1].
pub fn color_lut(p: &AugmentParams, c: usize) -> [f32; 256] {
    let mut lut = [0f32; 256];
    for (v, o) in lut.iter_mut().enumerate() {
        let x = v as f64 / 255.0;
        *o = (x.powf(p.gamma) * p.brightness * p.gain[c]).clamp(0.0, 1.0) as f32;
    }
    lut
}

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(CoreError::Invalid(format!(
            "{what} has {got} values, expected {want}"
        )));
    }
    Ok(())
}

fn full_box(h: usize, w: usize) -> CropBox {
    CropBox {
        top: 0,
        left: 0,
        height: h,
        width: w,
    }
}

/// Step 1 for the image: crop box (or the whole frame) resized to the output size.
fn crop_resize_rgb8<'a>(
    src: &'a [u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
) -> Result<Cow<'a, [u8]>> {
    if b == full_box(h, w) && (oh, ow) == (h, w) {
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
    let img = ImageRef::new(w as u32, h as u32, src, PixelType::U8x3)
        .map_err(|e| CoreError::Invalid(format!("augment: image buffer: {e}")))?;
    let mut dst = Image::new(ow as u32, oh as u32, PixelType::U8x3);
    let opts = ResizeOptions::new()
        .resize_alg(ResizeAlg::Convolution(FilterType::Bilinear))
        .crop(b.left as f64, b.top as f64, b.width as f64, b.height as f64);
    Resizer::new()
        .resize(&img, &mut dst, &opts)
        .map_err(|e| CoreError::Invalid(format!("augment: resize: {e}")))?;
    Ok(Cow::Owned(dst.into_vec()))
}

/// Step 1 for depth: the crop box resized with sparse-aware nearest. Bit-identical to
/// [`crate::resize::resize_sparse`] (`Nearest`) applied to the cropped map — the same footprints,
/// the same f64 distances, the same row-major tie-break — but with the per-axis footprints and
/// squared distances computed once instead of per pixel, and no copy of the crop.
fn sparse_nearest<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    w: usize,
    b: CropBox,
    ow: usize,
    oh: usize,
    out: &mut Vec<T>,
) {
    sparse_nearest_with(src, w, b, ow, oh, out, true)
}

/// [`sparse_nearest`]; `simd` = false keeps to the scalar loops (for the equality test).
fn sparse_nearest_with<T: Copy + PartialOrd + Default + 'static>(
    src: &[T],
    w: usize,
    b: CropBox,
    ow: usize,
    oh: usize,
    out: &mut Vec<T>,
    simd: bool,
) {
    // For each target index along an axis: its footprint (crop-local) and the squared distance
    // of every footprint pixel centre to the target centre.
    fn axis(src: usize, dst: usize) -> (Vec<(usize, usize)>, Vec<Vec<f64>>) {
        let s = src as f64 / dst as f64;
        let mut spans = Vec::with_capacity(dst);
        let mut d2 = Vec::with_capacity(dst);
        for i in 0..dst {
            let a = (((i as f64) * s).floor() as usize).min(src - 1);
            let e = ((((i + 1) as f64) * s).ceil() as usize).clamp(a + 1, src);
            let c = (i as f64 + 0.5) * s;
            spans.push((a, e));
            d2.push(
                (a..e)
                    .map(|k| {
                        let d = k as f64 + 0.5 - c;
                        d * d
                    })
                    .collect(),
            );
        }
        (spans, d2)
    }
    let (cols, cd2) = axis(b.width, ow);
    let (rows, rd2) = axis(b.height, oh);
    let zero = T::default();
    // Both loops below write every output value: no clearing pass.
    out.resize(ow * oh, zero);
    if cols.iter().chain(&rows).all(|(a, e)| e - a <= 2) {
        // Upscaling: at most 2×2 candidates, visited in row-major order as resize_sparse does.
        let c0: Vec<usize> = cols.iter().map(|c| c.0).collect();
        let dxa: Vec<f64> = cd2.iter().map(|d| d[0]).collect();
        let dxb: Vec<f64> = cd2.iter().map(|d| *d.get(1).unwrap_or(&f64::INFINITY)).collect();
        // Branch-free: an absent candidate reads a valid index but has distance ∞, which never
        // beats the running key (∞ < ∞ is false), so the selects below reproduce the visit order.
        let cb: Vec<usize> = cols.iter().map(|c| (c.0 + 1).min(b.width - 1)).collect();
        // The AVX2 kernel (u16 maps) reads each candidate pair as one 32-bit word, so it stops
        // before the first column whose right neighbour would lie past the crop row.
        #[cfg(target_arch = "x86_64")]
        let avx2 = (simd
            && std::any::TypeId::of::<T>() == std::any::TypeId::of::<u16>()
            && b.width <= i32::MAX as usize
            && std::arch::is_x86_feature_detected!("avx2"))
        .then(|| {
            let lim = c0.iter().take_while(|&&c| c + 1 < b.width).count();
            (c0[..lim].iter().map(|&c| c as i32).collect::<Vec<i32>>(), lim)
        });
        #[cfg(not(target_arch = "x86_64"))]
        let _ = simd;
        for (i, orow) in out.chunks_exact_mut(ow).enumerate() {
            let (r0, r1) = rows[i];
            let row0 = &src[(b.top + r0) * w + b.left..][..b.width];
            let row1 = if r1 - r0 == 2 {
                &src[(b.top + r0 + 1) * w + b.left..][..b.width]
            } else {
                row0
            };
            let (dya, dyb) = (rd2[i][0], *rd2[i].get(1).unwrap_or(&f64::INFINITY));
            #[allow(unused_mut)]
            let mut done = 0;
            #[cfg(target_arch = "x86_64")]
            if let Some((ca, lim)) = &avx2 {
                // SAFETY: T is u16 (checked above), so these casts only restate the types; AVX2
                // was detected at run time.
                unsafe {
                    let cast = |r: &[T]| std::slice::from_raw_parts(r.as_ptr() as *const u16, r.len());
                    let o16 = std::slice::from_raw_parts_mut(orow.as_mut_ptr() as *mut u16, orow.len());
                    done = x86::nearest_2x2_u16_avx2(
                        (cast(row0), cast(row1)),
                        ca,
                        (&dxa[..*lim], &dxb[..*lim]),
                        (dya, dyb),
                        o16,
                    );
                }
            }
            for (j, o) in orow.iter_mut().enumerate().skip(done) {
                let (ca, cb) = (c0[j], cb[j]);
                let (dxa, dxb) = (dxa[j], dxb[j]);
                let mut best = zero;
                let mut key = f64::INFINITY;
                // Validity first, then strictly nearer, in resize_sparse's row-major order.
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
        return;
    }
    for (i, orow) in out.chunks_exact_mut(ow).enumerate() {
        let (r0, r1) = rows[i];
        for (j, o) in orow.iter_mut().enumerate() {
            let (c0, c1) = cols[j];
            let mut best = zero;
            let mut best_key = f64::INFINITY;
            for (r, dy2) in (r0..r1).zip(&rd2[i]) {
                let base = (b.top + r) * w + b.left;
                for (v, dx2) in src[base + c0..base + c1].iter().zip(&cd2[j]) {
                    // Invalid (0, or NaN for floats) pixels never win.
                    let d2 = dx2 + dy2;
                    if *v > zero && d2 < best_key {
                        best_key = d2;
                        best = *v;
                    }
                }
            }
            *o = best;
        }
    }
}

fn crop_resize_sparse<'a, T: Copy + PartialOrd + Default + 'static>(
    src: &'a [T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
    scratch: &'a mut Vec<T>,
) -> &'a [T] {
    if b == full_box(h, w) && (oh, ow) == (h, w) {
        return src;
    }
    if (b.height, b.width) == (oh, ow) {
        scratch.clear();
        for r in b.top..b.top + b.height {
            scratch.extend_from_slice(&src[r * w + b.left..r * w + b.left + b.width]);
        }
        return scratch;
    }
    sparse_nearest(src, w, b, ow, oh, scratch);
    scratch
}

/// The inverse rotation map shared by image and depth: output pixel centre → source point, or
/// `None` when that point lies outside the frame.
#[derive(Clone, Copy)]
struct Rotation {
    sin: f64,
    cos: f64,
    cx: f64,
    cy: f64,
    w: f64,
    h: f64,
}

impl Rotation {
    fn new(angle_deg: f64, h: usize, w: usize) -> Self {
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
    fn map(&self, x: usize, y: usize) -> (f64, f64) {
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
    fn span(&self, y: usize, ow: usize) -> (usize, usize) {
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

/// 32.32 fixed point for stepping source coordinates along an output row.
const FIX: f64 = 4294967296.0;
const WBITS: u32 = 11;
const WONE: u32 = 1 << WBITS;

/// Bilinear blend of four taps with 11-bit weights, rounded (wrapping ops: no overflow is
/// possible, 255·2¹¹·2¹¹ < 2³², and dev builds would otherwise check every step).
#[inline(always)]
fn bilerp(p00: u8, p01: u8, p10: u8, p11: u8, wx: u32, wy: u32) -> u8 {
    let l = |a: u8, b: u8| {
        (a as u32)
            .wrapping_mul(WONE - wx)
            .wrapping_add((b as u32).wrapping_mul(wx))
    };
    let (top, bot) = (l(p00, p01), l(p10, p11));
    let val = top.wrapping_mul(WONE - wy).wrapping_add(bot.wrapping_mul(wy));
    (val.wrapping_add(1 << (2 * WBITS - 1)) >> (2 * WBITS)) as u8
}

/// Steps 1–2 in one pass for the image: output pixel → rotation about the output centre →
/// crop box scaled onto the output → bilinear sample of the source (edge-clamped taps, 11-bit
/// weights), black where the rotation uncovers the frame. Used when the crop box is not larger
/// than the output (an upscale, i.e. plain bilinear interpolation), so no antialiasing is lost.
#[allow(clippy::too_many_arguments)]
fn warp_rgb8(
    src: &[u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
    angle: f64,
    out: &mut Vec<u8>,
) {
    let rot = Rotation::new(angle, oh, ow);
    let (kx, ky) = (b.width as f64 / ow as f64, b.height as f64 / oh as f64);
    // Source sample position (pixel-centre convention) + 1, so that it is always positive.
    let (ox, oy) = (b.left as f64 + 0.5, b.top as f64 + 0.5);
    let (du, dv) = ((kx * rot.cos * FIX) as i64, (ky * rot.sin * FIX) as i64);
    // No clearing pass: each row's uncovered ends are zeroed below and the rest is written.
    out.resize(oh * ow * 3, 0);
    #[cfg(target_arch = "x86_64")]
    let (avx2, sse41) = (
        std::arch::is_x86_feature_detected!("avx2"),
        std::arch::is_x86_feature_detected!("sse4.1"),
    );
    for y in 0..oh {
        let (s, e) = rot.span(y, ow);
        let row = &mut out[y * ow * 3..(y + 1) * ow * 3];
        row[..s * 3].fill(0);
        row[e.max(s) * 3..].fill(0);
        if s == e {
            continue;
        }
        let (ux, uy) = rot.map(s, y);
        let u = ((ox + ux * kx) * FIX) as i64;
        let v = ((oy + uy * ky) * FIX) as i64;
        let span = &mut out[(y * ow + s) * 3..(y * ow + e) * 3];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: AVX2 was detected at run time.
            unsafe { x86::warp_span_avx2(src, w, h, span, (u, v), (du, dv)) };
            continue;
        }
        #[cfg(target_arch = "x86_64")]
        if sse41 {
            // SAFETY: SSE4.1 was detected at run time.
            unsafe { x86::warp_span_sse41(src, w, h, span, (u, v), (du, dv)) };
            continue;
        }
        warp_span(src, w, h, span, (u, v), (du, dv));
    }
}

/// Bilinear sample position `(u, v)` (32.32 fixed point, +1) → top-left tap `(xi, yi)` (may lie
/// outside the frame) and the 11-bit weights `(wx, wy)`.
#[inline(always)]
fn split(u: i64, v: i64) -> (i64, i64, u32, u32) {
    (
        (u >> 32) - 1,
        (v >> 32) - 1,
        ((u >> (32 - WBITS)) as u32) & (WONE - 1),
        ((v >> (32 - WBITS)) as u32) & (WONE - 1),
    )
}

/// The byte offset of the top-left tap when all four taps lie inside the `w`×`h` frame.
/// (Index arithmetic cannot overflow then: it stays inside the source frame.)
#[inline(always)]
fn interior(xi: i64, yi: i64, w: usize, h: usize) -> Option<usize> {
    (xi >= 0 && xi < w as i64 - 1 && yi >= 0 && yi < h as i64 - 1).then(|| {
        (yi as usize)
            .wrapping_mul(w)
            .wrapping_add(xi as usize)
            .wrapping_mul(3)
    })
}

/// The taps of bilinear sample `(u, v)` clamped to the frame: `(x0, x1, y0, y1, wx, wy)`.
#[inline(always)]
fn taps(w: usize, h: usize, u: i64, v: i64) -> (usize, usize, usize, usize, u32, u32) {
    let (xi, yi, wx, wy) = split(u, v);
    let (wm, hm) = (w as i64 - 1, h as i64 - 1);
    (
        xi.clamp(0, wm) as usize,
        (xi + 1).clamp(0, wm) as usize,
        yi.clamp(0, hm) as usize,
        (yi + 1).clamp(0, hm) as usize,
        wx,
        wy,
    )
}

/// One edge-clamped bilinear RGB sample into `px`.
#[inline(always)]
fn sample_clamped(src: &[u8], w: usize, h: usize, u: i64, v: i64, px: &mut [u8]) {
    let (xa, xb, ya, yb, wx, wy) = taps(w, h, u, v);
    let g = |y: usize, x: usize, k: usize| src[(y * w + x) * 3 + k];
    for k in 0..3 {
        px[k] = bilerp(g(ya, xa, k), g(ya, xb, k), g(yb, xa, k), g(yb, xb, k), wx, wy);
    }
}

/// The output pixels of one row span, source position `(u, v)` stepping by `(du, dv)`.
fn warp_span(
    src: &[u8],
    w: usize,
    h: usize,
    out: &mut [u8],
    (mut u, mut v): (i64, i64),
    (du, dv): (i64, i64),
) {
    let w3 = w * 3;
    for px in out.chunks_exact_mut(3) {
        let (xi, yi, wx, wy) = split(u, v);
        if let Some(i) = interior(xi, yi, w, h) {
            // The four taps are two 2-pixel runs.
            let (r0, r1) = (&src[i..i + 6], &src[i + w3..i + w3 + 6]);
            for k in 0..3 {
                px[k] = bilerp(r0[k], r0[k + 3], r1[k], r1[k + 3], wx, wy);
            }
        } else {
            sample_clamped(src, w, h, u, v, px);
        }
        u = u.wrapping_add(du);
        v = v.wrapping_add(dv);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{WBITS, WONE, interior, sample_clamped, split};
    use std::arch::x86_64::*;

    /// The 2×2 loop of [`super::sparse_nearest`] for u16 maps, four output pixels at a time:
    /// the same f64 sums, the same strict comparisons in the same row-major order, so the
    /// same result. Candidate pairs `(row[c], row[c + 1])` come in as one 32-bit gather per
    /// source row. Returns how many leading outputs it wrote (a multiple of 4, ≤ `ca.len()`);
    /// the caller finishes the row.
    ///
    /// # Safety
    /// The CPU must support AVX2; `ca[j] + 1 < row.len()` for both rows and every `j`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn nearest_2x2_u16_avx2(
        (row0, row1): (&[u16], &[u16]),
        ca: &[i32],
        (dxa, dxb): (&[f64], &[f64]),
        (dya, dyb): (f64, f64),
        out: &mut [u16],
    ) -> usize {
        let n = ca.len().min(dxa.len()).min(dxb.len()).min(out.len()) / 4 * 4;
        debug_assert!(
            ca[..n]
                .iter()
                .all(|&c| (c as usize) + 1 < row0.len().min(row1.len()))
        );
        let (ya, yb) = (_mm256_set1_pd(dya), _mm256_set1_pd(dyb));
        let (lo, zero) = (_mm_set1_epi32(0xffff), _mm256_setzero_si256());
        let mut j = 0;
        while j < n {
            // SAFETY: j + 4 ≤ n ≤ every slice's length; the gathered words lie inside the rows
            // (the caller's contract).
            unsafe {
                let idx = _mm_loadu_si128(ca.as_ptr().add(j) as *const __m128i);
                let g0 = _mm_i32gather_epi32::<2>(row0.as_ptr() as *const i32, idx);
                let g1 = _mm_i32gather_epi32::<2>(row1.as_ptr() as *const i32, idx);
                let (xa, xb) = (
                    _mm256_loadu_pd(dxa.as_ptr().add(j)),
                    _mm256_loadu_pd(dxb.as_ptr().add(j)),
                );
                let cands = [
                    (_mm_and_si128(g0, lo), _mm256_add_pd(xa, ya)),
                    (_mm_srli_epi32::<16>(g0), _mm256_add_pd(xb, ya)),
                    (_mm_and_si128(g1, lo), _mm256_add_pd(xa, yb)),
                    (_mm_srli_epi32::<16>(g1), _mm256_add_pd(xb, yb)),
                ];
                let mut key = _mm256_set1_pd(f64::INFINITY);
                let mut best = zero;
                for (v, k) in cands {
                    let v = _mm256_cvtepu32_epi64(v);
                    let better = _mm256_and_si256(
                        _mm256_cmpgt_epi64(v, zero),
                        _mm256_castpd_si256(_mm256_cmp_pd::<_CMP_LT_OQ>(k, key)),
                    );
                    key = _mm256_blendv_pd(key, k, _mm256_castsi256_pd(better));
                    best = _mm256_blendv_epi8(best, v, better);
                }
                let mut lanes = [0u64; 4];
                _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, best);
                for (o, l) in out[j..j + 4].iter_mut().zip(lanes) {
                    *o = l as u16;
                }
            }
            j += 4;
        }
        n
    }

    /// Nearest rotation of one covered span for u16 depth → f32 metres, eight samples per step:
    /// sample k reads `src[clamp(v_k >> 32)·w + clamp(u_k >> 32)]` with `(u_k, v_k) = (u, v) +
    /// k·(du, dv)` (32.32 fixed point, exactly the scalar loop's positions), and goes to
    /// `out[k]`, or `out[len − 1 − k]` when `rev`. Returns how many leading samples it wrote (a
    /// multiple of 8); the caller does the rest.
    ///
    /// # Safety
    /// The CPU must support AVX2; `2 ≤ src.len() ≤ i32::MAX` and `src.len() ≥ w·h`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn rotate_span_metres_avx2(
        src: &[u16],
        w: usize,
        h: usize,
        out: &mut [f32],
        (u, v): (i64, i64),
        (du, dv): (i64, i64),
        rev: bool,
    ) -> usize {
        let n = out.len() / 8 * 8;
        let lanes = |p: i64, d: i64| {
            let at = |k: i64| p.wrapping_add(k.wrapping_mul(d));
            (
                _mm256_setr_epi64x(at(0), at(1), at(2), at(3)),
                _mm256_setr_epi64x(at(4), at(5), at(6), at(7)),
            )
        };
        let ((mut u0, mut u1), (mut v0, mut v1)) = (lanes(u, du), lanes(v, dv));
        let (su, sv) = (
            _mm256_set1_epi64x(du.wrapping_mul(8)),
            _mm256_set1_epi64x(dv.wrapping_mul(8)),
        );
        // The high 32 bits of each 64-bit position, as signed ints: the arithmetic `>> 32`.
        let odd = _mm256_setr_epi32(1, 3, 5, 7, 1, 3, 5, 7);
        let high = |a: __m256i, b: __m256i| {
            _mm256_permute2x128_si256::<0x20>(
                _mm256_permutevar8x32_epi32(a, odd),
                _mm256_permutevar8x32_epi32(b, odd),
            )
        };
        let zero = _mm256_setzero_si256();
        let (wm, hm) = (_mm256_set1_epi32(w as i32 - 1), _mm256_set1_epi32(h as i32 - 1));
        let (wv, last) = (
            _mm256_set1_epi32(w as i32),
            _mm256_set1_epi32(src.len() as i32 - 2),
        );
        let (lo16, scale) = (_mm256_set1_epi32(0xffff), _mm256_set1_ps(1.0 / 256.0));
        let reverse = _mm256_setr_epi32(7, 6, 5, 4, 3, 2, 1, 0);
        let mut k = 0;
        while k < n {
            let ix = _mm256_min_epi32(_mm256_max_epi32(high(u0, u1), zero), wm);
            let iy = _mm256_min_epi32(_mm256_max_epi32(high(v0, v1), zero), hm);
            let idx = _mm256_add_epi32(_mm256_mullo_epi32(iy, wv), ix);
            // A 32-bit gather reads two values; the very last one is read as the high half of
            // the word before it, so no read passes the end of `src`.
            let at = _mm256_min_epi32(idx, last);
            // SAFETY: 0 ≤ at ≤ len − 2, so each 4-byte read lies inside `src`.
            let word = unsafe { _mm256_i32gather_epi32::<2>(src.as_ptr() as *const i32, at) };
            let shift = _mm256_slli_epi32::<4>(_mm256_sub_epi32(idx, at));
            let val = _mm256_and_si256(_mm256_srlv_epi32(word, shift), lo16);
            // v / 256 == v · (1/256) exactly (a power of two).
            let m = _mm256_mul_ps(_mm256_cvtepi32_ps(val), scale);
            // SAFETY: k + 8 ≤ n ≤ out.len(), both for k and for the mirrored position.
            unsafe {
                if rev {
                    let r = _mm256_permutevar8x32_ps(m, reverse);
                    _mm256_storeu_ps(out.as_mut_ptr().add(out.len() - k - 8), r);
                } else {
                    _mm256_storeu_ps(out.as_mut_ptr().add(k), m);
                }
            }
            (u0, u1) = (_mm256_add_epi64(u0, su), _mm256_add_epi64(u1, su));
            (v0, v1) = (_mm256_add_epi64(v0, sv), _mm256_add_epi64(v1, sv));
            k += 8;
        }
        n
    }

    /// [`warp_span_sse41`] two pixels per step, one in each 128-bit lane, over the stretch of
    /// the span whose taps all lie well inside the frame (with `xi ≤ w − 3`, so that each
    /// 8-byte row load stays in the frame); the pixels before and after it, and an odd last
    /// one, go through [`warp_span_sse41`]. Positions are linear along the span and the
    /// frame's interior is convex, so that stretch is one interval, found from its two ends.
    /// Same integers as the scalar kernel.
    ///
    /// # Safety
    /// The CPU must support AVX2 (and so SSE4.1).
    #[target_feature(enable = "avx2")]
    pub unsafe fn warp_span_avx2(
        src: &[u8],
        w: usize,
        h: usize,
        out: &mut [u8],
        (u, v): (i64, i64),
        (du, dv): (i64, i64),
    ) {
        let n = out.len() / 3;
        let at = |k: usize| {
            (
                u.wrapping_add((k as i64).wrapping_mul(du)),
                v.wrapping_add((k as i64).wrapping_mul(dv)),
            )
        };
        let inside = |k: usize| {
            let (uk, vk) = at(k);
            let (xi, yi, _, _) = split(uk, vk);
            xi >= 0 && xi + 3 <= w as i64 && yi >= 0 && yi + 2 <= h as i64
        };
        let Some(a) = (0..n).find(|&k| inside(k)) else {
            // SAFETY: SSE4.1 comes with AVX2.
            unsafe { warp_span_sse41(src, w, h, out, (u, v), (du, dv)) };
            return;
        };
        let b = (a..n).rev().find(|&k| inside(k)).map_or(a, |k| k + 1);
        let pairs_end = a + (b - a) / 2 * 2;
        let (w3, p) = (w * 3, src.as_ptr());
        let (zero, round) = (_mm256_setzero_si256(), _mm256_set1_epi32(1 << (2 * WBITS - 1)));
        let pairs = |r| _mm256_unpacklo_epi8(_mm256_unpacklo_epi8(r, _mm256_srli_si256::<3>(r)), zero);
        let (mut ua, mut va) = at(a);
        let mut k = a;
        while k < pairs_end {
            let (ub, vb) = (ua.wrapping_add(du), va.wrapping_add(dv));
            let (xa, ya, wxa, wya) = split(ua, va);
            let (xb, yb, wxb, wyb) = split(ub, vb);
            let (ia, ib) = (
                (ya as usize * w + xa as usize) * 3,
                (yb as usize * w + xb as usize) * 3,
            );
            // SAFETY: both pixels are inside (see above): each 8-byte load ends within the frame.
            let (r0, r1) = unsafe {
                let l = |i: usize| _mm_loadl_epi64(p.add(i) as *const __m128i);
                (
                    _mm256_set_m128i(l(ib), l(ia)),
                    _mm256_set_m128i(l(ib + w3), l(ia + w3)),
                )
            };
            let (pa, pb) = (
                ((wxa << 16) | (WONE - wxa)) as i32,
                ((wxb << 16) | (WONE - wxb)) as i32,
            );
            let wx = _mm256_setr_epi32(pa, pa, pa, pa, pb, pb, pb, pb);
            let (ta, tb) = ((WONE - wya) as i32, (WONE - wyb) as i32);
            let (ba, bb) = (wya as i32, wyb as i32);
            let val = _mm256_add_epi32(
                _mm256_mullo_epi32(
                    _mm256_madd_epi16(pairs(r0), wx),
                    _mm256_setr_epi32(ta, ta, ta, ta, tb, tb, tb, tb),
                ),
                _mm256_mullo_epi32(
                    _mm256_madd_epi16(pairs(r1), wx),
                    _mm256_setr_epi32(ba, ba, ba, ba, bb, bb, bb, bb),
                ),
            );
            let q = _mm256_srli_epi32::<{ 2 * WBITS as i32 }>(_mm256_add_epi32(val, round));
            let packed = _mm256_packus_epi16(_mm256_packus_epi32(q, zero), zero);
            let qa = _mm_cvtsi128_si32(_mm256_castsi256_si128(packed)).to_le_bytes();
            let qb = _mm_cvtsi128_si32(_mm256_extracti128_si256::<1>(packed)).to_le_bytes();
            out[k * 3..k * 3 + 3].copy_from_slice(&qa[..3]);
            out[k * 3 + 3..k * 3 + 6].copy_from_slice(&qb[..3]);
            (ua, va) = (ub.wrapping_add(du), vb.wrapping_add(dv));
            k += 2;
        }
        // SAFETY: SSE4.1 comes with AVX2.
        unsafe {
            warp_span_sse41(src, w, h, &mut out[..a * 3], (u, v), (du, dv));
            warp_span_sse41(src, w, h, &mut out[pairs_end * 3..], at(pairs_end), (du, dv));
        }
    }

    /// [`super::warp_span`] with the interior blend in SSE4.1: both taps of a row become
    /// (left, right) 16-bit pairs per channel (the row's bytes interleaved with themselves
    /// shifted by one pixel), `pmaddwd` blends them horizontally and 32-bit multiplies
    /// vertically. The integers are exactly the scalar ones: the bilinear form has no
    /// intermediate rounding, so its evaluation order does not matter.
    ///
    /// # Safety
    /// The CPU must support SSE4.1.
    #[target_feature(enable = "sse4.1")]
    pub unsafe fn warp_span_sse41(
        src: &[u8],
        w: usize,
        h: usize,
        out: &mut [u8],
        (mut u, mut v): (i64, i64),
        (du, dv): (i64, i64),
    ) {
        let w3 = w * 3;
        let zero = _mm_setzero_si128();
        let round = _mm_set1_epi32(1 << (2 * WBITS - 1));
        for px in out.chunks_exact_mut(3) {
            let (xi, yi, wx, wy) = split(u, v);
            // Each row load takes 8 bytes (6 used), so the last pixels stay scalar.
            let fast = interior(xi, yi, w, h).filter(|i| i + w3 + 8 <= src.len());
            if let Some(i) = fast {
                let wxv = _mm_set1_epi32(((wx << 16) | (WONE - wx)) as i32);
                // SAFETY: i + w3 + 8 ≤ src.len() was checked above.
                let (r0, r1) = unsafe {
                    let p = src.as_ptr().add(i);
                    (
                        _mm_loadl_epi64(p as *const __m128i),
                        _mm_loadl_epi64(p.add(w3) as *const __m128i),
                    )
                };
                let pairs = |r| _mm_unpacklo_epi8(_mm_unpacklo_epi8(r, _mm_srli_si128::<3>(r)), zero);
                let top = _mm_madd_epi16(pairs(r0), wxv);
                let bot = _mm_madd_epi16(pairs(r1), wxv);
                let val = _mm_add_epi32(
                    _mm_mullo_epi32(top, _mm_set1_epi32((WONE - wy) as i32)),
                    _mm_mullo_epi32(bot, _mm_set1_epi32(wy as i32)),
                );
                let q = _mm_srli_epi32::<{ 2 * WBITS as i32 }>(_mm_add_epi32(val, round));
                let b = _mm_cvtsi128_si32(_mm_packus_epi16(_mm_packus_epi32(q, zero), zero)) as u32;
                (px[0], px[1], px[2]) = (b as u8, (b >> 8) as u8, (b >> 16) as u8);
            } else {
                sample_clamped(src, w, h, u, v, px);
            }
            u = u.wrapping_add(du);
            v = v.wrapping_add(dv);
        }
    }
}

/// Steps 2–3 for depth: nearest rotation (0 where uncovered, the same coverage as the image)
/// and the flip, writing `f(value)` straight into `out`.
fn rotate_flip_into<T: Copy + Default, U: Copy>(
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
fn rotate_flip_with<T: Copy + Default, U: Copy>(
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
    let bx = p.crop.unwrap_or(full_box(h, w));
    let geo: &[u8] = if bx.height <= oh && bx.width <= ow && (p.angle != 0.0 || bx != full_box(oh, ow)) {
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
                warp_rgb8(&g, oh, ow, oh, ow, full_box(oh, ow), p.angle, scratch);
                scratch
            }
        }
    };
    let plane = oh * ow;
    let saturate = p.saturation != 1.0;
    let mut luts = [color_lut(p, 0), color_lut(p, 1), color_lut(p, 2)];
    if let (Some(n), false) = (norm, saturate) {
        // Fold the normalisation into the tables: the same f32 operations, 256 times.
        for (c, lut) in luts.iter_mut().enumerate() {
            for v in lut.iter_mut() {
                *v = (*v - n.mean[c]) * (1.0 / n.std[c]);
            }
        }
    }
    let s = p.saturation as f32;
    let (m, sd) = norm.map_or(([0.0; 3], [1.0; 3]), |n| (n.mean, n.std));
    let inv = sd.map(|s| 1.0 / s);
    let normed = norm.is_some();
    let (r_out, rest) = out.split_at_mut(plane);
    let (g_out, b_out) = rest.split_at_mut(plane);
    // Per row: the colour tables (a gather, scalar) straight into the output planes, then,
    // when asked, saturation and normalisation over those planar rows (element-wise, so it
    // vectorises), with the same f32 operations in the same order as separate passes would use.
    let sat = |r: f32, g: f32, b: f32| {
        let grey = 0.299f32 * r + 0.587f32 * g + 0.114f32 * b;
        (
            (grey + s * (r - grey)).clamp(0.0, 1.0),
            (grey + s * (g - grey)).clamp(0.0, 1.0),
            (grey + s * (b - grey)).clamp(0.0, 1.0),
        )
    };
    for y in 0..oh {
        let srow = &geo[y * ow * 3..(y + 1) * ow * 3];
        let o = y * ow..(y + 1) * ow;
        let (rr, gg, bb) = (&mut r_out[o.clone()], &mut g_out[o.clone()], &mut b_out[o]);
        let dst = rr.iter_mut().zip(gg.iter_mut()).zip(bb.iter_mut());
        let lookup = |px: &[u8]| {
            (
                luts[0][px[0] as usize],
                luts[1][px[1] as usize],
                luts[2][px[2] as usize],
            )
        };
        if p.flip {
            for (((r, g), b), px) in dst.zip(srow.chunks_exact(3).rev()) {
                (*r, *g, *b) = lookup(px);
            }
        } else {
            for (((r, g), b), px) in dst.zip(srow.chunks_exact(3)) {
                (*r, *g, *b) = lookup(px);
            }
        }
        if !saturate {
            continue;
        }
        let dst = rr.iter_mut().zip(gg.iter_mut()).zip(bb.iter_mut());
        if normed {
            for ((r, g), b) in dst {
                let (x, y, z) = sat(*r, *g, *b);
                (*r, *g, *b) = ((x - m[0]) * inv[0], (y - m[1]) * inv[1], (z - m[2]) * inv[2]);
            }
        } else {
            for ((r, g), b) in dst {
                (*r, *g, *b) = sat(*r, *g, *b);
            }
        }
    }
    Ok(())
}

/// `(x − mean[c]) · (1 / std[c])` in place on a planar (3, plane) buffer.
pub fn normalize_planar(out: &mut [f32], plane: usize, n: &Normalize) {
    for (c, ch) in out.chunks_exact_mut(plane).enumerate().take(3) {
        for v in ch {
            *v = (*v - n.mean[c]) * (1.0 / n.std[c]);
        }
    }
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
    Ok(crop_resize_sparse(
        src,
        h,
        w,
        oh,
        ow,
        p.crop.unwrap_or(full_box(h, w)),
        scratch,
    ))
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
    if simd && std::arch::is_x86_feature_detected!("avx2") && geo.len() >= 2 && geo.len() <= i32::MAX as usize
    {
        let fast = |dst: &mut [f32], uv, step, rev, src: &[u16]| {
            // SAFETY: AVX2 was detected; 2 ≤ src.len() ≤ i32::MAX was checked.
            unsafe { x86::rotate_span_metres_avx2(src, ow, oh, dst, uv, step, rev) }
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
    use super::*;
    use crate::resize::{SparseResize, resize_sparse};

    fn frame(h: usize, w: usize) -> (Vec<u8>, Vec<u16>) {
        let mut img = vec![0u8; h * w * 3];
        let mut d = vec![0u16; h * w];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                img[i * 3] = (x * 255 / w) as u8;
                img[i * 3 + 1] = (y * 255 / h) as u8;
                img[i * 3 + 2] = ((x + y) % 256) as u8;
                if (x + 2 * y) % 3 == 0 {
                    d[i] = (1 + i) as u16;
                }
            }
        }
        (img, d)
    }

    #[test]
    fn determinism_and_ranges() {
        let cfg = AugmentConfig::student();
        let a = AugmentParams::draw(&cfg, &mut sample_rng(1, 2, 3), 64, 128);
        let b = AugmentParams::draw(&cfg, &mut sample_rng(1, 2, 3), 64, 128);
        assert_eq!(a, b);
        let mut flips = 0;
        let mut crops = 0;
        for i in 0..2000 {
            let p = AugmentParams::draw(&cfg, &mut sample_rng(7, 0, i), 64, 128);
            flips += p.flip as usize;
            if p.color {
                assert!((0.9..=1.1).contains(&p.gamma));
                assert!((0.8..=1.2).contains(&p.brightness));
                assert!(p.gain.iter().all(|g| (0.8..=1.2).contains(g)));
                assert!((0.8..=1.2).contains(&p.saturation));
            } else {
                assert_eq!(
                    (p.gamma, p.brightness, p.gain, p.saturation),
                    (1.0, 1.0, [1.0; 3], 1.0)
                );
            }
            if let Some(c) = p.crop {
                crops += 1;
                assert!(c.top + c.height <= 64 && c.left + c.width <= 128);
                assert!(c.height >= 51 && c.width >= 102);
            }
            assert!(p.angle.abs() <= 2.5);
        }
        assert!((850..1150).contains(&flips), "{flips}");
        assert!((850..1150).contains(&crops), "{crops}");
        // Different epoch → different draws.
        let c = AugmentParams::draw(&cfg, &mut sample_rng(1, 3, 3), 64, 128);
        assert_ne!(a, c);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_warps_equal_scalar() {
        if !std::arch::is_x86_feature_detected!("sse4.1") {
            return;
        }
        let mut st = sample_rng(8, 0, 0);
        for (h, w) in [(2, 2), (3, 5), (37, 61), (64, 128)] {
            let src: Vec<u8> = (0..h * w * 3).map(|_| st.next_u32() as u8).collect();
            for _ in 0..200 {
                let n = 1 + below(&mut st, 2 * w as u64) as usize;
                // Start anywhere around the frame (edges, corners, outside), any direction.
                let pos = |st: &mut Pcg64, size: usize| ((unit(st) * (size + 4) as f64 - 1.0) * FIX) as i64;
                let uv = (pos(&mut st, w), pos(&mut st, h));
                let step = |st: &mut Pcg64| ((unit(st) * 2.5 - 1.25) * FIX) as i64;
                let d = (step(&mut st), step(&mut st));
                let (mut a, mut b) = (vec![0u8; 3 * n], vec![0u8; 3 * n]);
                warp_span(&src, w, h, &mut a, uv, d);
                unsafe { x86::warp_span_sse41(&src, w, h, &mut b, uv, d) };
                assert_eq!(a, b, "{h}x{w} start {uv:?} step {d:?}");
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut c = vec![0u8; 3 * n];
                    unsafe { x86::warp_span_avx2(&src, w, h, &mut c, uv, d) };
                    assert_eq!(a, c, "avx2 {h}x{w} start {uv:?} step {d:?}");
                }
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

    #[test]
    fn fast_sparse_nearest_equals_resize_sparse() {
        let mut rng = sample_rng(3, 1, 4);
        for (h, w, b, oh, ow) in [
            (
                20,
                30,
                CropBox {
                    top: 2,
                    left: 3,
                    height: 16,
                    width: 25,
                },
                20,
                30,
            ),
            (
                20,
                30,
                CropBox {
                    top: 0,
                    left: 0,
                    height: 20,
                    width: 30,
                },
                9,
                13,
            ),
            (
                17,
                23,
                CropBox {
                    top: 1,
                    left: 5,
                    height: 11,
                    width: 17,
                },
                40,
                51,
            ),
            (
                64,
                128,
                CropBox {
                    top: 6,
                    left: 11,
                    height: 53,
                    width: 107,
                },
                64,
                128,
            ),
            // Touching the right and bottom edges: the last gathers end at the buffer's end.
            (
                40,
                61,
                CropBox {
                    top: 7,
                    left: 12,
                    height: 33,
                    width: 49,
                },
                40,
                61,
            ),
            // Exactly 1.25×: candidates at equal distances, where the row-major tie-break decides.
            (
                32,
                40,
                CropBox {
                    top: 0,
                    left: 0,
                    height: 32,
                    width: 40,
                },
                40,
                50,
            ),
        ] {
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
                    let mut got = Vec::new();
                    sparse_nearest_with(&src, w, b, ow, oh, &mut got, simd);
                    assert_eq!(got, want, "{h}x{w} {b:?} -> {oh}x{ow} @ {density}, simd {simd}");
                }
            }
        }
    }

    #[test]
    fn json_presets_and_overrides() {
        let c = AugmentConfig::from_json(r#"{"preset": "default", "rotate_deg": 0.0}"#).unwrap();
        assert_eq!(c.hflip_p, 0.5);
        assert_eq!(c.rotate_deg, 0.0);
        assert!(AugmentConfig::from_json(r#"{"hflip": 0.5}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"hflip_p": 1.5}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"preset": "wild"}"#).is_err());
        let s = AugmentConfig::student();
        assert_eq!(AugmentConfig::from_json(&s.to_json()).unwrap(), s);
    }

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

    #[test]
    fn photometric_identity_and_normalised_lut() {
        let (h, w) = (4, 5);
        let (img, _) = frame(h, w);
        let mut p = AugmentParams::identity();
        p.color = true;
        p.gamma = 1.05;
        p.brightness = 0.95;
        p.gain = [1.1, 0.9, 1.0];
        let mut a = vec![0f32; 3 * h * w];
        let mut b = vec![0f32; 3 * h * w];
        let n = Normalize::IMAGENET;
        augment_image(&img, h, w, h, w, &p, None, &mut a).unwrap();
        normalize_planar(&mut a, h * w, &n);
        augment_image(&img, h, w, h, w, &p, Some(&n), &mut b).unwrap();
        assert_eq!(
            a, b,
            "folding the normalisation into the table must not change a bit"
        );
    }
}
