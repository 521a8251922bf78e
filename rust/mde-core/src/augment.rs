//! Per-sample augmentation (SPEC §1.6 input noise), deterministic given `(seed, epoch, index)`.
//!
//! The parameters of one sample are drawn from a PCG-64 generator seeded from
//! `(seed, epoch, index)` ([`sample_rng`]), always in the same order and always all of them, so
//! a parameter never depends on thread scheduling, world size or which other operations are
//! switched on. They are then applied in a fixed order:
//!
//! 1. **crop-rescale** (or a plain resize when the output size differs from the stored size):
//!    an integer box of side scale `s` of the frame, resized back to the output size, antialiased
//!    bilinear for the image and sparse-aware nearest ([`resize_sparse`]) for depth;
//! 2. **rotation** by `angle` degrees about the output centre (counter-clockwise for a positive
//!    angle): bilinear for the image, nearest for depth; pixels whose source falls outside the
//!    frame become black / invalid (0) depth;
//! 3. **horizontal flip** of image and depth together;
//! 4. **photometric** (the "colour" block, all-or-nothing with probability `color_p`), on
//!    values in [0, 1]: `x ← clip(x^gamma · brightness · gain[c], 0, 1)` per channel (computed in
//!    f64 on the 256 possible inputs, then rounded to f32), then optionally
//!    `x ← clip(grey + saturation·(x − grey), 0, 1)` with `grey = 0.299 r + 0.587 g + 0.114 b` (f32);
//! 5. optional normalisation `(x − mean[c]) / std[c]` in f32 (the loader's, not the augmentation's).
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
use crate::resize::{SparseResize, resize_sparse};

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
            Some(serde_json::Value::String(p)) => Self::preset(&p)
                .ok_or_else(|| bad(format!("unknown preset {p:?} (expected one of {:?})", Self::PRESETS)))?,
            Some(other) => return Err(bad(format!("preset must be a string, got {other}"))),
        };
        let mut merged = serde_json::to_value(&base).expect("config serialises");
        let m = merged.as_object_mut().expect("config is an object");
        for (k, val) in obj.iter() {
            if !m.contains_key(k) {
                return Err(bad(format!("unknown key {k:?} (expected one of {:?})", m.keys().collect::<Vec<_>>())));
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
        for (n, p) in [("hflip_p", self.hflip_p), ("color_p", self.color_p), ("crop_p", self.crop_p), ("rotate_p", self.rotate_p)] {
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
                return bad(format!("{n} = [{lo}, {hi}] must be finite, ordered and non-negative (gamma positive)"));
            }
        }
        let [lo, hi] = self.crop_scale;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return bad(format!("crop_scale = [{lo}, {hi}] must satisfy 0 < lo <= hi <= 1"));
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
            p.crop = Some(CropBox { top, left, height: ch, width: cw });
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
    Pcg64::new(((b as u128) << 64) | c as u128, ((s as u128) << 64) | 0x5851_F42D_4C95_7F2D)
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
    pub const IMAGENET: Self = Self { mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };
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
        return Err(CoreError::Invalid(format!("{what} has {got} values, expected {want}")));
    }
    Ok(())
}

fn full_box(h: usize, w: usize) -> CropBox {
    CropBox { top: 0, left: 0, height: h, width: w }
}

/// Step 1 for the image: crop box (or the whole frame) resized to the output size.
fn crop_resize_rgb8<'a>(src: &'a [u8], h: usize, w: usize, oh: usize, ow: usize, b: CropBox) -> Result<Cow<'a, [u8]>> {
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
    let opts = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear)).crop(
        b.left as f64,
        b.top as f64,
        b.width as f64,
        b.height as f64,
    );
    Resizer::new().resize(&img, &mut dst, &opts).map_err(|e| CoreError::Invalid(format!("augment: resize: {e}")))?;
    Ok(Cow::Owned(dst.into_vec()))
}

/// Step 1 for depth: crop box resized with sparse-aware nearest.
fn crop_resize_sparse<'a, T: Copy + PartialOrd + Default>(
    src: &'a [T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
) -> Result<Cow<'a, [T]>> {
    if b == full_box(h, w) && (oh, ow) == (h, w) {
        return Ok(Cow::Borrowed(src));
    }
    let crop: Cow<[T]> = if b == full_box(h, w) {
        Cow::Borrowed(src)
    } else {
        let mut v = Vec::with_capacity(b.height * b.width);
        for r in b.top..b.top + b.height {
            v.extend_from_slice(&src[r * w + b.left..r * w + b.left + b.width]);
        }
        Cow::Owned(v)
    };
    if (b.height, b.width) == (oh, ow) {
        return Ok(Cow::Owned(crop.into_owned()));
    }
    Ok(Cow::Owned(resize_sparse(&crop, b.width, b.height, ow, oh, SparseResize::Nearest)?))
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
        Self { sin, cos, cx: w as f64 / 2.0, cy: h as f64 / 2.0, w: w as f64, h: h as f64 }
    }
    #[inline]
    fn source(&self, x: usize, y: usize) -> Option<(f64, f64)> {
        let dx = x as f64 + 0.5 - self.cx;
        let dy = y as f64 + 0.5 - self.cy;
        let sx = self.cx + self.cos * dx - self.sin * dy;
        let sy = self.cy + self.sin * dx + self.cos * dy;
        (sx >= 0.0 && sx < self.w && sy >= 0.0 && sy < self.h).then_some((sx, sy))
    }
}

/// Step 2 for the image: bilinear rotation of an RGB8 frame, black where uncovered.
fn rotate_rgb8(src: &[u8], h: usize, w: usize, angle: f64) -> Vec<u8> {
    let rot = Rotation::new(angle, h, w);
    let mut out = vec![0u8; h * w * 3];
    let (wi, hi) = (w as isize - 1, h as isize - 1);
    for y in 0..h {
        let row = &mut out[y * w * 3..(y + 1) * w * 3];
        for x in 0..w {
            let Some((sx, sy)) = rot.source(x, y) else { continue };
            let (u, v) = (sx - 0.5, sy - 0.5);
            let (x0, y0) = (u.floor(), v.floor());
            let (fx, fy) = ((u - x0) as f32, (v - y0) as f32);
            let (x0, y0) = (x0 as isize, y0 as isize);
            let xa = x0.clamp(0, wi) as usize;
            let xb = (x0 + 1).clamp(0, wi) as usize;
            let ya = y0.clamp(0, hi) as usize;
            let yb = (y0 + 1).clamp(0, hi) as usize;
            let (p00, p01) = ((ya * w + xa) * 3, (ya * w + xb) * 3);
            let (p10, p11) = ((yb * w + xa) * 3, (yb * w + xb) * 3);
            for c in 0..3 {
                let top = src[p00 + c] as f32 * (1.0 - fx) + src[p01 + c] as f32 * fx;
                let bot = src[p10 + c] as f32 * (1.0 - fx) + src[p11 + c] as f32 * fx;
                let val = top * (1.0 - fy) + bot * fy;
                row[x * 3 + c] = (val + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// Step 2 for depth: nearest rotation, 0 where uncovered.
fn rotate_nearest<T: Copy + Default>(src: &[T], h: usize, w: usize, angle: f64) -> Vec<T> {
    let rot = Rotation::new(angle, h, w);
    let mut out = vec![T::default(); h * w];
    for y in 0..h {
        for x in 0..w {
            if let Some((sx, sy)) = rot.source(x, y) {
                let (ix, iy) = ((sx as usize).min(w - 1), (sy as usize).min(h - 1));
                out[y * w + x] = src[iy * w + ix];
            }
        }
    }
    out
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
    check_len("image", src.len(), h * w * 3)?;
    check_len("image output", out.len(), oh * ow * 3)?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(CoreError::Invalid("augment: sizes must be positive".into()));
    }
    let geo = crop_resize_rgb8(src, h, w, oh, ow, p.crop.unwrap_or(full_box(h, w)))?;
    let geo: Cow<[u8]> = if p.angle != 0.0 { Cow::Owned(rotate_rgb8(&geo, oh, ow, p.angle)) } else { geo };
    let plane = oh * ow;
    let saturate = p.saturation != 1.0;
    for c in 0..3 {
        let mut lut = color_lut(p, c);
        if let (Some(n), false) = (norm, saturate) {
            // Fold the normalisation into the table: the same f32 operations, 256 times.
            for v in lut.iter_mut() {
                *v = (*v - n.mean[c]) / n.std[c];
            }
        }
        let dst = &mut out[c * plane..(c + 1) * plane];
        for y in 0..oh {
            let srow = &geo[y * ow * 3..(y + 1) * ow * 3];
            let drow = &mut dst[y * ow..(y + 1) * ow];
            if p.flip {
                for (x, d) in drow.iter_mut().enumerate() {
                    *d = lut[srow[(ow - 1 - x) * 3 + c] as usize];
                }
            } else {
                for (d, px) in drow.iter_mut().zip(srow.chunks_exact(3)) {
                    *d = lut[px[c] as usize];
                }
            }
        }
    }
    if saturate {
        let s = p.saturation as f32;
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for ((r, g), b) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()) {
            let grey = 0.299f32 * *r + 0.587f32 * *g + 0.114f32 * *b;
            *r = (grey + s * (*r - grey)).clamp(0.0, 1.0);
            *g = (grey + s * (*g - grey)).clamp(0.0, 1.0);
            *b = (grey + s * (*b - grey)).clamp(0.0, 1.0);
        }
        if let Some(n) = norm {
            normalize_planar(out, plane, n);
        }
    }
    Ok(())
}

/// `(x − mean[c]) / std[c]` in place on a planar (3, plane) buffer.
pub fn normalize_planar(out: &mut [f32], plane: usize, n: &Normalize) {
    for (c, ch) in out.chunks_exact_mut(plane).enumerate().take(3) {
        for v in ch {
            *v = (*v - n.mean[c]) / n.std[c];
        }
    }
}

/// Apply the geometric part of `p` to a depth map (0 = invalid) of `h`×`w` into `out`
/// (`oh`×`ow`). Values are moved, never blended.
pub fn augment_depth<T: Copy + PartialOrd + Default>(
    src: &[T],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    out: &mut [T],
) -> Result<()> {
    check_len("depth", src.len(), h * w)?;
    check_len("depth output", out.len(), oh * ow)?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(CoreError::Invalid("augment: sizes must be positive".into()));
    }
    let geo = crop_resize_sparse(src, h, w, oh, ow, p.crop.unwrap_or(full_box(h, w)))?;
    let geo: Cow<[T]> = if p.angle != 0.0 { Cow::Owned(rotate_nearest(&geo, oh, ow, p.angle)) } else { geo };
    for (srow, drow) in geo.chunks_exact(ow).zip(out.chunks_exact_mut(ow)) {
        if p.flip {
            for (d, s) in drow.iter_mut().zip(srow.iter().rev()) {
                *d = *s;
            }
        } else {
            drow.copy_from_slice(srow);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
                assert_eq!((p.gamma, p.brightness, p.gain, p.saturation), (1.0, 1.0, [1.0; 3], 1.0));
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
        let cfg = AugmentConfig { rotate_p: 1.0, rotate_deg: 10.0, crop_p: 1.0, crop_scale: [0.5, 0.9], ..AugmentConfig::none() };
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
        assert_eq!(a, b, "folding the normalisation into the table must not change a bit");
    }
}
