//! The crate's random numbers: PCG-64 generators keyed on `(seed, epoch, index, stream)`.
//!
//! Every random choice in mde-core (augmentation parameters, the loader's permutations, test
//! data) comes from a generator built here, so a draw depends only on its key, never on thread
//! scheduling or on how many draws other keys consumed. The key mixing, the stream numbers and
//! the conversions below are part of the reproducibility contract (docs/loader.md): changing
//! any of them changes every batch.

use rand_core::Rng;
use rand_pcg::Pcg64;

/// Stream of the per-sample augmentation parameters ([`sample_rng`]).
pub const STREAM_AUGMENT: u64 = 0;
/// Stream of the loader's per-epoch order.
pub const STREAM_EPOCH: u64 = 1;
/// Stream of the loader's per-source permutations.
pub const STREAM_SOURCE: u64 = 2;
/// Stream of the loader's CutMix draws, one generator per target sample (keyed like
/// [`sample_rng`], so switching CutMix on leaves every other draw as it was).
pub const STREAM_CUTMIX: u64 = 3;
/// Stream of the loader's quasi-random order (record batches permuted, then rows within a
/// window of them), used only with `LoaderOptions::quasi_window` > 0.
pub const STREAM_QUASI: u64 = 4;

/// SplitMix64's finaliser: a bijective 64-bit mixer.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A PCG-64 generator for `(seed, epoch, index)` in the domain `stream` (see the `STREAM_*`
/// constants).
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
    keyed_rng(seed, epoch, index, STREAM_AUGMENT)
}

/// Uniform in [0, 1) with 53 random bits.
#[inline]
pub fn unit(rng: &mut Pcg64) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Uniform in `[lo, hi)` (one draw, even when `lo == hi`, so the draw order never depends on
/// the configuration).
#[inline]
pub fn range(rng: &mut Pcg64, [lo, hi]: [f64; 2]) -> f64 {
    lo + (hi - lo) * unit(rng)
}

/// Uniform integer in [0, n) (multiply-shift; the bias is below 2⁻⁶⁴·n).
#[inline]
pub fn below(rng: &mut Pcg64, n: u64) -> u64 {
    ((rng.next_u64() as u128 * n as u128) >> 64) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_pinned() {
        // Values of the generator as it stood when it moved here: any change to the key
        // mixing or the conversions would silently change every batch and shard.
        let mut r = sample_rng(1, 2, 3);
        assert_eq!(r.next_u64(), 0x7c83_651a_5cbc_e5f9);
        assert_eq!(unit(&mut r), 0.6292064234217397);
        assert_eq!(below(&mut r, 1000), 750);
        assert_eq!(
            keyed_rng(u64::MAX, 7, 11, STREAM_SOURCE).next_u64(),
            0x0e36_64b8_a06d_277c
        );
        assert_eq!(mix64(12345), 0x2211_8258_a9d1_11a0);
    }
}
