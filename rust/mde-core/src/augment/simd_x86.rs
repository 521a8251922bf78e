//! The x86 kernels of the augmentation: the image warp's span (SSE4.1, AVX2) and depth's
//! nearest rotation to metres (AVX2). Each is used only where the CPU has its instruction set
//! (detected at run time by the caller) and reproduces its scalar counterpart exactly (unit
//! tests compare them). The sparse resize's kernel lives with it in `resize`.

use super::warp::{WBITS, WONE, interior, sample_clamped, split};
use std::arch::x86_64::*;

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

/// [`super::warp::warp_span`] with the interior blend in SSE4.1: both taps of a row become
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
