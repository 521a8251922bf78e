//! The image's geometric pass: crop-rescale and rotation folded into one bilinear warp, with
//! the scalar span kernel (and its helpers) that the SIMD kernels in [`super::simd_x86`]
//! reproduce integer for integer.

use super::CropBox;
use super::geometry::{FIX, Rotation};
#[cfg(target_arch = "x86_64")]
use super::simd_x86;

pub(super) const WBITS: u32 = 11;
pub(super) const WONE: u32 = 1 << WBITS;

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
pub(super) fn warp_rgb8(
    src: &[u8],
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    b: CropBox,
    angle: f64,
    out: &mut Vec<u8>,
) {
    // The SIMD spans below read the frame through raw pointers, bounded by w and h only: what
    // keeps them inside `src` is this (the callers' size checks make it hold; a corrupt row's
    // sizes are refused before it gets here).
    assert!(
        src.len() >= h * w * 3,
        "warp_rgb8: a {}-byte frame for {h}x{w}x3",
        src.len()
    );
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
            unsafe { simd_x86::warp_span_avx2(src, w, h, span, (u, v), (du, dv)) };
            continue;
        }
        #[cfg(target_arch = "x86_64")]
        if sse41 {
            // SAFETY: SSE4.1 was detected at run time.
            unsafe { simd_x86::warp_span_sse41(src, w, h, span, (u, v), (du, dv)) };
            continue;
        }
        warp_span(src, w, h, span, (u, v), (du, dv));
    }
}

/// Bilinear sample position `(u, v)` (32.32 fixed point, +1) → top-left tap `(xi, yi)` (may lie
/// outside the frame) and the 11-bit weights `(wx, wy)`.
#[inline(always)]
pub(super) fn split(u: i64, v: i64) -> (i64, i64, u32, u32) {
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
pub(super) fn interior(xi: i64, yi: i64, w: usize, h: usize) -> Option<usize> {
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
pub(super) fn sample_clamped(src: &[u8], w: usize, h: usize, u: i64, v: i64, px: &mut [u8]) {
    let (xa, xb, ya, yb, wx, wy) = taps(w, h, u, v);
    let g = |y: usize, x: usize, k: usize| src[(y * w + x) * 3 + k];
    for k in 0..3 {
        px[k] = bilerp(g(ya, xa, k), g(ya, xb, k), g(yb, xa, k), g(yb, xb, k), wx, wy);
    }
}

/// The output pixels of one row span, source position `(u, v)` stepping by `(du, dv)`.
pub(super) fn warp_span(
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

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use rand_core::Rng;
    use rand_pcg::Pcg64;

    use super::*;
    use crate::rng::{below, sample_rng, unit};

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
                unsafe { simd_x86::warp_span_sse41(&src, w, h, &mut b, uv, d) };
                assert_eq!(a, b, "{h}x{w} start {uv:?} step {d:?}");
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut c = vec![0u8; 3 * n];
                    unsafe { simd_x86::warp_span_avx2(&src, w, h, &mut c, uv, d) };
                    assert_eq!(a, c, "avx2 {h}x{w} start {uv:?} step {d:?}");
                }
            }
        }
    }
}
