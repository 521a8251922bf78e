//! The AVX2 kernel of the sparse gather for u16 maps, called only where the CPU has AVX2
//! (detected at run time by the caller).

use std::arch::x86_64::*;

/// The 2×2 loop of [`super::sparse::gather_2x2`] for u16 maps, four output pixels at a time:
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
